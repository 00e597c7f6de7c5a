"""The learning core: F-ML-IRL learners for finite MDPs and continuous control (SAC)."""
