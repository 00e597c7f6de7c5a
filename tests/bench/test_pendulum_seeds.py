"""``fml bench pendulum --seeds ...``: the seed goal's verdict and resuming finished runs."""

from __future__ import annotations

import json
from pathlib import Path

from fmlirl.bench.federation import _finished, seed_rows
from fmlirl.irl.config import RunSettings


def _run(seed: int, final: float) -> dict[str, object]:
    history = [{"round": 2, "true_return_mean": -1000.0}, {"round": 4, "true_return_mean": final}]
    return {"seed": seed, "true_return_mean": final, "random_return": -1200.0,
            "expert_return_per_client": [-200.0, -400.0, None], "history": history}


def test_seed_goal_allows_one_seed_below_the_goal_but_none_below_the_floor() -> None:
    # normalised = (r + 1200) / 1000
    ok = seed_rows([_run(s, -250.0) for s in range(9)] + [_run(9, -450.0)])  # 0.95 x 9, 0.75
    assert ok[-1].startswith("**9 of 10") and "is met" in ok[-1]
    assert "| 9 | -450 | 0.750 | -1,000 / -450 |" in ok
    two_low = seed_rows([_run(s, -250.0) for s in range(8)] + [_run(8, -450.0), _run(9, -450.0)])
    assert "MISSED" in two_low[-1]
    floor = seed_rows([_run(s, -250.0) for s in range(9)] + [_run(9, -600.0)])  # 0.6 < 0.7
    assert "MISSED" in floor[-1]


def test_a_finished_run_is_read_back_only_for_the_same_settings(tmp_path: Path) -> None:
    run = RunSettings(env="Pendulum-v1", rounds=2)
    d = tmp_path / "r"
    d.mkdir()
    (d / "summary.json").write_text(json.dumps({"seed": 0, "true_return_mean": -200.0}))
    (d / "metrics.jsonl").write_text('{"round": 1}\n{"round": 2}\n')
    assert _finished(d, run) is None  # no run.json: not known to be this run
    (d / "run.json").write_text(json.dumps({"settings": run.model_dump(mode="json")}))
    done = _finished(d, run)
    assert done is not None and [h["round"] for h in done["history"]] == [1, 2]
    other = RunSettings(env="Pendulum-v1", rounds=2, seed=1)
    assert _finished(d, other) is None
    (d / "metrics.jsonl").write_text('{"round": 1}\n')  # a run cut short
    assert _finished(d, run) is None
