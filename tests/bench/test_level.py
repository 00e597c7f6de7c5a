"""bench/paper/level.py: the reward's level against the agents' survival, on made-up cells."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fmlirl.bench.paper.level import LENGTH, LEVEL, main, series, summary


def _cell(work: Path, name: str, lengths: list[float], levels: list[float]) -> None:
    (work / name).mkdir(parents=True)
    rows = [{"round": i + 1, LENGTH: n, LEVEL: v}
            for i, (n, v) in enumerate(zip(lengths, levels, strict=True))]
    rows.insert(1, {"round": 99})  # a row without the diagnostics is skipped
    (work / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_summary_counts_falls_above_and_rises_below_the_threshold() -> None:
    cell = ([100.0, 700.0, 800.0, 300.0], [0.0, 0.2, 0.1, -0.3])
    s = summary([cell], 610)
    # transitions: (100, +0.2) rises below, (700, -0.1) falls above, (800, -0.4) falls above
    assert (s["transitions"], s["above"], s["above_fell"], s["below"], s["below_rose"]) == (3, 2, 2, 1, 1)
    assert s["above_mean_change"] == pytest.approx(-0.25) and s["below_mean_change"] == pytest.approx(0.2)
    assert s["correlation"] < -0.9


def test_main_reads_matching_cells(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "t" / "cells" / "Hopper-v5" / "work"
    _cell(work, "n5_s0", [100.0, 700.0, 800.0], [0.0, 0.2, 0.1])
    _cell(work, "n3_s0", [900.0, 900.0], [0.5, 0.9])  # not matched
    assert series(work / "n5_s0" / "metrics.jsonl") == ([100.0, 700.0, 800.0], [0.0, 0.2, 0.1])
    main(["--results", str(tmp_path), "--tier", "t", "--pattern", "n5_*", "--threshold", "610"])
    out = capsys.readouterr().out
    assert "n3_s0" not in out and "2 transitions" in out and "fell in 1 of 1" in out
    assert "rose in 1 of 1" in out
    with pytest.raises(SystemExit, match="no cell matching"):
        main(["--results", str(tmp_path), "--tier", "t", "--pattern", "x*", "--threshold", "1"])
