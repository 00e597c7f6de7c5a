"""Ctrl-C and SIGTERM (``docker stop``) of fml-client and fml-server (issue 35, item 6): one line
each, no traceback; the stopped client leaves (the server shows it as left, not training); the
stopped server keeps its checkpoint and writes what an operator looks at afterwards: status.html
and the learning curve. Exit status 130 after Ctrl-C, 143 after SIGTERM."""

from __future__ import annotations

import json
import signal
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from fmlirl.common.shards import bundled_shards
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server.checkpoint import read_state

if TYPE_CHECKING:
    from tests.conftest import Cluster

Wait = Callable[[Callable[[], Any], float, str], Any]

pytestmark = [pytest.mark.multiprocess]


def _sites(run_dir: Path) -> dict[str, str]:
    port = int((run_dir / "metrics_port").read_text())
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json", timeout=10) as r:
        view = json.loads(r.read())
    return {s["client_id"]: s["state"] for s in view["sites"]}


def test_ctrl_c_and_sigterm_leave_cleanly_and_the_server_keeps_its_views(
        tmp_path: Path, cluster: Cluster, wait_for: Wait) -> None:
    run_dir = tmp_path / "run"

    def log(name: str) -> str:
        return cluster.log(name, tail=None)

    server, port = cluster.server(run_dir, ["--env", GRID, "--rounds", "200", "--local-steps", "1",
                                            "--min-clients", "2", "--metrics-port", "0",
                                            "--round-deadline-s", "60"], timeout_s=60)
    clients = [cluster.client(shard, port, i) for i, shard in enumerate(bundled_shards(GRID)[:3])]
    wait_for(lambda: (st := read_state(run_dir)) is not None and st.round_done >= 2, 120,
          "two rounds done")
    for i, sig, status, word in ((1, signal.SIGINT, 130, "interrupted"),
                                 (2, signal.SIGTERM, 143, "terminated (SIGTERM)")):
        # two of the three start the rounds: a slow starter may not have joined yet
        wait_for(lambda: '"pushed"' in log(f"client{i}"), 120,  # noqa: B023
              f"client{i} pushed an update")
        clients[i].send_signal(sig)
        assert clients[i].wait(timeout=30) == status
        err = log(f"client{i}")
        assert "Traceback" not in err and f"fml-client: {word}; left the run" in err, err
        wait_for(lambda: _sites(run_dir).get(f"client{i}") == "left", 30,  # noqa: B023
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


def test_ctrl_c_of_a_server_waiting_for_its_clients_writes_its_page(
        tmp_path: Path, cluster: Cluster) -> None:
    run_dir = tmp_path / "run"
    server, _ = cluster.server(run_dir, ["--env", GRID, "--rounds", "2", "--min-clients", "2",
                                         "--metrics-port", "0"], timeout_s=60)
    server.send_signal(signal.SIGINT)
    assert server.wait(timeout=30) == 130
    err = cluster.log("server", tail=None)
    assert "Traceback" not in err and "fml-server: interrupted after round 0" in err, err
    assert "waiting" in (run_dir / "status.html").read_text().lower()
