"""The true-reward SAC diagnostic trains at the tier's (or a variant's) SAC and budget."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from fmlirl.bench.paper import true_reward_curve
from fmlirl.bench.paper.tiers import TIERS


def test_it_spends_the_variants_budget_with_its_sac_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[Any, ...]] = []

    def fake_train_sac(env_id: str, steps: int, config: Any, seed: int, *, eval_every: int,
                       eval_episodes: int, progress: bool) -> tuple[None, list[tuple[int, float]]]:
        calls.append((env_id, steps, config, seed, eval_every, eval_episodes))
        return None, [(s, float(s) / 1000) for s in range(eval_every, steps + 1, eval_every)]

    monkeypatch.setattr(true_reward_curve, "train_sac", fake_train_sac)
    out = tmp_path / "d.json"
    monkeypatch.setattr(sys, "argv", [
        "x", "--tier", "mujoco", "--task", "Walker2d-v5", "--seeds", "3", "4",
        "--set", "sac.hidden=[128,128]", "--set", "task.rounds=16", "--out", str(out)])
    true_reward_curve.main()
    base = TIERS["mujoco"].task("Walker2d-v5")
    per_round = base.local_steps * base.learner.irl.env_steps
    assert [c[0] for c in calls] == ["Walker2d-v5"] * 2 and [c[3] for c in calls] == [3, 4]
    assert {c[1] for c in calls} == {16 * per_round} != {base.rounds * per_round}
    assert {c[4] for c in calls} == {base.eval_every * per_round}
    assert all(c[2].hidden == (128, 128) and c[2].start_steps == base.learner.sac.start_steps
               for c in calls)
    rec = json.loads(out.read_text())
    assert rec["tier"] == "mujoco" and rec["overrides"] == ["sac.hidden=[128,128]", "task.rounds=16"]
    assert rec["sac"]["hidden"] == [128, 128] and rec["env_steps"] == 16 * per_round
    assert sorted(rec["curves"]) == ["3", "4"] and len(rec["curves"]["3"]) == 16 // base.eval_every


@pytest.mark.parametrize("argv", [["--task", "NoSuchTask-v0"], ["--set", "sac.hidden=12x"],
                                  ["--set", "task.rounds=0"], ["--set", "sac.no_such_field=1"]])
def test_a_bad_task_or_override_stops_it_with_a_message_before_any_training(
        argv: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(true_reward_curve, "train_sac", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(sys, "argv", ["x", "--tier", "mujoco", *argv, "--out", str(tmp_path / "d.json")])
    with pytest.raises(SystemExit) as e:
        true_reward_curve.main()
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert argv[1].split("=")[0] in err  # the task or the override's field, named
    assert not (tmp_path / "d.json").exists()
