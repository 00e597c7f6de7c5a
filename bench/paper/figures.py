"""Figures 2-4 of ``fml bench paper`` as PNG, from the cell records (and Figure 3's numbers, which
the claims read too)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.bench.paper.tiers import LABELS, Cell, Tier


def _plt() -> Any:
    import matplotlib  # start-up: the backend is chosen before pyplot loads, on first plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend (above)

    return plt


def _curve(recs: dict[Cell, dict[str, Any]], **match: Any) -> tuple[list[int], np.ndarray] | None:
    curves = [r["result"]["curve"] for c, r in recs.items()
              if all(getattr(c, k) == v for k, v in match.items())]
    if not curves:
        return None
    n = min(len(cv) for cv in curves)
    xs = [p["round"] for p in curves[0][:n]]
    return xs, np.array([[p["true_return_mean"] for p in cv[:n]] for cv in curves])


def _band(ax: Any, xs: Sequence[float], ys: np.ndarray, label: str, **kw: Any) -> None:
    (line,) = ax.plot(xs, ys.mean(0), label=f"{label} ({ys.shape[0]} seeds)", **kw)
    if ys.shape[0] > 1:
        ax.fill_between(xs, ys.mean(0) - ys.std(0), ys.mean(0) + ys.std(0), alpha=0.2,
                        facecolor=line.get_color())


def fig2(tier: Tier, recs: dict[Cell, dict[str, Any]], path: Path) -> bool:
    """Convergence against rounds, one panel per client count: the tier's Figure 2 methods
    (F-ML-IRL against each client alone, and centralized where the tier runs it)."""
    ns = [n for n in tier.fig2_clients if _curve(recs, clients=n, method="fmlirl")]
    if not ns:
        return False
    panels = [(f"{tier.fig2_task}, N = {n}", {"clients": n}) for n in ns]
    _curve_panels(recs, panels, [(m, LABELS[m]) for m in tier.fig2_methods], path)
    return True


def _curve_panels(recs: dict[Cell, dict[str, Any]], panels: Sequence[tuple[str, dict[str, Any]]],
                  series: Sequence[tuple[str, str]], path: Path) -> None:
    """One panel per (title, cell match) with one mean +/- std band per (method, label) against
    rounds: Figures 2 and 4."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (title, match) in zip(axes[0], panels, strict=True):
        for m, label in series:
            cv = _curve(recs, method=m, **match)
            if cv is not None:
                _band(ax, cv[0], cv[1], label)
        ax.set_title(title)
        ax.set_xlabel("round m")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("true return (mean over clients)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _final_by(recs: dict[Cell, dict[str, Any]], attr: str, **match: Any) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for c, r in recs.items():
        if all(getattr(c, k) == v for k, v in match.items()):
            out.setdefault(getattr(c, attr), []).append(r["result"]["true_return_mean"])
    return dict(sorted(out.items()))


def fig3_data(tier: Tier, recs: dict[Cell, dict[str, Any]]
              ) -> tuple[dict[int, list[float]], dict[int, list[float]]]:
    """Final F-ML-IRL returns by trajectory length, and by T (M * T fixed)."""
    t_len, t_t = tier.task(tier.fig3_length_task), tier.task(tier.fig3_t_task)
    by_len = _final_by(recs, "length", task=t_len.env_id, method="fmlirl", local_steps=t_len.local_steps,
                       rounds=t_len.rounds)
    by_len = {k: v for k, v in by_len.items() if k in tier.fig3_lengths}
    by_t = _final_by(recs, "local_steps", task=t_t.env_id, method="fmlirl", length=t_t.long)
    by_t = {k: v for k, v in by_t.items() if k in tier.fig3_ts}
    return by_len, by_t


def fig3(tier: Tier, recs: dict[Cell, dict[str, Any]], path: Path) -> bool:
    by_len, by_t = fig3_data(tier, recs)
    if not by_len and not by_t:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, data, xlabel, task in ((axes[0], by_len, "trajectory length L", tier.fig3_length_task),
                                   (axes[1], by_t, "local steps T (M T fixed)", tier.fig3_t_task)):
        if data:
            xs = list(data)
            ax.errorbar(xs, [np.mean(v) for v in data.values()], [np.std(v) for v in data.values()],
                        marker="o", capsize=3, label="F-ML-IRL mean ± std")
            for x, v in data.items():
                ax.scatter([x] * len(v), v, s=10, color="gray")
        ax.set_xlabel(xlabel)
        ax.set_title(task)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("final true return (mean over clients)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def table1_curves(tier: Tier, recs: dict[Cell, dict[str, Any]], path: Path) -> bool:
    """Table I's learning curves: one panel per (task, N, L) with cells, every method's mean over
    clients against rounds (mean +/- std over seeds), with the best level's expert return and
    the random policy's as lines (from any of the task's cells: they are the task's). A method
    with a single evaluation is drawn as a horizontal line at it."""
    panels = []
    for t in tier.tasks:
        for n in tier.clients:
            for length in (t.short, t.long):
                match = {"task": t.env_id, "clients": n, "length": length, "rounds": t.rounds,
                         "local_steps": t.local_steps}
                if any(_curve(recs, method=m, **match) for m in tier.methods):
                    panels.append((f"{t.env_id} ({n}, {length})", match))
    if not panels:
        return False
    plt = _plt()
    cols = min(len(panels), 4)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.6 * rows), squeeze=False)
    for ax, (title, match) in zip(axes.flat, panels, strict=False):
        for i, m in enumerate(tier.methods):  # one colour per method in every panel
            cv = _curve(recs, method=m, **match)
            if cv is None:
                continue
            if len(cv[0]) > 1:
                _band(ax, cv[0], cv[1], LABELS[m], color=f"C{i}")
            else:
                ax.axhline(float(cv[1].mean()), ls="-.", lw=1, color=f"C{i}",
                           label=f"{LABELS[m]} ({cv[1].shape[0]} seeds)")
        ref = next(r["result"] for c, r in recs.items() if c.task == match["task"])
        ax.axhline(ref["expert_best_return"], color="tab:green", ls="--", lw=0.8,
                   label="best level's expert")
        ax.axhline(ref["random_return"], color="tab:red", ls=":", lw=0.8, label="random")
        ax.set_title(title)
        ax.set_xlabel("round m")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    for r in range(rows):
        axes[r][0].set_ylabel("true return (mean over clients)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def fig4(tier: Tier, recs: dict[Cell, dict[str, Any]], path: Path) -> bool:
    tasks = [t for t in tier.fig4_tasks if _curve(recs, task=t)]
    if not tasks:
        return False
    _curve_panels(recs, [(t, {"task": t}) for t in tasks],
                  [("fmlirl", "dual"), ("q_only", "q_only"), ("reward_only", "reward_only")], path)
    return True


def transfer_by_clients(tier: Tier, recs: dict[Cell, dict[str, Any]], path: Path) -> bool:
    """Reward transfer against N (Figure 2's sweep of client counts), one line per source of the
    reward (F-ML-IRL, centralized), where transfers at two or more N exist."""
    series = {m: _final_by(recs, "clients", method=m, kind="transfer")
              for m in ("fmlirl", "centralized")}
    series = {m: d for m, d in series.items() if len(d) >= 2}
    if not series:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for m, data in series.items():
        xs = list(data)
        ax.errorbar(xs, [np.mean(v) for v in data.values()], [np.std(v) for v in data.values()],
                    marker="o", capsize=3, label=f"reward of {LABELS[m]}")
        for x, v in data.items():
            ax.scatter([x] * len(v), v, s=10, color="gray")
    truth = [r["result"]["true_return_mean"] for c, r in recs.items()
             if c.method == "true_reward" and c.kind == "transfer"]
    if truth:
        ax.axhline(float(np.mean(truth)), color="gray", ls="--", lw=0.8, label="SAC on the true reward")
    ax.set_xlabel("clients N")
    ax.set_ylabel("fresh SAC's true return")
    ax.set_title(f"{', '.join(tier.transfer_tasks)}: reward transfer")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
