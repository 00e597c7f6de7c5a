"""Privacy's price: utility against differential privacy, and secure aggregation's cost.

    fml bench privacy [--part utility|cost|dropout ...] [--tasks T ...] [--epsilons E ...]
                      [--seeds S ...] [--clients N ...] [--docs DIR] [--report-only]

``utility``: one cell per (task, epsilon, seed): ``fml simulate``'s federation (3 clients, dual
aggregation, the task's ``cpu`` preset) with ``--privacy.dp-epsilon E --privacy.dp-delta 1e-5``
(epsilon ``inf``: no DP), on shards larger than the bundled ones (DP's noise is over the number
of trajectories: :data:`TRAJECTORIES` per client, drawn here from the bundled experts' policies,
the same levels). Its final true return, normalised between the random policy (0) and the best
client's expert (1). A cell is a JSON file under ``RESULTS/privacy/cells/``, skipped when
present (runs resume; one process per core on disjoint ``--tasks`` or ``--seeds``).

``cost``: secure aggregation against plain aggregation over loopback gRPC, N clients in this
process (:data:`CLIENTS`), each speaking the real protocol (``SecureStep``, what ``fml-client``
runs) with an update of the Pendulum ``cpu`` preset's sizes: bytes per client per round (every
call of the round, both directions, as serialized), the round's wall time on the server, the
server's and a client's CPU time per round in the protocol (per-thread CPU time, so N threads
on 2 cores do not inflate one another).

``dropout``: 10 clients with SecAgg+'s 6 neighbours; 3 stop after sending their shares (their
masked updates never arrive), and separately 3 stop after sending their masked updates (they
never reveal): the round completes, and its aggregate is compared with the plain mean of the
clients whose updates arrived.

Every run rewrites the section between :data:`BEGIN` and :data:`END` of ``DOCS/privacy.md`` and
``DOCS/privacy-utility.png`` from all results present.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import gymnasium as gym
import matplotlib
import numpy as np
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from fmlirl.bench.compression import write_section
from fmlirl.bench.provenance import code_state, short_commit
from fmlirl.client.session import SecureStep, Session
from fmlirl.common.aggregation import aggregate
from fmlirl.common.grpc_options import client_channel_options
from fmlirl.common.shards import Shard, bundled_shards, load_shard, save_shard
from fmlirl.common.tensors import load_tensors
from fmlirl.irl.config import RunSettings
from fmlirl.irl.experts import finite_expert_shards, rollouts
from fmlirl.irl.factory import space_spec
from fmlirl.irl.federation import simulate
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.irl.sac import SAC, SACConfig
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server import secround
from fmlirl.server.coordinator import Coordinator, expected_groups
from fmlirl.server.rounds import OpenRound
from fmlirl.server.service import start_server
from fmlirl.server.settings import ServerSettings

BEGIN = "<!-- begin: fml bench privacy -->"
END = "<!-- end: fml bench privacy -->"
DELTA = 1e-5
EPSILONS = (1.0, 3.0, 10.0, math.inf)
SEEDS = (0, 1, 2)
CLIENTS = (3, 10, 30, 100)
SPARSE = 10
"""SecAgg+'s neighbour count in the cost rows beside the full graph (N > SPARSE + 1)."""
TASKS: dict[str, dict[str, Any]] = {
    # The clip is each task's a-priori bound on a unit's term where one exists (the gridworld's
    # features: ||h(tau)|| <= 1 / (1 - gamma) = 10), else its typical size at the start (never
    # measured on the shards the cells learn from): FrozenLake's one-hot state features give
    # ||h|| of 25-70 (bound 100), Pendulum's reward-net gradients of a trajectory's reward 300-500.
    "gridworld": {"env": GRIDWORLD_ID, "dp": {"clip": 10.0, "sample_rate": 0.2}},
    "frozenlake": {"env": "FrozenLake8x8-v1", "dp": {"clip": 50.0, "sample_rate": 0.2}},
    "pendulum": {"env": "Pendulum-v1", "dp": {"clip": 300.0, "sample_rate": 0.2}},
    # The weaker unit: one transition (its gradient's median norm at the start is 1.6).
    "pendulum-transition": {"env": "Pendulum-v1",
                            "dp": {"clip": 2.0, "sample_rate": 0.2, "unit": "transition"}},
}
SHARDS_OF = {"pendulum-transition": "pendulum"}
"""Tasks that learn from another task's shards."""
TRAJECTORIES = {"gridworld": 200, "frozenlake": 200, "pendulum": 100}
"""Demonstrations per client in the utility cells (the bundled shards have 3 to 5)."""


def _eps_name(eps: float) -> str:
    return "inf" if math.isinf(eps) else f"{eps:g}"


# ---------------------------------------------------------------------------------------------
# Utility against privacy.

def utility_shards(task: str, cache: Path) -> list[Path]:
    """The 3 clients' shards of ``task`` (best level first; :data:`SHARDS_OF`), made once into
    ``cache``: the
    bundled levels' experts (the finite soft-optimal policies; Pendulum's SAC checkpoints) with
    :data:`TRAJECTORIES` trajectories each, from fixed seeds."""
    task = SHARDS_OF.get(task, task)
    env = TASKS[task]["env"]
    out = cache / task
    paths = sorted(out.glob("*.npz"))
    if len(paths) == 3:
        return paths
    out.mkdir(parents=True, exist_ok=True)
    n = TRAJECTORIES[task]
    if task != "pendulum":
        return finite_expert_shards(env, out, trajectories=n, seed=7)
    bundled = bundled_shards(env)[0].parent  # the checkpoints stay in the repository
    levels = json.loads((bundled / "experts.json").read_text())[:3]
    gym_env = gym.make(env)
    box = gym_env.action_space
    assert isinstance(box, gym.spaces.Box)
    obs_dim = int(np.prod(gym_env.observation_space.shape or (1,)))
    act_dim = int(np.prod(box.shape))
    for lvl, ckpt in zip(levels, sorted((bundled / "checkpoints").glob("*.safetensors")), strict=True):
        state = load_tensors(ckpt)
        sac = SAC(obs_dim, act_dim, box.low, box.high, SACConfig(hidden=(64, 64)), 0)
        sac.load_actor(state)
        obs, act, rew, term, lengths = rollouts(gym_env, sac, n, 200, seed=7000 + 100 * lvl["level"])
        meta = {k: lvl[k] for k in ("env_id", "expertise", "level", "checkpoint_step")}
        meta.update(mean_return=float(rew.sum(axis=1).mean()),
                    return_kind="mean undiscounted true return of the shard's trajectories",
                    source=f"the bundled {lvl['expertise']} checkpoint, {n} deterministic episodes")
        save_shard(out / lvl["file"], Shard(obs, act, lengths, meta, terminals=term, rewards=rew))
    gym_env.close()
    return sorted(out.glob("*.npz"))


def utility_settings(task: str, eps: float, seed: int) -> Any:
    spec = dict(TASKS[task])
    privacy = {} if math.isinf(eps) else {"privacy": {"dp_epsilon": eps, "dp_delta": DELTA}}
    if math.isinf(eps):
        spec.pop("dp")
    return RunSettings.model_validate({**spec, **privacy, "seed": seed, "aggregate": "dual"})


def utility_cell(results: Path, task: str, eps: float, seed: int) -> Path:
    return results / "privacy" / "cells" / f"{task}-eps{_eps_name(eps)}-s{seed}.json"


def run_utility_cell(task: str, eps: float, seed: int, path: Path, cache: Path) -> dict[str, Any]:
    settings = utility_settings(task, eps, seed)
    spec = space_spec(settings.env)
    shards = [load_shard(p, spec) for p in utility_shards(task, cache)]
    t0 = time.perf_counter()
    summary, history = simulate(settings, shards, progress=False)
    cell = {"task": task, "epsilon": _eps_name(eps), "seed": seed, "env": settings.env,
            "true_return_mean": summary["true_return_mean"],
            "random_return": summary["random_return"],
            # the harness's own view of the shards: a private run does not release these
            "expert_return_per_client": [s.meta.get("mean_return") for s in shards],
            "privacy_epsilon": summary.get("privacy_epsilon"),
            "noise_multiplier": settings.dp.noise_multiplier,
            "dp": settings.dp.model_dump(), "trajectories": [s.num_trajectories for s in shards],
            "curve": [[h["round"], h["true_return_mean"]] for h in history
                      if "true_return_mean" in h],
            "wall_seconds": round(time.perf_counter() - t0, 1),
            "commit": code_state()["sha"], "dirty": code_state()["dirty"]}
    _write(path, cell)
    return cell


def _write(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)


def normalised(cell: dict[str, Any]) -> float:
    best = max(e for e in cell["expert_return_per_client"] if e is not None)
    return (cell["true_return_mean"] - cell["random_return"]) / (best - cell["random_return"])


def utility_table(results: Path) -> tuple[list[str], dict[str, list[tuple[float, float, float]]]]:
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for p in sorted((results / "privacy" / "cells").glob("*.json")):
        c = json.loads(p.read_text())
        cells.setdefault((c["task"], c["epsilon"]), []).append(c)
    lines = ["| task | epsilon (delta 1e-5) | noise multiplier | epsilon spent | true return "
             "(mean ± std over seeds) | normalised | seeds |", "|---|---|---|---|---|---|---|"]
    points: dict[str, list[tuple[float, float, float]]] = {}
    for task in TASKS:
        for eps in EPSILONS:
            runs = cells.get((task, _eps_name(eps)))
            if not runs:
                continue
            rets = [r["true_return_mean"] for r in runs]
            norms = [normalised(r) for r in runs]
            spent = max((r["privacy_epsilon"] or 0.0) for r in runs)
            lines.append(
                f"| {task} | {_eps_name(eps)} | "
                f"{runs[0]['noise_multiplier']:.3g} | {'-' if math.isinf(eps) else f'{spent:.3f}'} | "
                f"{np.mean(rets):.4g} ± {np.std(rets):.3g} | {np.mean(norms):.3f} ± "
                f"{np.std(norms):.3f} | {','.join(str(r['seed']) for r in runs)} |")
            points.setdefault(task, []).append((eps, float(np.mean(norms)), float(np.std(norms))))
    return lines, points


def plot_utility(points: dict[str, list[tuple[float, float, float]]], path: Path) -> None:
    if not points:
        return
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ticks = list(range(len(EPSILONS)))
    for i, (task, pts) in enumerate(points.items()):
        xs = [EPSILONS.index(e) for e, _, _ in pts]
        ax.errorbar(xs, [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", capsize=3,
                    color=f"C{i}", label=task)
    ax.set_xticks(ticks, [_eps_name(e) for e in EPSILONS])
    ax.axhline(0.0, color="gray", lw=0.6, ls=":")
    ax.set_xlabel("epsilon per trajectory (per transition: pendulum-transition), delta 1e-5")
    ax.set_ylabel("final normalised return (mean ± std, 3 seeds)")
    ax.set_title("F-ML-IRL under DP-SGD of the expert term, 3 clients")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Secure aggregation's cost and dropouts, over loopback gRPC.

class _Bytes:
    """A client interceptor counting the serialized bytes of every call (both directions)."""

    def __init__(self) -> None:
        self.n = 0
        self.lock = threading.Lock()

    def add(self, k: int) -> None:
        with self.lock:
            self.n += k


def _counting(counter: _Bytes) -> Any:
    class Interceptor(grpc.UnaryUnaryClientInterceptor):
        def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
            counter.add(request.ByteSize())
            out = continuation(details, request)
            with contextlib.suppress(Exception):  # a refused call: its status, no message
                counter.add(out.result().ByteSize())
            return out

    return Interceptor()


class _CPU:
    """Per-thread CPU seconds spent in wrapped functions, summed over threads."""

    def __init__(self) -> None:
        self.s = 0.0
        self.lock = threading.Lock()

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*a: Any, **kw: Any) -> Any:
            t = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                with self.lock:
                    self.s += time.thread_time() - t
        return timed


def pendulum_update(seed: int) -> Any:
    """A Pendulum ``cpu``-preset learner's reward, critic and actor, as random tensors."""
    s = RunSettings.model_validate({"env": "Pendulum-v1"})
    spec = expected_groups(s.env, s.learner())
    g = torch.Generator().manual_seed(seed)
    return {name: {n: torch.randn(tuple(sh), generator=g) * 0.1 for n, (_, sh) in ts.items()}
            for name, ts in spec.items()}


def cost_round(n: int, secure: bool, run_dir: Path, drops: dict[int, str] | None = None,
               neighbours: int = 0) -> dict[str, Any]:
    """One round of ``n`` lightweight clients against a live server in this process: what it
    cost, and the aggregate against the plain mean of the updates that arrived."""
    drops = drops or {}
    env = "Pendulum-v1"
    privacy = {"secure_aggregation": True, "secagg_neighbours": neighbours} if secure else {}
    settings = ServerSettings.model_validate({
        "env": env, "rounds": 1, "local_steps": 1, "min_clients": n, "run_dir": str(run_dir),
        "insecure": True, "final_grace_s": 0.2, "max_calls_per_peer": 4096,
        "max_streams_per_connection": 4096, "secagg_timeout_s": 5.0,
        "round_deadline_s": 8.0 if drops else 600.0, "privacy": privacy})
    c = Coordinator(settings, space_spec(env))
    server_cpu = _CPU()
    saved = {}
    # (SecureRound.add_input runs inside OpenRound.fold: counted there.)
    for owner, name in ((secround.SecureRound, "advance"), (secround.SecureRound, "step"),
                        (OpenRound, "fold"),
                        (OpenRound, "validate"), (Coordinator, "close_round")):
        saved[(owner, name)] = owner.__dict__[name]
        fn = getattr(owner, name)
        setattr(owner, name, staticmethod(server_cpu.wrap(fn)) if isinstance(
            owner.__dict__[name], staticmethod) else server_cpu.wrap(fn))
    handle, port = start_server(c, settings.learner_json(), "127.0.0.1", 0)
    stop = threading.Event()
    coord = threading.Thread(target=c.run, args=(stop,), daemon=True)
    try:
        shard = load_shard(bundled_shards(env)[0], space_spec(env))
        sessions, counters = [], []
        for i in range(n):
            s = Session(f"127.0.0.1:{port}", f"c{i}", shard, space_spec(env), i)
            counter = _Bytes()
            # Its own connection, as a client process has (channels of one process share one
            # by default, and the server would count them as one peer).
            s.channel.close()
            own = grpc.insecure_channel(f"127.0.0.1:{port}", options=[
                *client_channel_options(), ("grpc.use_local_subchannel_pool", 1)])
            s.channel = grpc.intercept_channel(own, _counting(counter))
            s.stub = pb_grpc.FederationStub(s.channel)
            s.join()
            counter.n = 0  # the round's calls only
            sessions.append(s)
            counters.append(counter)
        updates = [pendulum_update(i) for i in range(n)]
        client_cpu = [0.0] * n
        names = list(c.names)

        def play(i: int) -> None:
            s = sessions[i]
            head, reference = s.fetch(1, None)
            t = time.thread_time()
            if not secure:
                s.push(1, updates[i], {}, 1)
                client_cpu[i] = time.thread_time() - t
                return
            step = SecureStep(s, head)
            ok = step.share()
            if not ok or drops.get(i) == "share":
                client_cpu[i] = time.thread_time() - t
                return
            ok = step.push(updates[i], names, reference, {})
            if ok and drops.get(i) != "push":
                step.reveal()
            client_cpu[i] = time.thread_time() - t

        coord.start()
        t0 = time.perf_counter()
        threads = [threading.Thread(target=play, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        end = time.monotonic() + 120
        while c.state.round_done < 1 and time.monotonic() < end:
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        row = c.state.pending or (c.state.history[-1] if c.state.history else {})
        arrived = [i for i in range(n) if drops.get(i) != "share"] if secure else list(range(n))
        plain = aggregate([updates[i] for i in arrived], [1.0] * len(arrived), names)
        got = c.global_groups
        err = max(float((got[g][k].double() - plain[g][k].double()).abs().max())
                  for g in plain for k in plain[g]) if got else math.inf
        for s in sessions:
            s.close()
        return {"clients": n, "secure": secure, "neighbours": neighbours, "drops": drops,
                "round_done": c.state.round_done, "round_seconds": row.get("round_seconds"),
                "wall_seconds": wall, "bytes_per_client": float(np.mean([k.n for k in counters])),
                "client_cpu_s": float(np.median(client_cpu)), "server_cpu_s": server_cpu.s,
                "secagg": row.get("secagg"), "max_abs_error": err,
                "params": sum(t.numel() for ts in updates[0].values() for t in ts.values())}
    finally:
        stop.set()
        if coord.is_alive():
            coord.join(30)  # the run writes its summary a final grace after the round
        handle.stop(0).wait(10)
        for (owner, name), fn in saved.items():
            setattr(owner, name, fn)
        torch.set_num_threads(1)


def cost_path(results: Path, name: str) -> Path:
    return results / "privacy" / f"{name}.json"


def cost_table(results: Path) -> list[str]:
    p = cost_path(results, "cost")
    if not p.is_file():
        return []
    doc = json.loads(p.read_text())
    by = {(r["clients"], r["secure"], r.get("neighbours", 0)): r for r in doc["rows"]}
    lines = [f"Secure aggregation's cost, measured by `{doc['command']}` at commit "
             f"`{doc['commit']}`: one round, N lightweight clients in one process over loopback "
             f"gRPC (plaintext), each an update of {doc['rows'][0]['params']:,} float32 "
             "parameters (the Pendulum cpu preset's reward, critic and actor); SecAgg (every "
             f"client a neighbour of every other) and SecAgg+ with k = {SPARSE} neighbours. "
             "Bytes: every call of the round, both directions, serialized. CPU: per-thread CPU "
             "seconds in the protocol and the aggregation (the server's summed over its threads; "
             "a client's the median), not counting gRPC's own threads. Round: from its opening to "
             "its close, all N clients and the server sharing this process (and 2 cores).", "",
             "| N | aggregation | bytes per client | x plain | round wall s | server CPU s | "
             "client CPU s |", "|---|---|---|---|---|---|---|"]
    for n in sorted({k[0] for k in by}):
        plain = by.get((n, False, 0))
        for key, name in (((n, False, 0), "plain"), ((n, True, 0), "SecAgg"),
                          ((n, True, SPARSE), f"SecAgg+ k={SPARSE}")):
            r = by.get(key)
            if r is None:
                continue
            x = r["bytes_per_client"] / plain["bytes_per_client"] if plain else math.nan
            lines.append(f"| {n} | {name} | {r['bytes_per_client']:,.0f} | {x:.2f} | "
                         f"{r['round_seconds']:.2f} | {r['server_cpu_s']:.3f} | "
                         f"{r['client_cpu_s']:.4f} |")
    return lines


def dropout_table(results: Path) -> list[str]:
    p = cost_path(results, "dropout")
    if not p.is_file():
        return []
    doc = json.loads(p.read_text())
    lines = [f"Dropouts, measured by `{doc['command']}` at commit `{doc['commit']}`: 10 clients, "
             "SecAgg+ with 6 neighbours, threshold 4 of a client's 7 share holders.", "",
             "| 3 clients stop | survivors | revealed | round completes | max abs error against "
             "the plain mean of the arrived updates | resolution 2^-24 |",
             "|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        when = next(iter(r["drops"].values()))
        sa = r["secagg"] or {}
        done = "yes" if r["round_done"] == 1 and "abandoned" not in sa else "no"
        what = "after their shares" if when == "share" else "after their masked updates"
        lines.append(f"| {what} | {len(sa.get('survivors', []))} | "
                     f"{len(sa.get('revealed', []))} | {done} | {r['max_abs_error']:.3g} | "
                     f"{2 ** -24:.3g} |")
    return lines


# ---------------------------------------------------------------------------------------------

def report(docs: Path, results: Path, command: str, plot: bool = True) -> list[str]:
    """The section of every result under ``results``; with ``plot``, writes the utility plot
    into ``docs``."""
    lines, points = utility_table(results)
    if plot:
        plot_utility(points, docs / "privacy-utility.png")
    cells = sorted((results / "privacy" / "cells").glob("*.json"))
    commits = sorted({(lambda c: c["commit"][:7] + ("+dirty" if c["dirty"] else ""))(
        json.loads(p.read_text())) for p in cells})
    out = ["## Measured: utility against privacy, and secure aggregation's cost", ""]
    if cells:
        out += [f"Utility, written by `{command}` at commit `{short_commit()}`; cells from "
                f"commit(s) {', '.join(f'`{c}`' for c in commits)}. 3 clients (expert, medium, "
                f"novice; {', '.join(f'{t} {n}' for t, n in TRAJECTORIES.items())} "
                "trajectories each), dual aggregation, each task's `cpu` preset, DP-SGD on the "
                "expert term per trajectory, or per transition for pendulum-transition (clip "
                "and sample rate per task: "
                + ", ".join(f"{t} C = {v['dp']['clip']:g}, q = {v['dp']['sample_rate']:g}"
                            for t, v in TASKS.items())
                + "), the noise multiplier calibrated by RDP to the run's rounds x local steps.",
                "", *lines, "", "![utility against privacy](privacy-utility.png)", ""]
    for part in (cost_table(results), dropout_table(results)):
        if part:
            out += [*part, ""]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fml bench privacy")
    p.add_argument("--part", nargs="+", choices=["utility", "cost", "dropout"],
                   default=["utility", "cost", "dropout"])
    p.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    p.add_argument("--epsilons", nargs="+", type=float, default=list(EPSILONS))
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    p.add_argument("--clients", type=int, nargs="+", default=list(CLIENTS))
    p.add_argument("--docs", default="docs", help="where the table and plot go")
    p.add_argument("--results", default="results", help="where the cells and rounds' JSON go")
    p.add_argument("--cache", default="runs/privacy-shards", help="the utility cells' shards")
    p.add_argument("--report-only", action="store_true", help="rewrite the section only")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    code_state()
    docs, results = Path(args.docs), Path(args.results)
    command = ("fml bench privacy " + " ".join(argv or [])).strip()
    if not args.report_only:
        if "utility" in args.part:
            todo = [(t, e, s) for t in args.tasks for e in args.epsilons for s in args.seeds]
            for k, (task, eps, seed) in enumerate(todo, 1):
                path = utility_cell(results, task, eps, seed)
                if path.is_file():
                    print(f"[{k}/{len(todo)}] {task} eps {_eps_name(eps)} seed {seed}: done "
                          "before", flush=True)
                    continue
                cell = run_utility_cell(task, eps, seed, path, Path(args.cache))
                print(f"[{k}/{len(todo)}] {task} eps {_eps_name(eps)} seed {seed}: normalised "
                      f"{normalised(cell):.3f} (sigma {cell['noise_multiplier']:.3g}, spent "
                      f"{cell['privacy_epsilon']}), {cell['wall_seconds']:.0f} s", flush=True)
        cost_runs = [(n, sec, None, 0) for n in args.clients for sec in (False, True)]
        cost_runs += [(n, True, None, SPARSE) for n in args.clients if n > SPARSE + 1]
        for part, runs in (("cost", cost_runs),
                           ("dropout", [(10, True, {i: "share" for i in (3, 5, 8)}, 6),
                                        (10, True, {i: "push" for i in (3, 5, 8)}, 6)])):
            if part not in args.part:
                continue
            rows = []
            for n, sec, drops, k in runs:
                with tempfile.TemporaryDirectory() as tmp:
                    r = cost_round(n, sec, Path(tmp) / "run", drops, neighbours=k)
                rows.append(r)
                print(f"{part}: N={n} secure={sec} k={k} drops={drops}: "
                      f"{r['bytes_per_client']:,.0f} "
                      f"bytes/client, round {r['round_seconds']} s, server CPU "
                      f"{r['server_cpu_s']:.3f} s, client CPU {r['client_cpu_s']:.4f} s, "
                      f"error {r['max_abs_error']:.3g}", flush=True)
            _write(cost_path(results, part), {"command": command, "commit": short_commit(),
                                           "dirty": code_state()["dirty"], "rows": rows})
    lines = report(docs, results, command)
    write_section(docs / "privacy.md", lines, BEGIN, END)
    print("\n".join(lines))
    errs = [r["max_abs_error"] for r in json.loads(cost_path(results, "dropout").read_text())["rows"]] \
        if cost_path(results, "dropout").is_file() else []
    if errs:
        print(f"dropout_max_error={max(errs):.3g}")
    return 0


