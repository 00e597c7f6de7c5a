"""Bring your own demonstrations: Minari datasets, ``imitation`` trajectories and plain npz
episode arrays into a shard (:mod:`fmlirl.common.shards`), and a shard back out to Minari.

Every reader yields :class:`Episode` objects (one episode's steps, in the order the env gave
them: observation t is the one action t was taken in), and :func:`episodes_to_shard` checks each
episode against the environment's spaces and builds the shard, so a bad episode is refused with
one line naming the file, the episode and the field (:class:`ImportDataError`). A step is
*terminal* only where the episode really terminated; a time limit (a truncation) is not.

Nothing is ever unpickled: npz files are read with ``allow_pickle=False`` (an object array is
refused or, for imitation's ``infos``, skipped), Minari datasets through Minari's own readers
(JSON metadata, HDF5 or Arrow), imitation's HuggingFace ``datasets`` directories with pyarrow's
Arrow IPC reader. The optional packages are imported only when their format is read.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.common.episodes import (
    ARRAY_FIELDS,
    IMITATION_HINT,
    MINARI_HINT,
    Episode,
    ImportDataError,
    MissingExtraError,
    episodes_to_shard,
    read_arrays,
    read_npz,
    write_shard,
)
from fmlirl.common.shards import Shard

# -- imitation ---------------------------------------------------------------------------------

def read_imitation(path: str | Path, max_episode_steps: int | None = None) -> list[Episode]:
    """The trajectories ``imitation.data.serialize.save`` wrote at ``path``: a HuggingFace
    ``datasets`` directory (imitation >= 1.0; read with pyarrow, columns ``obs`` (T+1 rows),
    ``acts``, ``terminal``, ``rews``, ``infos``) or the older ``.npz`` (``obs``, ``acts``,
    ``indices``, ``terminal``, ``rews``; its ``infos``, an object array, is not read). The
    oldest format, a pickle, is refused.

    imitation's ``terminal`` says the trajectory reached the end of its episode, a time limit
    included; here a trajectory is terminated when ``terminal`` is true and it was not
    truncated: its last info's ``TimeLimit.truncated`` (stable-baselines3's VecEnv records it)
    where the infos have it, else whether its length reached ``max_episode_steps`` (the env's
    time limit)."""
    path = Path(path)
    if path.is_dir():
        rows = _arrow_rows(path)
    elif path.is_file():
        rows = _imitation_npz(path)
    else:
        raise ImportDataError(path, None, None, "no such file or directory")
    episodes = []
    for k, (obs, acts, terminal, rews, last_info) in enumerate(rows):
        if len(obs) != len(acts) + 1:
            raise ImportDataError(path, k, "obs", f"{len(obs)} observations for {len(acts)} "
                                  "actions: imitation keeps one more (the last next observation)")
        truncated = _truncated_info(last_info)
        if truncated is None:
            truncated = max_episode_steps is not None and len(acts) >= max_episode_steps
        episodes.append(Episode(obs[:-1], acts, rews, bool(terminal) and not truncated))
    return episodes


ImitationRow = tuple[np.ndarray, np.ndarray, bool, np.ndarray | None, str | None]


def _truncated_info(info: str | None) -> bool | None:
    """``TimeLimit.truncated`` of a jsonpickle'd info dict, read as plain JSON (never decoded
    by jsonpickle); None where it is not there."""
    if not info:
        return None
    try:
        d = json.loads(info)
    except (ValueError, RecursionError):
        return None
    if isinstance(d, dict) and isinstance(d.get("TimeLimit.truncated"), bool):
        return bool(d["TimeLimit.truncated"])
    return None


def _arrow_rows(path: Path) -> list[ImitationRow]:
    try:
        import pyarrow as pa
    except ImportError:
        raise MissingExtraError(path, None, None, "a HuggingFace datasets directory: reading it "
                                f"needs pyarrow ({IMITATION_HINT})") from None
    state = path / "state.json"
    if state.is_file():
        try:
            files = [path / f["filename"] for f in json.loads(state.read_text())["_data_files"]]
        except (ValueError, KeyError, TypeError) as e:
            raise ImportDataError(state, None, "_data_files", f"unreadable ({e})") from None
    else:
        files = sorted(path.glob("data-*.arrow"))
    if not files:
        raise ImportDataError(path, None, None, "no state.json and no data-*.arrow: not a "
                              "datasets directory that imitation.data.serialize.save wrote")
    rows: list[ImitationRow] = []
    for f in files:
        try:
            with pa.memory_map(str(f)) as source:
                table = pa.ipc.open_stream(source).read_all()
        except (OSError, pa.ArrowInvalid) as e:
            raise ImportDataError(f, None, None, f"not an Arrow stream ({e})") from None
        names = set(table.column_names)
        for required in ("obs", "acts", "terminal"):
            if required not in names:
                raise ImportDataError(f, None, required, f"missing (columns {sorted(names)})")
        cols = {n: table.column(n) for n in ("obs", "acts", "terminal", "rews", "infos") if n in names}
        for i in range(table.num_rows):
            k = len(rows)
            obs = _arrow_array(cols["obs"][i], f, k, "obs")
            acts = _arrow_array(cols["acts"][i], f, k, "acts")
            terminal = cols["terminal"][i].as_py()
            if not isinstance(terminal, bool):
                raise ImportDataError(f, k, "terminal", f"must be a bool, got {terminal!r}")
            rews = _arrow_array(cols["rews"][i], f, k, "rews") if "rews" in cols else None
            last = None
            if "infos" in cols:
                infos = cols["infos"][i].values
                last = infos[len(infos) - 1].as_py() if infos is not None and len(infos) else None
            rows.append((obs, acts, terminal, rews, last if isinstance(last, str) else None))
    return rows


def _arrow_array(scalar: Any, path: Path, k: int, name: str) -> np.ndarray:
    """One row of a list column as an array: (T,) for a list of numbers, (T, d) for a list of
    lists of one length d."""
    import pyarrow as pa

    values = scalar.values
    if values is None:
        raise ImportDataError(path, k, name, "is null")
    if pa.types.is_list(values.type) or pa.types.is_large_list(values.type) \
            or pa.types.is_fixed_size_list(values.type):
        inner = values.flatten()
        if not (pa.types.is_integer(inner.type) or pa.types.is_floating(inner.type)
                or pa.types.is_boolean(inner.type)):
            raise ImportDataError(path, k, name, f"nested deeper than (steps, features): {values.type}")
        widths = values.value_lengths().to_numpy(zero_copy_only=False)
        if len(widths) and (widths != widths[0]).any():
            raise ImportDataError(path, k, name, "rows of different lengths")
        d = int(widths[0]) if len(widths) else 0
        return np.asarray(inner.to_numpy(zero_copy_only=False)).reshape(len(values), d)
    if not (pa.types.is_integer(values.type) or pa.types.is_floating(values.type)
            or pa.types.is_boolean(values.type)):
        raise ImportDataError(path, k, name, f"must hold numbers, got {values.type}")
    return np.asarray(values.to_numpy(zero_copy_only=False))


def _imitation_npz(path: Path) -> list[ImitationRow]:
    a = read_npz(path, {"obs", "acts", "indices", "terminal", "rews"}, skip=("infos",))
    for required in ("obs", "acts", "indices", "terminal"):
        if required not in a:
            raise ImportDataError(path, None, required, "missing: not an npz that "
                                  "imitation.data.serialize.save wrote")
    idx, terminal = a["indices"], a["terminal"]
    if idx.dtype.kind not in "iu" or idx.ndim != 1:
        raise ImportDataError(path, None, "indices", f"must be integers, got {idx.dtype}{idx.shape}")
    K = len(idx) + 1
    if terminal.shape != (K,):
        raise ImportDataError(path, None, "terminal", f"must have {K} entries (len(indices) + 1), "
                              f"got {terminal.shape}")
    obs = np.split(a["obs"], idx + np.arange(len(idx)) + 1)
    acts = np.split(a["acts"], idx)
    rews = np.split(a["rews"], idx) if "rews" in a else [None] * K
    return [(o, ac, bool(t), r, None) for o, ac, t, r in zip(obs, acts, terminal, rews, strict=True)]


# -- Minari -------------------------------------------------------------------------------------

def minari_data_path(dataset: str | Path) -> Path:
    """The ``data`` directory of a Minari dataset: ``dataset`` a path (the dataset's directory
    or its ``data``) or an id under the Minari root (``MINARI_DATASETS_PATH``, default
    ``~/.minari/datasets``). Nothing is downloaded."""
    p = Path(dataset)
    for cand in (p / "data", p):
        if (cand / "metadata.json").is_file():
            return cand.resolve()
    if p.exists():
        raise ImportDataError(p, None, None, "not a Minari dataset (no metadata.json in it or in "
                              "its data/)")
    try:
        from minari.storage import get_dataset_path
    except ImportError:
        raise MissingExtraError(dataset, None, None, f"reading a Minari dataset by id needs minari "
                                f"({MINARI_HINT})") from None
    root = get_dataset_path(str(dataset))
    if not (root / "data" / "metadata.json").is_file():
        raise ImportDataError(dataset, None, None, f"no such Minari dataset on disk (looked for "
                              f"{root / 'data'}; nothing is downloaded: minari download it first)")
    return root / "data"


def read_minari(dataset: str | Path) -> tuple[list[Episode], str | None, dict[str, Any]]:
    """The episodes of a Minari dataset on disk (HDF5 or Arrow storage, read by Minari), the id
    of the env it was collected on (None if it records none) and some provenance. An episode is
    terminated where its last step's ``terminations`` is true; a truncation is not terminal.
    Box and Discrete spaces only."""
    data = minari_data_path(dataset)
    try:
        import gymnasium as gym
        import minari
    except ImportError:
        raise MissingExtraError(data, None, None, f"reading a Minari dataset needs minari "
                                f"({MINARI_HINT})") from None
    try:
        ds = minari.MinariDataset(data)
    except (ValueError, KeyError, OSError, TypeError) as e:
        raise ImportDataError(data, None, None, f"Minari cannot read it ({e})") from None
    for name, space in (("observations", ds.observation_space), ("actions", ds.action_space)):
        if not isinstance(space, gym.spaces.Box | gym.spaces.Discrete):
            raise ImportDataError(data, None, name, f"space {space}: only Box and Discrete "
                                  "spaces become shards")
    episodes = []
    for k, ep in enumerate(ds.iterate_episodes()):
        obs, acts = np.asarray(ep.observations), np.asarray(ep.actions)
        T = len(ep.rewards)
        if len(obs) != T + 1:
            raise ImportDataError(data, k, "observations", f"{len(obs)} observations for {T} "
                                  "steps (Minari keeps T + 1)")
        term = np.asarray(ep.terminations, dtype=bool)
        if term.shape != (T,):
            raise ImportDataError(data, k, "terminations", f"shape {term.shape}, expected ({T},)")
        if term[:-1].any():
            raise ImportDataError(data, k, "terminations", f"true at step "
                                  f"{int(np.flatnonzero(term[:-1])[0])}, before the last step")
        episodes.append(Episode(obs[:-1], acts, np.asarray(ep.rewards), bool(term[-1]) if T else False))
    spec = ds.env_spec
    env_id = spec.id if spec is not None else None
    return episodes, env_id, {"minari_dataset_id": ds.id}


def export_minari(shard: Shard, out: str | Path, dataset_id: str, observation_space: Any,
                  action_space: Any, env_id: str | None, data_format: str = "hdf5") -> Path:
    """Write ``shard`` as a Minari dataset in the directory ``out`` (its ``data/`` is what
    ``minari.MinariDataset`` reads; under the Minari root at ``<root>/<dataset_id>`` it is
    what ``minari.load_dataset(dataset_id)`` finds). A shard does not keep the observation
    after an episode's last action, which Minari stores: the last observation is repeated
    there. An episode that terminated ends in ``terminations``, every other in
    ``truncations``; rewards are the shard's, or zeros if it has none. Returns ``out``."""
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.dataset.minari_storage import MinariStorage
    except ImportError:
        raise MissingExtraError(out, None, None, f"writing a Minari dataset needs minari "
                                f"({MINARI_HINT})") from None
    out = Path(out).resolve()  # Minari's storage joins a relative data path twice
    if out.exists() and any(out.iterdir()):
        raise ImportDataError(out, None, None, "exists and is not empty: give a new directory")
    env_spec = None
    if env_id is not None:
        try:
            env_spec = gym.spec(env_id)
        except gym.error.Error:
            env_spec = None
    buffers = []
    for k in range(shard.num_trajectories):
        T = int(shard.lengths[k])
        obs = shard.observations[k, :T]
        obs = np.concatenate([obs, obs[-1:]])
        obs_space_shape = getattr(observation_space, "shape", None)
        if obs.ndim > 1 and obs_space_shape and len(obs_space_shape) > 1:
            obs = obs.reshape(T + 1, *obs_space_shape)
        act = shard.actions[k, :T]
        # in the spaces' own dtypes (Minari's Arrow storage insists; float32 -> float64 is exact)
        obs = obs.astype(getattr(observation_space, "dtype", None) or obs.dtype)
        act = act.astype(getattr(action_space, "dtype", None) or act.dtype)
        terminated = bool(shard.terminals[k, T - 1]) if shard.terminals is not None else False
        rewards = (shard.rewards[k, :T].astype(np.float64) if shard.rewards is not None
                   else np.zeros(T))
        term = np.zeros(T, dtype=bool)
        trunc = np.zeros(T, dtype=bool)
        (term if terminated else trunc)[T - 1] = True
        buffers.append(EpisodeBuffer(id=k, observations=obs, actions=act, rewards=list(rewards),
                                     terminations=list(term), truncations=list(trunc), infos={}))
    out.mkdir(parents=True, exist_ok=True)
    storage = MinariStorage.new(out / "data", observation_space=observation_space,
                                action_space=action_space, env_spec=env_spec,
                                data_format=data_format)
    storage.update_metadata({"dataset_id": dataset_id, "minari_version": minari.__version__,
                             "algorithm_name": "fmlirl shard export",
                             "description": f"exported by fml export minari from {shard.path}"})
    storage.update_episodes(buffers)
    return out


def dataset_id_for(out: str | Path) -> str:
    """A Minari dataset id for an export to ``out``: its path under the Minari root
    (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``) where it lies there, else the
    directory's name; ``-v0`` added when it has no version."""
    out = Path(out).expanduser().resolve()
    root = Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")
    root = root.expanduser().resolve()
    name = out.relative_to(root).as_posix() if out.is_relative_to(root) and out != root else out.name
    head, _, version = name.rpartition("-v")
    return name if head and version.isdigit() else f"{name}-v0"


__all__ = ["ARRAY_FIELDS", "Episode", "ImportDataError", "MissingExtraError", "dataset_id_for",
           "episodes_to_shard", "export_minari", "minari_data_path", "read_arrays",
           "read_imitation", "read_minari", "write_shard"]

