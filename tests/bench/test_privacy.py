"""``fml bench privacy``: utility cells and resuming, the cost and dropout rounds over loopback
gRPC, the section of the docs; the committed section is what the committed results say."""

from __future__ import annotations

import json
from pathlib import Path

from fmlirl.bench import privacy as bench
from fmlirl.bench.compression import section

DOCS = Path(__file__).resolve().parents[2] / "docs"
RESULTS = DOCS.parent / "results"


def test_cells_cost_dropout_and_section(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "privacy.md").write_text("# Privacy\n\nkept above\n")
    args = ["--tasks", "gridworld", "--epsilons", "1", "inf", "--seeds", "0", "--clients", "3",
            "--docs", str(docs), "--results", str(tmp_path / "results"), "--cache", str(tmp_path / "shards")]
    assert bench.main(args) == 0
    cells = {p.name: json.loads(p.read_text())
             for p in (tmp_path / "results/privacy/cells").glob("*.json")}
    assert set(cells) == {"gridworld-eps1-s0.json", "gridworld-epsinf-s0.json"}
    private = cells["gridworld-eps1-s0.json"]
    assert 0.99 <= private["privacy_epsilon"] <= 1.0 and private["noise_multiplier"] > 1
    assert private["trajectories"] == [200, 200, 200]
    assert cells["gridworld-epsinf-s0.json"]["privacy_epsilon"] is None
    cost = json.loads((tmp_path / "results/privacy/cost.json").read_text())["rows"]
    plain, secure = (next(r for r in cost if r["secure"] is s) for s in (False, True))
    # Masked words are 8 bytes a float32 parameter: about twice the plain upload, plus the keys
    # and shares; both aggregates are the plain mean (the plain one exactly).
    assert plain["max_abs_error"] == 0 and secure["max_abs_error"] <= 2 ** -24
    assert 1.8 < secure["bytes_per_client"] / plain["bytes_per_client"] < 2.5
    drops = json.loads((tmp_path / "results/privacy/dropout.json").read_text())["rows"]
    assert [len(r["secagg"]["survivors"]) for r in drops] == [7, 10]
    assert all(r["round_done"] == 1 and r["max_abs_error"] <= 2 ** -24 for r in drops)
    text = (docs / "privacy.md").read_text()
    assert text.startswith("# Privacy\n\nkept above\n") and text.count(bench.BEGIN) == 1
    rows = [ln for ln in section(docs / "privacy.md", bench.BEGIN, bench.END).splitlines()
            if ln.startswith("| gridworld")]
    assert [r.split("|")[2].strip() for r in rows] == ["1", "inf"]
    assert (docs / "privacy-utility.png").stat().st_size > 1000
    # A second run resumes the utility cells.
    mtime = (tmp_path / "results/privacy/cells/gridworld-eps1-s0.json").stat().st_mtime_ns
    assert bench.main([*args, "--part", "utility"]) == 0
    assert (tmp_path / "results/privacy/cells/gridworld-eps1-s0.json").stat().st_mtime_ns == mtime
    assert (docs / "privacy.md").read_text().count(bench.BEGIN) == 1


def test_committed_section_is_the_committed_results() -> None:
    committed = [ln for ln in section(DOCS / "privacy.md", bench.BEGIN, bench.END).splitlines()
                 if ln.startswith("| ")]
    fresh = [ln for ln in bench.report(DOCS, RESULTS, "", plot=False) if ln.startswith("| ")]
    assert committed == fresh and len(fresh) > 10
