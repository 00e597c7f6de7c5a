"""Reports of ``fml bench paper``, computed from the cell files alone: Markdown tables (Table I
with the best of each row in bold, the Table II comparison), PNG figures (2-4), the reward
transfer, and the claim-by-claim verdicts of docs/results/README.md."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.bench.paper.cells import read_cell
from fmlirl.bench.paper.cost import estimate, hms
from fmlirl.bench.paper.figures import fig2, fig3, fig3_data, fig4, table1_curves, transfer_by_clients
from fmlirl.bench.paper.tiers import EXPERIMENTS, LABELS, TIERS, Cell, Tier, exp_cells, is_finite
from fmlirl.common.files import write_atomic

SIMILAR = 0.05  # "similar" (Table II): within this fraction of (best expert - random)


def _records(tier: Tier, exp: str, cells_dir: Path, tasks: Sequence[str] | None,
             seeds: Sequence[int] | None) -> dict[Cell, dict[str, Any]]:
    out = {}
    for c in exp_cells(tier, exp, tasks, seeds):
        r = read_cell(c.path(cells_dir))
        if r is not None:
            out[c] = r
    return out


def final_return(record: dict[str, Any]) -> float:
    """A run cell's final true return, mean over clients (what Table I reports)."""
    return float(record["result"]["true_return_mean"])


def late_return(record: dict[str, Any]) -> float:
    """Mean over the evaluations in the last half of a run's rounds (round > M / 2) of the true
    return (mean over clients): how well a method holds what it learned, where ``final_return``
    is one evaluation that a late collapse or a lucky spike decides."""
    rounds = int(record["cell"]["rounds"])
    late = [p["true_return_mean"] for p in record["result"]["curve"] if 2 * p["round"] > rounds]
    return float(np.mean(late)) if late else final_return(record)


def _values(recs: dict[Cell, dict[str, Any]], value: Callable[[dict[str, Any]], float] = final_return,
            **match: Any) -> list[float]:
    """``value`` (default: the final true return) of the cells matching every field, one per seed."""
    return [value(r) for c, r in recs.items() if all(getattr(c, k) == v for k, v in match.items())]


def fmt(values: Sequence[float]) -> str:
    return f"{np.mean(values):.4g} ± {np.std(values):.2g}" if values else "not run"


def table1_rows(tier: Tier, recs: dict[Cell, dict[str, Any]],
                value: Callable[[dict[str, Any]], float] = final_return) -> list[str]:
    """Table I: one row per (task, N, L), mean ± std over seeds of each method's ``value`` (the
    mean-over-clients final true return); the best mean of each row in bold."""
    methods = list(tier.methods)
    lines = ["| task | setting (N, L) | " + " | ".join(LABELS[m] for m in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for t in tier.tasks:
        for n in tier.clients:
            for length in (t.short, t.long):
                vals = {m: _values(recs, value, task=t.env_id, clients=n, length=length, method=m,
                                   rounds=t.rounds, local_steps=t.local_steps) for m in methods}
                if not any(vals.values()):
                    continue
                means = {m: float(np.mean(v)) for m, v in vals.items() if v}
                best = max(means.values())
                cells = []
                for m in methods:
                    if not vals[m]:
                        cells.append("n/a (finite MDP)" if is_finite(t.env_id) else "not run")
                    else:
                        s = fmt(vals[m])
                        cells.append(f"**{s}**" if means[m] == best else s)
                lines.append(f"| {t.env_id} | ({n}, {length}) | " + " | ".join(cells) + " |")
    return lines


def table2_rows(tier: Tier, recs: dict[Cell, dict[str, Any]]) -> list[str]:
    """Table II: F-ML-IRL against centralized ML-IRL on the pooled data, with the difference in
    units of (best expert - random)."""
    lines = ["| task | setting (N, L) | F-ML-IRL | Centralized ML-IRL | difference / (expert - random) |",
             "|---|---|---|---|---|"]
    for t in tier.tasks:
        for n in tier.clients:
            for length in (t.short, t.long):
                f = _values(recs, task=t.env_id, clients=n, length=length, method="fmlirl")
                c = _values(recs, task=t.env_id, clients=n, length=length, method="centralized")
                if not f and not c:
                    continue
                diff = "-"
                if f and c:
                    scale = _scale(recs, t.env_id)
                    diff = f"{(np.mean(f) - np.mean(c)) / scale:+.3f}" if scale else "-"
                lines.append(f"| {t.env_id} | ({n}, {length}) | {fmt(f)} | {fmt(c)} | {diff} |")
    return lines


def components_rows(tier: Tier, recs: dict[Cell, dict[str, Any]]) -> list[str]:
    """Where the final return comes from, for the tasks whose env reports its reward terms
    (``true_return_components``: e.g. Reacher's distance and control cost): per (task, N, L,
    method), the mean over seeds of each term's per-episode sum, mean over clients."""
    lines: list[str] = []
    for t in tier.tasks:
        rows = [(c, r["result"]["true_return_components"]) for c, r in recs.items()
                if c.task == t.env_id and c.kind == "run" and r["result"].get("true_return_components")
                and c.rounds == t.rounds and c.local_steps == t.local_steps]
        keys = sorted({k for _, comp in rows for k in comp})
        if not keys:
            continue
        lines += [f"| {t.env_id}: setting (N, L) | method | seeds | return | "
                  + " | ".join(f"`{k}`" for k in keys) + " |", "|---|---|---|---|" + "---|" * len(keys)]
        for n in tier.clients:
            for length in (t.short, t.long):
                for m in tier.methods:
                    mine = [(c, comp) for c, comp in rows
                            if c.clients == n and c.length == length and c.method == m]
                    if not mine:
                        continue
                    ret = np.mean([final_return(recs[c]) for c, _ in mine])
                    terms = [f"{np.mean([comp[k] for _, comp in mine if k in comp]):.4g}"
                             if any(k in comp for _, comp in mine) else "-" for k in keys]
                    lines.append(f"| ({n}, {length}) | {LABELS[m]} | {len(mine)} | {ret:.4g} | "
                                 + " | ".join(terms) + " |")
        lines.append("")
    return lines


def _scale(recs: dict[Cell, dict[str, Any]], task: str) -> float | None:
    for c, r in recs.items():
        if c.task == task and c.kind == "run":
            res = r["result"]
            return float(res["expert_best_return"] - res["random_return"]) or None
    return None


def _reference_lines(tier: Tier, recs: dict[Cell, dict[str, Any]]) -> list[str]:
    lines = []
    for t in tier.tasks:
        for c, r in recs.items():
            if c.task == t.env_id and c.kind == "run":
                res = r["result"]
                lines.append(f"- {t.env_id}: best level's expert return {res['expert_best_return']:.4g}, "
                             f"random policy {res['random_return']:.4g}; "
                             + ("exact discounted returns (no episodes)" if is_finite(t.env_id) else
                                f"{res['eval_episodes']} deterministic evaluation episodes per "
                                "client") + ".")
                break
    return lines


def transfer_rows(tier: Tier, recs: dict[Cell, dict[str, Any]]) -> list[str]:
    lines = ["| task | N | reward the fresh SAC learns from | fresh SAC's true return | the source "
             "run's own policy | SAC steps | eval episodes |", "|---|---|---|---|---|---|---|"]
    for task in tier.transfer_tasks:
        ns = sorted({c.clients for c in recs if c.task == task and c.kind == "transfer"})
        for n in ns:
            for src in tier.transfer_sources:
                rs = [r for c, r in recs.items() if c.task == task and c.method == src
                      and c.kind == "transfer" and c.clients == n]
                if not rs:
                    continue
                own = [r["result"]["source_true_return_mean"] for r in rs
                       if r["result"]["source_true_return_mean"] is not None]
                lines.append(f"| {task} | {n} | {LABELS[src]} | "
                             f"{fmt([r['result']['true_return_mean'] for r in rs])} | "
                             f"{fmt(own) if own else '-'} | {rs[0]['result']['sac_steps']:,d} | "
                             f"{rs[0]['result']['eval_episodes']} |")
    return lines


# -- claims -----------------------------------------------------------------------------------
def _verdict(wins: int, total: int) -> str:
    """holds / mostly holds / mixed / mostly does not hold / does not hold, by the share of the
    comparisons that go the paper's way."""
    if total == 0:
        return "not run yet"
    if wins == total:
        return "holds"
    if wins == 0:
        return "does not hold"
    share = "mostly holds" if 2 * wins > total else "mixed" if 2 * wins == total else "mostly does not hold"
    return f"{share} ({wins} of {total})"


def _pairs(recs: dict[Cell, dict[str, Any]], a: str, b: str) -> list[tuple[str, float, float, float]]:
    """(setting, mean a, mean b, pooled std) for every Table I setting where both ran."""
    keys = sorted({(c.task, c.clients, c.length) for c in recs if c.method == a})
    out = []
    for task, n, length in keys:
        va = _values(recs, task=task, clients=n, length=length, method=a)
        vb = _values(recs, task=task, clients=n, length=length, method=b)
        if va and vb:
            out.append((f"{task} ({n}, {length})", float(np.mean(va)), float(np.mean(vb)),
                        float(np.sqrt((np.var(va) + np.var(vb)) / 2))))
    return out


def claims(tier: Tier, cells_dir: Path, tasks: Sequence[str] | None = None,
           seeds: Sequence[int] | None = None) -> list[dict[str, str]]:
    """Each of the paper's findings, judged on the cells present: a verdict and the evidence."""
    t1 = _records(tier, "table1", cells_dir, tasks, seeds)
    short = {c: r for c, r in t1.items() if c.length == tier.task(c.task).short}
    out: list[dict[str, str]] = []

    def pairwise(name: str, paper: str, recs: dict[Cell, dict[str, Any]], a: str, b: str) -> None:
        ps = _pairs(recs, a, b)
        wins = sum(pa >= pb for _, pa, pb, _ in ps)
        clear = sum(pa - pb > sd for _, pa, pb, sd in ps)
        evidence = (f"{LABELS[a]} >= {LABELS[b]} in {wins} of {len(ps)} settings ({clear} by more "
                    f"than one std over seeds): " + "; ".join(f"{s}: {pa:.4g} vs {pb:.4g}"
                                                            for s, pa, pb, _ in ps)) if ps else ""
        out.append({"claim": name, "paper": paper, "verdict": _verdict(wins, len(ps)),
                    "evidence": evidence})

    pairwise("F-ML-IRL beats each client alone (ML-IRL on its own trajectory)",
             "Table I: F-ML-IRL >= ML-IRL in most settings", t1, "fmlirl", "mlirl_alone")
    # Table II: similar = within SIMILAR of (expert - random), or better.
    ps = _pairs(t1, "fmlirl", "centralized")
    similar = 0
    ev = []
    for s, pa, pb, _ in ps:
        task = s.split(" (")[0]
        scale = _scale(t1, task) or 1.0
        similar += (pa - pb) / scale >= -SIMILAR
        ev.append(f"{s}: {pa:.4g} vs {pb:.4g} ({(pa - pb) / scale:+.3f})")
    out.append({"claim": "F-ML-IRL is close to centralized ML-IRL on the pooled data (the upper bound)",
                "paper": "Table II: similar in most settings",
                "verdict": _verdict(similar, len(ps)),
                "evidence": (f"within {SIMILAR} of (expert - random) or better in {similar} of {len(ps)} "
                             "settings: " + "; ".join(ev)) if ps else ""})
    for b in ("bc", "gail"):
        pairwise(f"F-ML-IRL beats {LABELS[b]} with scarce data (the short trajectories)",
                 "Table I: BC and GAIL lower, failing in some settings", short, "fmlirl", b)
    pairwise("F-ML-IRL beats f-IRL (FKL)", "Table I: f-IRL does well in some settings but below "
             "F-ML-IRL in most", t1, "fmlirl", "firl_fkl")
    f4 = _records(tier, "fig4", cells_dir, tasks, seeds)
    wins = total = 0
    ev = []
    for task in tier.fig4_tasks:
        d = _values(f4, task=task, method="fmlirl")
        singles = {m: _values(f4, task=task, method=m) for m in ("q_only", "reward_only")}
        if d and all(singles.values()):
            total += 1
            wins += np.mean(d) >= max(np.mean(v) for v in singles.values())
            ev.append(f"{task}: dual {fmt(d)}, q_only {fmt(singles['q_only'])}, "
                      f"reward_only {fmt(singles['reward_only'])}")
    out.append({"claim": "dual aggregation beats aggregating only Q (q_only) or only the reward",
                "paper": "Figure 4", "verdict": _verdict(wins, total), "evidence": "; ".join(ev)})
    f2 = _records(tier, "fig2", cells_dir, tasks, seeds)
    gaps = {}
    for n in tier.fig2_clients:
        f, a = _values(f2, clients=n, method="fmlirl"), _values(f2, clients=n, method="mlirl_alone")
        if f and a:
            gaps[n] = float(np.mean(f) - np.mean(a))
    grows = len(gaps) >= 2 and gaps[max(gaps)] > gaps[min(gaps)]
    out.append({"claim": "F-ML-IRL's gain over each client alone grows with the client count "
                         "(largest N against smallest)",
                "paper": "Figure 2 (3 to 30 clients)",
                "verdict": ("holds" if grows else "does not hold") if len(gaps) >= 2 else "not run yet",
                "evidence": ", ".join(f"N={n}: {g:+.4g}" for n, g in gaps.items())})
    f3 = _records(tier, "fig3", cells_dir, tasks, seeds)
    by_len, by_t = fig3_data(tier, f3)
    for name, paper, data, better in (
            ("longer trajectories give higher returns (longest against shortest)", "Figure 3 (left)",
             by_len, max),
            ("fewer local steps T between aggregations give higher returns (smallest T against "
             "largest)", "Figure 3 (right)", by_t, min)):
        if len(data) >= 2:
            means = {k: float(np.mean(v)) for k, v in data.items()}
            other = min if better is max else max
            holds = means[better(means)] >= means[other(means)]
            verdict = "holds" if holds else "does not hold"
            evidence = ", ".join(f"{k}: {v:.4g}" for k, v in means.items())
        else:
            verdict, evidence = "not run yet", ""
        out.append({"claim": name, "paper": paper, "verdict": verdict, "evidence": evidence})
    return out


# -- writing ----------------------------------------------------------------------------------
def _header(tier: Tier, title: str, recs: dict[Cell, dict[str, Any]]) -> list[str]:
    """What a report is computed from: its cells only (the report holds nothing else, so writing
    it again from the same cells gives the same bytes)."""
    commits = sorted({(r["commit"]["sha"][:12] + ("+dirty" if r["commit"]["dirty"] else ""))
                      for r in recs.values()})
    cell_wall = sum(r["wall_seconds"] for r in recs.values())
    steps = sum(int(r["env_steps"]) for r in recs.values())
    eval_steps = sum(int(r["eval_env_steps"]) for r in recs.values())
    return [f"# {title} ({tier.name} tier)", "",
            f"Computed from {len(recs)} cells alone (`fml bench paper --report-only` writes it again "
            f"from them); the cells ran at commit(s) {', '.join(commits) or '-'}; their runs took "
            f"{cell_wall:.0f} s in all (1 torch thread each), {steps:,d} learning env steps and "
            f"{eval_steps:,d} evaluation env steps (counted apart); each cell records the command "
            "that ran it.", "",
            f"Tier: {tier.note}", ""]


def write_reports(tier: Tier, exps: Sequence[str], cells_dir: Path, out: Path,
                  tasks: Sequence[str] | None = None,
                  seeds: Sequence[int] | None = None, readme: bool = True) -> list[Path]:
    """Write each experiment's report (those with cells) and the claims, and (``readme``)
    docs/results/README.md from every tier's claims; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for exp in exps:
        recs = _records(tier, exp, cells_dir, tasks, seeds)
        if not recs:
            continue
        if exp == "table1":
            lines = [*_header(tier, "Table I: F-ML-IRL against the baselines", recs),
                     "Final true return of the recovered policies, mean over clients, then mean ± "
                     "std over seeds; the best of each row in **bold**. Baselines and ML-IRL (alone) "
                     "train per client without communication (as in the paper); FedAvg BC and "
                     "FedAvg GAIL average their networks every T local steps as F-ML-IRL does "
                     "(the policy; GAIL's discriminator, critic and policy). Finite MDPs have "
                     "only the ML-IRL family.", "", *table1_rows(tier, recs), "",
                     *_reference_lines(tier, recs), "",
                     "## Table II: F-ML-IRL against centralized ML-IRL (all trajectories pooled)", "",
                     *table2_rows(tier, recs), "",
                     "## Late training: mean over the last half of the rounds", "",
                     "The same cells, each scored by the mean of its evaluations in rounds M/2 < "
                     "m <= M instead of the last one alone: a policy that collapses in the last "
                     "round, or spikes in it, moves the table above but not this one. The verdicts "
                     "in docs/results/README.md use the final return (the paper's measure).", "",
                     *table1_rows(tier, recs, late_return), ""]
            comp = components_rows(tier, recs)
            if comp:
                lines += ["## Where the return comes from", "",
                          "The env's own reward terms (gymnasium's `info[\"reward_*\"]`) of the final "
                          "evaluation, per-episode sums, mean over clients and seeds; they add up "
                          "to the return. A state-only reward (f-IRL's r(s), GAIL's D(s)) cannot "
                          "see a control cost.", "", *comp]
            curves = out / "table1.png"
            if table1_curves(tier, recs, curves):
                lines += ["## Learning curves", "",
                          "True return (mean over clients) at every evaluation round, mean ± std "
                          "over seeds, one panel per setting.", "", "![table1](table1.png)", ""]
                written.append(curves)
            path = out / "table1.md"
            write_atomic(path, "\n".join(lines))
        elif exp == "transfer":
            lines = [*_header(tier, "Reward transfer", recs),
                     "A fresh SAC (new seed) trained only on the learned reward (client 0's copy; "
                     f"for GAIL its discriminator's {_gail_reward(tier)}), evaluated on the true reward; "
                     "the last row trains on the true reward with the same budget.", "",
                     *transfer_rows(tier, recs), ""]
            png = out / "transfer.png"
            if transfer_by_clients(tier, recs, png):
                lines += ["The fresh SAC's true return against the number of clients whose "
                          "demonstrations made the reward (mean ± std over seeds):", "",
                          "![transfer](transfer.png)", ""]
                written.append(png)
            path = out / "transfer.md"
            write_atomic(path, "\n".join(lines))
        else:
            path = out / f"{exp}.png"
            drawn = {"fig2": fig2, "fig3": fig3, "fig4": fig4}[exp](tier, recs, path)
            if not drawn:
                continue
            md = out / f"{exp}.md"
            write_atomic(md, "\n".join([*_header(tier, f"Figure {exp[-1]}", recs),
                                        f"![{exp}]({exp}.png)", ""]))
            written.append(md)
        written.append(path)
    verdicts = claims(tier, cells_dir, tasks, seeds)
    every = {c.path(cells_dir): r for exp in EXPERIMENTS
             for c, r in _records(tier, exp, cells_dir, tasks, seeds).items()}
    write_atomic(out / "claims.json", json.dumps({
        "tier": tier.name, "note": tier.note, "cells": len(every),
        "cell_wall_seconds": round(sum(r["wall_seconds"] for r in every.values()), 1),
        "claims": verdicts}, indent=1) + "\n")
    written.append(out / "claims.json")
    if readme:
        written.append(write_readme(out.parent))
    return written


README_INTRO = """# Reproducing the paper's evaluation

Generated by `fml bench paper` from the cells present (`docs/results/<tier>/claims.json`); a
claim without its cells says "not run yet". The cells, one JSON file each with its run's work
folder (metrics, the learned reward), live in the results store `results/<tier>/cells/` at the
top of the repository (not in the wheel); `fml bench paper --tier TIER --report-only` writes
every table, figure and claim of a tier again from them. Verdicts hold only AT THE TIER THAT WAS
RUN: the quick tier is a smoke test at tiny budgets, the cpu tier a reduced budget, the paper
tier the paper's.

Client i of a setting (N, L) holds one trajectory: trajectory i // n_levels of expertise level
(i mod n_levels) + 1, its first L steps. Tiers and budgets: `bench/paper/tiers.py` (the cpu and
paper tiers run the `cpu` and `paper` presets of `fml simulate`, `irl/presets.py`), the cost
model: `bench/paper/cost.py`;
`fml bench paper --tier TIER --dry-run` lists every cell with its env-step budget and estimated time.

Methods: `fmlirl` = F-ML-IRL (dual aggregation of reward, critic and actor); `mlirl_alone` = ML-IRL
on each client's own trajectory, no communication; `centralized` = one ML-IRL learner on all the
clients' trajectories pooled (Table II's upper bound); `bc`, `gail`, `firl_fkl` = the baselines,
trained per client without communication (as in the paper) on the same SAC, reward net and
env-step budget per local step (f-IRL's covariance pools 10 resampled expert trajectories with
the agent's, as the reference code does: `irl.firl_expert_resample`; 0, the covariance over
agent trajectories only as in Ni et al.'s Theorem 4.1, is much weaker here: see the cpu
findings); `q_only`, `reward_only` = Figure 4's ablation. Finite MDPs have only the ML-IRL family.
Figure 3's T sweep keeps M T fixed. Every cell file records the commit (and whether tracked
files other than benchmark outputs had changes: `+dirty`), the command, the seeds, its wall time, the
learning env steps and, apart, the evaluation env steps (the random-policy reference of 30
episodes per run is not counted).

Running a tier: `fml bench paper --tier cpu --exp all` (cells under `results/cpu/cells/`,
reports under `docs/results/cpu/`). It is resumable: a finished cell is kept and skipped, a cell
cut short is redone. Cells are separate files, so processes on disjoint `--tasks` or `--methods`
may run side by side, one per core. A variant (`--set irl.reward_weight_decay=0 --variant wd0`,
with `--tasks`, `--methods` and `--seeds` to pick cells) reruns cells with a changed learner
or budget (`--set task.rounds=16`: M, T and `eval_every` are task fields), its cells under
`results/<tier>/variants/<name>/cells/` and its reports under
`docs/results/<tier>/variants/<name>/`, apart from the tier's; `--extra-methods firl_rkl
firl_js --variant NAME` adds Table I methods the tier does not list.
The cpu and paper tiers read `data/paper/<env>/level{k}_*.npz` (`fml experts` makes them); the
true returns of each level (the table of the paper's Data 1-7 that it never published) are in
`data/paper/<env>/experts.md`: [Pendulum-v1](../../data/paper/Pendulum-v1/experts.md),
[Reacher-v5](../../data/paper/Reacher-v5/experts.md),
[HalfCheetah-v5](../../data/paper/HalfCheetah-v5/experts.md).
"""


def budget_rows(tier: Tier) -> list[str]:
    """The tier's per-task budgets, from its definition."""
    lines = ["| task | M | T | env steps per local step | agent trajectories | SAC hidden, batch | "
             "reward hidden | eval episodes, every | L short, long | seeds | transfer SAC steps |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in tier.tasks:
        irl, sac = t.learner.irl, t.learner.sac
        seeds = ", ".join(map(str, t.seeds or tier.seeds))
        if is_finite(t.env_id):
            lines.append(f"| {t.env_id} | {t.rounds} | {t.local_steps} | exact (model known) | - | - | "
                         f"{t.learner.finite.reward} (finite) | exact, {t.eval_every} | "
                         f"{t.short}, {t.long} | {seeds} (deterministic: the first only) | - |")
            continue
        lines.append(f"| {t.env_id} | {t.rounds} | {t.local_steps} | {irl.env_steps:,d} | "
                     f"{irl.agent_trajectories} | {'x'.join(map(str, sac.hidden))}, {sac.batch_size} | "
                     f"{'x'.join(map(str, irl.reward_hidden))} | {irl.eval_episodes}, {t.eval_every} | "
                     f"{t.short}, {t.long} | {seeds} | {t.transfer_steps:,d} |")
    lines += ["", f"Table I: N in {list(tier.clients)}, methods {', '.join(tier.methods)}. Figure 2: "
              f"{tier.fig2_task}, N in {list(tier.fig2_clients)}. Figure 3: {tier.fig3_length_task}, "
              f"L in {list(tier.fig3_lengths)}; {tier.fig3_t_task}, T in {list(tier.fig3_ts)} with "
              f"{_fig3_budget(tier)}. Figure 4: {', '.join(tier.fig4_tasks)}. Transfer: "
              f"{', '.join(tier.transfer_tasks)}."]
    return lines


def _fig3_budget(tier: Tier) -> str:
    """What Figure 3's T sweep holds fixed, and where it cannot."""
    t = tier.task(tier.fig3_t_task)
    total = t.rounds * t.local_steps
    uneven = [f"T = {k}: M = {tier.fig3_rounds(k)}, M T = {tier.fig3_rounds(k) * k}"
              for k in tier.fig3_uneven()]
    if not uneven:
        return f"M T = {total} fixed"
    return (f"M T = {total} fixed except where T does not divide it ({'; '.join(uneven)}): those "
            "points had fewer local steps")


def _gail_reward(tier: Tier) -> str:
    irl = tier.task(tier.transfer_tasks[0]).learner.irl if tier.transfer_tasks else None
    if irl is None:
        return "reward"
    form = {"-log(1-D)": "(-log(1 - D(s)))", "log D": "log D(s)", "logit": "logit D(s)"}[irl.gail_reward]
    return f"{irl.gail_reward_scale:g} {form}"


def write_readme(results: Path) -> Path:
    """docs/results/README.md: every tier's claims, read from the tiers' claims.json files."""
    lines = [README_INTRO]
    for name, tier in TIERS.items():
        f = results / name / "claims.json"
        lines += [f"## {name} tier", ""]
        cells = {c.path(Path(".")): c for exp in EXPERIMENTS for c in exp_cells(tier, exp)}
        seconds = sum(estimate(tier, c)[1] for c in cells.values())
        lines += [tier.note, "", *budget_rows(tier), "",
                  f"{len(cells)} cells; the cost model (`--dry-run`) estimates {hms(seconds)} of one "
                  "core for all of them.", ""]
        if not f.is_file():
            lines += ["Not run yet.", ""]
            continue
        data = json.loads(f.read_text())
        lines += [f"{data['cells']} cells, {data['cell_wall_seconds']:.0f} s of runs on one core.", ""]
        if data["cells"] < len(cells):
            lines += [f"**Partial: {data['cells']} of the tier's {len(cells)} cells are present.** "
                      "Each verdict below uses only the cells present (a setting with fewer seeds "
                      "than the tier's, or a claim missing some of its settings, can still change).",
                      ""]
        lines += [
                  "| claim | paper | verdict here | evidence |", "|---|---|---|---|"]
        for c in data["claims"]:
            lines.append(f"| {c['claim']} | {c['paper']} | **{c['verdict']}** | {c['evidence'] or '-'} |")
        lines += ["", f"Tables and figures: [{name}/]({name}/).", ""]
        findings = results / name / "findings.md"
        if findings.is_file():  # the analysis, written by hand from the cells (not generated)
            lines += [findings.read_text().strip(), ""]
    path = results / "README.md"
    write_atomic(path, "\n".join(lines))
    return path

