"""Fixtures of the server tests: a gridworld coordinator's helpers (``grid``), and hosts in Linux
network namespaces for the network-fault tests (``net``, ``test_netns.py``).

The network namespaces (:class:`Lab`, :class:`Net`):

Topology (one run of :class:`Lab`; ``K`` hosts, every name carries a per-run tag)::

      srv 10.77.0.2 --veth-- 10.77.0.1 [r0]
                                       rt (router, ip_forward=1; also runs the userspace relay)
      c1  10.77.1.2 --veth-- 10.77.1.1 [r1]
      c2  10.77.2.2 --veth-- 10.77.2.1 [r2]      ...

Every host namespace has one veth to the router namespace and a default route via the router,
so client ``i`` reaches the server at 10.77.0.2 through ``rt``, as a separate machine on its own
network would. The interfaces are created directly inside their namespaces, so nothing appears in
the root namespace and parallel runs do not collide.

Faults, kernel-level where this kernel can do them:

* cut (:meth:`Lab.cut`): the router's end of a host's link set down; the host keeps its
  address and routes but loses carrier, so what it sends is dropped silently, and the router
  drops the route to its subnet (the other side gets ICMP "network unreachable").
* blackhole (:meth:`Lab.blackhole`): ``ip rule ... blackhole`` policy rules in the router for
  a host's address, both directions: its packets are forwarded nowhere, silently; links stay up.
* unreachable (:meth:`Lab.rule`): ``ip rule from HOST unreachable``: the router answers the
  host's packets with ICMP host unreachable, so its new connections fail at once.
* reset (:meth:`Lab.reset`): ``ss -K`` (``SOCK_DESTROY``) of the server's TCP sockets to a host:
  both ends see the connection aborted (RST), as after a middlebox or NAT timeout.

Emulated in userspace, by :class:`Relay` (a TCP relay in the router namespace that a client
dials instead of the server): a fixed latency per direction, and "reply lost after the request
was delivered" (the relay forwards a large request, swallows the answer and resets the
connection). The kernel here has no ``sch_netem`` (``tc qdisc add ... netem`` fails with
"Specified qdisc kind is unknown"; only tbf/htb/ingress, u32/bpf classifiers and the mirred action
are built in, no iptables/nft userspace), and losing exactly one reply needs to see message
boundaries, which no qdisc does.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import pytest

from fmlirl.client.security import ClientSecurity, resolve_client_security
from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import load_shard
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.factory import make_learner, space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.proto.v1 import federation_pb2 as pb
from fmlirl.server.checkpoint import RunState, read_state
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.rounds import PushResult
from fmlirl.server.settings import ServerSettings


class Grid:
    """A gridworld run seen from the coordinator: settings, a learner's groups, uploads."""

    env = GRIDWORLD_ID

    def __init__(self, shard: Path) -> None:
        self.shard = shard
        self.space = space_spec(self.env)
        self.sp = (self.space.kind, self.space.obs_dim, self.space.act_dim)
        """The space as ``Coordinator.join`` takes it."""

    def settings(self, tmp: Path, **kw: Any) -> ServerSettings:
        """3 rounds of 1 local step, 2 clients needed, run dir under ``tmp``; ``kw`` overrides."""
        return ServerSettings.model_validate({"run_dir": str(tmp / "run"), "rounds": 3,
                                              "local_steps": 1, "min_clients": 2, **kw})

    def groups(self) -> Groups:
        """A gridworld learner's reward and critic groups (what a client uploads)."""
        shard = load_shard(self.shard, self.space)
        return make_learner(self.env, [shard], LearnerConfig(), 0).get_groups(["reward", "critic"])

    @staticmethod
    def push_all(c: Coordinator, sid: str, round_: int, nonce: str, groups: Groups,
                 steps: int = 1) -> PushResult | None:
        """Upload ``groups`` to ``c`` in chunks of 4 kB; the last chunk's result."""
        result = None
        for chunk in chunk_groups(groups, 4096):
            result = c.push(sid, round_, nonce, chunk, {"irl/reward_gap": 1.0}, steps)
        return result

    @staticmethod
    def shifted(groups: Groups, by: float) -> Groups:
        """Every tensor plus ``by`` (copies)."""
        return {g: {n: t + by for n, t in ts.items()} for g, ts in groups.items()}


@pytest.fixture(scope="session")
def grid(bundled: Callable[[str], list[Path]]) -> Grid:
    return Grid(bundled(GRIDWORLD_ID)[0])


# ---------------------------------------------------------------------------------------------
# Calls to a live server (test_security.py, test_hostile.py).

def join_req(cid: str, **fields: Any) -> pb.JoinRequest:
    """A gridworld Join of client ``cid`` with 3 demonstrations; ``fields`` override."""
    space = space_spec(GRIDWORLD_ID)
    return pb.JoinRequest(**{"client_id": cid, "protocol_version": PROTOCOL_VERSION,
                             "shard_size": 3, "env_id": GRIDWORLD_ID,
                             "space": pb.SpaceSpec(kind=space.kind, obs_dim=space.obs_dim,
                                                   act_dim=space.act_dim), **fields})


def code_of(fn: Callable[[], Any]) -> tuple[grpc.StatusCode, str]:
    """The status code and details of the call ``fn`` makes, which must fail."""
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value.code(), e.value.details() or ""  # type: ignore[attr-defined]


def client_sec(creds: Path, cid: str, **over: Any) -> ClientSecurity:
    """Client ``cid``'s credentials from a deployment made by init_deployment; ``over`` replaces
    fields (a wrong token, no token...)."""
    sec = resolve_client_security(False, str(creds / cid))
    return ClientSecurity(**{**sec.__dict__, **over})


class Recorder:
    """Stands in for the servicer's structlog logger and keeps what it was told."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def warning(self, event: str, **kw: Any) -> None:
        self.events.append((event, kw))

    info = debug = error = warning

    def refused(self) -> list[dict[str, Any]]:
        """The fields of every "refused" line."""
        return [kw for ev, kw in self.events if ev == "refused"]

    def unlogged(self, code: str) -> int:
        """Refusals with ``code`` counted in "refusals not logged" lines instead of logged."""
        return sum(int(kw["count"]) for ev, kw in self.events
                   if ev == "refusals not logged" and kw["code"] == code)


# ---------------------------------------------------------------------------------------------
# Hosts in network namespaces.

CLONE_NEWNET = 0x40000000
SERVER_IP = "10.77.0.2"


def host_ip(k: int) -> str:
    return f"10.77.{k}.2"


def router_ip(k: int) -> str:
    return f"10.77.{k}.1"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=False)
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")
    return res


def probe() -> str | None:
    """Why namespaces cannot be used here, or None when they can."""
    if os.name != "posix" or not hasattr(os, "geteuid"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_SYS_ADMIN/CAP_NET_ADMIN)"
    for tool in ("ip", "ss"):
        if shutil.which(tool) is None:
            return f"`{tool}` (iproute2) is not installed"
    name = f"fmlprobe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    res = _ip("netns", "add", name, check=False)
    if res.returncode != 0:
        return f"`ip netns add` failed: {res.stderr.strip()}"
    try:
        veth = _ip("-n", name, "link", "add", "pa", "type", "veth", "peer", "name", "pb", check=False)
        if veth.returncode != 0:
            return f"cannot create a veth pair: {veth.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


def our_namespaces(prefix: str = "fmlnt-") -> list[str]:
    res = _ip("netns", "list", check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.startswith(prefix)]


@contextlib.contextmanager
def in_netns(ns: str) -> Iterator[None]:
    """Run the body with the *calling thread* in namespace ``ns`` (sockets made there stay there)."""
    libc = ctypes.CDLL(None, use_errno=True)
    own = os.open(f"/proc/self/task/{threading.get_native_id()}/ns/net", os.O_RDONLY)
    target = os.open(f"/var/run/netns/{ns}", os.O_RDONLY)
    try:
        if libc.setns(target, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns({ns})")
        try:
            yield
        finally:
            if libc.setns(own, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), "setns(back)")
    finally:
        os.close(own)
        os.close(target)


@dataclass
class Lab:
    """A router namespace, a server host (k=0) and client hosts k=1..n, all cleaned up by close()."""

    n_clients: int
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}{uuid.uuid4().hex[:5]}")
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    relays: list[Relay] = field(default_factory=list)
    made: list[str] = field(default_factory=list)
    pref: int = 3000

    @property
    def router(self) -> str:
        return f"fmlnt-{self.tag}-rt"

    def host(self, k: int) -> str:
        return f"fmlnt-{self.tag}-{'srv' if k == 0 else f'c{k}'}"

    def up(self) -> Lab:
        for ns in [self.router, *(self.host(k) for k in range(self.n_clients + 1))]:
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        rt = self.router
        _ip("netns", "exec", rt, "sysctl", "-qw", "net.ipv4.ip_forward=1")
        for k in range(self.n_clients + 1):
            h = self.host(k)
            _ip("link", "add", "eth0", "netns", h, "type", "veth", "peer", "name", f"r{k}", "netns", rt)
            _ip("-n", h, "addr", "add", f"{host_ip(k)}/24", "dev", "eth0")
            _ip("-n", rt, "addr", "add", f"{router_ip(k)}/24", "dev", f"r{k}")
            _ip("-n", h, "link", "set", "eth0", "up")
            _ip("-n", rt, "link", "set", f"r{k}", "up")
            _ip("-n", h, "route", "add", "default", "via", router_ip(k))
        return self

    # -- processes --------------------------------------------------------------------------
    def spawn(self, k: int, argv: Sequence[str], out: Path, err: Path, cwd: Path,
              env: dict[str, str]) -> subprocess.Popen[bytes]:
        """``argv`` on host ``k`` (``ip netns exec`` execs it: the Popen's pid is the process)."""
        with out.open("ab") as o, err.open("ab") as e:
            p = subprocess.Popen(["ip", "netns", "exec", self.host(k), *argv], stdout=o, stderr=e,
                                 cwd=cwd, env=env)
        self.procs.append(p)
        return p

    def relay(self, k: int, port: int, target: tuple[str, int]) -> Relay:
        """A relay listening on the router's address on host ``k``'s link."""
        r = Relay(self.router, (router_ip(k), port), target)
        self.relays.append(r)
        return r.start()

    # -- faults -----------------------------------------------------------------------------
    def cut(self, k: int) -> None:
        _ip("-n", self.router, "link", "set", f"r{k}", "down")

    def restore(self, k: int) -> None:
        _ip("-n", self.router, "link", "set", f"r{k}", "up")

    def blackhole(self, k: int, on: bool = True) -> None:
        for i, sel in enumerate(("from", "to")):
            pref = str(1000 + 10 * k + i)
            if on:
                _ip("-n", self.router, "rule", "add", sel, host_ip(k), "blackhole", "pref", pref)
            else:
                _ip("-n", self.router, "rule", "del", "pref", pref, check=False)

    def rule(self, *selector_and_action: str) -> None:
        """A policy rule in the router, e.g. ``rule("from", host_ip(1), "unreachable")`` (the
        router answers that host's packets with ICMP host unreachable)."""
        self.pref += 1
        _ip("-n", self.router, "rule", "add", *selector_and_action, "pref", str(self.pref))

    def reset(self, k: int) -> str:
        """Abort the server's TCP connections to host ``k`` (kernel SOCK_DESTROY); returns ss output."""
        res = subprocess.run(["ip", "netns", "exec", self.host(0), "ss", "-tnK", "dst", host_ip(k)],
                             capture_output=True, text=True, timeout=30, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"ss -K: {res.stderr.strip()}")
        return res.stdout

    # -- teardown ---------------------------------------------------------------------------
    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=10)
        for r in self.relays:
            r.stop()
        for ns in reversed(self.made):
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:  # only processes inside our own namespaces
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            _ip("netns", "del", ns, check=False)
        self.made.clear()


# ---------------------------------------------------------------------------------------------
# The userspace relay.

@dataclass
class _Conn:
    client: socket.socket
    server: socket.socket
    up: bytearray = field(default_factory=bytearray)
    """Everything the client sent (the test looks for nonces in it)."""
    burst: int = 0
    trapped: bool = False


class Relay:
    """TCP relay in a namespace: pass, fixed latency per direction, and one swallowed reply.

    ``delay_s``: every chunk read is written to the other side ``delay_s`` later, in order (both
    directions, so a round trip gains 2 * delay_s). :meth:`trap_next_push`: the next time the
    client sends at least ``min_bytes`` before any answer (a PushUpdate carrying an update, not a
    heartbeat), that request is forwarded, the answer is swallowed, and after ``hold_s`` the
    client's connection is reset (RST) and the server's closed.
    """

    def __init__(self, ns: str, listen: tuple[str, int], target: tuple[str, int]) -> None:
        self.ns, self.listen, self.target = ns, listen, target
        self.delay_s = 0.0
        self.conns: list[_Conn] = []
        self.trap_bytes: int | None = None
        self.hold_s = 0.5
        self.sprung: list[float] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="relay", daemon=True)

    def start(self) -> Relay:
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def trap_next_push(self, min_bytes: int, hold_s: float = 0.5) -> None:
        with self._lock:
            self.trap_bytes, self.hold_s = min_bytes, hold_s

    def sent_by_client(self) -> list[bytes]:
        with self._lock:
            return [bytes(c.up) for c in self.conns]

    def _serve(self) -> None:
        try:
            with in_netns(self.ns):
                lsock = socket.create_server(self.listen, reuse_port=False)
                lsock.settimeout(0.1)
                self._ready.set()
                while not self._stop.is_set():
                    try:
                        cs, _ = lsock.accept()
                    except TimeoutError:
                        continue
                    try:
                        ss = socket.create_connection(self.target, timeout=5)
                    except OSError:
                        cs.close()
                        continue
                    conn = _Conn(cs, ss)
                    with self._lock:
                        self.conns.append(conn)
                    threading.Thread(target=self._pump, args=(conn,), daemon=True).start()
                lsock.close()
        except BaseException as e:  # reported by start()
            self._error = e
            self._ready.set()

    def _pump(self, c: _Conn) -> None:
        sel = selectors.DefaultSelector()
        sel.register(c.client, selectors.EVENT_READ, "up")
        sel.register(c.server, selectors.EVENT_READ, "down")
        pending: list[tuple[float, str, bytes]] = []
        try:
            while not self._stop.is_set():
                timeout = 0.05 if not pending else max(0.0, min(0.05, pending[0][0] - time.monotonic()))
                for key, _ in sel.select(timeout):
                    data = key.fileobj.recv(65536)  # type: ignore[union-attr]
                    if not data:
                        return
                    pending.append((time.monotonic() + self.delay_s, key.data, data))
                now = time.monotonic()
                while pending and pending[0][0] <= now:
                    _, way, data = pending.pop(0)
                    if way == "up":
                        sprung = False
                        with self._lock:
                            c.up += data
                            c.burst += len(data)
                            if self.trap_bytes is not None and not c.trapped and c.burst >= self.trap_bytes:
                                self.trap_bytes, c.trapped, sprung = None, True, True
                                self.sprung.append(time.time())
                        c.server.sendall(data)
                        if sprung:
                            threading.Timer(self.hold_s, self._abort, args=(c,)).start()
                    elif not c.trapped:
                        c.burst = 0
                        c.client.sendall(data)
        except (OSError, ValueError):
            return
        finally:
            sel.close()
            if not c.trapped:
                c.client.close()
                c.server.close()

    @staticmethod
    def _abort(c: _Conn) -> None:
        with contextlib.suppress(OSError):
            c.client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
            c.client.close()
        with contextlib.suppress(OSError):
            c.server.close()


class Net:
    """Server and clients of one test in the namespaces of a :class:`Lab`."""

    server_ip = SERVER_IP
    port = 50051
    host_ip = staticmethod(host_ip)
    router_ip = staticmethod(router_ip)

    def __init__(self, lab: Lab, tmp: Path, shards: Sequence[Path],
                 wait_for: Callable[[Callable[[], Any], float, str], Any]) -> None:
        self.lab, self.tmp, self.shards, self.wait_for = lab, tmp, list(shards), wait_for
        self.run_dir = tmp / "run"
        self.run_dir.mkdir()
        env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
        self.env = {**env, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}

    def server(self, flags: Sequence[str]) -> subprocess.Popen[bytes]:
        p = self.lab.spawn(0, [sys.executable, "-m", "fmlirl.server.main", "--insecure", "--host",
                               SERVER_IP, "--port", str(self.port), "--run-dir", str(self.run_dir),
                               "--log-level", "debug", *flags],
                           self.tmp / "server.out", self.tmp / "server.err", self.tmp, self.env)
        self.wait_for(lambda: (self.run_dir / "port").is_file() or p.poll() is not None, 60, "server")
        assert p.poll() is None, self.log("server")
        return p

    def client(self, i: int, target: str = f"{SERVER_IP}:50051", give_up_s: float = 60,
               name: str | None = None) -> subprocess.Popen[bytes]:
        name = name or f"client{i}"
        return self.lab.spawn(i + 1, [sys.executable, "-m", "fmlirl.client.main", "--insecure",
                                      "--data", str(self.shards[i]), "--server", target, "--index",
                                      str(i), "--client-id", f"client{i}", "--give-up-s",
                                      str(give_up_s)],
                              self.tmp / f"{name}.out", self.tmp / f"{name}.err", self.tmp, self.env)

    def log(self, name: str, tail: int | None = 3000) -> str:
        path = self.tmp / f"{name}.err"
        text = path.read_text() if path.is_file() else ""
        return text if tail is None else text[-tail:]

    def events(self, name: str = "server", event: str | None = None) -> list[dict[str, Any]]:
        out = []
        for line in self.log(name, tail=None).splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict) and (event is None or e.get("event") == event):
                out.append(e)
        return out

    def opened(self) -> list[dict[str, Any]]:
        return self.events("server", "round open")

    def counted(self, index: int) -> list[dict[str, Any]]:
        return [e for e in self.events("server", "update counted") if e["index"] == index]

    def heartbeats(self, client_id: str) -> list[dict[str, Any]]:
        return [e for e in self.events("server", "heartbeat") if e.get("client_id") == client_id]

    def state(self) -> RunState | None:
        """The server's last checkpoint (None before the first)."""
        return read_state(self.run_dir)

    def rows(self) -> list[dict[str, Any]]:
        path = self.run_dir / "metrics.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines()]

    def wait_all(self, procs: Sequence[subprocess.Popen[bytes]], timeout_s: float) -> list[int]:
        end = time.monotonic() + timeout_s
        codes = []
        for p in procs:
            try:
                codes.append(p.wait(timeout=max(0.1, end - time.monotonic())))
            except subprocess.TimeoutExpired:
                codes.append(-999)
        return codes

    def dump(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n, 2000)}" for n in ("server", "client0", "client1",
                                                                  "client2"))


@pytest.fixture
def net(tmp_path: Path, bundled: Callable[[str], list[Path]],
        wait_for: Callable[[Callable[[], Any], float, str], Any]) -> Iterator[Net]:
    """Three client hosts and a server host behind a router, torn down with every process."""
    why = probe()
    if why is not None:
        pytest.skip(f"cannot create network namespaces here: {why}")
    lab = Lab(3)
    try:
        lab.up()
        yield Net(lab, tmp_path, bundled(GRIDWORLD_ID), wait_for)
    finally:
        lab.close()
        left = [ns for ns in our_namespaces() if lab.tag in ns]
        assert not left, f"namespaces left behind: {left}"
