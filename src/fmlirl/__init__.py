"""fmlirl: federated maximum-likelihood inverse reinforcement learning (F-ML-IRL).

Subpackages, from the bottom up (``tests/test_layering.py`` checks that imports only go up):

- ``fmlirl.common``: shard format, tensors on disk, atomic files, aggregation (eq. 13-15),
  settings loading, the wire format, credentials, logging; imports nothing else of ours.
- ``fmlirl.proto``: the ``fmlirl.v1`` wire contract and its generated code.
- ``fmlirl.irl``: the learning core (finite-MDP theory, SAC, the continuous learner and its
  baselines, the in-process federation, presets, experts); no networking.
- ``fmlirl.server`` and ``fmlirl.client``: ``fml-server`` and ``fml-client``, over gRPC; they
  never import each other.
- ``fmlirl.bench``: benchmarks, their reports and plots, the experiment-only attacks.
- ``fmlirl.cli``: the ``fml`` command; nothing imports it.
- ``fmlirl.data``: the bundled demonstration shards.

In the repository each subpackage is a top-level folder of the same name; ``src/fmlirl/`` holds
this file and one relative symlink per folder (README, "What is here").
"""

__version__ = "0.1.0"
