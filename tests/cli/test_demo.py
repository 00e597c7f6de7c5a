"""fml demo end to end: a server and 3 client processes over gRPC on localhost."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fmlirl.cli.demo import MARKER, prepare_run_dir
from fmlirl.cli.main import main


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
