"""The convergence plot of fml simulate, fml demo and fml-server: each client's line is drawn
over the mean (once hidden under it) and each client's expert has a label of its own (the three
once shared one)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import fmlirl.common.plots as plots


def test_clients_drawn_over_the_mean_and_each_expert_named(monkeypatch: pytest.MonkeyPatch,
                                                          tmp_path: Path) -> None:
    figs: list[Any] = []
    real = plots.plt.subplots

    def keep(*a: Any, **k: Any) -> Any:
        fig, axes = real(*a, **k)
        figs.append(fig)
        return fig, axes

    monkeypatch.setattr(plots.plt, "subplots", keep)
    history = [{"round": r, "true_return_mean": -500.0 + r,
                "clients": [{"eval/true_return": -500.0 + r} for _ in range(3)]} for r in (1, 2)]
    summary = {"env": "Pendulum-v1", "aggregate": "dual", "local_steps": 5,
               "random_return": -1200.0, "expert_return_per_client": [-143.0, -397.0, None]}
    plots.convergence_plot(history, summary, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
    ax = figs[0].axes[0]
    labels = ax.get_legend_handles_labels()[1]
    assert labels.count("client 0's expert") == 1 and "client 1's expert" in labels
    assert "client 2's expert" not in labels  # no expert return: no line
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert all(lines[f"client {i}"].get_zorder() > lines["mean over clients"].get_zorder()
               for i in range(3))
