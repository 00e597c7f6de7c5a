"""A bad shard stops ``fml-client`` before it connects: exit status 2, one stderr line, nothing sent.

Each case runs ``fmlirl.client.main.main`` in-process (the torch import is paid once) against a
plain TCP socket the test listens on, and checks that the client never connected to it; one case
runs the real ``fml-client`` entry point as a subprocess.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from fmlirl.client.main import main as client_main
from fmlirl.common.shards import bundled_shards
from fmlirl.irl.mdp import GRIDWORLD_ID

GRID_SHARD = bundled_shards(GRIDWORLD_ID)[0]
PENDULUM_SHARD = bundled_shards("Pendulum-v1")[0]


def arrays_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def save(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]  # pickles object arrays, as an attacker would
    return path


def truncated(p: Path) -> Path:
    data = GRID_SHARD.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def pickled(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    return save(p, {**a, "observations": a["observations"].astype(object)})


def wrong_dims(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    return save(p, {**a, "observations": a["observations"][..., None, None]})


def nan(p: Path) -> Path:
    a = arrays_of(PENDULUM_SHARD)
    a["observations"][0, 0, 0] = np.nan
    return save(p, a)


def negative_lengths(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    a["lengths"][-1] = -3
    return save(p, a)


def grid_states_out_of_range(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    a["observations"][0, 0] = 10_000
    return save(p, a)


def pendulum_obs_dim(p: Path) -> Path:
    a = arrays_of(PENDULUM_SHARD)
    a["observations"] = np.concatenate([a["observations"]] * 2, axis=2)
    return save(p, a)


def finite_arrays_for_pendulum(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    return save(p, {**a, "meta": np.array(json.dumps({"env_id": "Pendulum-v1"}))})


def unknown_env(p: Path) -> Path:
    a = arrays_of(GRID_SHARD)
    return save(p, {**a, "meta": np.array(json.dumps({"env_id": "NoSuchEnv-v0"}))})


CASES: list[tuple[str, Callable[[Path], Path], list[str], tuple[str, ...]]] = [
    ("truncated", truncated, [], ("not a readable .npz file",)),
    ("pickled-object-array", pickled, [], ("field 'observations'", "pickle")),
    ("wrong-dims", wrong_dims, [], ("field 'observations'", "must have 2 (finite) or 3 dims")),
    ("nan", nan, [], ("field 'observations'", "NaN")),
    ("negative-lengths", negative_lengths, [], ("field 'lengths'", "= -3 outside")),
    ("env-flag-mismatch", lambda p: save(p, arrays_of(GRID_SHARD)), ["--env", "Pendulum-v1"],
     ("field 'meta'", "env_id is 'fmlirl/Gridworld-v0', but the environment is 'Pendulum-v1'")),
    ("states-outside-env", grid_states_out_of_range, [], ("field 'observations'", "indices must lie")),
    ("obs-dim-of-env", pendulum_obs_dim, [], ("field 'observations'", "obs_dim is 6, Pendulum-v1 has 3")),
    ("finite-for-continuous-env", finite_arrays_for_pendulum, [],
     ("field 'observations'", "Pendulum-v1 is continuous")),
]


@pytest.fixture
def listener() -> Iterator[socket.socket]:
    """A plain TCP socket listening on loopback, standing in for the server."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    s.setblocking(False)
    try:
        yield s
    finally:
        s.close()


def assert_no_connection(s: socket.socket) -> None:
    with pytest.raises(BlockingIOError):
        conn, _ = s.accept()
        conn.close()


def check_stderr(stderr: str, path: Path, words: tuple[str, ...]) -> None:
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("fml-client: error: ") and str(path) in lines[0], lines[0]
    assert all(w in lines[0] for w in words), lines[0]


@pytest.mark.parametrize(("name", "make", "flags", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_shard_exits_2_with_one_line_and_sends_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], listener: socket.socket, name: str,
        make: Callable[[Path], Path], flags: list[str], words: tuple[str, ...]) -> None:
    path = make(tmp_path / f"{name}.npz")
    port = listener.getsockname()[1]
    code = client_main(["--data", str(path), "--server", f"127.0.0.1:{port}", "--insecure", *flags])
    out = capsys.readouterr()
    assert code == 2 and out.out == ""
    check_stderr(out.err, path, words)
    assert_no_connection(listener)


def test_shard_of_unknown_env_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      listener: socket.socket) -> None:
    path = unknown_env(tmp_path / "unknown-env.npz")
    port = listener.getsockname()[1]
    try:
        code = client_main(["--data", str(path), "--server", f"127.0.0.1:{port}", "--insecure"])
    finally:
        assert_no_connection(listener)
    out = capsys.readouterr()
    assert code == 2
    check_stderr(out.err, path, ("field 'meta'", "NoSuchEnv-v0"))


@pytest.mark.multiprocess
def test_real_entry_point(tmp_path: Path, listener: socket.socket) -> None:
    """The installed ``fml-client`` script, as a subprocess: same status, line and silence."""
    path = negative_lengths(tmp_path / "bad.npz")
    script = Path(sys.executable).parent / "fml-client"
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "fmlirl.client.main"]
    res = subprocess.run([*cmd, "--data", str(path), "--server",
                          f"127.0.0.1:{listener.getsockname()[1]}", "--insecure"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2 and res.stdout == ""
    check_stderr(res.stderr, path, ("field 'lengths'", "= -3 outside"))
    assert_no_connection(listener)
