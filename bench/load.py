"""``fml bench load``: one ``fml-server`` under N clients at once, with stalled and garbage peers.

    fml bench load [--clients 10 100 1000] [--stalled 640] [--garbage 640] [--procs 3]
                   [--nice 10] [--env Hopper-v5] [--out runs/load] [--docs docs/load.md]
    fml bench load --fold-cost
    fml bench load --call-cost CLIENTS CALLS
    fml bench load --join-cost N

For each N: a real ``fml-server`` process (mutual TLS, a client registry, the ``paper`` preset's
256x256 SAC on Hopper-v5, one round of one local step) and N lightweight clients in ``--procs``
processes (asyncio, one TLS connection each) that speak the real protocol: join, long-poll the
round, push one real-sized update (reward, critic, actor), fetch the aggregate, report a final
evaluation and leave. Beside them, for the whole run, one more process holds ``--stalled``
streams that never send a message (valid certificates and tokens, 16 per identity) and
``--garbage`` peers that keep sending bytes that are not a request. Measured per N:

* the server's peak RSS (VmHWM of its process);
* the round's wall time (the server's ``round_seconds``: open to close), updates folded per
  second and MB/s ingested (the round's ``bytes_in``);
* the honest clients' p50/p99 latency of Heartbeat and of WaitRound probes (a poll that the
  server answers at once), timed by 10 clients (``--probe-clients``) in a process of their own
  every 0.25 s (until they have pushed, for the probe); every other client heartbeats when no
  call of its own has answered for the interval the server asks for (10 s), as fml-client does
  (its long polls and pushes renew its session: in a round, it sends none);
* in the same run, the ceilings, over loopback gRPC with the same TLS to a server that does
  nothing else: the round's traffic (each update up, the model down in answer) from as many
  connections as clients, and the same bytes up only from 16 connections (every sending
  process connected before any sends; the bytes over the wall time from the first sent to the
  last answered); and that raw server's peak RSS;
* the CPU seconds of the server, the honest client processes and the attackers in the round,
  and of the ceiling's server and senders while they send (a second table);
* the server's log lines.

The load generators run at ``--nice`` (10): on one machine the server under test gets the CPU
first, as on a machine of its own.

The last line is ``rss_ratio_1000_10=<x> ingest_vs_raw=<y> honest_p99_s=<z>`` (largest over
smallest N, the ingest at the largest N over its round-trip ceiling, the worst p99 of any N).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import grpc
import numpy as np
import torch

from fmlirl.bench.provenance import git_state
from fmlirl.client.security import resolve_client_security
from fmlirl.common.aggregation import GroupAggregator
from fmlirl.common.credentials import init_deployment
from fmlirl.common.grpc_options import channel_options, client_channel_options
from fmlirl.common.logs import configure_logging
from fmlirl.common.wire import DTYPES, PROTOCOL_VERSION, WireLimits, chunk_payload, serialize_groups
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.proto.v1 import federation_pb2_grpc as pb_grpc
from fmlirl.server.auth import resolve_security
from fmlirl.server.coordinator import Coordinator, expected_groups, update_bytes_bound
from fmlirl.server.rounds import OpenRound
from fmlirl.server.settings import ServerSettings

SERVICE = "fmlirl.v1.Federation"
PER_IDENTITY = 16
"""Stalled streams per registered identity (the server's default max_calls_per_peer)."""
CANCELLED_AT_ONCE_S = 0.5
MEASURE_S = 0.25
"""How often the measuring clients probe (the others heartbeat at the server's interval)."""
SENDING = 48
"""Model transfers (uploads, fetches of the aggregate) in flight per client process."""
RAMP_S = 10.0
"""Seconds over which a thousand clients start."""


# ---------------------------------------------------------------------------------------------
# The client side (runs in the worker processes).

def _dial(creds_dir: Path, cid: str, target: str) -> tuple[Any, tuple[tuple[str, str], ...]]:
    """A mutual-TLS asyncio channel with client ``cid``'s credentials, as fml-client dials, and
    its bearer-token metadata."""
    sec = resolve_client_security(False, str(creds_dir / cid))
    return (grpc.aio.secure_channel(target, sec.channel_credentials(), client_channel_options()),
            sec.metadata())


class AtOnceRetry:
    """A stub whose calls are made again when they end CANCELLED at once (within
    CANCELLED_AT_ONCE_S, which this client never does itself); counted in out["cancelled"].

    At 1,000 clients beside the attackers, calls of the crowded client processes sometimes end
    CANCELLED within milliseconds of starting, before the server has read their message (cause
    not found: docs/load.md); made again, they go through."""

    def __init__(self, stub: Any, out: dict[str, Any]) -> None:
        self._stub, self._out = stub, out
        self.last_answer = time.monotonic()
        """When a call last answered (a client heartbeats after an interval without one)."""

    def __getattr__(self, name: str) -> Any:
        method = getattr(self._stub, name)

        async def call(*args: Any, **kwargs: Any) -> Any:
            for _ in range(20):
                t0 = time.perf_counter()
                try:
                    result = await method(*args, **kwargs)
                    self.last_answer = time.monotonic()
                    return result
                except grpc.RpcError as e:
                    if (e.code() != grpc.StatusCode.CANCELLED
                            or time.perf_counter() - t0 > CANCELLED_AT_ONCE_S):
                        raise
                    self._out["cancelled"] += 1
                    await asyncio.sleep(0.05)
            return await method(*args, **kwargs)
        return call


async def _honest(cid: str, index: int, creds_dir: Path, target: str, chunks: list[Any],
                  measure: bool, lat: dict[str, list[float]], out: dict[str, Any]) -> None:
    """One client: join, wait for the round, push, fetch the aggregate, report, leave; it
    heartbeats when no call has answered for the interval the server asks for (as fml-client's
    Pacemaker does), and with ``measure`` times a heartbeat and a WaitRound probe every
    MEASURE_S instead."""
    channel, md = _dial(creds_dir, cid, target)
    async with channel as ch:
        stub = AtOnceRetry(pb_grpc.FederationStub(ch), out)
        sp = out["space"]
        # Clients start over RAMP_S per thousand, as a fleet would; a connection that the
        # server's backlog refuses is dialled again (wait_for_ready), as fml-client does.
        await asyncio.sleep(random.Random(index).random() * RAMP_S * out["n"] / 1000)
        reply = await stub.Join(pb.JoinRequest(
            client_id=cid, protocol_version=PROTOCOL_VERSION, shard_size=1, env_id=sp[0],
            space=pb.SpaceSpec(kind=sp[1], obs_dim=sp[2], act_dim=sp[3]), requested_index=index),
            metadata=md, timeout=300, wait_for_ready=True)
        sid = reply.session_id
        pushed = asyncio.Event()
        done = asyncio.Event()

        async def probes() -> None:
            rng = random.Random(index)
            first = True
            while not done.is_set():
                silent = time.monotonic() - stub.last_answer
                if not measure and silent < reply.heartbeat_interval_s:
                    await asyncio.sleep(reply.heartbeat_interval_s - silent)
                    continue
                t0 = time.perf_counter()
                await stub.Heartbeat(pb.HeartbeatRequest(session_id=sid, round=1), metadata=md,
                                     timeout=60)
                if measure:
                    lat["heartbeat"].append(time.perf_counter() - t0)
                if measure and not pushed.is_set():
                    t0 = time.perf_counter()
                    await stub.WaitRound(pb.WaitRoundRequest(session_id=sid, round=2,
                                                             wait_timeout_ms=0),
                                         metadata=md, timeout=60)
                    lat["wait_round"].append(time.perf_counter() - t0)
                if measure:
                    await asyncio.sleep(rng.random() * MEASURE_S if first else MEASURE_S)
                    first = False

        task = asyncio.create_task(probes())
        try:
            while True:  # the round opens when every client has joined
                rc = await stub.WaitRound(pb.WaitRoundRequest(session_id=sid, round=1,
                                                              wait_timeout_ms=5000),
                                          metadata=md, timeout=60)
                if rc.ready:
                    break
            out["opened_at"] = time.time()
            nonce = f"{cid}-1"
            if chunks[0].total > 1 and len(chunks[0].data) > reply.chunk_size:
                raise RuntimeError(f"the server takes chunks of {reply.chunk_size} bytes")
            for chunk in chunks:
                last = chunk.index == chunk.total - 1
                while True:
                    try:
                        async with out["sending"]:
                            await stub.PushUpdate(pb.UpdateChunk(
                                session_id=sid, round=1, nonce=nonce, chunk=chunk,
                                metrics={"irl/reward_gap": 0.0} if last else {},
                                num_local_steps=1 if last else 0),
                                metadata=md, timeout=120)
                        break
                    except grpc.RpcError as e:  # RESOURCE_EXHAUSTED: the server asks us to retry
                        if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
                            raise
                        out["retries"] += 1
                        await asyncio.sleep(0.2 + random.random() * 0.3)
            pushed.set()
            out["pushed_at"] = time.time()
            got = 0
            index = 0
            while True:  # the aggregate: the run's final state, chunk by chunk (counted, dropped)
                async with out["sending"]:
                    rc = await stub.WaitRound(pb.WaitRoundRequest(
                        session_id=sid, round=2, chunk_index=index, wait_timeout_ms=5000),
                        metadata=md, timeout=60)
                if not rc.ready:
                    continue
                got += len(rc.chunk.data)
                index += 1
                if index >= rc.chunk.total:
                    break
            out["aggregate_bytes"] = got
            await stub.Heartbeat(pb.HeartbeatRequest(
                session_id=sid, round=2, eval_round=1,
                metrics={"eval/true_return": 0.0, "final/random_return": 0.0}), metadata=md,
                timeout=60)
            done.set()
            task.cancel()
            with contextlib.suppress(grpc.RpcError):  # the server may be gone once all reported
                await stub.Leave(pb.LeaveRequest(session_id=sid, reason="done"), metadata=md,
                                 timeout=5)
        finally:
            done.set()
            task.cancel()


async def _honest_proc(ids: list[str], indices: list[int], n: int, creds_dir: Path, target: str,
                       update_path: Path, chunk_size: int, measure: bool,
                       space: list[Any]) -> dict[str, Any]:
    chunks = chunk_payload(update_path.read_bytes(), chunk_size)  # the same update for all
    lat: dict[str, list[float]] = {"heartbeat": [], "wait_round": []}
    # A site has one transfer in flight; a process that plays hundreds of sites lets SENDING of
    # theirs upload or fetch the model at once (with all of them at once, calls of this
    # process end CANCELLED under gRPC's own memory pressure).
    sending = asyncio.Semaphore(SENDING)
    outs = [{"space": space, "retries": 0, "cancelled": 0, "n": n, "sending": sending}
            for _ in ids]
    t0 = time.perf_counter()
    await asyncio.gather(*[_honest(cid, i, creds_dir, target, chunks, measure, lat, o)
                           for cid, i, o in zip(ids, indices, outs, strict=True)])
    return {"latency": lat, "retries": sum(o["retries"] for o in outs),
            "cancelled_at_once": sum(o["cancelled"] for o in outs),
            "aggregate_bytes": sorted({o["aggregate_bytes"] for o in outs}),
            "seconds": time.perf_counter() - t0,
            "window": [min(cast(float, o["opened_at"]) for o in outs),
                       max(cast(float, o["pushed_at"]) for o in outs)]}


async def _hostile_proc(stall_ids: list[str], junk_ids: list[str], n_stalled: int, n_garbage: int,
                        creds_dir: Path, target: str, stop_file: Path) -> dict[str, Any]:
    """Keep ``n_stalled`` streams open that never send (one that the server ends is opened
    again at once), and run ``n_garbage`` peers that send junk once a second."""
    ended: dict[str, int] = {}
    answers: dict[str, int] = {}
    channels = [_dial(creds_dir, cid, target)
                for cid in stall_ids[: -(-n_stalled // PER_IDENTITY)]]

    async def stall(k: int) -> None:
        ch, md = channels[k // PER_IDENTITY]
        while not stop_file.exists():
            call = ch.stream_stream(f"/{SERVICE}/Heartbeat")(metadata=md)
            while not call.done() and not stop_file.exists():
                await asyncio.sleep(0.1)
            if call.done():
                code = (await call.code()).name
                ended[code] = ended.get(code, 0) + 1
                if ended[code] <= 2:
                    print(f"stalled stream ended: {code} {await call.details()}", file=sys.stderr)
                if code == "UNAVAILABLE":  # not connected (yet, or any more): do not spin
                    await asyncio.sleep(1.0)
            else:
                call.cancel()

    rng = random.Random(0)

    async def garbage(k: int) -> None:
        cid = junk_ids[k % len(junk_ids)]
        channel, md = _dial(creds_dir, cid, target)
        async with channel as ch:
            raw = ch.unary_unary(f"/{SERVICE}/PushUpdate")
            await asyncio.sleep(rng.random())
            while not stop_file.exists():
                try:
                    await raw(bytes(rng.getrandbits(8) for _ in range(64)), metadata=md, timeout=30)
                except grpc.RpcError as e:
                    answers[e.code().name] = answers.get(e.code().name, 0) + 1
                    if answers[e.code().name] <= 2:
                        print(f"garbage answered: {e.code().name} {e.details()}", file=sys.stderr)
                await asyncio.sleep(1.0)

    tasks = [asyncio.create_task(stall(k)) for k in range(n_stalled)]
    tasks += [asyncio.create_task(garbage(k)) for k in range(n_garbage)]
    await asyncio.sleep(2.0)
    print("hostile ready", flush=True)
    while not stop_file.exists():
        await asyncio.sleep(0.5)
    await asyncio.gather(*tasks, return_exceptions=True)
    for ch, _ in channels:
        await ch.close()
    return {"stalled_ended": ended, "garbage_answers": answers}


async def _raw_server(creds_dir: Path, port_file: Path, update_path: Path) -> None:
    """A gRPC server that only receives messages (Take) or answers each with the model (Swap):
    the ceilings; and Echo, a stream-stream call with one message each way (``--call-cost``)."""
    d = creds_dir / "server"

    model = update_path.read_bytes()

    async def take(request: bytes, context: Any) -> bytes:
        return b""

    async def swap(request: bytes, context: Any) -> bytes:
        return model if request else b""

    async def echo(request_iterator: Any, context: Any) -> None:  # a call as fml-server's gate
        await context.read()  # makes one: read one message, write one, then the status
        await context.write(b"")

    server = grpc.aio.server(options=channel_options())
    server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler(
        "raw.Sink", {"Take": grpc.unary_unary_rpc_method_handler(take),
                     "Swap": grpc.unary_unary_rpc_method_handler(swap),
                     "Echo": grpc.stream_stream_rpc_method_handler(echo)})])
    creds = resolve_security(ServerSettings.model_validate({"credentials_dir": str(d)}))
    port = server.add_secure_port("127.0.0.1:0", creds.server_credentials())
    await server.start()
    port_file.write_text(str(port))
    await server.wait_for_termination()


async def _raw_client(ids: list[str], creds_dir: Path, target: str, update_path: Path,
                      per_client: int, method: str, go: Path) -> dict[str, Any]:
    """Connects every channel, says so on stdout and sends once ``go`` exists: every sending
    process then sends at once (a process still making its handshakes while another sends
    would stagger them, and the sum of their rates over the longest would overstate the rate
    they reach together)."""
    update = update_path.read_bytes()

    channels = [_dial(creds_dir, cid, target)[0] for cid in ids]
    takes = [ch.unary_unary(f"/raw.Sink/{method}") for ch in channels]
    for k in range(0, len(takes), 20):  # all connected before timing, a few handshakes at a time
        await asyncio.gather(*[take(b"", timeout=120, wait_for_ready=True)
                               for take in takes[k:k + 20]])
    sending = asyncio.Semaphore(SENDING)  # as many transfers in flight as an honest process
    print("raw ready", flush=True)
    while not go.exists():
        await asyncio.sleep(0.002)

    async def one(take: Any) -> None:
        for _ in range(per_client):
            async with sending:
                await take(update, timeout=120)

    t0 = time.time()
    await asyncio.gather(*[one(t) for t in takes])
    window = [t0, time.time()]
    for ch in channels:
        await ch.close()
    return {"bytes": len(update) * per_client * len(ids), "window": window}


def _worker(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["honest", "hostile", "raw-server", "raw-client"])
    p.add_argument("--spec", required=True)
    a = p.parse_args(argv)
    spec = json.loads(Path(a.spec).read_text())
    creds = Path(spec["creds"])
    if spec.get("nice"):
        os.nice(spec["nice"])
    if a.role == "honest":
        res = asyncio.run(_honest_proc(spec["ids"], spec["indices"], spec["n"], creds, spec["target"],
                                       Path(spec["update"]), spec["chunk_size"], spec["measure"],
                                       spec["space"]))
    elif a.role == "hostile":
        res = asyncio.run(_hostile_proc(spec["ids"], spec["junk"], spec["stalled"], spec["garbage"], creds,
                                        spec["target"], Path(spec["stop"])))
    elif a.role == "raw-server":
        asyncio.run(_raw_server(creds, Path(spec["port_file"]), Path(spec["update"])))
        return 0
    else:
        res = asyncio.run(_raw_client(spec["ids"], creds, spec["target"], Path(spec["update"]),
                                      spec["per_client"], spec["method"], Path(spec["go"])))
    print("RESULT " + json.dumps(res), flush=True)
    return 0


# ---------------------------------------------------------------------------------------------
# The driver.

@dataclass
class Point:
    clients: int
    peak_rss_mb: float
    round_s: float
    updates: int
    ingest_mb: float
    folds_per_s: float
    ingest_mb_s: float
    raw_mb_s: float
    """The ceiling: the round's traffic (Swap)."""
    heartbeat_p50: float
    heartbeat_p99: float
    wait_p50: float
    wait_p99: float
    probes: int
    retries: int
    cancelled_at_once: int
    stalled_ended: dict[str, int]
    garbage_answers: dict[str, int]
    wall_s: float
    raw_oneway_mb_s: float
    """The same bytes up only (Take)."""
    raw_rss_mb: float
    """Peak RSS of the raw server that swapped them with as many connections."""
    log_lines: int
    """Lines the server logged (at --server-log-level), refusals included."""
    server_sockets: int
    """The most sockets the server held open at once (clients' connections, the attackers',
    its listener)."""
    window_s: float
    """The round as its clients saw it: from the first seeing it open to the last push answered."""
    cpu_s: dict[str, float]
    """CPU seconds in that window of the server, the honest clients' processes and the attackers'."""
    raw_cpu_s: dict[str, float]
    """CPU seconds of the round-trip ceiling's server and clients while they sent (``window``:
    its wall seconds)."""


def _spawn(role: str, spec: dict[str, Any], tmp: Path, name: str) -> subprocess.Popen[str]:
    """A worker process; its spec is ``tmp/<name>.json``, its stderr ``tmp/<name>.err``."""
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(spec))
    return subprocess.Popen([sys.executable, "-m", "fmlirl.bench.load", "--worker", role,
                             "--spec", str(path)], stdout=subprocess.PIPE,
                            stderr=open(path.with_suffix(".err"), "w"), text=True)


def _result(proc: subprocess.Popen[str], timeout: float) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=timeout)
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return dict(json.loads(line[7:]))
    err = Path(cast(list[str], proc.args)[-1]).with_suffix(".err")  # beside the spec: _spawn
    tail = err.read_text(errors="replace")[-2000:] if err.exists() else ""
    raise RuntimeError(f"worker {proc.args!r} exited {proc.returncode} without a result; "
                       f"stdout: {out[-1000:]!r}; stderr ({err}): {tail}")


def _peak_rss(pid: int, stop: threading.Event, peak: list[float], sockets: bool = False) -> None:
    """``peak[0]``: the process's VmHWM (MB); with ``sockets``, ``peak[1]``: the most sockets it
    held open at once (sampled every 0.5 s; each client has one TCP connection of its own)."""
    last = 0.0
    while not stop.is_set():
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak[0] = max(peak[0], int(line.split()[1]) / 1024)
            if sockets and time.monotonic() - last >= 0.5:
                last = time.monotonic()
                fds = Path(f"/proc/{pid}/fd")
                socks = 0
                for fd in fds.iterdir():
                    with contextlib.suppress(OSError):
                        socks += os.readlink(fd).startswith("socket:")
                peak[1] = max(peak[1], socks)
        except OSError:
            return
        stop.wait(0.05)


def proc_cpu_s(pid: int, tick: int | None = None) -> float:
    """User + system CPU seconds process ``pid`` has spent (raises OSError once it is gone)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / (tick or os.sysconf("SC_CLK_TCK"))  # utime, stime


class CpuTrace:
    """User + system CPU seconds of named groups of processes, sampled every 50 ms with the
    wall time, so that the CPU a group spent inside a window (read elsewhere, in wall time) can
    be read off. A process that has exited keeps its last reading."""

    def __init__(self) -> None:
        self.pids: dict[str, list[int]] = {}
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._last: dict[int, float] = {}
        self._tick = os.sysconf("SC_CLK_TCK")
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def add(self, role: str, pid: int) -> None:
        self.pids.setdefault(role, []).append(pid)

    def _cpu(self, pid: int) -> float:
        with contextlib.suppress(OSError, IndexError, ValueError):
            self._last[pid] = proc_cpu_s(pid, self._tick)
        return self._last.get(pid, 0.0)

    def sample(self) -> None:
        """Take a sample now. A process's CPU enters the trace at its first sample, as a step:
        take one after adding processes and before the window to be measured opens."""
        now = time.time()
        self.samples.append((now, {r: sum(self._cpu(p) for p in list(ps))
                                   for r, ps in list(self.pids.items())}))

    def _run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(0.05)

    def stop(self) -> None:
        self._halt.set()
        self._thread.join()

    def between(self, role: str, t0: float, t1: float) -> float:
        """CPU seconds of ``role`` from wall time ``t0`` to ``t1`` (linear between samples)."""
        # In time order: sample() may run in another thread while the sampler's is appended.
        samples = sorted(self.samples, key=lambda s: s[0])
        ts = np.array([t for t, _ in samples])
        cpu = np.array([c.get(role, 0.0) for _, c in samples])
        if ts.size < 2:
            return float("nan")
        return float(np.interp(t1, ts, cpu) - np.interp(t0, ts, cpu))


def _update_bytes(env: str, tmp: Path) -> tuple[Path, list[Any], int]:
    """One real-sized update of the server's groups (random values), serialized."""
    s = ServerSettings.model_validate({"env": env, "preset": "paper"})
    spec = expected_groups(env, s.learner())
    g = torch.Generator().manual_seed(0)
    groups = {grp: {n: (torch.randn(tuple(sh), generator=g) * 0.01).to(
        DTYPES[d] if isinstance(d, str) else d) for n, (d, sh) in ts.items()}
        for grp, ts in spec.items()}
    path = tmp / "update.bin"
    data = serialize_groups(groups)
    path.write_bytes(data)
    sp = space_spec(env)
    params = sum(int(np.prod(sh)) for ts in spec.values() for _, sh in ts.values())
    return path, [sp.env_id, sp.kind, sp.obs_dim, sp.act_dim], params


def _server_argv(creds: Path, env: str, min_clients: int, run_dir: Path, log_level: str,
                 *extra: str) -> list[str]:
    """An ``fml-server`` for one round of one local step that opens once ``min_clients`` have
    joined (the paper preset, mutual TLS, any free port)."""
    return [sys.executable, "-m", "fmlirl.server.main", "--credentials-dir", str(creds / "server"),
            "--preset", "paper", "--env", env, "--rounds", "1", "--local-steps", "1",
            "--min-clients", str(min_clients), "--run-dir", str(run_dir), "--port", "0", *extra,
            "--heartbeat-interval-s", "10", "--liveness-timeout-s", "900", "--log-level", log_level]


def _started(proc: subprocess.Popen[Any], port_file: Path, what: str, timeout: float = 120,
             log: Path | None = None) -> str:
    """The target of a server once it has written its port to ``port_file``; raises, with the
    tail of ``log``, if it exits or takes longer than ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not (port_file.exists() and port_file.read_text().strip()):
        if proc.poll() is not None or time.monotonic() > deadline:
            tail = log.read_text(errors="replace")[-2000:] if log is not None else ""
            raise RuntimeError(f"{what} did not start (exit {proc.poll()}): {tail}")
        time.sleep(0.05)
    return f"127.0.0.1:{port_file.read_text().strip()}"


def run_point(n: int, args: argparse.Namespace, creds: Path, tmp: Path, update: Path,
              space: list[Any]) -> Point:
    t_start = time.perf_counter()
    run_dir = tmp / f"run-{n}"
    stop = tmp / f"stop-{n}"
    server_log = open(tmp / f"server-{n}.log", "w")  # noqa: SIM115
    server = subprocess.Popen(
        _server_argv(creds, args.env, n, run_dir, args.server_log_level,
                     "--round-deadline-s", "900", "--final-grace-s", "300"),
        stdout=server_log, stderr=subprocess.STDOUT)
    peak = [0.0, 0.0]
    halt = threading.Event()
    threading.Thread(target=_peak_rss, args=(server.pid, halt, peak, True), daemon=True).start()
    trace = CpuTrace()
    trace.add("server", server.pid)
    try:
        target = _started(server, run_dir / "port", "fml-server", log=tmp / f"server-{n}.log")
        stall_ids = [f"stall{k:03d}" for k in range(args.stall_identities)]
        hostile = _spawn("hostile", {"ids": stall_ids, "junk": junk_ids(args), "stalled": args.stalled,
                                     "garbage": args.garbage, "creds": str(creds), "nice": args.nice,
                                     "target": target, "stop": str(stop)}, tmp, f"hostile-{n}")
        trace.add("attackers", hostile.pid)
        assert hostile.stdout is not None
        line = hostile.stdout.readline()
        if "hostile ready" not in line:
            raise RuntimeError(f"hostile peers did not start: {line}")
        time.sleep(1.0)
        ids = [f"load{k:04d}" for k in range(n)]
        # The first --probe-clients clients run in a process of their own and time their calls
        # (a process that also drives hundreds of clients would add its own queueing).
        probe = list(range(min(args.probe_clients, n)))
        rest = list(range(len(probe), n))
        procs = max(1, min(args.procs, len(rest)))
        parts = [(probe, True)] + [(rest[k::procs], False) for k in range(procs) if rest[k::procs]]
        honest = [_spawn("honest", {"ids": [ids[i] for i in part], "indices": part, "n": n,
                                    "creds": str(creds), "target": target, "update": str(update),
                                    "chunk_size": 1 << 20, "measure": measure, "space": space,
                                    "nice": 0 if measure else args.nice},
                         tmp, f"honest-{n}-{k}")
                  for k, (part, measure) in enumerate(parts)]
        for proc in honest:
            trace.add("clients", proc.pid)
        # A client process that fails ends the point at once (the others would wait for a round
        # that can no longer close).
        deadline = time.monotonic() + 1800
        while any(p.poll() is None for p in honest):
            failed = [k for k, p in enumerate(honest) if p.poll() not in (None, 0)]
            if failed or time.monotonic() > deadline:
                for p in honest:
                    p.kill()
                err = (tmp / f"honest-{n}-{failed[0]}.err").read_text()[-1500:] if failed else ""
                raise RuntimeError(f"{n} clients: client process {failed or 'timeout'} failed: {err}")
            time.sleep(0.2)
        results = [_result(proc, timeout=60) for proc in honest]
        (tmp / f"honest-{n}.results.json").write_text(json.dumps(results))
        stop.write_text("stop")  # while the server still lingers: count what it answered
        hostile_res = _result(hostile, timeout=120)
        rc = server.wait(timeout=600)
        if rc != 0:
            raise RuntimeError(f"fml-server exited {rc}")
    finally:
        halt.set()
        trace.stop()
        stop.write_text("stop")
        if server.poll() is None:
            server.kill()
        server_log.close()
    log_lines = len((tmp / f"server-{n}.log").read_text(errors="replace").splitlines())
    row = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[0])
    ingest = sum(row["bytes_in"].values())
    # The round as the clients saw it: from the first seeing it open to the last push answered.
    w0, w1 = _span(results)
    cpu = {role: trace.between(role, w0, w1) for role in ("server", "clients", "attackers")}
    raw, raw_rss, raw_cpu = _raw_ceiling(n, args, creds, tmp, update, ingest, "Swap")
    oneway, _, _ = _raw_ceiling(n, args, creds, tmp, update, ingest, "Take")
    hb = np.array([x for r in results for x in r["latency"]["heartbeat"]])
    wr = np.array([x for r in results for x in r["latency"]["wait_round"]])
    return Point(n, peak[0], row["round_seconds"], row["updates"], ingest / 1e6,
                 row["updates"] / row["round_seconds"], ingest / 1e6 / row["round_seconds"], raw,
                 float(np.percentile(hb, 50)), float(np.percentile(hb, 99)),
                 float(np.percentile(wr, 50)) if wr.size else float("nan"),
                 float(np.percentile(wr, 99)) if wr.size else float("nan"), int(hb.size + wr.size),
                 sum(r["retries"] for r in results),
                 sum(r["cancelled_at_once"] for r in results), hostile_res["stalled_ended"],
                 hostile_res["garbage_answers"], time.perf_counter() - t_start, oneway, raw_rss,
                 log_lines, int(peak[1]), w1 - w0, cpu, raw_cpu)


def _span(results: list[dict[str, Any]]) -> tuple[float, float]:
    """From the earliest start to the latest end of the workers' ``window``s (wall time)."""
    return min(r["window"][0] for r in results), max(r["window"][1] for r in results)


def _raw_ceiling(n: int, args: argparse.Namespace, creds: Path, tmp: Path, update: Path,
                 ingest: int, method: str) -> tuple[float, float, dict[str, float]]:
    """MB/s of the same bytes, in messages of the same size, to a server that only receives them
    (``Take``, from 16 connections) or answers each with the model (``Swap``: the round's
    traffic, a model down for every update up, from as many connections as clients); the bytes
    sent up are counted, over the wall time from the first sent to the last answered, every
    sending process connected before any sends. Also the raw server's peak RSS (MB), and the
    CPU seconds of the raw server and of its clients while they sent, with the window's wall
    seconds (``window``)."""
    port_file = tmp / f"raw-port-{n}-{method}"
    server = _spawn("raw-server", {"creds": str(creds), "port_file": str(port_file),
                                   "update": str(update)}, tmp, f"raw-server-{n}-{method}")
    peak = [0.0]
    halt = threading.Event()
    threading.Thread(target=_peak_rss, args=(server.pid, halt, peak), daemon=True).start()
    trace = CpuTrace()
    trace.add("server", server.pid)
    try:
        target = _started(server, port_file, "raw server", timeout=60)
        size = update.stat().st_size
        messages = max(1, round(ingest / size))
        senders = min(messages, n if method == "Swap" else 16)
        ids = [f"load{k:04d}" for k in range(senders)]
        per = max(1, messages // senders)
        procs = max(1, min(args.procs, senders))
        go = tmp / f"raw-go-{n}-{method}"
        clients = [_spawn("raw-client", {"ids": ids[k::procs], "creds": str(creds), "target": target,
                                         "update": str(update), "per_client": per,
                                         "method": method, "nice": args.nice, "go": str(go)}, tmp,
                          f"raw-client-{n}-{method}-{k}") for k in range(procs)]
        for c in clients:
            trace.add("clients", c.pid)
        for k, c in enumerate(clients):
            assert c.stdout is not None
            if "raw ready" not in c.stdout.readline():  # connected: then all send at once
                err = (tmp / f"raw-client-{n}-{method}-{k}.err").read_text()[-1500:]
                raise RuntimeError(f"raw client {k} did not connect: {err}")
        trace.sample()  # every sender's CPU so far is before the window
        go.write_text("go")
        res = [_result(c, timeout=600) for c in clients]
        halt.set()
        trace.stop()
        # From the first byte sent to the last answered, over every process.
        w0, w1 = _span(res)
        cpu = {role: trace.between(role, w0, w1) for role in ("server", "clients")}
        return sum(r["bytes"] for r in res) / 1e6 / (w1 - w0), peak[0], {**cpu, "window": w1 - w0}
    finally:
        halt.set()
        trace.stop()
        server.kill()
        server.wait()


def fold_cost(env: str, tmp: Path, repeat: int = 200) -> dict[str, float]:
    """Milliseconds the server spends per real-sized update in each stage of taking it (one
    thread, nothing else running): the digest, decoding and checks, and adding it to the round's
    running means."""
    path, _, _ = _update_bytes(env, tmp)
    payload = path.read_bytes()
    s = ServerSettings.model_validate({"env": env, "preset": "paper"})
    spec = expected_groups(env, s.learner())
    names = list(spec)
    limits = WireLimits(max_payload_bytes=update_bytes_bound(spec, names))
    metrics = {"irl/reward_gap": 0.0}

    def check() -> Any:
        return OpenRound.validate(payload, metrics, 1, names, 1, spec, limits)

    sums = {g: GroupAggregator(g) for g in names}
    update = check()

    def add() -> None:
        for g, ts in update.groups.items():
            sums[g].add(ts, 1.0)

    out = {}
    for name, fn in [("sha256", lambda: hashlib.sha256(payload).digest()),
                     ("decode_and_check", check), ("running_mean_add", add)]:
        fn()
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        out[name] = (time.perf_counter() - t0) / repeat * 1e3
    out["total"] = sum(out.values())
    return out


def call_cost(tmp: Path, clients: int = 20, calls: int = 500) -> dict[str, float]:
    """Microseconds of server CPU per small call, ``clients`` connections making ``calls`` calls
    each, one at a time, over the same mutual TLS: a bare gRPC server's unary call and its
    stream-stream call (one message each way, as every fml-server method is served), then a real
    fml-server's Heartbeat and WaitRound answered at once (no round opens). What fml-server adds
    to gRPC per call, and what gRPC itself costs, apart from any model's bytes."""
    ids = [f"call{k:03d}" for k in range(clients)]
    creds = tmp / "creds"
    init_deployment(creds, ids, ["localhost", "127.0.0.1"])
    env = "Hopper-v5"
    sp = space_spec(env)

    async def timed(pid: int, target: str, make: Callable[[Any, Any, int], Awaitable[Any]]) -> float:
        chans = [_dial(creds, cid, target) for cid in ids]
        fns = [await make(ch, md, k) for k, (ch, md) in enumerate(chans)]
        await asyncio.gather(*[f() for f in fns])  # connected and warm before timing

        async def loop(f: Callable[[], Awaitable[Any]]) -> None:
            for _ in range(calls):
                await f()

        c0 = proc_cpu_s(pid)
        await asyncio.gather(*[loop(f) for f in fns])
        used = proc_cpu_s(pid) - c0
        for ch, _ in chans:
            await ch.close()
        return used / (calls * clients) * 1e6

    async def unary(ch: Any, md: Any, k: int) -> Any:
        f = ch.unary_unary("/raw.Sink/Take")
        return lambda: f(b"x", timeout=60)

    async def stream(ch: Any, md: Any, k: int) -> Any:
        f = ch.stream_stream("/raw.Sink/Echo")

        async def call() -> None:
            c = f(timeout=60)
            await c.write(b"x")
            await c.read()
            await c.done_writing()
            await c.code()
        return call

    async def session(ch: Any, md: Any, k: int) -> tuple[Any, str]:
        stub = pb_grpc.FederationStub(ch)
        r = await stub.Join(pb.JoinRequest(
            client_id=ids[k], protocol_version=PROTOCOL_VERSION, shard_size=1, env_id=env,
            space=pb.SpaceSpec(kind=sp.kind, obs_dim=sp.obs_dim, act_dim=sp.act_dim)),
            metadata=md, timeout=60, wait_for_ready=True)
        return stub, r.session_id

    async def heartbeat(ch: Any, md: Any, k: int) -> Any:
        stub, sid = await session(ch, md, k)
        req = pb.HeartbeatRequest(session_id=sid, round=1)
        return lambda: stub.Heartbeat(req, metadata=md, timeout=60)

    async def poll(ch: Any, md: Any, k: int) -> Any:
        stub, sid = await session(ch, md, k)
        req = pb.WaitRoundRequest(session_id=sid, round=1, wait_timeout_ms=0)
        return lambda: stub.WaitRound(req, metadata=md, timeout=60)

    out: dict[str, float] = {}

    def measure(proc: subprocess.Popen[Any], port_file: Path, what: str,
                kinds: dict[str, Callable[[Any, Any, int], Awaitable[Any]]],
                log: Path | None = None) -> None:
        try:
            target = _started(proc, port_file, what, log=log)
            for name, make in kinds.items():
                out[name] = asyncio.run(timed(proc.pid, target, make))
        finally:
            proc.kill()
            proc.wait()

    tiny = tmp / "tiny.bin"
    tiny.write_bytes(b"x")
    raw = _spawn("raw-server", {"creds": str(creds), "port_file": str(tmp / "raw-port"),
                                "update": str(tiny)}, tmp, "call-cost-raw")
    measure(raw, tmp / "raw-port", "raw server",
            {"bare_unary_us": unary, "bare_stream_us": stream})
    run_dir = tmp / "run"
    log = tmp / "call-cost-server.log"
    with open(log, "w") as out_log:  # no round opens: one client short
        server = subprocess.Popen(_server_argv(creds, env, clients + 1, run_dir, "warning"),
                                  stdout=out_log, stderr=subprocess.STDOUT)
        measure(server, run_dir / "port", "fml-server",
                {"heartbeat_us": heartbeat, "wait_round_us": poll}, log)
    return out


def join_cost(tmp: Path, n: int) -> dict[str, float]:
    """Seconds for ``n`` clients to join one coordinator in process (no gRPC), then for each to
    leave and join again, and the sessions it holds after: a join must not cost more with more
    clients (it runs under the lock every call takes)."""
    sp = space_spec(GRIDWORLD_ID)
    space = (sp.kind, sp.obs_dim, sp.act_dim)
    c = Coordinator(ServerSettings.model_validate({"run_dir": str(tmp / "run"), "rounds": 1,
                                                   "local_steps": 1, "min_clients": n + 1}), sp)

    def join(k: int) -> str:
        return c.join(f"c{k}", PROTOCOL_VERSION, 1, GRIDWORLD_ID, space).session_id

    t0 = time.perf_counter()
    sids = [join(k) for k in range(n)]
    t1 = time.perf_counter()
    for k, sid in enumerate(sids):
        c.leave(sid)
        join(k)
    t2 = time.perf_counter()
    return {"joins_s": t1 - t0, "rejoins_s": t2 - t1, "sessions": float(len(c.sessions))}


def junk_ids(args: argparse.Namespace) -> list[str]:
    """The garbage peers' identities: 8 peers each, below the per-peer limit."""
    return [f"junk{k:03d}" for k in range(max(1, -(-args.garbage // 8)))]


def _table(points: list[Point]) -> str:
    lines = ["| clients | server peak RSS (MB) | raw gRPC server's peak RSS, as many connections "
             "(MB) | round wall (s) | updates folded/s | ingest MB/s | "
             "raw loopback MB/s: round trip / up only | ingest / raw round trip (up only) | "
             "Heartbeat p50 / p99 (s) | WaitRound p50 / p99 (s) "
             "| stalled streams ended by the server | garbage answered | retries (busy) | "
             "calls CANCELLED at once, made again | server log lines |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in points:
        lines.append(f"| {p.clients} | {p.peak_rss_mb:.0f} | {p.raw_rss_mb:.0f} | {p.round_s:.2f} | "
                     f"{p.folds_per_s:.1f} | "
                     f"{p.ingest_mb_s:.1f} | {p.raw_mb_s:.1f} / {p.raw_oneway_mb_s:.1f} | "
                     f"{p.ingest_mb_s / p.raw_mb_s:.2f} ({p.ingest_mb_s / p.raw_oneway_mb_s:.2f}) | "
                     f"{p.heartbeat_p50:.4f} / {p.heartbeat_p99:.4f} | {p.wait_p50:.4f} / "
                     f"{p.wait_p99:.4f} | {_counts(p.stalled_ended)} | {_counts(p.garbage_answers)} | "
                     f"{p.retries} | {p.cancelled_at_once} | {p.log_lines} |")
    return "\n".join(lines)


def _cpu_table(points: list[Point]) -> str:
    """Where the CPU went in the round, against the round-trip ceiling moving the same bytes: on
    a machine whose cores the server shares with its load, wall-time ratios mix the server's
    cost with the load generators'; CPU seconds per byte do not."""
    lines = ["| clients | round as the clients saw it (s) | server CPU (s) | honest clients' CPU "
             "(s) | attackers' CPU (s) | ceiling: wall (s) / server CPU (s) / clients' CPU (s) | "
             "server CPU / ceiling server's | clients' CPU / ceiling clients' |",
             "|---|---|---|---|---|---|---|---|"]
    for p in points:
        c, r = p.cpu_s, p.raw_cpu_s
        lines.append(f"| {p.clients} | {p.window_s:.2f} | {c['server']:.2f} | {c['clients']:.2f} | "
                     f"{c['attackers']:.2f} | {r['window']:.2f} / {r['server']:.2f} / "
                     f"{r['clients']:.2f} | {_ratio(c['server'], r['server'])} | "
                     f"{_ratio(c['clients'], r['clients'])} |")
    return "\n".join(lines)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b > 0 else "-"


def _counts(c: dict[str, int]) -> str:
    return ", ".join(f"{v} {k}" for k, v in sorted(c.items())) or "-"


def last_line(points: list[Point]) -> str:
    lo = min(points, key=lambda p: p.clients)
    hi = max(points, key=lambda p: p.clients)
    worst = max(max(p.heartbeat_p99, p.wait_p99) for p in points)
    return (f"rss_ratio_{hi.clients}_{lo.clients}={hi.peak_rss_mb / lo.peak_rss_mb:.3f} "
            f"ingest_vs_raw={hi.ingest_mb_s / hi.raw_mb_s:.3f} honest_p99_s={worst:.4f}")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--worker"]:
        return _worker(argv[1:])
    p = argparse.ArgumentParser(prog="fml bench load", description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--stalled", type=int, default=640, help="streams that never send a message")
    p.add_argument("--garbage", type=int, default=640, help="peers sending junk once a second")
    p.add_argument("--stall-identities", type=int, default=40,
                   help=f"registered identities of the stalled/garbage peers ({PER_IDENTITY} "
                        "stalled streams each)")
    p.add_argument("--procs", type=int, default=3, help="processes for the honest clients")
    p.add_argument("--probe-clients", type=int, default=10, help="clients (of the N) that time "
                   "their calls, in a process of their own")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--out", default="runs/load", help="results.json goes here")
    p.add_argument("--docs", default="", help="write the Markdown table to this file")
    p.add_argument("--server-log-level", default="warning")
    p.add_argument("--nice", type=int, default=10,
                   help="niceness of the load-generating processes (not the servers, not the "
                        "measuring clients): on one machine the server under test gets the CPU "
                        "first, as it would on a machine of its own; 0 to share it evenly")
    p.add_argument("--keep", action="store_true", help="keep the logs and run dirs in OUT/work")
    p.add_argument("--fold-cost", action="store_true", help="only time the stages of taking one "
                   "update (digest, decoding and checks, running mean) on one thread and exit")
    p.add_argument("--call-cost", nargs=2, type=int, metavar=("CLIENTS", "CALLS"),
                   help="only measure the server's CPU per small call (a bare gRPC server's "
                        "unary and stream-stream calls, fml-server's Heartbeat and WaitRound), "
                        "CLIENTS connections making CALLS calls each, and exit")
    p.add_argument("--join-cost", type=int, metavar="N", help="only time N joins to one "
                   "coordinator in process, then N leaves and joins again, and exit")
    args = p.parse_args(argv)
    if args.join_cost:
        configure_logging("warning")  # not a line per join
        with tempfile.TemporaryDirectory(prefix="fml-joins-") as t:
            got = join_cost(Path(t), args.join_cost)
        print(f"joins_s={got['joins_s']:.3f} rejoins_s={got['rejoins_s']:.3f} "
              f"sessions={got['sessions']:.0f}")
        return 0
    if args.call_cost:
        with tempfile.TemporaryDirectory(prefix="fml-calls-") as t:
            cost = call_cost(Path(t), *args.call_cost)
        print(" ".join(f"{k}={v:.0f}" for k, v in cost.items()))
        return 0
    if args.fold_cost:
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory(prefix="fml-fold-") as t:
            cost = fold_cost(args.env, Path(t))
        print(" ".join(f"{k}_ms={v:.3f}" for k, v in cost.items()))
        return 0
    if args.stalled > args.stall_identities * PER_IDENTITY:
        p.error(f"--stalled {args.stalled} needs at least {-(-args.stalled // PER_IDENTITY)} "
                "--stall-identities")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="fml-load-") as t:
        tmp = Path(t)
        if args.keep:
            tmp = out / "work"
            tmp.mkdir(exist_ok=True)
        t0 = time.perf_counter()
        ids = [f"load{k:04d}" for k in range(max(args.clients))]
        stall = [f"stall{k:03d}" for k in range(args.stall_identities)]
        init_deployment(tmp / "creds", ids + stall + junk_ids(args), ["localhost", "127.0.0.1"])
        print(f"credentials for {len(ids) + len(stall)} clients: {time.perf_counter() - t0:.1f} s",
              flush=True)
        update, space, params = _update_bytes(args.env, tmp)
        print(f"update: {params:,} parameters, {update.stat().st_size:,} bytes", flush=True)
        points = []
        for n in args.clients:
            pt = run_point(n, args, tmp / "creds", tmp, update, space)
            points.append(pt)
            print(json.dumps(pt.__dict__), flush=True)
        table = _table(points) + "\n\nCPU seconds in the round:\n\n" + _cpu_table(points)
    state = git_state()
    result = {"command": "fml bench load " + " ".join(argv), "commit": state, "env": args.env,
              "parameters": params, "points": [pt.__dict__ for pt in points],
              "last_line": last_line(points)}
    (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
    print(table)
    if args.docs:
        Path(args.docs).write_text(table + "\n")
    print(last_line(points))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
