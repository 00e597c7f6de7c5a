"""bench/paper/temperature.py: the reward's level against the policy's entropy, on made-up cells."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmlirl.bench.paper.falls import EVALUATED, pairs
from fmlirl.bench.paper.temperature import ENTROPY, LENGTH, LEVEL, client_series, main, summary


def _cell(work: Path, name: str, clients: list[list[tuple[float, float, float]]]) -> None:
    """``clients[c][r]`` is client c's (level, entropy, length) in round r."""
    (work / name).mkdir(parents=True)
    rows = [{"round": r + 1, "clients": [{"client": c, LEVEL: v[r][0], ENTROPY: v[r][1], LENGTH: v[r][2]}
                                         for c, v in enumerate(clients)]}
            for r in range(len(clients[0]))]
    rows.append({"round": len(rows) + 1, "clients": [{"client": 0, ENTROPY: 9.0}]})  # incomplete: skipped
    (work / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


# Level falls -> entropy rises in the same round -> trajectories shorten in the next.
A = [(0.3, 1.0, 900), (0.1, 1.5, 950), (0.2, 1.2, 500), (0.0, 1.9, 700), (0.4, 0.8, 200)]
B = [(0.0, 1.0, 300), (0.2, 0.9, 400), (0.1, 1.1, 600), (0.3, 1.0, 350)]


def test_client_series_splits_rows_by_client_and_skips_incomplete_ones(tmp_path: Path) -> None:
    _cell(tmp_path, "c", [A, A])
    got = client_series(tmp_path / "c" / "metrics.jsonl")
    assert len(got) == 2 and np.array_equal(got[0], np.array(A)) and np.array_equal(got[1], np.array(A))


def test_summary_counts_transitions_within_each_client_only() -> None:
    s = summary([np.array(A), np.array(B)])
    # A: level -,+,-,+ with entropy +,-,+,-; B: level +,-,+ with entropy -,+,-.
    counts = (s["transitions"], s["fell"], s["fell_broadened"], s["rose"], s["rose_narrowed"])
    assert counts == (7, 3, 3, 4, 4)
    assert s["level_entropy"] < -0.9
    # Entropy change against the next round's length change: A (+0.5, -450), (-0.3, +200),
    # (+0.7, -500); B (-0.1, +200), (+0.2, -250): 5 pairs, all opposite.
    assert s["lagged"] == 5 and s["entropy_next_length"] < -0.9
    assert "level_entropy" not in summary([np.array(A[:2])])


def test_main_reports_each_tier_and_the_pool(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _cell(tmp_path / "a" / "cells" / "Hopper-v5" / "work", "n5_s0", [A])
    _cell(tmp_path / "b" / "cells" / "Hopper-v5" / "work", "n5_s1", [B])
    main(["--results", str(tmp_path), "--tier", "a", "b", "--pattern", "n5_*"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("a: 4 client transitions") and "level fell in 2, entropy rose in 2" in out[0]
    assert out[1].startswith("b: 3 client transitions")
    assert out[2].startswith("all 2 cells: 7 client transitions") and len(out) == 3
    with pytest.raises(SystemExit, match="no cell matching"):
        main(["--results", str(tmp_path), "--tier", "a", "--pattern", "x*"])


def test_the_entropy_is_set_against_the_evaluated_length_where_a_round_evaluates(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    work = tmp_path / "a" / "cells" / "Hopper-v5" / "work"
    _cell(work, "n5_s0", [A])
    m = work / "n5_s0" / "metrics.jsonl"
    rows = [json.loads(line) for line in m.read_text().splitlines()]
    for r, ev in zip(rows, [1000.0, 0.0, 600.0], strict=False):
        r["clients"][0][EVALUATED] = ev  # rounds 1-3 evaluate; rounds 4-6 do not
    m.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert pairs(m, ENTROPY, EVALUATED) == [(1.0, 1000.0), (1.5, 0.0), (1.2, 600.0)]
    main(["--results", str(tmp_path), "--tier", "a", "--pattern", "n5_*"])
    last = capsys.readouterr().out.splitlines()[-1]
    assert last == "entropy against the mean action's evaluated length, same client-round: -1.00 over 3"
