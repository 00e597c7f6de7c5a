"""The ``fml`` command line."""
