"""Bundled demonstration shards, installed with the package (``fmlirl.data``).

``<env id>/*.npz`` (one shard per expertise level) and ``<env id>/experts.json`` for the demo's
and the tests' defaults: :func:`fmlirl.common.shards.bundled_shards` finds them, from a checkout
and from an installed wheel alike. ``paper/`` (the benchmark's level pools) and the experts'
``checkpoints/`` stay in the repository and are not part of the wheel (README.md here).
"""
