"""Soak: fml-server and 3 fml-client processes SIGKILLed at random points and restarted.

``test_soak_random_kills`` runs many short gridworld rounds while a seeded schedule kills the
server or a client and starts it again (the server resumes from its run dir, a client rejoins with
the same ``--client-id``/``--index``). It checks that the run finishes, that metrics.jsonl holds
every round once and in order with no client counted twice, that ``round_done`` never goes
backwards, and that the checkpoint loads every time it is looked at.

``test_server_killed_inside_checkpoint_writes`` makes the server die (``os._exit``) at chosen
points inside ``save_checkpoint`` (half-written temporary files included), through a ``python -c``
wrapper that patches the writers and then calls ``fmlirl.server.main.main``: each restart must
resume from the last complete checkpoint and the run must finish with no temporary file left.
"""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch

import fmlirl.server.checkpoint as ck
from fmlirl.common.shards import bundled_shards
from fmlirl.common.wire import PROTOCOL_VERSION, chunk_groups
from fmlirl.irl.factory import space_spec
from fmlirl.irl.mdp import GRIDWORLD_ID as GRID
from fmlirl.server import coordinator
from fmlirl.server.checkpoint import STATE_FILE, load_checkpoint
from fmlirl.server.coordinator import Coordinator
from fmlirl.server.main import main as server_main
from fmlirl.server.settings import ServerSettings
from tests.conftest import SERVER, Cluster

SHARDS = bundled_shards(GRID)
pytestmark = pytest.mark.multiprocess

# Patches save_checkpoint's writers so that the server dies at one point of one round's checkpoint:
#   tensors-half  halfway through the safetensors temporary file
#   before-state  after the safetensors file, before state.json is written
#   state-half    halfway through state.json's temporary file
#   after-state   after state.json is replaced, before the old safetensors file is removed
WRAPPER = r"""
import json, os, sys, tempfile
from pathlib import Path
from safetensors.torch import save as st_save
import fmlirl.common.tensors as tensors_mod
import fmlirl.server.checkpoint as ck
from fmlirl.server.main import main

mode, die_at = sys.argv[1], int(sys.argv[2])
real_save_file, real_write_atomic = tensors_mod.save_file, ck.write_atomic

def save_file(tensors, filename, metadata=None):
    if mode == "tensors-half" and f".global-r{die_at:04d}.safetensors." in str(filename):
        data = st_save(tensors, metadata=metadata)
        with open(filename, "wb") as f:
            f.write(data[: len(data) // 2])
        os._exit(9)
    return real_save_file(tensors, filename, metadata=metadata)

def write_atomic(path, text):
    if path.name == "state.json" and json.loads(text)["round_done"] == die_at:
        if mode == "before-state":
            os._exit(9)
        if mode == "state-half":
            fd, _ = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            os.write(fd, text[: len(text) // 2].encode())
            os._exit(9)
        if mode == "after-state":
            real_write_atomic(path, text)
            os._exit(9)
    return real_write_atomic(path, text)

tensors_mod.save_file, ck.write_atomic = save_file, write_atomic
sys.exit(main(sys.argv[3:]))
"""


class Soak(Cluster):
    """The processes of one soak test in ``tmp`` (a :class:`Cluster`: mutual TLS, all killed on
    exit): a server on one run directory that is killed and started again on the same port, and
    the 3 gridworld clients."""

    def __init__(self, tmp: Path, server_flags: Sequence[str]) -> None:
        super().__init__(tmp)
        self.run_dir = tmp / "run"
        self.run_dir.mkdir()
        self.server_flags = ["--env", GRID, *server_flags]
        self.port = 0

    def start_server(self, wrap: tuple[str, int] | None = None) -> subprocess.Popen[bytes]:
        """Start fml-server (or the dying wrapper) on the run's port; wait until it listens."""
        head = ("-c", WRAPPER, wrap[0], str(wrap[1])) if wrap else SERVER
        p, self.port = self.server(self.run_dir, self.server_flags, self.port, 60, head, exit_ok=True)
        if p.poll() is not None:  # killed after it had finished: the restart only says so
            loaded = load_checkpoint(self.run_dir)
            assert p.returncode == 0 and loaded is not None and loaded[0].finished, self.log("server")
        return p

    def wait_resumed(self, after: int, timeout_s: float = 30) -> None:
        """Wait until the last server start has logged that it resumed after round ``after``."""
        pattern = re.compile(rf'"resumed_after": {after}[,}}]')
        end = time.monotonic() + timeout_s
        while not pattern.search(self.log("server", tail=None, last_start=True)):
            assert time.monotonic() < end, f"no resume after round {after}\n" + self.log("server")
            time.sleep(0.05)

    def start_client(self, i: int) -> subprocess.Popen[bytes]:
        return self.client(SHARDS[i], self.port, i)


@contextmanager
def procs(tmp: Path, server_flags: Sequence[str]) -> Iterator[Soak]:
    ps = Soak(tmp, server_flags)
    try:
        yield ps
    finally:
        ps.kill_all()


def check_checkpoint(run_dir: Path) -> int:
    """round_done of the checkpoint on disk (0 before the first), after checking that it loads.

    A load can race with the server's next checkpoint (which removes the safetensors file the old
    state.json named, or replaces state.json between our read and the loader's); it is retried
    when state.json changed meanwhile, and a failure with an unchanged state.json is a corrupt
    checkpoint.
    """
    path = run_dir / STATE_FILE
    for _ in range(20):
        try:
            before = path.read_bytes()
        except FileNotFoundError:
            return 0
        try:
            loaded = load_checkpoint(run_dir)
        except Exception as e:
            if path.read_bytes() != before:
                continue
            raise AssertionError(f"the checkpoint does not load: {type(e).__name__}: {e}") from None
        if path.read_bytes() != before:
            continue  # a newer checkpoint landed between the two reads; compare like with like
        assert loaded is not None
        state, groups, _ = loaded
        doc = json.loads(before)
        assert doc["global_file"] == f"global-r{state.round_done:04d}.safetensors"
        if state.round_done >= 1:
            assert set(groups) == {"reward", "critic"}, groups.keys()
            assert all(bool(torch.isfinite(t).all()) for ts in groups.values() for t in ts.values())
        assert len(set(state.nonces)) == len(state.nonces)
        return state.round_done
    raise AssertionError("state.json kept changing while it was read")


def check_history(run_dir: Path, rounds: int, local_steps: int) -> list[dict[str, Any]]:
    """metrics.jsonl: rounds 1..M once each, in order, every update counted once."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == list(range(1, rounds + 1))
    for r in rows:
        trained = [c["client"] for c in r["clients"] if "irl/reward_gap" in c]
        assert len(trained) == len(set(trained)) == r["updates"], r
        assert len({c["client"] for c in r["clients"]}) == len(r["clients"]), r
        assert sorted(trained + r["missing"]) == sorted(r["selected"]), r
        assert set(r["selected"]) <= {0, 1, 2} and r["local_steps_done"] == r["round"] * local_steps
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds_completed"] == rounds and summary["clients"] == 3
    return rows


ROUNDS, LOCAL_STEPS = 30, 40


@pytest.mark.slow
def test_soak_random_kills(tmp_path: Path) -> None:
    rng = random.Random(20261213)
    # 6 kills at distinct rounds, never in the last rounds (a client restarted after the server
    # finished and exited would retry until it gives up).
    at = sorted(rng.sample(range(2, ROUNDS - 10), 6))
    victims: list[str | int] = ["server", "server", 0, 1, 2, rng.choice([0, 1, 2])]
    rng.shuffle(victims)
    schedule = [(r, rng.uniform(0.0, 0.25), v) for r, v in zip(at, victims, strict=True)]
    flags = ["--rounds", str(ROUNDS), "--local-steps", str(LOCAL_STEPS), "--min-clients", "3",
             "--round-deadline-s", "30", "--final-grace-s", "20"]
    seen: list[int] = []
    kills: list[tuple[int, str | int]] = []
    with procs(tmp_path, flags) as ps:
        server = ps.start_server()
        clients = [ps.start_client(i) for i in range(3)]
        end = time.monotonic() + 150
        while server.poll() is None:
            assert time.monotonic() < end, "the run did not finish\n" + ps.log("server")
            done = check_checkpoint(ps.run_dir)
            assert not seen or done >= seen[-1], f"round_done went back from {seen[-1]} to {done}"
            seen.append(done)
            if schedule and done >= schedule[0][0]:
                _, delay, victim = schedule.pop(0)
                time.sleep(delay)  # a random point inside the round, not a synchronisation
                if victim == "server":
                    server.send_signal(signal.SIGKILL)
                    server.wait(timeout=10)
                    seen.append(check_checkpoint(ps.run_dir))
                    assert seen[-1] >= seen[-2]
                    server = ps.start_server()
                    if server.poll() is None:
                        ps.wait_resumed(seen[-1])  # from the checkpoint it was killed after
                else:
                    assert isinstance(victim, int)
                    clients[victim].send_signal(signal.SIGKILL)
                    clients[victim].wait(timeout=10)
                    clients[victim] = ps.start_client(victim)
                kills.append((done, victim))
            time.sleep(0.05)
        assert server.returncode == 0, ps.log("server")
        for i, c in enumerate(clients):
            assert c.wait(timeout=30) == 0, ps.log(f"client{i}")
    assert len(kills) == 6 and not schedule, kills
    assert check_checkpoint(ps.run_dir) == ROUNDS
    rows = check_history(ps.run_dir, ROUNDS, LOCAL_STEPS)
    loaded = load_checkpoint(ps.run_dir)
    assert loaded is not None  # every counted update of a kept round has its nonce, once
    assert len(loaded[0].nonces) == sum(r["updates"] for r in rows)
    assert not list(ps.run_dir.glob(".*.tmp"))


WRITE_DEATHS = [("tensors-half", 2), ("before-state", 4), ("state-half", 6), ("after-state", 8)]


@pytest.mark.slow
def test_server_killed_inside_checkpoint_writes(tmp_path: Path) -> None:
    rounds = 10
    flags = ["--rounds", str(rounds), "--local-steps", "2", "--min-clients", "3",
             "--round-deadline-s", "30", "--final-grace-s", "20"]
    with procs(tmp_path, flags) as ps:
        server = ps.start_server(WRITE_DEATHS[0])
        clients = [ps.start_client(i) for i in range(3)]
        for k, (mode, die_at) in enumerate(WRITE_DEATHS):
            assert server.wait(timeout=60) == 9, f"{mode}: " + ps.log("server")
            done = check_checkpoint(ps.run_dir)
            # The round whose checkpoint was cut short is lost unless state.json made it.
            assert done == (die_at if mode == "after-state" else die_at - 1), (mode, done)
            temps = sorted(p.name for p in ps.run_dir.glob(".*.tmp"))
            if mode.endswith("-half"):
                assert temps, f"{mode}: the half-written temporary file is missing"
            if mode == "after-state":  # the previous round's file is still there, unreferenced
                assert (ps.run_dir / f"global-r{die_at - 1:04d}.safetensors").is_file()
            nxt = WRITE_DEATHS[k + 1] if k + 1 < len(WRITE_DEATHS) else None
            server = ps.start_server(nxt)
            ps.wait_resumed(done)
        assert server.wait(timeout=90) == 0, ps.log("server")
        for i, c in enumerate(clients):
            assert c.wait(timeout=30) == 0, ps.log(f"client{i}")
    assert check_checkpoint(ps.run_dir) == rounds
    check_history(ps.run_dir, rounds, 2)
    assert not list(ps.run_dir.glob(".*.tmp")), "stale temporary files were left"
    assert sorted(p.name for p in ps.run_dir.glob("global-r*.safetensors")) == [
        f"global-r{rounds:04d}.safetensors"]


class _Died(BaseException):
    """Stands in for the process dying (not an Exception, so nothing on the way catches it)."""


def _one_round_run(run_dir: Path) -> tuple[Any, dict[str, Any]]:
    """An in-process coordinator with its one round closed; and its settings as flags."""
    flags = {"env": GRID, "rounds": 1, "local_steps": 1, "run_dir": str(run_dir),
             "aggregate": "reward_only"}
    space = space_spec(GRID)
    c = Coordinator(ServerSettings.model_validate(flags), space)
    sid = c.join("a", PROTOCOL_VERSION, 5, GRID, (space.kind, space.obs_dim, space.act_dim)).session_id
    c.open_round()
    for chunk in chunk_groups({"reward": {"theta": torch.zeros(4, dtype=torch.float64)}}):
        c.push(sid, 1, "n", chunk, {}, 1)
    c.close_round()
    return c, flags


def test_death_after_final_state_leaves_metrics_complete(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """metrics.jsonl is written before state.json: once a finished state.json is on disk (and a
    restart would only say 'already finished'), every row is too."""
    run_dir = tmp_path / "run"
    c, _ = _one_round_run(run_dir)
    real = ck.write_atomic

    def write_then_die(path: Path, text: str) -> None:
        real(path, text)
        if path.name == STATE_FILE and json.loads(text)["finished"]:
            raise _Died

    monkeypatch.setattr(ck, "write_atomic", write_then_die)
    with pytest.raises(_Died):
        c.finish()
    loaded = load_checkpoint(run_dir)
    assert loaded is not None and loaded[0].finished
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1]


def test_death_while_writing_the_outputs_is_finished_by_a_restart(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    run_dir = tmp_path / "run"
    c, flags = _one_round_run(run_dir)

    def die(*args: Any) -> None:
        raise _Died

    monkeypatch.setattr(coordinator, "write_outputs", die)
    with pytest.raises(_Died):
        c.finish()
    monkeypatch.undo()
    # The outputs come before the checkpoint that marks the run finished: the run on disk is
    # still "training done, not finished", so a restarted server finishes it again.
    loaded = load_checkpoint(run_dir)
    assert loaded is not None and not loaded[0].finished and loaded[0].round_done == 1
    argv = [f"--{k.replace('_', '-')}={v}" for k, v in flags.items()]
    assert server_main([*argv, "--insecure"]) == 0
    assert (run_dir / "summary.json").is_file()
