"""F-ML-IRL on finite MDPs with 3 non-iid clients (expert / medium / novice, 3 trajectories each):
dual aggregation matches the centralized upper bound and beats clients learning alone, and
Theorem 1's quantities fall over rounds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.config import RunSettings
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID


def run(env_id: str, mode: str, gradient: str = "exact", step_decay: float = 0.0) -> dict[str, Any]:
    """The cpu preset's run (gridworld M = 40, FrozenLake M = 25, T = 5) on the bundled shards."""
    spec_env = space_spec(env_id)
    shards = [load_shard(p, spec_env) for p in bundled_shards(env_id)]
    settings = RunSettings.model_validate({
        "env": env_id, "aggregate": mode, "seed": 0,
        "finite": {"gradient": gradient, "step_decay": step_decay}})
    summary, history = simulate(settings, shards, progress=False)
    return {**summary, "history": history}


@pytest.fixture(scope="module", params=["fmlirl/Gridworld-v0", "FrozenLake8x8-v1"])
def runs(request: pytest.FixtureRequest) -> dict[str, dict[str, Any]]:
    return {m: run(request.param, m) for m in ("centralized", "dual", "none")}


def test_dual_within_2_percent_of_centralized(runs: dict[str, dict[str, Any]]) -> None:
    rand = runs["dual"]["random_return"]
    central = runs["centralized"]["true_return_mean"]
    dual = runs["dual"]["true_return_mean"]
    assert central > rand
    assert (dual - rand) / (central - rand) >= 0.98


def test_dual_beats_clients_alone(runs: dict[str, dict[str, Any]]) -> None:
    assert runs["dual"]["true_return_mean"] > runs["none"]["true_return_mean"]


def test_dual_synchronises_all_clients(runs: dict[str, dict[str, Any]]) -> None:
    per_client = runs["dual"]["true_return_per_client"]
    assert max(per_client) - min(per_client) < 1e-12


@pytest.mark.parametrize("env_id", ["fmlirl/Gridworld-v0", "FrozenLake8x8-v1"])
def test_theorem1_quantities_fall(env_id: str) -> None:
    """With Theorem 1's step size alpha_0 / (mT + k + 1)^sigma, the log-policy distance and
    ||grad L(theta_bar)|| fall round after round.

    On FrozenLake with a per-state reward and 9 demonstrations no reward reproduces the empirical
    occupancy, so the likelihood has no finite maximiser and ||grad L|| levels off at that
    mismatch instead of reaching 0 (docs/finite-mdp.md); the gridworld's 4 linear features can be
    matched and its gradient keeps falling.
    """
    h = run(env_id, "dual", step_decay=0.5)["history"]
    dist = np.array([x["fed/log_policy_distance"] for x in h])
    grad = np.array([x["fed/grad_L_norm"] for x in h])
    assert dist[-1] < 0.25 * dist[0], dist
    assert grad[-1] < 0.8 * grad[0], grad
    assert (np.diff(grad) <= 1e-9 * grad[0]).mean() > 0.9, grad  # falls in (almost) every round


def test_sampled_gradient_also_learns() -> None:
    """Eq. (11) with sampled trajectories instead of occupancy measures still recovers a policy
    far above random on the gridworld."""
    s = run("fmlirl/Gridworld-v0", "dual", gradient="sampled")
    exact = run("fmlirl/Gridworld-v0", "dual")
    rand = s["random_return"]
    assert (s["true_return_mean"] - rand) / (exact["true_return_mean"] - rand) > 0.9


def test_a_non_finite_aggregate_leaves_the_global_model() -> None:
    """As the server does (server/rounds.py), ``fml simulate`` keeps the global model when a
    round's aggregate is not finite, instead of handing every client NaN."""
    from fmlirl.irl.federation import build_learners, run_round

    class Inf:
        clients = (1,)

        def __call__(self, client: int, round_: int, update: Groups, start: Groups) -> Groups:
            if round_ < 2:
                return update
            return {g: {n: torch.full_like(t, float("inf")) for n, t in ts.items()}
                    for g, ts in update.items()}

        def describe(self) -> dict[str, Any]:
            return {"kind": "inf"}

    settings = RunSettings.model_validate({"env": GRID, "rounds": 2, "local_steps": 1})
    shards = [load_shard(p) for p in bundled_shards(GRID)[:2]]
    learners = build_learners(settings, shards)
    run_round(learners, settings, None, 1, [Inf()])
    first = learners[0].get_groups(["reward", "critic"])
    run_round(learners, settings, first, 2, [Inf()])
    for lr in learners:
        got = lr.get_groups(["reward", "critic"])
        assert all(torch.equal(got[g][n], first[g][n]) for g in got for n in got[g])
