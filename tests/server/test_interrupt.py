"""Ctrl-C of fml-client and fml-server (issue 35, item 6): one line each, no traceback; the
interrupted client leaves (the server shows it as left, not training); the interrupted server
keeps its checkpoint and writes what an operator looks at afterwards: status.html and the
learning curve."""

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


def test_ctrl_c_leaves_cleanly_and_the_server_keeps_its_views(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FMLIRL_")}
    env.update(OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    run_dir = tmp_path / "run"
    started: list[subprocess.Popen[bytes]] = []

    def spawn(module: str, name: str, *args: str) -> subprocess.Popen[bytes]:
        with (tmp_path / f"{name}.err").open("wb") as err:
            p = subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.DEVNULL,
                                 stderr=err, env=env, cwd=tmp_path,
                                 preexec_fn=_as_from_a_terminal)
        started.append(p)
        return p

    def log(name: str) -> str:
        return (tmp_path / f"{name}.err").read_text()

    try:
        server = spawn("fmlirl.server.main", "server", "--env", GRID, "--run-dir", str(run_dir),
                       "--port", "0", "--insecure", "--rounds", "200", "--local-steps", "1",
                       "--min-clients", "2", "--metrics-port", "0", "--round-deadline-s", "60")
        _wait(lambda: (run_dir / "port").is_file(), 60, "the server did not start")
        port = (run_dir / "port").read_text().strip()
        clients = [spawn("fmlirl.client.main", f"client{i}", "--data", str(shard), "--server",
                         f"127.0.0.1:{port}", "--client-id", f"client{i}", "--index", str(i),
                         "--insecure")
                   for i, shard in enumerate(bundled_shards(GRID)[:2])]
        _wait(lambda: (st := read_state(run_dir)) is not None and st.round_done >= 2, 120,
              "two rounds done")
        clients[1].send_signal(signal.SIGINT)
        assert clients[1].wait(timeout=30) == 130
        err = log("client1")
        assert "Traceback" not in err and "fml-client: interrupted; left the run" in err, err
        _wait(lambda: _sites(run_dir).get("client1") == "left", 30, "client1 shown as left")
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=30) == 130
        err = log("server")
        assert "Traceback" not in err and "fml-server: interrupted after round" in err, err
        state = read_state(run_dir)
        assert state is not None and not state.finished and state.round_done >= 2
        page = (run_dir / "status.html").read_text()
        assert "client0" in page and "client1" in page
        assert (run_dir / "convergence.png").stat().st_size > 1000
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
