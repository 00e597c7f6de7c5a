"""fmlirl: federated maximum-likelihood inverse reinforcement learning (F-ML-IRL).

Subpackages: ``fmlirl.common`` (data formats, tensors, aggregation; imports nothing else of
ours), ``fmlirl.irl`` (the learning core, no networking) and ``fmlirl.cli`` (the ``fml``
command).
"""

__version__ = "0.1.0"
