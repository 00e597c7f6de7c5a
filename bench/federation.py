"""Benchmarks of whole federations, written as Markdown tables and PNG curves under docs/.

    fml bench finite     gridworld and FrozenLake8x8: every mode, bundled shards
    fml bench pendulum   3 Pendulum-v1 clients on the bundled shards, dual vs centralized/none
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from fmlirl.bench.provenance import short_commit
from fmlirl.common.files import write_atomic
from fmlirl.common.plots import convergence_plot
from fmlirl.common.shards import bundled_shards, load_shard
from fmlirl.irl.config import FiniteConfig, LearnerConfig, RunSettings
from fmlirl.irl.device import DEVICES, use_device
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate

MODES = ("centralized", "dual", "q_only", "reward_only", "none")
SIGMA_NOTE = {
    "finite": "Reward step: α₀ = 2 (× (1 − γ)) and σ = `finite.step_decay` = 0, a constant step "
              "(Theorem 1 assumes σ ∈ (0, 1); docs/theorem1.md measures σ > 0 at these "
              "settings: none does better here).",
    "pendulum": "Reward step: Adam at `irl.reward_lr` / k^σ for the k-th step, σ = "
                "`irl.reward_lr_decay` (the cpu preset: 1e-3 and σ = 0.5, eq. 12's decaying step).",
}
"""How each benchmark's reward step is sized, against Theorem 1's alpha_0 / (mT + k)^sigma."""


def run_modes(settings: RunSettings, modes: Sequence[str], seeds: Sequence[int],
              out: Path) -> dict[str, list[dict[str, Any]]]:
    """Every mode and seed of ``settings`` on the env's bundled shards; each summary with its
    ``history``. Resumable: a run folder whose ``run.json`` holds these exact settings and whose
    summary is written is read back instead of run again."""
    spec_env = space_spec(settings.env)
    shards = [load_shard(p, spec_env) for p in bundled_shards(settings.env)]
    results: dict[str, list[dict[str, Any]]] = {}
    for mode in modes:
        for seed in seeds:
            run = RunSettings.model_validate({**settings.model_dump(), "aggregate": mode, "seed": seed})
            run_dir = out / f"{settings.env.replace('/', '_')}-{mode}-s{seed}"
            done = _finished(run_dir, run)
            if done is not None:
                results.setdefault(mode, []).append(done)
                continue
            summary, history = simulate(run, shards, run_dir, progress=True)
            convergence_plot(history, summary, run_dir / "convergence.png")
            write_atomic(run_dir / "run.json", json.dumps(
                {"settings": run.model_dump(mode="json"), "commit": short_commit()}) + "\n")
            results.setdefault(mode, []).append({**summary, "history": history})
    return results


def _finished(run_dir: Path, run: RunSettings) -> dict[str, Any] | None:
    """The summary and history of a finished run of exactly ``run`` in ``run_dir``, else None."""
    try:
        meta = json.loads((run_dir / "run.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
        history = [json.loads(line) for line in
                   (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return None
    if meta.get("settings") != run.model_dump(mode="json") or len(history) != run.rounds:
        return None
    return {**summary, "history": history}


def seed_rows(results: list[dict[str, Any]], goal: float = 0.9, floor: float = 0.7) -> list[str]:
    """One row per seed (its final return, normalised, and its curve), then the seed goal's
    verdict: >= ``goal`` at all seeds but one, >= ``floor`` at all."""
    first = results[0]
    rand = first["random_return"]
    best = max(e for e in first["expert_return_per_client"] if e is not None)
    lines = ["| seed | final true return | normalised | curve (every evaluation) |", "|---|---|---|---|"]
    scores = []
    for r in results:
        score = normalised(r["true_return_mean"], rand, best)
        scores.append(score)
        curve = " / ".join(f"{h['true_return_mean']:,.0f}" for h in r["history"]
                           if "true_return_mean" in h)
        lines.append(f"| {r['seed']} | {r['true_return_mean']:,.0f} | {score:.3f} | {curve} |")
    above = sum(s >= goal for s in scores)
    met = above >= len(scores) - 1 and min(scores) >= floor
    lines += ["", f"**{above} of {len(scores)} seeds reach {goal} normalised, the lowest "
              f"{min(scores):.3f}: the seed goal (>= {goal} at all seeds but one, >= {floor} at "
              f"all) is {'met' if met else 'MISSED'}.**"]
    return lines


def normalised(value: float, random: float, reference: float) -> float:
    return (value - random) / (reference - random)


def table(env_id: str, results: dict[str, list[dict[str, Any]]]) -> list[str]:
    first = next(iter(results.values()))[0]
    rand = first["random_return"]
    experts = [e for e in first["expert_return_per_client"] if e is not None]
    best = max(experts)
    central = float(np.mean([r["true_return_mean"] for r in results.get("centralized", [])])) \
        if "centralized" in results else None
    lines = [f"### {env_id}", "",
             f"Clients' expert returns: {', '.join(f'{e:.4g}' for e in experts)}; "
             f"random policy: {rand:.4g}.", "",
             "| mode | true return (mean over clients; mean ± std over seeds) | per client "
             "| normalised to best expert | normalised to centralized | wall s |",
             "|---|---|---|---|---|---|"]
    for mode, runs in results.items():
        vals = np.array([r["true_return_mean"] for r in runs])
        per_client = np.mean([r["true_return_per_client"] for r in runs], axis=0)
        to_central = f"{normalised(vals.mean(), rand, central):.3f}" if central is not None else "-"
        lines.append(
            f"| {mode} | {vals.mean():.4g} ± {vals.std():.2g} | "
            f"{', '.join(f'{v:.4g}' for v in per_client)} | "
            f"{normalised(vals.mean(), rand, best):.3f} | {to_central} | "
            f"{np.mean([r['wall_seconds'] for r in runs]):.1f} |")
    return lines


def curves(results: dict[str, list[dict[str, Any]]], path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for mode, runs in results.items():
        xs = [h["round"] for h in runs[0]["history"] if "true_return_mean" in h]
        ys = np.array([[h["true_return_mean"] for h in r["history"] if "true_return_mean" in h]
                       for r in runs])
        ax.plot(xs, ys.mean(0), label=mode)
        if len(runs) > 1:
            ax.fill_between(xs, ys.mean(0) - ys.std(0), ys.mean(0) + ys.std(0), alpha=0.2)
    first = next(iter(results.values()))[0]
    for e in first["expert_return_per_client"]:
        if e is not None:
            ax.axhline(e, color="gray", ls="--", lw=0.7)
    ax.axhline(first["random_return"], color="tab:red", ls=":", lw=1, label="random")
    ax.set_xlabel("round m")
    ax.set_ylabel("true return (mean over clients)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None, which: str = "finite") -> int:
    p = argparse.ArgumentParser(prog=f"fml bench {which}")
    p.add_argument("--out", default="runs/bench", help="run directories (a finished run of the "
                   "same settings is read back, not run again)")
    p.add_argument("--docs", default="docs", help="where the Markdown and PNG go")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2] if which == "finite" else [0])
    if which == "pendulum":
        p.add_argument("--modes", nargs="+", choices=MODES, default=["dual", "centralized", "none"])
        p.add_argument("--doc", default="pendulum-results.md", help="the report's file name "
                       "under --docs (its plot: the same name, .png)")
        p.add_argument("--device", choices=DEVICES, default="cpu",
                       help="where the learners compute (docs/gpu.md)")
    p.add_argument("--rounds", type=int, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # small nets: one thread is fastest, and it avoids oversubscription
    if which == "pendulum":
        use_device(args.device)
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    command = f"fml bench {which} " + " ".join(argv or [])
    lines: list[str] = []
    if which == "finite":
        for env_id, rounds in (("fmlirl/Gridworld-v0", 40), ("FrozenLake8x8-v1", 25)):
            name = env_id.replace("/", "_")
            for gradient in ("exact", "sampled"):
                # The exact gradient (10) is deterministic: one seed says it all.
                seeds = args.seeds if gradient == "sampled" else args.seeds[:1]
                learner = LearnerConfig(finite=FiniteConfig(gradient=gradient))
                settings = RunSettings.of(learner, env=env_id, rounds=args.rounds or rounds,
                                          local_steps=5)
                res = run_modes(settings, MODES, seeds, Path(args.out) / gradient)
                lines += [*table(f"{env_id}, {gradient} gradient, seeds {seeds}", res), ""]
                curves(res, docs / f"finite-{name}-{gradient}.png",
                       f"{env_id}, {gradient} gradient, T = 5, 3 clients")
                lines += [f"![{env_id}](finite-{name}-{gradient}.png)", ""]
        doc = docs / "finite-mdp-results.md"
    else:
        # The cpu preset of `fml simulate --env Pendulum-v1` (irl/presets.py).
        settings = RunSettings(env="Pendulum-v1", preset="cpu",
                               **({"rounds": args.rounds} if args.rounds else {}))
        res = run_modes(settings, args.modes, args.seeds, Path(args.out))
        plot = Path(args.doc).with_suffix(".png").name
        lines += [*table("Pendulum-v1", res), ""]
        if len(args.seeds) > 1 and "dual" in res:
            lines += ["Each seed of `dual`:", "", *seed_rows(res["dual"]), ""]
        curves(res, docs / plot, "Pendulum-v1, 3 clients")
        lines += [f"![Pendulum-v1]({plot})", "",
                  f"Settings: the `cpu` preset, M = {settings.rounds}, T = {settings.local_steps}, "
                  f"evaluated every {settings.eval_every} rounds; learner `"
                  + json.dumps(settings.learner().model_dump(mode="json")) + "`", ""]
        if "dual" in res:
            dual = np.mean([r["true_return_mean"] for r in res["dual"]])
            first = res["dual"][0]
            best = max(e for e in first["expert_return_per_client"] if e is not None)
            score = normalised(dual, first["random_return"], best)
            lines += [f"**dual reaches {score:.3f} of the best client's expert return, normalised "
                      f"against a random policy (goal: >= 0.90).**", ""]
        doc = docs / args.doc
    header = [f"# {which} federation benchmark", "",
              f"Measured {time.strftime('%Y-%m-%d')} at commit `{short_commit()}` by `{command.strip()}` "
              f"on 2 CPU cores; {time.perf_counter() - t0:.0f} s in all.", "", SIGMA_NOTE[which], ""]
    doc.write_text("\n".join(header + lines))
    print("\n".join(lines))
    print(f"wrote {doc}")
    return 0


def finite(argv: list[str] | None = None) -> int:
    """``fml bench finite``: the finite MDPs (Gridworld, FrozenLake 8x8), exact and sampled."""
    return main(argv, which="finite")


def pendulum(argv: list[str] | None = None) -> int:
    """``fml bench pendulum``: 3 Pendulum-v1 clients on the bundled shards."""
    return main(argv, which="pendulum")
