"""Benchmarks, their reports and plots (``fml bench ...``), and the experiment-only attacks.

Nothing in ``fmlirl.irl``, ``fmlirl.common``, ``fmlirl.server`` or ``fmlirl.client`` imports
this package: it drives the learning core from above, as the client daemon and the server do.
"""
