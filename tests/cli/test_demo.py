"""fml demo end to end: a server and 3 client processes over gRPC on localhost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from fmlirl.cli.demo import MARKER, prepare_run_dir
from fmlirl.cli.main import main
from fmlirl.server.checkpoint import read_state
from tests.conftest import _sigint_as_from_a_terminal


@pytest.mark.multiprocess
def test_demo_on_the_gridworld(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "demo"
    assert main(["demo", "--env", "fmlirl/Gridworld-v0", "--rounds", "4", "--local-steps", "2",
                 "--run-dir", str(run_dir), "--timeout-s", "120"]) == 0
    out = capsys.readouterr().out
    assert "| 0 | 0_expert.npz |" in out and "recovered policy's return" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds_completed"] == 4 and len(summary["true_return_per_client"]) == 3
    assert all(r is not None for r in summary["true_return_per_client"])
    for f in ("convergence.png", "demo.md", "metrics.jsonl", "reward.safetensors"):
        assert (run_dir / f).is_file(), f
    assert "(mutual TLS + tokens)" in (run_dir / "server.log").read_text()


def test_demo_deletes_only_a_previous_demo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A run dir holding a user's file is refused, the file kept; an empty one is used; one that
    holds a previous demo (its marker) is replaced."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["demo", "--env", "fmlirl/Gridworld-v0", "--run-dir", str(mine)]) == 2
    assert (mine / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert "nothing was deleted" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    prepare_run_dir(empty)
    (empty / "server.log").write_text("old run")
    prepare_run_dir(empty)  # a previous demo: replaced
    assert sorted(p.name for p in empty.iterdir()) == [MARKER]
    with pytest.raises(ValueError, match="not a directory"):
        prepare_run_dir(mine / "notes.txt")


def _pids_of(run_dir: Path) -> set[int]:
    """The processes whose command line names ``run_dir``: the demo's server and clients."""
    found = set()
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and str(run_dir).encode() in (proc / "cmdline").read_bytes():
                found.add(int(proc.name))
        except OSError:  # it ended while we looked
            pass
    return found


@pytest.mark.multiprocess
@pytest.mark.parametrize(("sig", "status", "how"), [(signal.SIGTERM, 143, "terminated (SIGTERM)"),
                                                    (signal.SIGINT, 130, "interrupted")])
def test_a_stopped_demo_stops_its_server_and_clients_cleanly(
        tmp_path: Path, wait_for: Callable[[Callable[[], Any], float, str], Any],
        sig: signal.Signals, status: int, how: str) -> None:
    """SIGTERM (docker stop, systemd) or Ctrl-C stops the demo's children as they would stop a
    deployment: every client leaves the run, the server writes its final views, none is left
    running. Before, SIGTERM killed only the demo and left them all running."""
    run_dir = tmp_path / "demo"
    demo = subprocess.Popen(
        [sys.executable, "-m", "fmlirl.cli.main", "demo", "--env", "fmlirl/Gridworld-v0",
         "--rounds", "500", "--local-steps", "2", "--run-dir", str(run_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"}, preexec_fn=_sigint_as_from_a_terminal)
    try:
        wait_for(lambda: (s := read_state(run_dir) if (run_dir / "port").exists() else None)
                 is not None and s.round_done >= 1, 120, "the demo's first round")
        children = _pids_of(run_dir) - {demo.pid}
        assert len(children) == 4, children  # the server and 3 clients
        demo.send_signal(sig)
        _, err = demo.communicate(timeout=90)
    finally:
        demo.kill()
        for pid in _pids_of(run_dir):  # what a failed stop left running
            os.kill(pid, signal.SIGKILL)
    assert demo.returncode == status, err
    assert f"fml demo: {how}; stopped the server and its clients" in err.decode()
    assert not _pids_of(run_dir) & children
    for i in range(3):  # each client passed the signal's Leave on, not a kill
        assert "left the run" in (run_dir / f"client{i}.log").read_text(), i
    server_log = (run_dir / "server.log").read_text()
    assert f"fml-server: {how} after round" in server_log
    assert (run_dir / "status.html").is_file()  # its last view (a curve once a round is evaluated)
