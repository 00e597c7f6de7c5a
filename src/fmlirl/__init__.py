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
this file and one relative symlink per folder (README, "How the code is laid out").

The learned reward's API is exported here, loaded on first use (``import fmlirl`` stays cheap,
no torch): ``fmlirl.load_reward``, ``fmlirl.LearnedReward``, ``fmlirl.RewardWrapper``
(:mod:`fmlirl.irl.reward_file`, docs/reward.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_LAZY = {"load_reward": "fmlirl.irl.reward_file", "LearnedReward": "fmlirl.irl.reward_file",
         "RewardWrapper": "fmlirl.irl.reward_file", "RewardFileError": "fmlirl.irl.reward_file"}
__all__ = ["LearnedReward", "RewardFileError", "RewardWrapper", "__version__", "load_reward"]

if TYPE_CHECKING:
    from fmlirl.irl.reward_file import LearnedReward, RewardFileError, RewardWrapper, load_reward


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib  # start-up: only a use of the reward API pays for it (and for torch)

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'fmlirl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
