"""irl/shapes.py gives, from the settings alone, exactly the groups a real learner has: the same
groups, tensor names (in order), dtypes and shapes, for every method and a finite and a
continuous task."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from fmlirl.common.shards import load_shard
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.irl.shapes import group_shapes

PENDULUM = "Pendulum-v1"
SMALL_SAC = {"hidden": [24, 16, 8]}


def learner_spec(env_id: str, config: LearnerConfig, shard: Path) -> dict[str, Any]:
    """A real learner's groups as name -> [(tensor, dtype, shape)], in order."""
    learner = make_learner(env_id, [load_shard(shard, space_spec(env_id))], config, seed=3)
    groups = learner.get_groups(learner.group_names)
    return {g: [(n, str(t.dtype).removeprefix("torch."), tuple(t.shape)) for n, t in ts.items()]
            for g, ts in groups.items()}


def computed(env_id: str, config: LearnerConfig) -> dict[str, Any]:
    return {g: [(n, d, sh) for n, (d, sh) in ts.items()]
            for g, ts in group_shapes(env_id, config).items()}


@pytest.mark.parametrize("irl", [
    {"method": "mlirl"},
    {"method": "mlirl", "reward_input": "s", "reward_hidden": [7]},
    {"method": "mlirl", "terminations": "absorbing"},
    {"method": "gail", "disc_hidden": 9},
    {"method": "fkl"},
    {"method": "rkl", "reward_input": "sa"},
    {"method": "js", "reward_hidden": [5, 6, 7]},
    {"method": "bc"},
])
def test_continuous_groups_match_a_learner(irl: dict[str, Any],
                                           bundled: Callable[[str], list[Path]]) -> None:
    config = LearnerConfig.model_validate({"irl": {**irl, "env_steps": 1, "agent_trajectories": 1},
                                           "sac": SMALL_SAC})
    want = learner_spec(PENDULUM, config, bundled(PENDULUM)[0])
    assert computed(PENDULUM, config) == want
    assert list(want) == (["actor"] if irl["method"] == "bc" else ["reward", "critic", "actor"])


def test_the_default_continuous_settings_match_a_learner(bundled: Callable[[str], list[Path]]) -> None:
    config = LearnerConfig.model_validate({"irl": {"env_steps": 1, "agent_trajectories": 1}})
    assert computed(PENDULUM, config) == learner_spec(PENDULUM, config, bundled(PENDULUM)[0])


@pytest.mark.parametrize("env_id", [GRIDWORLD_ID, "FrozenLake8x8-v1"])
@pytest.mark.parametrize("reward", ["auto", "tabular", "state", "linear"])
def test_finite_groups_match_a_learner(env_id: str, reward: str,
                                       bundled: Callable[[str], list[Path]]) -> None:
    config = LearnerConfig.model_validate({"finite": {"reward": reward}})
    assert computed(env_id, config) == learner_spec(env_id, config, bundled(env_id)[0])


def test_a_finite_mdp_has_no_baselines() -> None:
    config = LearnerConfig.model_validate({"irl": {"method": "gail"}})
    with pytest.raises(ValueError, match="finite MDP"):
        group_shapes(GRIDWORLD_ID, config)


def test_no_parameters_are_allocated_nor_random_draws_made() -> None:
    before = torch.random.get_rng_state()
    group_shapes(PENDULUM, LearnerConfig.model_validate({"sac": {"hidden": [4096, 4096]}}))
    assert torch.equal(torch.random.get_rng_state(), before)
