"""``fml bench sac-speed``: our SAC update against stable-baselines3's, timed in one process."""

from __future__ import annotations

import re

import pytest

from fmlirl.bench.sac_speed import main as bench_main
from fmlirl.bench.sac_speed import sac_speed


def test_sac_speed_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    r = sac_speed(batch_size=32, hidden=32, iters=5, warmup=1)
    assert r["ours_ms"] > 0 and r["sb3_ms"] > 0
    assert r["ratio"] == pytest.approx(r["ours_ms"] / r["sb3_ms"])
    assert bench_main(["--iters", "5", "--hidden", "16", "--batch-size", "16"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"ratio=\d+\.\d{3}", last)
