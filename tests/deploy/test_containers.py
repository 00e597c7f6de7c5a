"""The deployment for real: the image built by a Docker engine from deploy/Dockerfile, the
repository's docker-compose.yml run with a test override, and container faults survived.

The override puts every container on the host's network (``network_mode: host``: all traffic
on loopback, never a bridge or another private-range address), moves the server to a free port
on 127.0.0.1, keeps the credentials in the test's temporary directory, and makes every root
filesystem read-only (a tmpfs /tmp only, as deploy/k8s declares); the runs live on the compose
file's named volume, as deployed. ``scripts/run.sh test`` brings up a Docker engine
when none answers (as root), builds a Debian base image with mmdebstrap (no image registry is
reachable here) into ``FMLTEST_BASE_IMAGE`` and fills deploy/wheelhouse/, so the build needs
no network; with ``FMLTEST_REQUIRE_DOCKER=1`` (it sets that) a missing engine fails instead of
skipping.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from fmlirl.server.checkpoint import RunState

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]
SERVICES = ("credentials", "server", "client0", "client1", "client2")
CLIENTS = SERVICES[2:]
RUN_NAME = "fmlirl_Gridworld-v0"


def _answers(cmd: list[str]) -> bool:
    try:
        return subprocess.run(cmd, capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _compose_cli() -> list[str] | None:
    for cli in (["docker-compose"], ["docker", "compose"]):
        if shutil.which(cli[0]) and _answers([*cli, "version"]):
            return cli
    return None


@pytest.fixture(scope="module")
def compose_cli() -> list[str]:
    why = None
    if shutil.which("docker") is None or not _answers(["docker", "info"]):
        why = "no Docker engine answers `docker info` (scripts/run.sh test starts one as root)"
    elif _compose_cli() is None:
        why = "neither `docker-compose` nor `docker compose`"
    if why:
        if os.environ.get("FMLTEST_REQUIRE_DOCKER") == "1":
            pytest.fail(why)
        pytest.skip(why)
    cli = _compose_cli()
    assert cli is not None
    return cli


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def override(base_image: str, port: int | None = None, secrets: Path | None = None,
             server_env: dict[str, str] | None = None) -> str:
    """The test override of docker-compose.yml: the base image to build on, and (for a run)
    host networking, the server on 127.0.0.1:``port``, credentials under ``secrets``."""
    services: dict[str, dict[str, Any]] = {s: {} for s in SERVICES}
    services["credentials"]["build"] = {"args": {"BASE_IMAGE": base_image}}  # the one that builds
    if port is not None and secrets is not None:
        for s in SERVICES:
            services[s]["network_mode"] = "host"
            # As the Kubernetes manifests declare it: a read-only root, a writable /tmp only.
            services[s]["read_only"] = True
            services[s]["tmpfs"] = ["/tmp"]
        services["credentials"]["volumes"] = [f"{secrets}:/secrets"]
        services["server"]["environment"] = {"FMLIRL_HOST": "127.0.0.1", "FMLIRL_PORT": str(port),
                                              **(server_env or {})}
        services["server"]["healthcheck"] = {
            "test": ["CMD", "fml-healthcheck", f"127.0.0.1:{port}", "--credentials", "/secrets"],
            "interval": "1s", "timeout": "5s", "retries": 60, "start_period": "5s"}
        services["server"]["volumes"] = [f"{secrets}/server:/secrets:ro"]
        for i, c in enumerate(CLIENTS):
            services[c]["command"] = ["fml-client", "--data", "/data/shard.npz", "--server",
                                      f"127.0.0.1:{port}", "--client-id", c, "--index", str(i),
                                      "--credentials", "/secrets"]
            services[c]["volumes"] = [f"{secrets}/{c}:/secrets:ro"]
    return json.dumps({"version": "3.8", "services": services}, indent=1)  # JSON is YAML


class Stack:
    """One compose project of the repository's docker-compose.yml plus a test override."""

    def __init__(self, cli: list[str], repo: Path, tmp: Path, base_image: str,
                 env: dict[str, str], server_env: dict[str, str] | None = None) -> None:
        self.repo, self.tmp = repo, tmp
        self.project = f"fmlirl-e2e-{uuid.uuid4().hex[:8]}"
        self.port = _free_port()
        (tmp / "secrets").mkdir()
        path = tmp / "override.yml"
        path.write_text(override(base_image, self.port, tmp / "secrets", server_env))
        self.base = [*cli, "-p", self.project, "-f", str(repo / "docker-compose.yml"), "-f", str(path)]
        self.env = {**{k: v for k, v in os.environ.items() if not k.startswith(("FML_", "FMLIRL_"))},
                    **env}
        rounds, steps = env.get("FML_ROUNDS", "40"), env.get("FML_LOCAL_STEPS", "5")
        self.run_dir = f"/runs/{RUN_NAME}-r{rounds}-t{steps}"

    def compose(self, *args: str, timeout: float = 600,
                check: bool = True) -> subprocess.CompletedProcess[str]:
        res = subprocess.run([*self.base, *args], cwd=self.repo, env=self.env, capture_output=True,
                             text=True, timeout=timeout)
        assert not check or res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        return res

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-a", "-q", service).stdout.split()
        assert len(ids) == 1, (service, ids)
        return ids[0]

    def inspect(self, service: str, fmt: str) -> str:
        return subprocess.run(["docker", "inspect", "-f", fmt, self.container(service)],
                              capture_output=True, text=True, timeout=30, check=True).stdout.strip()

    def logs(self, service: str) -> str:
        res = subprocess.run(["docker", "logs", self.container(service)], capture_output=True,
                             text=True, timeout=60)
        return res.stdout + res.stderr

    def events(self, service: str, event: str) -> list[dict[str, Any]]:
        out = []
        for line in self.logs(service).splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict) and e.get("event") == event:
                out.append(e)
        return out

    def state(self) -> RunState | None:
        """The server's last checkpoint, read inside the running server container."""
        res = subprocess.run(["docker", "exec", self.container("server"), "cat",
                              f"{self.run_dir}/state.json"], capture_output=True, text=True,
                             timeout=30)
        if res.returncode != 0:
            return None  # before the first checkpoint, or while the container restarts
        doc = json.loads(res.stdout)
        from fmlirl.server.checkpoint import ClientEntry

        doc["roster"] = {k: ClientEntry(**v) for k, v in doc["roster"].items()}
        return RunState(**doc)

    def crash(self, service: str) -> None:
        """SIGKILL the container's init process from the host: a crash (as an OOM kill or a
        fault looks), which the restart policy restarts. (`docker kill` would mark the container
        as stopped by hand, and Docker never restarts those.)"""
        os.kill(int(self.inspect(service, "{{.State.Pid}}")), signal.SIGKILL)

    def read(self, path: str) -> str:
        """A file of the run's volume, read by a fresh container of the image."""
        return self.compose("run", "--rm", "--no-deps", "server", "cat", path).stdout

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", timeout=300, check=False)


def wait(cond: Callable[[], Any], timeout_s: float, what: str, stack: Stack) -> Any:
    end = time.monotonic() + timeout_s
    while not (got := cond()):
        if time.monotonic() > end:
            logs = "\n".join(f"--- {s}\n{stack.logs(s)[-1500:]}" for s in SERVICES)
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{logs}")
        time.sleep(0.25)
    return got


@pytest.fixture(scope="module")
def base_image() -> str:
    return os.environ.get("FMLTEST_BASE_IMAGE", "python:3.11-slim")


@pytest.fixture(scope="module")
def built(compose_cli: list[str], repo: Path, base_image: str,
          tmp_path_factory: pytest.TempPathFactory) -> float:
    """The image, built by compose from docker-compose.yml (one service builds it, every other
    runs it); seconds."""
    tmp = tmp_path_factory.mktemp("build")
    (tmp / "override.yml").write_text(override(base_image))
    t0 = time.perf_counter()
    res = subprocess.run([*compose_cli, "-f", str(repo / "docker-compose.yml"), "-f",
                          str(tmp / "override.yml"), "build"], cwd=repo, capture_output=True,
                         text=True, timeout=3600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    seconds = time.perf_counter() - t0
    size = subprocess.run(["docker", "image", "inspect", "-f", "{{.Size}}", "fmlirl:latest"],
                          capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    print(f"image: fmlirl:latest on {base_image}, {int(size) / 1e9:.2f} GB, built in {seconds:.0f} s")
    return seconds


@pytest.fixture
def stack_of(compose_cli: list[str], repo: Path, base_image: str, built: float,
             tmp_path: Path) -> Iterator[Callable[..., Stack]]:
    made: list[Stack] = []

    def make(env: dict[str, str], server_env: dict[str, str] | None = None) -> Stack:
        s = Stack(compose_cli, repo, tmp_path, base_image, env, server_env)
        made.append(s)
        return s

    try:
        yield make
    finally:
        for s in made:
            s.down()


def test_image_runs_as_an_unprivileged_user_without_data(built: float, repo: Path) -> None:
    res = subprocess.run(["docker", "run", "--rm", "--network", "none", "fmlirl:latest", "sh", "-c",
                          "id -u; ls -A /data /runs /app | grep -v -e ':$' -e '^$'; "
                          "find / -xdev -name '*.npz' -path '*/site-packages/fmlirl/*'; "
                          "python -c 'import fmlirl; print(1)'"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    # Nothing in /data, /runs or /app, and no shard of the package's either.
    assert res.stdout.split() == ["10001", "1"], res.stdout
    hist = subprocess.run(["docker", "history", "--no-trunc", "--format", "{{.CreatedBy}}",
                           "fmlirl:latest"], capture_output=True, text=True, timeout=60).stdout
    assert "wheelhouse" not in hist and "secrets" not in hist, "only the deps venv leaves stage 2"


def test_compose_up_end_to_end(stack_of: Callable[..., Stack]) -> None:
    s = stack_of({"FML_ROUNDS": "3", "FML_LOCAL_STEPS": "5"})
    t0 = time.perf_counter()
    up = s.compose("up", "--no-build", timeout=900)  # returns when every container has exited
    print(f"compose up: 3 rounds, credentials to the last exit in {time.perf_counter() - t0:.0f} s")
    for service in SERVICES:
        code, restarts = s.inspect(service, "{{.State.ExitCode}} {{.RestartCount}}").split()
        assert (code, restarts) == ("0", "0"), f"{service}\n{up.stdout[-3000:]}"
    summary = json.loads(s.read(f"{s.run_dir}/summary.json"))
    assert summary["rounds_completed"] == 3 and len(summary["true_return_per_client"]) == 3
    assert None not in summary["true_return_per_client"] and summary["preset"] == "cpu"
    rows = [json.loads(x) for x in s.read(f"{s.run_dir}/metrics.jsonl").splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3] and all(r["updates"] == 3 for r in rows)
    listing = s.compose("run", "--rm", "--no-deps", "server", "ls", s.run_dir).stdout.split()
    assert {"metrics.jsonl", "summary.json", "reward.safetensors", "state.json"} <= set(listing)


def test_container_faults_end_to_end(stack_of: Callable[..., Stack]) -> None:
    """Four faults in one run. (1) Client 2 crashes mid-round: Docker restarts it at once, it
    rejoins with its index and still delivers that round's update. (2) Client 2's container is
    killed (`docker kill`, which Docker never restarts by itself): the round closes at its
    deadline without it; started again, it rejoins and is counted. (3) Client 2's container is
    stopped (`docker stop`: SIGTERM): the client sends Leave and exits 143; started again, it is
    counted. (4) The server crashes:
    Docker restarts it, it resumes from its checkpoint on the volume, and the run ends with
    every round counted once."""
    # Rounds of ~4-5 s (1,500 exact local steps on each of 3 clients, 2 cores), so that a fault
    # seen at the start of client 2's round lands before its update. The deadline must cover a
    # crashed client's restart, imports, rejoin and its whole round: its update came 6.2 s after
    # the crash here, but a CI machine once closed the round at 15 s without it, so it is 40 s,
    # which only fault (2) waits out.
    rounds, deadline_s = 14, 40
    s = stack_of({"FML_ROUNDS": str(rounds), "FML_LOCAL_STEPS": "1500"},
                 {"FMLIRL_ROUND_DEADLINE_S": str(deadline_s), "FMLIRL_FINAL_GRACE_S": "15"})
    s.compose("up", "-d", "--no-build", timeout=600)

    def counted(index: int) -> set[int]:
        return {e["round"] for e in s.events("server", "update counted") if e["index"] == index}

    def client2_training(after: int) -> Callable[[], int | None]:
        def round_started() -> int | None:
            started = [e["round"] for e in s.events("client2", "training") if e["round"] > after]
            return next((r for r in started if r not in counted(2)), None)
        return round_started

    def state() -> RunState:
        st = wait(s.state, 60, "the server's checkpoint", s)
        assert isinstance(st, RunState)
        return st

    # (1) a crash: restarted by the policy, back within the round.
    k1 = wait(client2_training(1), 120, "client 2 training a round", s)
    s.crash("client2")
    t_crash = time.perf_counter()
    restarts = wait(lambda: int(s.inspect("client2", "{{.RestartCount}}")), 60, "client 2 restarted", s)
    wait(lambda: k1 in counted(2) or state().round_done >= k1, deadline_s + 60, f"round {k1} closed", s)
    back_s = time.perf_counter() - t_crash
    # (2) docker kill: stays down; the round closes at its deadline without it.
    k2 = wait(client2_training(k1), 120, "client 2 training a later round", s)
    subprocess.run(["docker", "kill", s.container("client2")], check=True, capture_output=True,
                   timeout=60)
    wait(lambda: state().round_done >= k2, deadline_s + 60, f"round {k2} closed at its deadline", s)
    assert s.inspect("client2", "{{.State.Status}}") == "exited", "docker kill: not restarted"
    subprocess.run(["docker", "start", s.container("client2")], check=True, capture_output=True,
                   timeout=60)
    wait(lambda: any(r > k2 for r in counted(2)), 90, "client 2 counted again", s)
    # (3) docker stop: SIGTERM through the container's init; the client leaves and exits 143.
    k3 = wait(client2_training(max(counted(2))), 120, "client 2 training after its restart", s)
    subprocess.run(["docker", "stop", "-t", "30", s.container("client2")], check=True,
                   capture_output=True, timeout=90)
    stop_code = s.inspect("client2", "{{.State.ExitCode}}")
    assert stop_code == "143", (stop_code, s.logs("client2")[-2000:])
    assert "client2" in {e.get("client_id") for e in s.events("server", "leave")}, "no Leave"
    assert "left the run" in s.logs("client2"), s.logs("client2")[-2000:]
    subprocess.run(["docker", "start", s.container("client2")], check=True, capture_output=True,
                   timeout=60)
    wait(lambda: any(r > k3 for r in counted(2)), 90, "client 2 counted after docker stop", s)
    # (4) the server crashes mid-run.
    killed_after = state().round_done
    assert killed_after < rounds, "the run ended before the server's fault"
    s.crash("server")
    wait(lambda: int(s.inspect("server", "{{.RestartCount}}")) >= 1, 60, "the server restarted", s)
    wait(lambda: all(s.inspect(x, "{{.State.Status}}") == "exited" for x in ("server", *CLIENTS)),
         300, "the run to finish", s)

    for service in SERVICES:
        assert s.inspect(service, "{{.State.ExitCode}}") == "0", (service, s.logs(service)[-2000:])
    resumed = [e["resumed_after"] for e in s.events("server", "listening")]
    assert resumed[0] == 0 and killed_after <= resumed[-1] <= killed_after + 1, resumed
    rows = [json.loads(x) for x in s.read(f"{s.run_dir}/metrics.jsonl").splitlines()]
    assert [r["round"] for r in rows] == list(range(1, rounds + 1)), "every round once, in order"
    assert rows[k1 - 1]["missing"] == [] and rows[k1 - 1]["updates"] == 3, (
        rows[k1 - 1], f"round {k1} closed {back_s:.1f} s after the crash", s.logs("client2")[-3000:])
    assert rows[k2 - 1]["missing"] == [2] and rows[k2 - 1]["updates"] == 2, rows[k2 - 1]
    assert rows[k2 - 1]["round_seconds"] >= deadline_s, "closed at its deadline"
    for r in rows:  # no update counted twice
        trained = [c["client"] for c in r["clients"] if "irl/reward_gap" in c]
        assert len(trained) == len(set(trained)) == r["updates"], r
    summary = json.loads(s.read(f"{s.run_dir}/summary.json"))
    assert summary["rounds_completed"] == rounds and None not in summary["true_return_per_client"]
    assert summary["missing_updates"] == sum(len(r["missing"]) for r in rows) >= 1
    print(f"faults: client 2 crashed in round {k1} (restarted {restarts}x by the policy, its update "
          f"counted {back_s:.1f} s after the crash, the round counted {rows[k1 - 1]['updates']}); "
          f"docker kill in round {k2} (closed "
          f"after {rows[k2 - 1]['round_seconds']:.1f} s with {rows[k2 - 1]['updates']}); docker "
          f"stop in round {k3} (exit {stop_code}, left, counted again); server "
          f"crashed after round {killed_after}, resumed after {resumed[-1]}; {rounds} rounds, "
          f"missing updates {summary['missing_updates']}, run {summary['wall_seconds']:.0f} s")
