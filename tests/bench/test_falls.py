"""bench/paper/falls.py: sampled against evaluated trajectory lengths, on made-up cells."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fmlirl.bench.paper.falls import EVALUATED, SAMPLED, main, pairs, summary


def _cell(work: Path, name: str, rounds: list[list[tuple[float, float]]]) -> None:
    (work / name).mkdir(parents=True)
    rows = [{"round": i + 1, "clients": [{SAMPLED: s, EVALUATED: e} for s, e in r]}
            for i, r in enumerate(rounds)]
    rows[0]["clients"].append({SAMPLED: 5.0})  # a client without an evaluation is skipped
    (work / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_summary_counts_short_sampled_rounds_whose_mean_action_stands() -> None:
    s = summary([(200, 1000), (300, 250), (350, 300), (900, 1000), (950, 400)], 400, 900)
    assert (s["client_rounds"], s["short"], s["short_stands"], s["long"], s["long_stands"]) == (5, 3, 1, 2, 1)
    assert s["short_evaluated_median"] == 300
    assert summary([(1, 2)], 400, 900) == {"client_rounds": 1}


def test_main_pools_matching_cells_of_several_tiers(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    a = tmp_path / "a" / "cells" / "Hopper-v5" / "work"
    b = tmp_path / "b" / "cells" / "Hopper-v5" / "work"
    _cell(a, "n5_s0", [[(200, 1000), (300, 250)], [(900, 1000)]])
    _cell(b, "n5_s1", [[(350, 300)]])
    _cell(b, "n3_s0", [[(10, 10)] * 9])  # not matched
    assert pairs(a / "n5_s0" / "metrics.jsonl") == [(200, 1000), (300, 250), (900, 1000)]
    main(["--results", str(tmp_path), "--tier", "a", "b", "--pattern", "n5_*"])
    out = capsys.readouterr().out
    assert "2 cells, 4 client-rounds" in out and "400 steps: 3, of which the mean action stood" in out
    assert "(900+ steps) in 1 (median 300 steps)" in out and "or longer: 1, standing in 1" in out
    with pytest.raises(SystemExit, match="no cell matching"):
        main(["--results", str(tmp_path), "--tier", "a", "--pattern", "x*"])
