"""The committed cpu-tier reports are computed from the committed cells alone: written again from
the results store's ``results/cpu/cells`` they are the same bytes as ``docs/results/cpu/`` (tables,
claims, figures), and so is ``docs/results/README.md`` from the tiers' claims and findings."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from fmlirl.bench.paper.report import write_readme, write_reports
from fmlirl.bench.paper.tiers import EXPERIMENTS, TIERS

REPORTS = ("table1.md", "table1.png", "transfer.md", "fig2.md", "fig2.png", "fig3.md", "fig3.png",
           "fig4.md", "fig4.png", "claims.json")


@pytest.fixture(scope="module")
def regenerated(repo: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``fml bench paper --tier cpu --report-only``'s reports, written into a fresh directory."""
    tier = TIERS["cpu"]
    results = tmp_path_factory.mktemp("results")
    written = write_reports(tier, list(EXPERIMENTS), repo / "results" / "cpu" / "cells",
                            results / "cpu", None, sorted(tier.seeds), readme=False)
    assert {p.name for p in written} == set(REPORTS)
    return results


@pytest.mark.parametrize("name", REPORTS)
def test_cpu_report_regenerates_byte_identical(repo: Path, regenerated: Path, name: str) -> None:
    committed = repo / "docs" / "results" / "cpu" / name
    assert (regenerated / "cpu" / name).read_bytes() == committed.read_bytes(), (
        f"docs/results/cpu/{name} is not what its cells give: run "
        "`fml bench paper --tier cpu --report-only` and commit the result")


def test_results_readme_regenerates_byte_identical(repo: Path, regenerated: Path) -> None:
    results = repo / "docs" / "results"
    for tier in TIERS:
        for name in ("claims.json", "findings.md"):
            source = results / tier / name
            if source.is_file() and not (regenerated / tier / name).is_file():
                (regenerated / tier).mkdir(exist_ok=True)
                shutil.copy(source, regenerated / tier / name)
    assert write_readme(regenerated).read_bytes() == (results / "README.md").read_bytes()
