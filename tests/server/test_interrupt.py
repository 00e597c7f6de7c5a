"""Ctrl-C and SIGTERM (``docker stop``) of fml-client and fml-server (issue 35, item 6): one line
each, no traceback; the stopped client leaves (the server shows it as left, not training); the
stopped server keeps its checkpoint and writes what an operator looks at afterwards: status.html
and the learning curve. Exit status 130 after Ctrl-C, 143 after SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from fmlirl.common.shards import bundled_shards
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server.checkpoint import read_state

pytestmark = [pytest.mark.multiprocess]


def _wait(cond: object, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < end, what
        time.sleep(0.1)


def _sites(run_dir: Path) -> dict[str, str]:
    port = int((run_dir / "metrics_port").read_text())
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json", timeout=10) as r:
        view = json.loads(r.read())
    return {s["client_id"]: s["state"] for s in view["sites"]}


def _as_from_a_terminal() -> None:
    # A job that a non-interactive shell starts with `&` (CI scripts, nohup ... &) inherits
    # SIGINT ignored, and a Python started so never installs its KeyboardInterrupt handler:
    # the children get Ctrl-C's default disposition, as a terminal's foreground job has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class _Procs:
    """The server and clients a test starts, each with its stderr in a file; all killed at the
    end, whatever happened."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
        self.env.update(OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.started: list[subprocess.Popen[bytes]] = []

    def spawn(self, module: str, name: str, *args: str) -> subprocess.Popen[bytes]:
        with (self.tmp_path / f"{name}.err").open("wb") as err:
            p = subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.DEVNULL,
                                 stderr=err, env=self.env, cwd=self.tmp_path,
                                 preexec_fn=_as_from_a_terminal)
        self.started.append(p)
        return p

    def log(self, name: str) -> str:
        return (self.tmp_path / f"{name}.err").read_text()

    def kill_all(self) -> None:
        for p in self.started:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)


def test_ctrl_c_and_sigterm_leave_cleanly_and_the_server_keeps_its_views(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    procs = _Procs(tmp_path)
    spawn, log = procs.spawn, procs.log
    try:
        server = spawn("fmlirl.server.main", "server", "--env", GRID, "--run-dir", str(run_dir),
                       "--port", "0", "--insecure", "--rounds", "200", "--local-steps", "1",
                       "--min-clients", "2", "--metrics-port", "0", "--round-deadline-s", "60")
        _wait(lambda: (run_dir / "port").is_file(), 60, "the server did not start")
        port = (run_dir / "port").read_text().strip()
        clients = [spawn("fmlirl.client.main", f"client{i}", "--data", str(shard), "--server",
                         f"127.0.0.1:{port}", "--client-id", f"client{i}", "--index", str(i),
                         "--insecure")
                   for i, shard in enumerate(bundled_shards(GRID)[:3])]
        _wait(lambda: (st := read_state(run_dir)) is not None and st.round_done >= 2, 120,
              "two rounds done")
        for i, sig, status, word in ((1, signal.SIGINT, 130, "interrupted"),
                                     (2, signal.SIGTERM, 143, "terminated (SIGTERM)")):
            # two of the three start the rounds: a slow starter may not have joined yet
            _wait(lambda: '"pushed"' in log(f"client{i}"), 120,  # noqa: B023
                  f"client{i} pushed an update")
            clients[i].send_signal(sig)
            assert clients[i].wait(timeout=30) == status
            err = log(f"client{i}")
            assert "Traceback" not in err and f"fml-client: {word}; left the run" in err, err
            _wait(lambda: _sites(run_dir).get(f"client{i}") == "left", 30,  # noqa: B023
                  f"client{i} shown as left")
        server.send_signal(signal.SIGTERM)  # as `docker stop` stops it
        assert server.wait(timeout=30) == 143
        err = log("server")
        assert ("Traceback" not in err
                and "fml-server: terminated (SIGTERM) after round" in err), err
        state = read_state(run_dir)
        assert state is not None and not state.finished and state.round_done >= 2
        page = (run_dir / "status.html").read_text()
        assert all(f"client{i}" in page for i in range(3))
        assert (run_dir / "convergence.png").stat().st_size > 1000
    finally:
        procs.kill_all()


def test_ctrl_c_of_a_server_waiting_for_its_clients_writes_its_page(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    procs = _Procs(tmp_path)
    try:
        server = procs.spawn("fmlirl.server.main", "server", "--env", GRID, "--run-dir",
                             str(run_dir), "--port", "0", "--insecure", "--rounds", "2",
                             "--min-clients", "2", "--metrics-port", "0")
        _wait(lambda: (run_dir / "port").is_file(), 60, "the server did not start")
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=30) == 130
        err = procs.log("server")
        assert "Traceback" not in err and "fml-server: interrupted after round 0" in err, err
        assert "waiting" in (run_dir / "status.html").read_text().lower()
    finally:
        procs.kill_all()
