"""PNG plots of runs (matplotlib, headless): what ``fml simulate``, ``fml demo``, ``fml-server``
and the benchmarks draw of a run's rows."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def convergence_plot(history: Sequence[dict[str, Any]], summary: dict[str, Any],
                     path: Path) -> None:
    """True return per client and mean against rounds, with expert and random levels; for finite
    MDPs also Theorem 1's ||grad L|| and log-policy distance."""
    evald = [h for h in history if "true_return_mean" in h]
    theory = [h for h in evald if "fed/grad_L_norm" in h]
    ncols = 2 if theory else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6.5 * ncols, 4.2), squeeze=False)
    ax = axes[0][0]
    rounds = [h["round"] for h in evald]
    n_clients = len(evald[0]["clients"]) if evald else 0
    colours = plt.get_cmap("tab10")
    # the mean first and under the clients, so that a client's line equal to it stays visible
    ax.plot(rounds, [h["true_return_mean"] for h in evald], color="0.55", lw=4, alpha=0.5,
            label="mean over clients", zorder=1)
    for i in range(n_clients):
        ys = [h["clients"][i].get("eval/true_return") if i < len(h["clients"]) else None
              for h in evald]
        ax.plot(rounds, [float("nan") if y is None else y for y in ys], marker="o", ms=3, lw=1.2,
                color=colours(i % 10), label=f"client {i}", zorder=2)
    experts = summary.get("expert_return_per_client", []) or []
    for i, e in enumerate(experts):
        if e is not None:
            ax.axhline(e, color=colours(i % 10), ls="--", lw=0.8, label=f"client {i}'s expert")
    ax.axhline(summary["random_return"], color="tab:red", ls=":", lw=1, label="random policy")
    ax.set_xlabel("round m")
    ax.set_ylabel("true-reward return")
    ax.set_title(f"{summary['env']}: {summary['aggregate']}, T={summary['local_steps']}")
    ax.legend(fontsize=7, ncol=2 if n_clients > 4 else 1)
    if theory:
        ax2 = axes[0][1]
        tr = [h["round"] for h in theory]
        ax2.semilogy(tr, [h["fed/grad_L_norm"] for h in theory], label="||grad L(theta)||")
        ax2.semilogy(tr, [h["fed/log_policy_distance"] for h in theory],
                     label="||log pi - log pi_theta||_inf")
        ax2.set_xlabel("round m")
        ax2.set_title("Theorem 1")
        ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
