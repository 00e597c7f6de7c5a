"""``fml import minari|imitation|arrays`` and ``fml export minari``: demonstrations in and out.

The arrays and imitation's older npz run without extras; Minari datasets are built here with
Minari's own writer (skipped without minari), imitation's HuggingFace directory with the
``datasets`` library imitation saves with (skipped without it). Nothing is downloaded.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from fmlirl.cli.main import main
from fmlirl.common.importers import read_imitation
from fmlirl.common.shards import load_shard
from fmlirl.irl.factory import space_spec

HOPPER_LIMIT = 30


def rollouts(env_id: str, episodes: int, limit: int | None = None,
             seed: int = 0) -> list[dict[str, Any]]:
    """Episodes of uniformly random actions: obs (T+1), acts, rews, terminations, truncations."""
    env = gym.make(env_id, max_episode_steps=limit) if limit else gym.make(env_id)
    env.action_space.seed(seed)
    out = []
    for ep in range(episodes):
        o, _ = env.reset(seed=seed + ep)
        obs, acts, rews, term, trunc = [o], [], [], [], []
        while True:
            a = env.action_space.sample()
            o, r, t, u, _ = env.step(a)
            obs.append(o)
            acts.append(a)
            rews.append(r)
            term.append(t)
            trunc.append(u)
            if t or u:
                break
        out.append({"obs": np.array(obs), "acts": np.array(acts), "rews": np.array(rews),
                    "term": np.array(term), "trunc": np.array(trunc)})
    env.close()
    return out


@pytest.fixture(scope="module")
def hopper() -> list[dict[str, Any]]:
    """Hopper-v5 episodes (float64 observations), some terminated, the last cut by the limit."""
    eps = rollouts("Hopper-v5", 5, HOPPER_LIMIT)
    assert any(e["term"][-1] for e in eps) and any(e["trunc"][-1] for e in eps)
    return eps


def one_line_error(capsys: pytest.CaptureFixture[str], *parts: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for p in parts:
        assert p in err[0], (p, err[0])
    return err[0]


def check_shard(path: Path, eps: list[dict[str, Any]], env_id: str = "Hopper-v5") -> None:
    """The shard at ``path`` holds ``eps`` (float32), terminal only where they terminated."""
    shard = load_shard(path, space_spec(env_id))  # what fml inspect --check-env checks
    assert shard.observations.dtype == np.float32
    assert shard.lengths.tolist() == [len(e["acts"]) for e in eps]
    assert shard.terminals is not None and shard.rewards is not None
    for k, e in enumerate(eps):
        T = len(e["acts"])
        np.testing.assert_allclose(shard.observations[k, :T], e["obs"][:-1].astype(np.float32))
        np.testing.assert_allclose(shard.actions[k, :T], e["acts"].astype(np.float32))
        np.testing.assert_allclose(shard.rewards[k, :T], e["rews"].astype(np.float32))
        assert shard.terminals[k].tolist() == [t == T - 1 and bool(e["term"][-1]) for t in
                                               range(shard.observations.shape[1])]


# -- arrays (no extras) --------------------------------------------------------------------------

def flat_arrays(eps: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {"observations": np.concatenate([e["obs"][:-1] for e in eps]),
            "actions": np.concatenate([e["acts"] for e in eps]),
            "rewards": np.concatenate([e["rews"] for e in eps]),
            "terminals": np.concatenate([e["term"] for e in eps]),   # D4RL's names
            "timeouts": np.concatenate([e["trunc"] for e in eps])}


def test_arrays_flat_float64_episodes_cut_at_terminations_and_truncations(
        tmp_path: Path, hopper: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "episodes.npz"
    np.savez(src, **flat_arrays(hopper), env_id=np.array("Hopper-v5"))  # type: ignore[arg-type]
    out = tmp_path / "mine.npz"
    assert main(["import", "arrays", str(src), "--out", str(out), "--expertise", "random"]) == 0
    cap = capsys.readouterr()
    assert "observations: float64 cast to float32" in cap.err and "Hopper-v5" in cap.out
    check_shard(out, hopper)
    meta = load_shard(out).meta
    assert meta["expertise"] == "random" and meta["import_notes"]
    assert main(["inspect", str(out), "--check-env"]) == 0


def test_arrays_by_lengths_and_padded(tmp_path: Path, hopper: list[dict[str, Any]]) -> None:
    flat = flat_arrays(hopper)
    lengths = np.array([len(e["acts"]) for e in hopper])
    src = tmp_path / "by_lengths.npz"
    np.savez(src, observations=flat["observations"], actions=flat["actions"],
             rewards=flat["rewards"], terminations=flat["terminals"], lengths=lengths)
    assert main(["import", "arrays", str(src), "--env", "Hopper-v5", "--out",
                 str(tmp_path / "a.npz")]) == 0
    check_shard(tmp_path / "a.npz", hopper)
    K, L = len(hopper), int(lengths.max())
    obs = np.zeros((K, L, 11))
    act = np.zeros((K, L, 3))
    rew = np.zeros((K, L))
    term = np.zeros((K, L), dtype=bool)
    for k, e in enumerate(hopper):
        T = len(e["acts"])
        obs[k, :T], act[k, :T], rew[k, :T], term[k, :T] = e["obs"][:-1], e["acts"], e["rews"], e["term"]
    src = tmp_path / "padded.npz"
    np.savez(src, observations=obs, actions=act, rewards=rew, terminations=term, lengths=lengths)
    assert main(["import", "arrays", str(src), "--env", "Hopper-v5", "--out",
                 str(tmp_path / "b.npz")]) == 0
    check_shard(tmp_path / "b.npz", hopper)


@pytest.mark.parametrize(("break_it", "episode", "field"), [
    (lambda a: a["actions"].__setitem__((25, 1), np.nan), 1, "actions"),   # step 25: episode 1
    (lambda a: a["actions"].__setitem__((3, 0), 7.0), 0, "actions"),       # outside [-1, 1]
    (lambda a: a["rewards"].__setitem__(40, np.inf), 2, "rewards"),
])
def test_arrays_bad_episode_is_one_line_naming_file_episode_field(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], break_it: Any, episode: int,
        field: str) -> None:
    eps = [{"obs": np.zeros((21, 11)), "acts": np.zeros((20, 3)), "rews": np.zeros(20),
            "term": np.eye(20, dtype=bool)[-1], "trunc": np.zeros(20, dtype=bool)}
           for _ in range(3)]
    arrays = flat_arrays(eps)
    break_it(arrays)
    src = tmp_path / "bad.npz"
    np.savez(src, **arrays)  # type: ignore[arg-type]
    out = tmp_path / "never.npz"
    assert main(["import", "arrays", str(src), "--env", "Hopper-v5", "--out", str(out)]) == 2
    one_line_error(capsys, str(src), f"episode {episode}", f"'{field}'")
    assert not out.exists()


def test_arrays_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obs, act = np.zeros((10, 3), np.float32), np.zeros((10, 1), np.float32)
    wrong_dim = tmp_path / "dim.npz"
    np.savez(wrong_dim, observations=np.zeros((10, 4)), actions=act, lengths=np.array([10]))
    assert main(["import", "arrays", str(wrong_dim), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, str(wrong_dim), "episode 0", "'observations'", "obs_dim is 4")

    objects = tmp_path / "objects.npz"
    np.savez(objects, observations=np.array([obs, None], dtype=object), actions=act)
    assert main(["import", "arrays", str(objects), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, str(objects), "'observations'", "pickle")

    pickled = tmp_path / "episodes.pkl"
    pickled.write_bytes(pickle.dumps({"observations": obs}))
    assert main(["import", "arrays", str(pickled), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, str(pickled), "never unpickles")

    no_env = tmp_path / "noenv.npz"
    np.savez(no_env, observations=obs, actions=act, lengths=np.array([10]))
    assert main(["import", "arrays", str(no_env)]) == 2
    one_line_error(capsys, "--env")

    unknown = tmp_path / "unknown.npz"
    np.savez(unknown, observations=obs, actions=act, lengths=np.array([10]))
    assert main(["import", "arrays", str(unknown), "--env", "NoSuchEnv-v9"]) == 2
    one_line_error(capsys, "NoSuchEnv-v9")

    no_bounds = tmp_path / "nobounds.npz"
    np.savez(no_bounds, observations=obs, actions=act)
    assert main(["import", "arrays", str(no_bounds), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, "'lengths'", "episode boundaries")


def test_arrays_finite_mdp(tmp_path: Path) -> None:
    src = tmp_path / "grid.npz"
    np.savez(src, observations=np.array([0, 1, 2, 3, 0, 8]), actions=np.array([1, 1, 1, 3, 3, 0]),
             lengths=np.array([4, 2]), env_id=np.array("fmlirl/Gridworld-v0"))
    assert main(["import", "arrays", str(src), "--out", str(tmp_path / "g.npz")]) == 0
    shard = load_shard(tmp_path / "g.npz", space_spec("fmlirl/Gridworld-v0"))
    assert shard.observations.dtype == np.int64 and shard.lengths.tolist() == [4, 2]


# -- imitation --------------------------------------------------------------------------------------

def imitation_dict(eps: list[dict[str, Any]], with_infos: bool) -> dict[str, list[Any]]:
    """What imitation.data.huggingface_utils.trajectories_to_dict makes of TrajectoryWithRew
    objects from a stable-baselines3 VecEnv rollout (infos jsonpickle'd; SB3 records
    TimeLimit.truncated; imitation's terminal is true at every episode's end)."""
    def info(e: dict[str, Any], t: int) -> str:
        if not with_infos:
            return "{}"
        d: dict[str, Any] = {}
        if t == len(e["acts"]) - 1:
            d = {"TimeLimit.truncated": bool(e["trunc"][-1] and not e["term"][-1]),
                 "terminal_observation": {"py/object": "numpy.ndarray", "values": [0.0]}}
        return json.dumps(d)

    return {"obs": [e["obs"] for e in eps], "acts": [e["acts"] for e in eps],
            "infos": [[info(e, t) for t in range(len(e["acts"]))] for e in eps],
            "terminal": [True for _ in eps], "rews": [e["rews"] for e in eps]}


@pytest.mark.parametrize("with_infos", [True, False])
def test_imitation_datasets_directory(tmp_path: Path, hopper: list[dict[str, Any]],
                                      with_infos: bool) -> None:
    datasets = pytest.importorskip("datasets")
    pytest.importorskip("pyarrow")
    d = tmp_path / "trajectories"
    datasets.Dataset.from_dict(imitation_dict(hopper, with_infos)).save_to_disk(str(d))
    out = tmp_path / "imitation.npz"
    if with_infos:  # the infos say which episode was truncated
        assert main(["import", "imitation", str(d), "--env", "Hopper-v5", "--out", str(out)]) == 0
        check_shard(out, hopper)
    else:  # the time limit says it: an episode of the env's max_episode_steps was truncated
        eps = read_imitation(d, max_episode_steps=HOPPER_LIMIT)
        assert [e.terminated for e in eps] == [bool(e["term"][-1]) for e in hopper]
        assert all(e.terminated for e in read_imitation(d))  # no limit known: all terminal


def test_imitation_legacy_npz_without_pickle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    eps = rollouts("Pendulum-v1", 2)  # 200 steps each: Pendulum's time limit
    lengths = np.array([len(e["acts"]) for e in eps])
    src = tmp_path / "old.npz"
    infos = np.empty(int(lengths.sum()), dtype=object)
    infos[:] = [{} for _ in infos]
    np.savez_compressed(src, obs=np.concatenate([e["obs"] for e in eps]),
                        acts=np.concatenate([e["acts"] for e in eps]), infos=infos,
                        terminal=np.array([True, True]), indices=np.cumsum(lengths)[:-1],
                        rews=np.concatenate([e["rews"] for e in eps]))
    out = tmp_path / "old_shard.npz"
    assert main(["import", "imitation", str(src), "--env", "Pendulum-v1", "--out", str(out)]) == 0
    shard = load_shard(out, space_spec("Pendulum-v1"))
    assert shard.lengths.tolist() == [200, 200]
    assert shard.terminals is not None and not shard.terminals.any()  # the time limit, not a fall
    np.testing.assert_allclose(shard.observations[1], eps[1]["obs"][:-1].astype(np.float32))

    oldest = tmp_path / "trajectories.pkl"
    oldest.write_bytes(pickle.dumps([1, 2, 3]))
    assert main(["import", "imitation", str(oldest), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, str(oldest), "never unpickles", "imitation.data.serialize.save")


# -- Minari ---------------------------------------------------------------------------------------

def minari_dataset(dataset_id: str, eps: list[dict[str, Any]], data_format: str) -> None:
    """A dataset written by Minari itself (create_dataset_from_buffers: the storage
    DataCollector writes, without its jax step buffer)."""
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Hopper-v5", max_episode_steps=HOPPER_LIMIT)
    buffers = [EpisodeBuffer(observations=e["obs"], actions=e["acts"], rewards=list(e["rews"]),
                             terminations=list(e["term"]), truncations=list(e["trunc"]), infos={})
               for e in eps]
    with pytest.warns(UserWarning):  # Minari asks for an author, a description, ...
        minari.create_dataset_from_buffers(dataset_id, buffers, env=env, data_format=data_format)


@pytest.mark.parametrize("data_format", ["hdf5", "arrow"])
def test_minari_by_id_and_path_then_export_and_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hopper: list[dict[str, Any]],
        data_format: str, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("minari")
    pytest.importorskip("h5py" if data_format == "hdf5" else "pyarrow")
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    minari_dataset("hopper/random-v0", hopper, data_format)
    by_id, by_path = tmp_path / "id.npz", tmp_path / "path.npz"
    assert main(["import", "minari", "hopper/random-v0", "--out", str(by_id)]) == 0
    assert "float64 cast to float32" in capsys.readouterr().err
    assert main(["import", "minari", str(root / "hopper" / "random-v0"), "--out", str(by_path)]) == 0
    for p in (by_id, by_path):
        check_shard(p, hopper)
    assert load_shard(by_id).meta["minari_dataset_id"] == "hopper/random-v0"

    back = root / "hopper" / "back-v0"
    assert main(["export", "minari", str(by_id), "--out", str(back), "--format", data_format]) == 0
    assert "hopper/back-v0" in capsys.readouterr().out
    again = tmp_path / "again.npz"
    assert main(["import", "minari", "hopper/back-v0", "--out", str(again)]) == 0
    a, b = load_shard(by_id), load_shard(again)
    for name in ("observations", "actions", "lengths", "terminals", "rewards"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    import minari

    ds = minari.load_dataset("hopper/back-v0")
    ends = [(bool(e.terminations[-1]), bool(e.truncations[-1])) for e in ds.iterate_episodes()]
    assert ends == [(bool(e["term"][-1]), not e["term"][-1]) for e in hopper]


def test_minari_missing_dataset_and_missing_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    assert main(["import", "minari", "pendulum/none-v0"]) == 2
    one_line_error(capsys, "pendulum/none-v0", "nothing is downloaded")
    (tmp_path / "ds" / "data").mkdir(parents=True)
    (tmp_path / "ds" / "data" / "metadata.json").write_text("{}")
    monkeypatch.setitem(__import__("sys").modules, "minari", None)  # as if not installed
    assert main(["import", "minari", str(tmp_path / "ds")]) == 2
    one_line_error(capsys, "fmlirl[minari]")


def test_imitation_directory_without_pyarrow_names_the_extra(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "trajectories"
    d.mkdir()
    (d / "state.json").write_text(json.dumps({"_data_files": [{"filename": "data-00000-of-00001.arrow"}]}))
    monkeypatch.setitem(__import__("sys").modules, "pyarrow", None)  # as if not installed
    assert main(["import", "imitation", str(d), "--env", "Pendulum-v1"]) == 2
    one_line_error(capsys, str(d), "fmlirl[imitation]")
