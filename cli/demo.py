"""``fml demo``: a real federation on localhost, one server and one client process per shard.

The server and the clients are separate processes talking gRPC on loopback, exactly as
deployed: mutual TLS with certificates and tokens made for the demo by ``fml credentials init``
(in RUN_DIR/credentials), every call checked. The shards are the bundled ones (``fmlirl.data``).
Progress is read from the server's checkpoint as rounds complete; the run ends with a table of
each client's expert return against the return of the policy the federation recovered, and a
learning-curve PNG.

Ctrl-C or SIGTERM stops the demo as they stop a deployment: the children run in their own
session (a terminal's Ctrl-C reaches only the demo), and the demo passes the signal on, first to
the clients (each tells the server it left), then to the server (its last status page and
curve), and kills what is still running after a grace period.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from fmlirl.common.credentials import init_deployment
from fmlirl.common.shards import bundled_envs, bundled_shards
from fmlirl.common.signals import Terminated, exit_status, sigterm_as_interrupt, stopped_by
from fmlirl.irl.config import RunSettings
from fmlirl.server.checkpoint import read_state


def _wait_for_port(run_dir: Path, server: subprocess.Popen[bytes], timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"fml-server exited with {server.returncode}: see "
                               f"{run_dir / 'server.log'}")
        try:
            return int((run_dir / "port").read_text())
        except (OSError, ValueError):
            time.sleep(0.1)
    raise RuntimeError(f"fml-server did not start within {timeout_s:.0f} s")


def _rounds_done(run_dir: Path) -> int:
    try:
        state = read_state(run_dir)
    except OSError:  # the run directory is being made
        return 0
    return state.round_done if state is not None else 0


def _stop(procs: list[subprocess.Popen[bytes]], sig: int, grace_s: float) -> None:
    """Send ``sig`` to the clients (``procs[1:]``), wait for them, then to the server."""
    for group in (procs[1:], procs[:1]):
        for p in group:
            if p.poll() is None:
                p.send_signal(sig)
        deadline = time.monotonic() + grace_s
        for p in group:
            with contextlib.suppress(subprocess.TimeoutExpired):  # killed by run_demo's finally
                p.wait(timeout=max(0.1, deadline - time.monotonic()))


def _table(summary: dict[str, Any], shards: list[Path]) -> list[str]:
    rand = summary["random_return"]
    lines = ["| client | shard | expert return | recovered policy's return | normalised |",
             "|---|---|---|---|---|"]
    for i, (shard, expert, got) in enumerate(zip(shards, summary["expert_return_per_client"],
                                                 summary["true_return_per_client"], strict=True)):
        norm = "-" if None in (expert, got, rand) else f"{(got - rand) / (expert - rand):.3f}"
        e = "-" if expert is None else f"{expert:.4g}"
        g = "-" if got is None else f"{got:.4g}"
        lines.append(f"| {i} | {shard.name} | {e} | {g} | {norm} |")
    lines.append(f"| | random policy | {rand:.4g} | | 0 |" if rand is not None else "")
    return lines


MARKER = ".fml-demo"
"""The file that says a directory holds a previous ``fml demo`` run (the only kind it empties)."""


def prepare_run_dir(run_dir: Path) -> None:
    """Make ``run_dir`` ready for a fresh demo: create it, reuse it empty, or empty it when it
    holds a previous demo (its `MARKER`); anything else is refused (ValueError naming the
    directory), so no file the demo did not make is deleted."""
    if run_dir.exists():
        if not run_dir.is_dir():
            raise ValueError(f"{run_dir} exists and is not a directory")
        if any(run_dir.iterdir()):
            if not (run_dir / MARKER).is_file():
                raise ValueError(f"{run_dir} is not empty and holds no previous fml demo run "
                                 f"(no {MARKER} file): nothing was deleted; pass another "
                                 "--run-dir or empty it yourself")
            shutil.rmtree(run_dir)  # a previous demo's, as its marker says
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / MARKER).write_text("a run directory of fml demo: the next demo here replaces it\n")


STOP_GRACE_S = 30.0
"""How long the clients, then the server, have to stop after the demo passed a signal on."""


def run_demo(env_id: str, run_dir: Path, rounds: int | None, local_steps: int | None,
             timeout_s: float) -> int:
    """The server's cpu preset sizes the run (minutes on 2 cores); ``rounds`` and
    ``local_steps`` override it."""
    with sigterm_as_interrupt():
        return _run_demo(env_id, run_dir, rounds, local_steps, timeout_s)


def _run_demo(env_id: str, run_dir: Path, rounds: int | None, local_steps: int | None,
              timeout_s: float) -> int:
    shards = bundled_shards(env_id)
    if not shards:
        print(f"fml demo: no bundled shards for {env_id}", file=sys.stderr)
        return 2
    given = {k: v for k, v in (("rounds", rounds), ("local_steps", local_steps)) if v}
    settings = RunSettings.model_validate({"env": env_id, **given})
    rounds, local_steps = settings.rounds, settings.local_steps
    try:  # a demo starts afresh (a real server would resume from its run dir)
        prepare_run_dir(run_dir)
    except ValueError as e:
        print(f"fml demo: {e}", file=sys.stderr)
        return 2
    creds = run_dir / "credentials"
    init_deployment(creds, [f"client{i}" for i in range(len(shards))], ["127.0.0.1", "localhost"])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    py = sys.executable
    server_cmd = [py, "-m", "fmlirl.server.main", "--env", env_id, "--rounds", str(rounds),
                  "--local-steps", str(local_steps), "--min-clients", str(len(shards)),
                  "--run-dir", str(run_dir), "--port", "0", "--round-deadline-s", "600",
                  "--credentials-dir", str(creds / "server")]
    procs: list[subprocess.Popen[bytes]] = []
    t0 = time.perf_counter()
    try:
        with (run_dir / "server.log").open("wb") as log:
            server = subprocess.Popen(server_cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                      start_new_session=True)
        procs.append(server)
        port = _wait_for_port(run_dir, server, 60)
        print(f"fml demo: server on 127.0.0.1:{port}, {len(shards)} clients, {env_id}, "
              f"preset {settings.preset}, M={rounds}, T={local_steps}, mutual TLS; logs in "
              f"{run_dir}/")
        for i, shard in enumerate(shards):
            with (run_dir / f"client{i}.log").open("wb") as log:
                procs.append(subprocess.Popen(
                    [py, "-m", "fmlirl.client.main", "--data", str(shard), "--server",
                     f"127.0.0.1:{port}", "--client-id", f"client{i}", "--index", str(i),
                     "--credentials", str(creds / f"client{i}")],
                    stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True))
        with tqdm(total=rounds, desc="rounds", unit="round") as bar:
            while server.poll() is None:
                if time.perf_counter() - t0 > timeout_s:
                    raise RuntimeError(f"the demo did not finish within {timeout_s:.0f} s")
                bar.update(_rounds_done(run_dir) - bar.n)
                time.sleep(0.5)
            bar.update(_rounds_done(run_dir) - bar.n)
        if server.returncode != 0:
            raise RuntimeError(f"fml-server exited with {server.returncode}: see "
                               f"{run_dir / 'server.log'}")
        for p in procs[1:]:
            p.wait(timeout=30)
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        print(f"fml demo: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (common/signals.py): passed on
        _stop(procs, signal.SIGTERM if isinstance(e, Terminated) else signal.SIGINT, STOP_GRACE_S)
        print(f"fml demo: {stopped_by(e)}; stopped the server and its clients after round "
              f"{_rounds_done(run_dir)}; logs in {run_dir}/", file=sys.stderr)
        return exit_status(e)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    summary = json.loads((run_dir / "summary.json").read_text())
    history = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    from fmlirl.common.plots import convergence_plot  # start-up: matplotlib, ~0.7 s on fml --help

    convergence_plot(history, summary, run_dir / "convergence.png")
    lines = [f"# fml demo: {env_id}, {summary['aggregate']}, {len(shards)} client processes "
             f"over gRPC", "", f"{rounds} rounds x {local_steps} local steps, "
             f"{time.perf_counter() - t0:.0f} s wall.", "", *_table(summary, shards), "",
             "![learning curve](convergence.png)", ""]
    (run_dir / "demo.md").write_text("\n".join(lines))
    print("\n".join(lines[:-2]))
    print(f"learning curve: {run_dir / 'convergence.png'}; table: {run_dir / 'demo.md'}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="Pendulum-v1", choices=bundled_envs(),
                   help="task with bundled shards (default Pendulum-v1)")
    p.add_argument("--run-dir", default="runs/demo", help="server run directory (made afresh)")
    p.add_argument("--rounds", type=int, help="rounds M (default: the cpu preset's, per task)")
    p.add_argument("--local-steps", type=int, help="local steps T (default: the cpu preset's)")
    p.add_argument("--timeout-s", type=float, default=900.0, help="give up after this long")


def run(args: argparse.Namespace) -> int:
    return run_demo(args.env, Path(args.run_dir), args.rounds, args.local_steps, args.timeout_s)
