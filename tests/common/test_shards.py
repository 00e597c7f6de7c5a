"""The shard loader: valid shards load; every kind of broken shard fails naming file and field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmlirl.common.shards import Shard, ShardError, SpaceSpec, load_shard, save_shard, summary

SPEC = SpaceSpec("Pendulum-v1", "continuous", 3, 1, (-2.0,), (2.0,))


def arrays(K: int = 2, L: int = 4) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "observations": rng.normal(size=(K, L, 3)).astype(np.float32),
        "actions": rng.uniform(-2, 2, size=(K, L, 1)).astype(np.float32),
        "lengths": np.array([L, L - 1], dtype=np.int64)[:K],
        "meta": np.array(json.dumps({"env_id": "Pendulum-v1", "mean_return": -150.0})),
        "rewards": rng.normal(size=(K, L)).astype(np.float32),
    }


def write(tmp_path: Path, **over: np.ndarray | None) -> Path:
    a = arrays()
    for k, v in over.items():
        if v is None:
            a.pop(k)
        else:
            a[k] = v
    path = tmp_path / "shard.npz"
    np.savez(path, **a)  # type: ignore[arg-type]
    return path


def test_valid_shard_round_trips(tmp_path: Path) -> None:
    shard = load_shard(write(tmp_path), SPEC)
    assert shard.num_trajectories == 2 and shard.num_steps == 7
    assert shard.mask().sum() == 7
    save_shard(tmp_path / "again.npz", shard)
    again = load_shard(tmp_path / "again.npz", SPEC)
    np.testing.assert_array_equal(again.observations, shard.observations)
    assert again.meta == shard.meta
    assert "Pendulum-v1" in summary(again)


@pytest.mark.parametrize(
    ("over", "field", "words"),
    [
        ({"observations": None}, "observations", "missing"),
        ({"observations": np.zeros((2, 4, 3))}, "observations", "float32"),
        ({"observations": np.zeros((2, 4, 5), np.float32)}, "observations", "obs_dim"),
        ({"actions": np.zeros((2, 4, 2), np.float32)}, "actions", "act_dim"),
        ({"actions": np.full((2, 4, 1), 5.0, np.float32)}, "actions", "bounds"),
        ({"lengths": np.array([4, -1])}, "lengths", "outside"),
        ({"lengths": np.array([4, 9])}, "lengths", "outside"),
        ({"lengths": np.array([4.0, 3.0])}, "lengths", "integers"),
        ({"observations": np.full((2, 4, 3), np.nan, np.float32)}, "observations", "NaN"),
        ({"rewards": np.full((2, 4), np.inf, np.float32)}, "rewards", "NaN"),
        ({"meta": np.array("not json")}, "meta", "JSON"),
        ({"meta": np.array(json.dumps({"env_id": "Hopper-v5"}))}, "meta", "Hopper-v5"),
        ({"extra": np.zeros(3)}, "extra", "unknown"),
        ({"terminals": np.zeros((2, 4), np.int8)}, "terminals", "bool"),
    ],
)
def test_broken_shards_name_file_and_field(tmp_path: Path, over: dict[str, np.ndarray | None],
                                           field: str, words: str) -> None:
    path = write(tmp_path, **over)
    with pytest.raises(ShardError) as err:
        load_shard(path, SPEC)
    assert err.value.field == field
    assert str(path) in str(err.value) and words in str(err.value)


def test_pickled_object_array_is_refused_not_unpickled(tmp_path: Path) -> None:
    path = write(tmp_path, meta=np.array([{"env_id": "Pendulum-v1"}], dtype=object))
    with pytest.raises(ShardError, match="pickle") as err:
        load_shard(path, SPEC)
    assert err.value.field == "meta"


def test_truncated_file(tmp_path: Path) -> None:
    path = write(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardError, match=str(path)):
        load_shard(path, SPEC)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match="no such file"):
        load_shard(tmp_path / "nope.npz")


def test_finite_shard_checks_indices(tmp_path: Path) -> None:
    spec = SpaceSpec("FrozenLake8x8-v1", "finite", 64, 4)
    states = np.array([[0, 1, 70]], dtype=np.int64)
    shard = Shard(states, np.zeros((1, 3), np.int64), np.array([3]),
                  {"env_id": "FrozenLake8x8-v1"})
    save_shard(tmp_path / "f.npz", shard)
    with pytest.raises(ShardError, match=r"\[0, 64\)") as err:
        load_shard(tmp_path / "f.npz", spec)
    assert err.value.field == "observations"
    # The out-of-range state is padding when the trajectory is shorter: then it is fine.
    save_shard(tmp_path / "g.npz", Shard(states, np.zeros((1, 3), np.int64), np.array([2]),
                                         {"env_id": "FrozenLake8x8-v1"}))
    assert load_shard(tmp_path / "g.npz", spec).num_steps == 2
