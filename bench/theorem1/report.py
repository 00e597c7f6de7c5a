"""docs/theorem1.md and its plots, computed from the cells alone."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from fmlirl.bench.theorem1.analysis import (
    MAGNITUDE_TIE,
    RETURN_TIE,
    TOLERANCE,
    BoundFit,
    RateRow,
    Records,
    SweetSpot,
    a27,
    a28,
    bench_rows,
    bound_fits,
    bound_funcs,
    draws,
    floor_rows,
    rate_rows,
    sweep,
    sweet_spots,
    verdict,
)
from fmlirl.bench.theorem1.plan import FROZEN_LAKE, Plan, horizon, sweep_settings
from fmlirl.common.files import write_atomic
from fmlirl.irl.config import FiniteConfig
from fmlirl.irl.experts import finite_levels

DOC = "theorem1.md"


def _png(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


def rate_plot(records: Records, plan: Plan, path: Path) -> None:
    fig, axes = plt.subplots(2, len(plan.sigmas), figsize=(4.3 * len(plan.sigmas), 7.2),
                             squeeze=False)
    ms = np.arange(1, plan.rate_rounds + 1)
    for j, s in enumerate(plan.sigmas):
        for i, (quantity, series) in enumerate((("(27) A27(M)", a27), ("(28) A28(M)", a28))):
            ax = axes[i][j]
            anchor = None
            for n in plan.clients:
                for mode, ls in (("dual", "-"), ("centralized", ":")):
                    rs = draws(records, env=plan.env, clients=n, mode=mode, sigma=s,
                               local_steps=plan.rate_t, gamma=plan.gamma)
                    ys = np.array([series(r)[: plan.rate_rounds] for r in rs])
                    line, = ax.loglog(ms, ys.mean(0), ls=ls, label=f"{mode}, N={n}")
                    ax.fill_between(ms, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
                    if anchor is None:
                        anchor = ys.mean(0)[plan.fit_from - 1]
            assert anchor is not None
            ref = anchor * (ms / plan.fit_from) ** -s
            ax.loglog(ms, ref, "k--", lw=0.9, label=f"theorem: M^-{s:g}")
            if i == 1 and s != 0.5:
                ax.loglog(ms, anchor * (ms / plan.fit_from) ** -min(s, 1 - s), color="gray",
                          ls="-.", lw=0.9, label=f"M^-{min(s, 1 - s):g} (eq. 66, decaying step)")
            ax.axvline(plan.fit_from, color="gray", lw=0.5)
            ax.set_title(f"{quantity}, σ = {s:g}, T = {plan.rate_t}", fontsize=9)
            ax.set_xlabel("rounds M")
            ax.legend(fontsize=6)
    _png(fig, path)


def t_plot(records: Records, plan: Plan, fits: Mapping[tuple[float, float], Mapping[str, BoundFit]],
           path: Path) -> None:
    fig, axes = plt.subplots(2, len(plan.sigmas), figsize=(4.3 * len(plan.sigmas), 7.2),
                             squeeze=False)
    tt = np.geomspace(1, max(plan.ts), 200)
    for j, s in enumerate(plan.sigmas):
        pts = sweep(records, plan, s, plan.gamma, "budget")
        t = np.array([p.t for p in pts])
        for i, (name, key, fitnames) in enumerate((("A27", "a27", ("27",)),
                                                   ("A28", "a28", ("28", "28d")))):
            ax = axes[i][j]
            vals = [getattr(p, key) for p in pts]
            mean = np.array([v.mean for v in vals])
            err = np.array([[v.mean - v.lo for v in vals], [v.hi - v.mean for v in vals]])
            ax.errorbar(t, mean, yerr=err, fmt="o-", ms=4, label="measured (mean, draws' range)")
            for fn in fitnames:
                fit = fits[(s, plan.gamma)][fn]
                pred = fit.predict(bound_funcs(fn, s, plan.gamma), plan.budget / tt, tt)
                ax.loglog(tt, pred, "--" if fn != "28d" else ":", lw=1,
                          label="bound (27), fitted" if fn == "27" else
                          ("bound (28), fitted" if fn == "28" else "(28) + decaying-step term"))
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{name} at M·T = {plan.budget}, σ = {s:g}", fontsize=9)
            ax.set_xlabel("local steps T")
            ax.legend(fontsize=6)
    _png(fig, path)


def sweet_spot_plot(records: Records, plan: Plan, path: Path) -> None:
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.2))
    for j, fixed in enumerate(("rounds", "budget")):
        for s, g in sweep_settings(plan):
            pts = sweep(records, plan, s, g, fixed)
            t = [p.t for p in pts]
            axes[0][j].semilogx(t, [p.ret.mean for p in pts], "o-", ms=3, label=f"σ={s:g}, γ={g:g}")
            axes[1][j].loglog(t, [p.grad_sq.mean for p in pts], "o-", ms=3, label=f"σ={s:g}, γ={g:g}")
        what = f"M = {plan.fixed_rounds}" if fixed == "rounds" else f"M·T = {plan.budget}"
        axes[0][j].set_title(f"return after the last round, {what}", fontsize=9)
        axes[1][j].set_title(f"||∇L(θ̄)||² after the last round, {what}", fontsize=9)
        for i in range(2):
            axes[i][j].set_xlabel("local steps T")
            axes[i][j].legend(fontsize=6)
        axes[0][j].set_ylabel("normalised return (1 = best client's expert)")
    _png(fig, path)


def frozen_plot(records: Records, plan: Plan, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for env, gamma, rounds in ((plan.env, plan.gamma, plan.frozen_rounds),
                               (FROZEN_LAKE, 0.99, plan.frozen_rounds)):
        for mode, ls in (("dual", "-"), ("centralized", ":")):
            rs = draws(records, env=env, clients=3, mode=mode, sigma=0.5,
                       local_steps=plan.rate_t, gamma=gamma)
            ys = np.array([r["series"]["grad_norm"][:rounds] for r in rs])
            ax.loglog(np.arange(1, rounds + 1), ys.mean(0), ls=ls, label=f"{env}, {mode}")
    ax.set_xlabel("round m")
    ax.set_ylabel("||∇L(θ̄)||")
    ax.set_title(f"σ = 0.5, T = {plan.rate_t}, 3 clients", fontsize=9)
    ax.legend(fontsize=7)
    _png(fig, path)


def _rate_table(rows: Sequence[RateRow]) -> list[str]:
    head = ("| clients | mode | σ | slope of A27 | M^-σ through the window | verdict | slope of A28 "
            "| M^-σ | verdict | M^-min(σ, 1−σ) | verdict | per-round slopes: gap; ‖∇L‖² | A27(M) "
            "| A28(M) |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in rows:
        cells = [str(r.clients), r.mode, f"{r.sigma:g}", r.slope27.fmt(),
                 f"−{r.sigma:g} ({r.predicted:.2f})", verdict(r.slope27, r.predicted),
                 r.slope28.fmt(), f"−{r.sigma:g} ({r.predicted:.2f})",
                 verdict(r.slope28, r.predicted),
                 f"−{min(r.sigma, 1 - r.sigma):g} ({r.predicted28_decaying:.2f})",
                 verdict(r.slope28, r.predicted28_decaying),
                 f"{r.last27.fmt()}; {r.last28.fmt()}", r.end27.fmt_g(), r.end28.fmt_g()]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _summary_of_rates(rows: Sequence[RateRow]) -> list[str]:
    fed = [r for r in rows if r.mode == "dual"]
    out = []
    v27 = sorted({verdict(r.slope27, r.predicted) for r in fed})
    out.append("- **(27), the policy:** federated A27 slopes against M^-σ through the window: "
               + "; ".join(f"N={r.clients}, σ={r.sigma:g}: {r.slope27.fmt()} vs {r.predicted:.2f} "
                           f"({verdict(r.slope27, r.predicted)})" for r in fed)
               + f". Verdicts: {', '.join(v27)}. The per-round gap falls as "
               + ", ".join(f"m^{r.last27.mean:.2f}" for r in fed) + " (same order).")
    slow = [r for r in fed if verdict(r.slope28, r.predicted) == "slower"]
    out.append("- **(28), the reward gradient:** federated A28 slopes against M^-σ: "
               + "; ".join(f"N={r.clients}, σ={r.sigma:g}: {r.slope28.fmt()} vs {r.predicted:.2f} "
                           f"({verdict(r.slope28, r.predicted)})" for r in fed) + ".")
    if slow:
        held = all(verdict(r.slope28, r.predicted28_decaying) != "slower" for r in fed)
        out.append(
            f"- **(28) falls slower than M^-σ at σ = "
            f"{', '.join(sorted({f'{r.sigma:g}' for r in slow}))}.** "
            "The proof divides eq. (66) by α(T−1)M as if α were constant; with the decaying step "
            "its second term, E[L(θ̄_M) − L(θ̄_0)] / (α_M (T−1) M), is of order (MT)^σ / (MT) = "
            "M^-(1−σ) T^-(1−σ), the usual non-convex rate 1 / Σ_k α_k. Then (28) reads "
            "O(M^-1) + O(M^-σ T^-σ) + O(M^-(1−σ) T^-(1−σ)) + O(M^(−1−σ) T^(1−σ)), a rate of "
            "M^-min(σ, 1−σ), and σ = 1/2 is the best exponent (28) allows. The measured "
            + ("slopes respect that corrected rate in every federated row."
               if held else "slopes do not all respect even that corrected rate (see the table)."))
    central = {(r.clients, r.sigma): r for r in rows if r.mode == "centralized"}
    pairs = [(r, central[(r.clients, r.sigma)]) for r in fed if (r.clients, r.sigma) in central]
    if pairs:
        ratio27 = [f.end27.mean / c.end27.mean for f, c in pairs]
        diff28 = [abs(f.end28.mean - c.end28.mean) / c.end28.mean for f, c in pairs]
        out.append(
            "- **Centralized (one learner on the pooled shards) beside federated** (the paper: "
            "centralized converges as M^-σ, federated a little slower). A27 slopes, centralized "
            "vs federated: " + "; ".join(f"N={f.clients}, σ={f.sigma:g}: {c.slope27.fmt()} vs "
                                          f"{f.slope27.fmt()}" for f, c in pairs)
            + f". At the largest M the federated A27 is {min(ratio27):.0f}-{max(ratio27):.0f}× "
            "the centralized one: (27) compares π̄ with each client's own θᵢ, which has moved "
            "for T steps towards its own shard's optimum; a centralized learner has no such "
            "drift. A28, the reward, is the same in both to within "
            f"{100 * max(diff28):.2g}% at the largest M (slopes "
            + "; ".join(f"{c.slope28.fmt()} vs {f.slope28.fmt()}" for f, c in pairs)
            + "): with exact gradients the average of the clients' T local steps follows the "
            "centralized trajectory.")
    return out


def _sweep_table(records: Records, plan: Plan, sigma: float, gamma: float,
                 fits: Mapping[tuple[float, float], Mapping[str, BoundFit]] | None) -> list[str]:
    lines = ["| fixed | T | M | A27 | A28 | return after round M | ‖∇L(θ̄_M)‖² |"
             + (" bound (27) fitted | bound (28) fitted |" if fits else ""),
             "|---|---|---|---|---|---|---|" + ("---|---|" if fits else "")]
    for fixed in ("budget", "rounds"):
        what = f"M·T = {plan.budget}" if fixed == "budget" else f"M = {plan.fixed_rounds}"
        for p in sweep(records, plan, sigma, gamma, fixed):
            row = [what, str(p.t), str(p.m), p.a27.fmt_g(), p.a28.fmt_g(), p.ret.fmt(3),
                   p.grad_sq.fmt_g()]
            if fits:
                f27, f28 = fits[(sigma, gamma)]["27"], fits[(sigma, gamma)]["28"]
                m, t = np.array([float(p.m)]), np.array([float(p.t)])
                row += [f"{f27.predict(bound_funcs('27', sigma, gamma), m, t)[0]:.3g}",
                        f"{f28.predict(bound_funcs('28', sigma, gamma), m, t)[0]:.3g}"]
            lines.append("| " + " | ".join(row) + " |")
    return lines


def _sweet_summary(spots: Sequence[SweetSpot], plan: Plan) -> list[str]:
    rounds = [sp for sp in spots if sp.fixed == "rounds"]
    budget = [sp for sp in spots if sp.fixed == "budget"]
    largest = max(plan.ts)
    out = []
    at_largest = [sp for sp in rounds if largest in sp.best_return]
    by_gamma = sorted((sp for sp in rounds if sp.sigma == plan.sigma_gamma), key=lambda sp: sp.gamma)
    monotone = all(min(a.best_a27) <= min(b.best_a27) for a, b in itertools.pairwise(by_gamma))
    out.append(
        f"- **At a fixed M = {plan.fixed_rounds} rounds** the return is best at T = "
        + ("; ".join(f"{_ts(sp.best_return, plan.ts)} (σ={sp.sigma:g}, γ={sp.gamma:g})" for sp in rounds))
        + (f": in {len(at_largest)} of {len(rounds)} settings the largest T tried, so within "
           f"T ≤ {largest} more local work per round only helps the reward. " if at_largest else ". ")
        + "The policy gap A27, which grows with the clients' drift, is lowest at T = "
        + "; ".join(f"{_ts(sp.best_a27, plan.ts)} (σ={sp.sigma:g}, γ={sp.gamma:g})" for sp in rounds)
        + ". That is (27)'s sweet spot. With γ, at σ = " + f"{plan.sigma_gamma:g}: "
        + ", ".join(f"γ = {sp.gamma:g}: T = {_ts(sp.best_a27, plan.ts)}" for sp in by_gamma)
        + ("; it grows with γ, as the γ^(T−1) term, which lasts longer at a larger γ, predicts"
           if monotone else "; not monotone in γ, although the γ^(T−1) term, which lasts longer "
           "at a larger γ, would move it up with γ")
        + ". With σ, at γ = " + f"{plan.gamma:g}: "
        + ", ".join(f"σ = {sp.sigma:g}: T = {_ts(sp.best_a27, plan.ts)}"
                    for sp in rounds if sp.gamma == plan.gamma) + ".")
    fitted = [sp for sp in rounds if sp.predicted27 is not None]
    if fitted:
        out.append("- The fitted (27) bound puts its minimum at T = "
                   + ", ".join(f"{sp.predicted27:.1f}" for sp in fitted)
                   + " (same order): fitted over every M, its γ^(T−1)/M constant is too small to "
                   f"reproduce the interior minimum measured at M = {plan.fixed_rounds}.")
    flat = [sp for sp in budget if len(sp.best_return) == len(plan.ts)]
    out.append(
        f"- **At a fixed budget M·T = {plan.budget}** the return is the same for every T in "
        f"{len(flat)} of {len(budget)} settings (all within {RETURN_TIE:g}): with exact gradients, "
        "how the local steps are split into rounds hardly moves the reward, so T = "
        f"{largest} needs {largest}× fewer rounds than T = 1 for the same return; only the policy "
        "gap A27 grows with T (best at T = "
        + "; ".join(_ts(sp.best_a27, plan.ts) for sp in budget) + ").")
    return out


def _trend(ts: Sequence[int], values: Sequence[float]) -> str:
    d = np.diff(values)
    if np.all(d > 0):
        return f"rises ({values[0]:.3g} to {values[-1]:.3g})"
    if np.all(d < 0):
        return f"falls ({values[0]:.3g} to {values[-1]:.3g})"
    return (f"is lowest at T = {ts[int(np.argmin(values))]} ({min(values):.3g}; "
            f"{values[0]:.3g} to {values[-1]:.3g})")


def _ts(ts: tuple[int, ...], every: Sequence[int]) -> str:
    return "all (flat)" if len(ts) == len(every) else ", ".join(str(t) for t in ts)


def write_report(records: Records, plan: Plan, docs: Path, command: str, commit: str,
                 last_run: Mapping[str, Any] | None) -> Path:
    """Write the plan's page (docs/theorem1.md for the full plan) and its PNGs from the cells;
    ``command`` and ``commit`` are this invocation's, ``last_run`` what the cells directory
    says of the last run that ran cells (command, commit, jobs, cells run, wall seconds)."""
    docs.mkdir(parents=True, exist_ok=True)
    prefix = "theorem1" if plan.name == "full" else f"theorem1-{plan.name}"
    fits = {(s, g): bound_fits(records, plan, s, g) for s, g in sweep_settings(plan)}
    rate_plot(records, plan, docs / f"{prefix}-rate.png")
    t_plot(records, plan, fits, docs / f"{prefix}-T.png")
    sweet_spot_plot(records, plan, docs / f"{prefix}-sweet-spot.png")
    rows = rate_rows(records, plan)
    levels = finite_levels(plan.env)
    run_seconds = sum(r["wall_seconds"] for r in records.values())
    cell_commits = sorted({r["commit"][:7] + ("+dirty" if r["dirty"] else "") for r in records.values()})
    alpha0 = FiniteConfig().step_size
    lines = [
        "# Theorem 1, measured", "",
        f"{len(records)} cells, run at commit(s) {', '.join(cell_commits)} on 2 CPU cores; "
        f"their runs take {run_seconds:.0f} s of one core in all"
        + (f"; the last run that ran cells, `{last_run['command']}` on {last_run['date']}, ran "
           f"{last_run['cells_run']} of them in {last_run['wall_seconds']:.0f} s wall with "
           f"{last_run['jobs']} process(es)" if last_run else "")
        + f". This page: `{command}` at commit `{commit}`, from the cell files alone "
        "(`--report-only` writes it again from them).", "",
        "## What is measured", "",
        f"- **Task:** `{plan.env}` (linear reward in its 4 terrain features, a finite maximiser "
        f"of the likelihood), γ = {plan.gamma:g}, the finite learner of `irl/finite.py`: exact "
        "soft policy evaluation (7)-(8), Boltzmann improvement (9), the exact gradient (10), "
        f"the reward step (12) with α = α₀(1 − γ)/(mT + k + 1)^σ, α₀ = {alpha0:g} (the default; "
        "the +1 makes the first step finite, docs/finite-mdp.md), dual aggregation (13)-(15) "
        "with 1/N weights.",
        f"- **Clients (non-iid):** client i holds {plan.trajectories} demonstrations of the "
        f"expert of level i mod {len(levels)} ("
        + ", ".join(f"{n}: soft-optimal for {b:g} × the true reward" for n, b in levels)
        + f"), each {horizon(plan.gamma)} steps long (γ^L ≤ 0.002). A **data draw** samples "
        f"every client's demonstrations afresh; each setting runs {plan.draws} draws "
        "(everything else is exact and deterministic). Slopes are given as mean [95% "
        "t-interval] over the draws, magnitudes (round averages, returns, gradient norms) as "
        "mean [smallest, largest draw].",
        "- **(27)**, per round m: gap(m) = (1/N) Σ_i ‖log π̄_m − log π_θᵢ‖_∞, π̄_m the Boltzmann "
        "policy of the aggregated Q (14), θᵢ client i's reward parameters after its T local "
        "steps, before the aggregation (15), π_θ the soft-optimal policy of r_θ (soft policy "
        "iteration to 1e-10). **A27(M)** = (1/M) Σ_{m≤M} gap(m).",
        "- **(28)**, per round: ‖∇L(θ̄_m)‖², L = (1/N) Σ_i l_i the global likelihood over every "
        "client's shard, its gradient (10) taken at π_θ̄ exactly. **A28(M)** = (1/M) Σ_{m≤M} "
        "‖∇L(θ̄_m)‖².",
        "- Both summands are `fed/local_policy_gap` and `fed/grad_L_norm` of every finite run "
        "(`irl.federation.FiniteDiagnostics`); a test recomputes them by hand on a 3×3 "
        "gridworld (tests/bench/test_theorem1.py). The step size does not depend on M, so a run "
        "of M rounds is the first M rounds of a longer one: one run per setting gives A(M) for "
        "every M up to its length.",
        f"- **Slopes** are least-squares fits of log A against log M on {25} log-spaced M in "
        f"[{plan.fit_from}, {plan.rate_rounds}], one per draw. Verdicts: *matches* when the "
        f"interval comes within {TOLERANCE:g} of the theorem's exponent, *faster* when it lies "
        "wholly below (the O(·) bound holds, not tightly), *slower* when wholly above (the bound "
        "fails over this range).", "",
        f"## Rates in M (T = {plan.rate_t}, M = 1 … {plan.rate_rounds})", "",
        *_rate_table(rows), "",
        *_summary_of_rates(rows), "",
        f"![rates in M]({prefix}-rate.png)", "",
        f"## T at a fixed budget M·T = {plan.budget} and at a fixed M = {plan.fixed_rounds}", "",
        f"Federated, N = {plan.clients[0]}, γ = {plan.gamma:g}. Upper block: M = {plan.budget}/T; "
        f"lower block: M = {plan.fixed_rounds}. Return: normalised, 0 = uniform policy, 1 = "
        "the best client's expert. The bound columns evaluate the bound's terms with the "
        "constants fitted below.", ""]
    for s in plan.sigmas:
        lines += [f"### σ = {s:g}", "", *_sweep_table(records, plan, s, plan.gamma, fits), ""]
    shape = []
    for s in plan.sigmas:
        pts = sweep(records, plan, s, plan.gamma, "budget")
        ts = [p.t for p in pts]
        shape.append(f"σ = {s:g}: A27 {_trend(ts, [p.a27.mean for p in pts])}, A28 "
                     f"{_trend(ts, [p.a28.mean for p in pts])}, the return between "
                     f"{min(p.ret.mean for p in pts):.3f} and {max(p.ret.mean for p in pts):.3f}")
    lines += ["At a fixed budget the bound grows with T: (27) as T (its M^-σ T^(1−σ) term is "
              "B^-σ T), (28)'s terms as T, T⁰ and T² (B = M·T). Measured over T = "
              + ", ".join(str(t) for t in plan.ts) + ": " + "; ".join(shape) + ".", "",
              f"![T at a fixed budget]({prefix}-T.png)", "",
              "## The bound's constants", "",
              "Non-negative constants of each bound's terms, fitted to the mean round averages at "
              "every T of the sweep and M on a log grid up to each run's length (relative "
              "least squares); the errors say how well the bound's shape in (M, T) describes "
              "the measurements.", "",
              "| σ | γ | quantity | terms | constants | median / max relative error | points |",
              "|---|---|---|---|---|---|---|"]
    for (s, g), fs in fits.items():
        for f in fs.values():
            label = {"27": "(27)", "28": "(28)", "28d": "(28) + decaying-step term"}[f.quantity]
            lines.append(f"| {s:g} | {g:g} | {label} | {', '.join(f.terms)} | "
                         f"{', '.join(f'{c:.3g}' for c in f.constants)} | "
                         f"{f.median_error:.2f} / {f.max_error:.2f} | {f.points} |")
    better = [(s, g, fs["28"].median_error, fs["28d"].median_error) for (s, g), fs in fits.items()]
    lines += ["", "Adding the decaying-step term M^-(1−σ) T^-(1−σ) to (28) changes the median "
              "relative error of its fit to " + "; ".join(
                  f"σ={s:g}, γ={g:g}: {a:.2f} → {b:.2f}" for s, g, a, b in better) + "."]
    spots = sweet_spots(records, plan, fits)
    lines += ["", "## The sweet spot in T", "",
              "The T that does best, per setting, at a fixed number of rounds (communication "
              "is the cost) and at a fixed budget of local steps (computation is); every T "
              f"within {RETURN_TIE:g} of the best normalised return, or within "
              f"{100 * MAGNITUDE_TIE:g}% of the lowest magnitude, is listed. The last column is "
              "the T in [1, " + str(max(plan.ts)) + "] that minimises the fitted bounds at M = "
              f"{plan.fixed_rounds}: (27)'s γ^(T−1)/M term falls with T and its M^-σ T^(1−σ) "
              "term rises; (28)'s M^(−1−σ) T^(1−σ) rises against M^-σ T^-σ and "
              "M^-(1−σ) T^-(1−σ).", "",
              "| σ | γ | fixed | best T for the return | for ‖∇L(θ̄_M)‖² | for A27 | for A28 "
              "| fitted bounds' T*: (27); (28) |",
              "|---|---|---|---|---|---|---|---|"]
    for sp in spots:
        what = f"M = {plan.fixed_rounds}" if sp.fixed == "rounds" else f"M·T = {plan.budget}"
        pred = (f"{sp.predicted27:.1f}; {sp.predicted28:.1f}"
                if sp.predicted27 is not None and sp.predicted28 is not None else "-")
        lines.append(f"| {sp.sigma:g} | {sp.gamma:g} | {what} | {_ts(sp.best_return, plan.ts)} | "
                     f"{_ts(sp.best_grad, plan.ts)} | {_ts(sp.best_a27, plan.ts)} | "
                     f"{_ts(sp.best_a28, plan.ts)} | {pred} |")
    lines += ["", *_sweet_summary(spots, plan)]
    for s, g in sweep_settings(plan):
        if g != plan.gamma:
            lines += ["", f"### γ = {g:g}, σ = {s:g}", "", *_sweep_table(records, plan, s, g, None)]
    lines += ["", f"![sweet spot]({prefix}-sweet-spot.png)", ""]
    if plan.frozen_rounds:
        frozen_plot(records, plan, docs / f"{prefix}-frozenlake.png")
        floors = floor_rows(records, plan)
        at = [k for k, _ in floors[0].norms]
        lines += ["## FrozenLake8x8-v1: no finite maximiser", "",
                  "A per-state reward (64 parameters), γ = 0.99, demonstrations of "
                  f"{horizon(0.99)} steps, 3 clients, {plan.frozen_draws} draws, σ = 0.5, "
                  f"T = {plan.rate_t}, M = 1 … {plan.frozen_rounds}, beside the gridworld's first "
                  f"{plan.frozen_draws} draws over the same rounds. No reward makes a slippery "
                  "lake's occupancy equal that of a few sampled trajectories, so the likelihood "
                  "has no finite maximiser (docs/finite-mdp.md): Theorem 1 assumes one.", "",
                  "| env | mode | ‖∇L(θ̄_m)‖ at m = " + ", ".join(str(k) for k in at)
                  + " | slope of A28 | slope of ‖∇L‖² over the last half |",
                  "|---|---|---|---|---|"]
        for fl in floors:
            lines.append(f"| {fl.env} | {fl.mode} | " + "; ".join(v.fmt_g() for _, v in fl.norms)
                         + f" | {fl.slope_a28.fmt()} | {fl.last_half.fmt()} |")
        half = {(fl.env, fl.mode): fl.last_half.mean for fl in floors}
        end = {(fl.env, fl.mode): fl.norms[-1][1].mean for fl in floors}
        lines += ["", "Over the last half of the run ‖∇L‖² falls as "
                  f"m^{half[(FROZEN_LAKE, 'dual')]:.2f} (dual) and "
                  f"m^{half[(FROZEN_LAKE, 'centralized')]:.2f} (centralized) on the lake, against "
                  f"m^{half[(plan.env, 'dual')]:.2f} and m^{half[(plan.env, 'centralized')]:.2f} on "
                  f"the gridworld, from a norm {end[(FROZEN_LAKE, 'dual')] / end[(plan.env, 'dual')]:.0f}× "
                  "larger: on the lake it falls ever more slowly, as it would towards a floor at "
                  "the size of the mismatch, and a slope fitted to A28 there measures that "
                  "approach, not Theorem 1's rate.", "",
                  f"![FrozenLake]({prefix}-frozenlake.png)", ""]
    if plan.bench_sigmas:
        brs = bench_rows(records, plan)
        lines += ["## σ in the other benchmarks", "",
                  "`fml bench finite`, the `cpu` preset of `fml simulate` and the finite cells of "
                  "`fml bench paper` all run `finite.step_decay` = σ = "
                  f"{FiniteConfig().step_decay:g} (a constant step, outside the theorem's "
                  "σ ∈ (0, 1)). The continuous backend's reward step is Adam at a constant "
                  "learning rate (`irl.reward_lr`), which has no σ. The dual runs of `fml bench "
                  "finite` (bundled shards, T = 5) at each σ:", "",
                  "| env | M | σ | return after round M | ‖∇L(θ̄_M)‖ |", "|---|---|---|---|---|"]
        for b in brs:
            lines.append(f"| {b.env} | {b.rounds} | {b.sigma:g} | {b.ret:.3f} | {b.grad_norm:.3g} |")
        lines.append("")
        for env in sorted({b.env for b in brs}):
            env_rows = [b for b in brs if b.env == env]
            best = max(env_rows, key=lambda b: b.ret)
            zero = next((b for b in env_rows if b.sigma == 0), None)
            if zero is None:
                continue
            if best.sigma != 0 and best.ret - zero.ret > RETURN_TIE:
                lines.append(f"- {env}: σ = {best.sigma:g} serves it better than σ = 0 "
                             f"({best.ret:.3f} vs {zero.ret:.3f}).")
            else:
                lines.append(f"- {env}: σ = 0 does as well as any σ > 0 here ({zero.ret:.3f}; the "
                             f"best σ > 0 reaches {max(b.ret for b in env_rows if b.sigma > 0):.3f}): "
                             "a decaying step only slows a run this short.")
        improved = []
        for env in sorted({b.env for b in brs}):
            env_rows = [b for b in brs if b.env == env]
            best = max(env_rows, key=lambda b: b.ret)
            zero_ret = next((b.ret for b in env_rows if b.sigma == 0), None)
            if zero_ret is not None and best.sigma != 0 and best.ret - zero_ret > RETURN_TIE:
                improved.append(env)
        lines += ["", "**The default stays σ = 0**: no benchmark run is better with σ > 0 at its "
                  "budget; Theorem 1's σ is for its guarantee, and this page measures it."
                  if not improved else
                  f"**σ > 0 serves {', '.join(improved)} better at its budget**: the default "
                  "`finite.step_decay` should follow.", ""]
    path = docs / (DOC if plan.name == "full" else f"theorem1-{plan.name}.md")
    write_atomic(path, "\n".join(lines) + "\n")
    return path
