"""Differential privacy's defects of issue 37, each with the test that would have caught it: the
finite learner's horizon came from the shards' padded width (the longest demonstration), the
accountant assumed add-or-remove neighbours while the trajectory count is released, the ledger
could not be recomputed from what it logs, and the demonstrations' mean return was released."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fmlirl.common.shards import Shard, bundled_shards, load_shard
from fmlirl.irl import finite
from fmlirl.irl.config import RunSettings
from fmlirl.irl.dp import DPConfig, calibrate, epsilon_of, spent
from fmlirl.irl.experts import FINITE_LENGTH
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID


def _shard(width: int) -> Shard:
    """The bundled gridworld expert's trajectories, cut to lengths 60, 41 and 23, in arrays
    padded (with state 0 and action 0) to ``width`` steps."""
    s = load_shard(bundled_shards(GRIDWORLD_ID)[0], space_spec(GRIDWORLD_ID))
    lengths = np.array([60, 41, 23])
    obs, act = s.observations.copy(), s.actions.copy()
    for i, n in enumerate(lengths):
        obs[i, n:], act[i, n:] = 0, 0
    pad = ((0, 0), (0, width - obs.shape[1]))
    return Shard(np.pad(obs, pad), np.pad(act, pad), lengths, dict(s.meta))


@pytest.mark.parametrize("unit", ["trajectory", "transition"])
@pytest.mark.parametrize("gradient", ["exact", "sampled"])
def test_padding_does_not_change_what_a_private_finite_learner_learns(
        monkeypatch: pytest.MonkeyPatch, unit: str, gradient: str) -> None:
    """The same trajectories in arrays of width 60 and 97 train bit for bit alike under DP (the
    noise seeded alike here): the horizon is public (60, the project's gridworld length), not the
    width, which a neighbouring dataset's longest demonstration sets. Without DP the learner
    keeps the width (unchanged arithmetic)."""
    assert finite.public_horizon(GRIDWORLD_ID) == FINITE_LENGTH[GRIDWORLD_ID] == 60
    s = RunSettings.model_validate({"env": GRIDWORLD_ID, "finite": {"gradient": gradient},
                                    "dp": {"noise_multiplier": 2.0, "unit": unit,
                                           "sample_rate": 0.5}})
    thetas = []
    for width in (60, 97):
        monkeypatch.setattr(finite, "noise_generator",
                            lambda: torch.Generator().manual_seed(5))
        lr = make_learner(GRIDWORLD_ID, [_shard(width)], s.learner(), 0)
        assert lr.horizon == 60  # type: ignore[attr-defined]
        for _ in range(4):
            lr.local_step()
        thetas.append(lr.theta.copy())  # type: ignore[attr-defined]
    assert np.array_equal(thetas[0], thetas[1])
    plain = RunSettings.model_validate({"env": GRIDWORLD_ID})
    assert make_learner(GRIDWORLD_ID, [_shard(97)], plain.learner(), 0).horizon == 97  # type: ignore[attr-defined]


@pytest.mark.slow  # PLD: about 6 s
def test_the_accountant_is_for_replace_one_neighbours() -> None:
    """The shard size is released (the normaliser, the demos weight, the join), so neighbours
    keep it: one trajectory replaced. Without sampling that is the Gaussian mechanism at twice
    the sensitivity, i.e. half the noise of add-or-remove, to the last digit; with sampling
    PLD's replace-one is above its add-or-remove (the old accountant) and RDP's group bound above
    PLD. A calibrated run meets its target under that relation."""
    import dp_accounting
    from dp_accounting import pld

    def add_remove(sigma: float, q: float, steps: int) -> float:
        acc = pld.PLDAccountant()
        step = dp_accounting.GaussianDpEvent(sigma)
        if q < 1:
            step = dp_accounting.PoissonSampledDpEvent(q, step)
        acc.compose(dp_accounting.SelfComposedDpEvent(step, steps))
        return float(acc.get_epsilon(1e-5))

    assert spent(DPConfig(noise_multiplier=8.0), 20, 1e-5, "pld") == pytest.approx(
        add_remove(4.0, 1.0, 20), rel=1e-3)
    dp = DPConfig(noise_multiplier=6.0, sample_rate=0.2)
    replace = spent(dp, 50, 1e-5, "pld")
    assert replace > 1.5 * add_remove(6.0, 0.2, 50)
    assert spent(dp, 50, 1e-5, "rdp") >= replace
    s = RunSettings.model_validate({"rounds": 5, "local_steps": 2, "dp": {"sample_rate": 0.2},
                                    "privacy": {"dp_epsilon": 2.0}})
    assert spent(s.dp, 10, 1e-5) <= 2.0 and spent(s.dp, 10, 1e-5, "pld") <= 2.0
    assert s.dp.noise_multiplier == calibrate(2.0, 1e-5, 0.2, 10)
    assert spent(s.dp.model_copy(update={"noise_multiplier": s.dp.noise_multiplier / 1.002}),
                 10, 1e-5) > 2.0
    # A composition of two mechanisms is the composition's, not the sum of the parts' epsilons.
    both = epsilon_of([(6.0, 0.2, 50), (8.0, 1.0, 20)], 1e-5, "pld")
    assert replace < both < replace + spent(DPConfig(noise_multiplier=8.0), 20, 1e-5, "pld")


@pytest.mark.slow  # two fml simulate runs: about 8 s
def test_the_ledger_recomputes_and_the_mean_return_is_not_released(tmp_path: Path) -> None:
    """Every row's ledger logs what its epsilon is computed from (noise multiplier, sample rate,
    clip, steps, delta, accountant, unit, neighbours): spent() of those values gives the logged
    epsilon back; the summary neither has nor prints the shards' mean return under DP (without
    DP it has)."""
    from fmlirl.cli.main import main

    for private in (True, False):
        out = tmp_path / f"run{private}"
        dp = ["--privacy.dp-epsilon", "3", "--dp.sample-rate", "0.5", "--dp.clip", "7"]
        assert main(["simulate", "--env", GRIDWORLD_ID, "--rounds", "3", "--local-steps", "2",
                     *(dp if private else []), "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        experts = summary["expert_return_per_client"]
        if not private:
            assert all(isinstance(e, float) for e in experts)
            assert "privacy_epsilon" not in summary
            continue
        assert experts == [None] * len(experts)
        rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        for row in [*rows, summary]:
            assert row["privacy_clip"] == 7 and row["privacy_sample_rate"] == 0.5
            assert row["privacy_neighbours"] == "replace-one"
            logged = DPConfig(noise_multiplier=row["privacy_noise_multiplier"],
                              sample_rate=row["privacy_sample_rate"], clip=row["privacy_clip"],
                              unit=row["privacy_unit"])
            assert spent(logged, row["privacy_steps"], row["privacy_delta"],
                         row["privacy_accountant"]) == row["privacy_epsilon"]
        assert [r["privacy_steps"] for r in rows] == [2, 4, 6]
        assert summary["privacy_epsilon"] == rows[-1]["privacy_epsilon"] <= 3.0
