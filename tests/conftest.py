"""Shared fixtures: single-threaded torch, the repository, the bundled shards, a local cluster.

The tests mirror the package (``tests/irl``, ``tests/common``, ``tests/server``,
``tests/client``, ``tests/bench``, ``tests/cli``, ``tests/deploy``; ``test_layering.py``
checks the whole package). No test module imports another: what several share is a fixture
here or in a directory's own ``conftest.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import torch

from fmlirl.common.credentials import init_deployment
from fmlirl.common.logs import configure_logging
from fmlirl.common.shards import bundled_shards

TESTS = Path(__file__).resolve().parent

SLOW: dict[str, tuple[str, ...]] = {
    "bench/test_load.py": ("test_bench_load_small", "test_call_cost"),
    "bench/test_paper.py": ("test_ray_executor_writes_the_local_executors_cells",
                            "test_quick_tier_writes_every_report",
                            "test_cells_record_commit_command_seeds_and_counted_env_steps",
                            "test_rerun_does_no_work_and_redoes_a_partial_cell",
                            "test_extra_methods_run_as_a_variant_with_their_own_table_column"),
    "bench/test_device_check.py": (),
    "bench/test_paper_reports.py": (),
    "bench/test_privacy.py": ("test_cells_cost_dropout_and_section",),
    "bench/test_sac_speed.py": ("test_sac_speed_smoke",),
    "bench/test_theorem1.py": ("test_command_writes_the_report_and_resumes",
                               "test_gradient_norm_falls_with_m_at_sigma_one_half"),
    "cli/test_demo.py": (),
    "client/test_network_equivalence.py": (),
    "irl/test_baselines.py": ("test_bc_beats_random_on_the_expert_shard",),
    "irl/test_batched.py": ("test_lockstep_federation_equals_clients_one_by_one",),
    "irl/test_continuous_learns.py": (),
    "irl/test_dp.py": ("test_the_accountant_is_dp_accountings_and_the_gaussian_mechanisms",),
    "server/test_faults.py": ("test_server_killed_and_resumed",
                              "test_client_killed_mid_round_then_rejoins"),
    "server/test_interrupt.py": (),
    "server/test_fuzz.py": (
        "test_coordinator_refuses_or_counts_and_global_model_changes_only_by_valid_updates",),
    "server/test_ops.py": ("test_live_server_metrics_status_page_and_tensorboard",),
    "server/test_secure_aggregation.py": ("test_ten_clients_three_dropped",
                                          "test_hostile_steps_are_refused_and_the_round_stays_correct"),
}
"""Test module (under tests/) -> its slow tests, () for all of it: the tests of 5 s or more on 2
busy cores (``pytest --durations=0``), marked ``slow`` here beside those marked so in place, so
that ``bash scripts/run.sh test --quick`` (``-m "not slow"``) leaves them out. A new test is
quick until it is listed here; CI runs everything."""


@pytest.hookimpl(tryfirst=True)  # before -m deselects
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the tests :data:`SLOW` names ``slow``; a name there that is no test is an error."""
    for rel in SLOW:
        if not (TESTS / rel).is_file():
            raise pytest.UsageError(f"tests/conftest.py SLOW names tests/{rel}, which does not exist")
    checked: set[str] = set()
    for item in items:
        rel = item.path.relative_to(TESTS).as_posix() if item.path.is_relative_to(TESTS) else ""
        names = SLOW.get(rel)
        if names is None:
            continue
        if rel not in checked and isinstance(item, pytest.Function):
            checked.add(rel)
            missing = [n for n in names if not hasattr(item.module, n)]
            if missing:
                raise pytest.UsageError(f"tests/conftest.py SLOW names {missing} in tests/{rel}, "
                                        "which has no such test")
        if not names or getattr(item, "originalname", item.name) in names:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True, scope="session")
def _single_thread_and_logging() -> None:
    """One torch thread; in-process servers and clients log JSON to stderr, as deployed."""
    torch.set_num_threads(1)
    configure_logging("info", json=True)


@pytest.fixture(scope="session")
def repo() -> Path:
    """The repository checkout the tests run from."""
    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def bundled() -> Callable[[str], list[Path]]:
    """``bundled(env_id)``: the env's bundled shards (3 levels, best first)."""
    def shards(env_id: str) -> list[Path]:
        paths = bundled_shards(env_id)
        assert len(paths) == 3, f"expected 3 bundled shards for {env_id}, found {paths}"
        return paths

    return shards


def process_env() -> dict[str, str]:
    """The environment of a spawned server or client: no FMLIRL_* settings leak in, one thread."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
    return {**env, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _sigint_as_from_a_terminal() -> None:
    # A job that a non-interactive shell starts with `&` (CI scripts, nohup ... &) inherits
    # SIGINT ignored, and a Python started so never installs its KeyboardInterrupt handler:
    # spawned processes get Ctrl-C's default disposition, as a terminal's foreground job has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


SERVER = ("-m", "fmlirl.server.main")


class Cluster:
    """``fml-server`` and ``fml-client`` processes of one test, on localhost with the deployed
    security (mutual TLS, a token per client); every process is killed when the test ends."""

    def __init__(self, tmp: Path, clients: int = 3) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []
        self.started_at: dict[str, int] = {}
        """Where each name's last start begins in its ``.err`` log."""
        self.env = process_env()
        self.creds = tmp / "credentials"
        init_deployment(self.creds, [f"client{i}" for i in range(clients)], ["127.0.0.1"])

    def _spawn(self, args: Sequence[str], name: str) -> subprocess.Popen[bytes]:
        """``python ARGS``; stdout and stderr appended to ``NAME.out`` and ``NAME.err``."""
        err_path = self.tmp / f"{name}.err"
        self.started_at[name] = err_path.stat().st_size if err_path.is_file() else 0
        with (self.tmp / f"{name}.out").open("ab") as out, err_path.open("ab") as err:
            p = subprocess.Popen([sys.executable, *args], stdout=out, stderr=err, env=self.env,
                                 cwd=self.tmp, preexec_fn=_sigint_as_from_a_terminal)
        self.procs.append(p)
        return p

    def server(self, run_dir: Path, flags: Sequence[str], port: int = 0, timeout_s: float = 30,
               head: Sequence[str] = SERVER, exit_ok: bool = False) -> tuple[subprocess.Popen[bytes], int]:
        """Start ``fml-server`` on ``run_dir`` (``head``: what runs it, e.g. a ``-c`` wrapper);
        wait until it listens; (process, port). With ``exit_ok`` a server that exits before it
        listens is returned too (with ``port``), for the caller to judge."""
        (run_dir / "port").unlink(missing_ok=True)
        p = self._spawn([*head, "--run-dir", str(run_dir), "--port", str(port),
                         "--credentials-dir", str(self.creds / "server"), *flags], "server")
        end = time.monotonic() + timeout_s
        while not (run_dir / "port").is_file():
            if p.poll() is not None:
                assert exit_ok, self.log("server")
                return p, port
            assert time.monotonic() < end, "server did not start"
            time.sleep(0.05)
        return p, int((run_dir / "port").read_text())

    def client(self, shard: Path, port: int, index: int, name: str | None = None,
               seed: int | None = None) -> subprocess.Popen[bytes]:
        """Start ``fml-client`` ``client{index}`` on ``shard``."""
        extra = [] if seed is None else ["--seed", str(seed)]
        return self._spawn(["-m", "fmlirl.client.main", "--data", str(shard), "--server",
                            f"127.0.0.1:{port}", "--index", str(index), "--client-id",
                            f"client{index}", "--credentials", str(self.creds / f"client{index}"),
                            "--give-up-s", "60", *extra], name or f"client{index}")

    def run(self, env_id: str, shards: Sequence[Path], flags: Sequence[str], timeout_s: float = 60,
            seed: int = 0) -> Path:
        """One whole networked run, one client per shard; returns its run directory."""
        run_dir = self.tmp / "run"
        run_dir.mkdir()
        server, port = self.server(run_dir, ["--env", env_id, "--min-clients", str(len(shards)),
                                             "--seed", str(seed), "--final-grace-s", "20", *flags])
        clients = [self.client(s, port, i, seed=seed) for i, s in enumerate(shards)]
        codes = self.wait_all([*clients, server], timeout_s)
        names = ["server", *(f"client{i}" for i in range(len(shards)))]
        assert codes == [0] * (len(shards) + 1), "\n".join(self.log(n) for n in names)
        return run_dir

    def log(self, name: str, tail: int | None = 3000, last_start: bool = False) -> str:
        """A process's stderr: its last ``tail`` characters (for failure messages), or all; with
        ``last_start``, only what its last start wrote."""
        path = self.tmp / f"{name}.err"
        data = path.read_bytes() if path.is_file() else b""
        text = data[self.started_at.get(name, 0) if last_start else 0:].decode(errors="replace")
        return text if tail is None else text[-tail:]

    def wait_all(self, procs: Sequence[subprocess.Popen[bytes]], timeout_s: float) -> list[int]:
        end = time.monotonic() + timeout_s
        return [p.wait(timeout=max(0.1, end - time.monotonic())) for p in procs]

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait(timeout=10)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    """A :class:`Cluster` in the test's temporary directory."""
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.kill_all()


def poll_until(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """``cond()``'s first truthy value, polled every 50 ms; fails after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while not (got := cond()):
        assert time.monotonic() < end, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(0.05)
    return got


@pytest.fixture(scope="session")
def wait_for() -> Callable[[Callable[[], Any], float, str], Any]:
    """``wait_for(cond, timeout_s, what)``: poll ``cond`` until it holds (tests never sleep)."""
    return poll_until


@pytest.fixture(scope="session")
def read_rows() -> Callable[[Path], list[dict[str, Any]]]:
    """``read_rows(run_dir)``: the rows of a run's metrics.jsonl."""
    def rows(run_dir: Path) -> list[dict[str, Any]]:
        return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]

    return rows
