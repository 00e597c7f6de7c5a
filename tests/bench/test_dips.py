"""The late-collapse count of bench/paper/dips.py, on made-up curves and on a made-up cell tree."""

from __future__ import annotations

import json
from pathlib import Path

from fmlirl.bench.paper.dips import dips, table


def _curve(values: list[float]) -> list[dict[str, float]]:
    return [{"round": 2 * (i + 1), "true_return_mean": v} for i, v in enumerate(values)]


def test_dips_count_only_after_the_first_learned_round() -> None:
    c = _curve([-1500, -900, -200, -1100, -190, -600, -450])
    assert dips(c, learned=-300, below=-500) == (6, 4, 2)  # -1500 and -900 came before
    assert dips(_curve([-1500, -1200]), learned=-300, below=-500) == (None, 0, 0)
    assert dips(_curve([-200]), learned=-300, below=-500) == (2, 0, 0)


def test_table_reads_tier_and_variants_and_skips_transfer_cells(tmp_path: Path) -> None:
    def cell(d: Path, name: str, values: list[float], kind: str = "run") -> None:
        d.mkdir(parents=True, exist_ok=True)
        result = {"curve": _curve(values)} if kind == "run" else {}
        (d / f"{name}.json").write_text(json.dumps({"cell": {"kind": kind}, "result": result}))

    tier = tmp_path / "cpu"
    cell(tier / "cells" / "T", "a_s0", [-1000, -200, -900])
    cell(tier / "cells" / "T", "a_s1", [-200, -210])
    cell(tier / "cells" / "T", "a_s0_transfer", [], kind="transfer")
    cell(tier / "variants" / "v" / "cells" / "T", "a_s0", [-1000, -1000])
    rows = table(tmp_path, "cpu", "T", "a_s*", learned=-300, below=-500)
    assert rows[2] == "| (the tier) | 2 | 4, 2 | 2 | 1 | -900, -210 |"
    assert rows[3] == "| v | 1 | never | 0 | 0 | -1000 |"
    assert len(rows) == 4
