"""``fml bench compression``: cells, resuming, the table and its section of the docs; the
committed table is what the committed cells say."""

from __future__ import annotations

import json
from pathlib import Path

from fmlirl.bench import compression as bench

DOCS = Path(__file__).resolve().parents[2] / "docs"
RESULTS = DOCS.parent / "results"


def test_cells_table_and_section(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "communication.md").write_text("# Communication\n\nkept above\n")
    args = ["--tasks", "gridworld-exact", "--docs", str(docs), "--results", str(tmp_path / "results")]
    assert bench.main(args) == 0
    cells = sorted(p.name for p in (tmp_path / "results/compression/cells").glob("*.json"))
    assert cells == [f"gridworld-exact-{c}-s0.json" for c in ("float16", "int8", "none")]
    none = json.loads((tmp_path / "results/compression/cells/gridworld-exact-none-s0.json").read_text())
    int8 = json.loads((tmp_path / "results/compression/cells/gridworld-exact-int8-s0.json").read_text())
    # int8 codes the float64 tabular critic in one byte an element (plus names and a scale).
    assert int8["bytes_per_update"]["critic"] < none["bytes_per_update"]["critic"] / 6
    assert int8["true_return_mean"] != none["true_return_mean"]  # the codec changed the run
    text = (docs / "communication.md").read_text()
    assert text.startswith("# Communication\n\nkept above\n") and text.count(bench.BEGIN) == 1
    rows = [ln for ln in bench.section(docs / "communication.md").splitlines()
            if ln.startswith("| gridworld-exact")]
    assert [r.split("|")[2].strip() for r in rows] == ["none", "float16", "int8"]
    assert (docs / "compression.png").stat().st_size > 1000
    # A second run resumes (every cell done) and rewrites the section in place.
    mtime = (tmp_path / "results/compression/cells/gridworld-exact-int8-s0.json").stat().st_mtime_ns
    assert bench.main(args) == 0
    assert (tmp_path / "results/compression/cells/gridworld-exact-int8-s0.json").stat().st_mtime_ns \
        == mtime
    assert (docs / "communication.md").read_text().count(bench.BEGIN) == 1


def test_committed_table_is_the_committed_cells() -> None:
    """The table in docs/communication.md is the report of results/compression/cells
    (the header names the command and commit, so only the table rows are compared)."""
    committed = [ln for ln in bench.section(DOCS / "communication.md").splitlines()
                 if ln.startswith("| ")]
    fresh = [ln for ln in bench.report_lines(RESULTS) if ln.startswith("| ")]
    assert committed == fresh and len(fresh) > 2
