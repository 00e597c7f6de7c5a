"""The per-client reward gaps of bench/paper/gaps.py, on a made-up cell work tree."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fmlirl.bench.paper.gaps import main, rows, table


def _round(r: int, gaps: list[float], lengths: list[float], ev: float | None = None) -> dict:
    clients = []
    for i, (g, n) in enumerate(zip(gaps, lengths, strict=True)):
        c = {"client": i, "irl/reward_gap": g, "irl/agent_length": n}
        if ev is not None:
            c["eval/true_return"] = ev
        clients.append(c)
    return {"round": r, "clients": clients}


def test_rows_count_negative_gaps_and_average_them() -> None:
    out = rows([_round(1, [30.0, -10.0, -50.0], [100, 200, 300]),
                _round(2, [12.4, 8.0, 1.0], [900, 950, 1000], ev=1234.4),
                {"round": 3, "clients": [{"client": 0}]}])  # no reward step reported: no row
    assert out == ["| 1 | - | 30 / -10 / -50 | 2 | -10 | 200 |",
                   "| 2 | 1234 | 12 / 8 / 1 | 0 | 7 | 950 |"]


def test_table_reads_only_matching_work_dirs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "mujoco" / "cells" / "Hopper-v5" / "work"
    for name, gap in (("n5_a_s1", -5.0), ("n5_a_s0", 5.0), ("n3_a_s0", 1.0)):
        (work / name).mkdir(parents=True)
        (work / name / "metrics.jsonl").write_text(
            json.dumps(_round(1, [gap, gap], [10, 20])) + "\n")
    (work / "n5_a_s2").mkdir()  # a cell that has not written metrics yet
    lines = table(tmp_path, "mujoco", "Hopper-v5", "n5_a_s*")
    assert [ln for ln in lines if ln.endswith(":")] == ["n5_a_s0:", "n5_a_s1:"]
    assert "| 1 | - | -5 / -5 | 2 | -5 | 15 |" in lines
    main(["--results", str(tmp_path), "--pattern", "n3_*"])
    assert "n3_a_s0:" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no work directory"):
        main(["--results", str(tmp_path), "--pattern", "n10_*"])
