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
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fmlirl.common.shards import Shard, ShardError, SpaceSpec, load_shard, save_shard

MINARI_HINT = "pip install 'fmlirl[minari]'"
IMITATION_HINT = "pip install 'fmlirl[imitation]' (pyarrow)"


class ImportDataError(ShardError):
    """Data that cannot become a shard; the message names the file, the episode and the field."""

    def __init__(self, path: str | Path, episode: int | None, field_name: str | None,
                 problem: str) -> None:
        where = f"{path}" + (f": episode {episode}" if episode is not None else "")
        super().__init__(where, field_name, problem)
        self.path = str(path)
        self.episode = episode


class MissingExtraError(ImportDataError):
    """The optional package a format needs is not installed."""


@dataclass(frozen=True)
class Episode:
    """One episode: ``observations`` (T, ...) and ``actions`` (T, ...), observation t the one
    action t was taken in (the observation after the last action is not kept); ``rewards``
    (T,) or None; ``terminated``: the episode ended in a real termination after its last step
    (not a time limit, not the end of the recording)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray | None
    terminated: bool


# -- episodes -> a shard ---------------------------------------------------------------------

def episodes_to_shard(episodes: Sequence[Episode], spec: SpaceSpec, source: str | Path,
                      meta: dict[str, Any] | None = None) -> tuple[Shard, list[str]]:
    """The shard of ``episodes`` for the env ``spec`` describes, and notes on what was changed
    (float64 cast to float32, rewards dropped). Each episode is checked first: its lengths, its
    dtypes, its values against the spaces (finite, within the action bounds, state indices in
    range); a problem raises :class:`ImportDataError` naming ``source``, the episode and the
    field."""
    if not episodes:
        raise ImportDataError(source, None, None, "holds no episodes")
    notes: list[str] = []
    cast: set[str] = set()
    finite = spec.kind == "finite"
    obs_rows, act_rows, rew_rows = [], [], []
    for i, ep in enumerate(episodes):
        o, a, r = _check_episode(ep, i, spec, source, cast)
        obs_rows.append(o)
        act_rows.append(a)
        rew_rows.append(r)
    for name in sorted(cast):
        notes.append(f"{name}: float64 cast to float32")
    K, L = len(episodes), max(len(o) for o in obs_rows)
    lengths = np.array([len(o) for o in obs_rows], dtype=np.int64)
    if finite:
        obs = np.zeros((K, L), dtype=np.int64)
        act = np.zeros((K, L), dtype=np.int64)
    else:
        obs = np.zeros((K, L, spec.obs_dim), dtype=np.float32)
        act = np.zeros((K, L, spec.act_dim), dtype=np.float32)
    terminals = np.zeros((K, L), dtype=bool)
    with_rewards = all(r is not None for r in rew_rows)
    if not with_rewards and any(r is not None for r in rew_rows):
        notes.append("rewards: only some episodes have them; dropped (they are for reporting only)")
    rewards = np.zeros((K, L), dtype=np.float32) if with_rewards else None
    for k, (o, a, r) in enumerate(zip(obs_rows, act_rows, rew_rows, strict=True)):
        T = len(o)
        obs[k, :T], act[k, :T] = o, a
        terminals[k, T - 1] = episodes[k].terminated
        if rewards is not None and r is not None:
            rewards[k, :T] = r
    info: dict[str, Any] = {"source": f"imported from {source}", **(meta or {}),
                            "env_id": spec.env_id}
    if rewards is not None:
        returns = rewards.sum(axis=1)
        info["mean_return"] = float(returns.mean())
        info["return_kind"] = "mean undiscounted true return of the shard's trajectories"
    shard = Shard(obs, act, lengths, info, terminals, rewards)
    return shard, notes


def _check_episode(ep: Episode, i: int, spec: SpaceSpec, source: str | Path,
                   cast: set[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    def bad(field_name: str, problem: str) -> ImportDataError:
        return ImportDataError(source, i, field_name, problem)

    o, a = np.asarray(ep.observations), np.asarray(ep.actions)
    for name, arr in (("observations", o), ("actions", a)):
        if arr.dtype.hasobject or arr.dtype.kind not in "biuf":
            raise bad(name, f"must be numbers, got {arr.dtype}")
        if arr.ndim == 0:
            raise bad(name, "is a scalar, not one row per step")
    T = len(o)
    if T == 0:
        raise bad("observations", "the episode has no steps")
    if len(a) != T:
        raise bad("actions", f"{len(a)} actions for {T} observations (one per step)")
    r = None
    if ep.rewards is not None:
        r = np.asarray(ep.rewards)
        if r.dtype.kind not in "biuf" or r.shape != (T,):
            raise bad("rewards", f"must be {T} numbers, got {r.dtype}{r.shape}")
        r = r.astype(np.float64)
        if not np.isfinite(r).all():
            raise bad("rewards", f"contains NaN or Inf at step {int(np.flatnonzero(~np.isfinite(r))[0])}")
    if spec.kind == "finite":
        for name, arr, n in (("observations", o, spec.obs_dim), ("actions", a, spec.act_dim)):
            flat = arr.reshape(T, -1)
            if flat.shape[1] != 1:
                raise bad(name, f"{spec.env_id} is a finite MDP: one integer per step, got shape "
                                f"{arr.shape}")
            flat = flat[:, 0]
            if flat.dtype.kind == "f" and (not np.isfinite(flat).all()
                                           or (flat != np.round(flat)).any()):
                raise bad(name, f"{spec.env_id} is a finite MDP: integer indices, got "
                                f"non-integer {flat.dtype} values")
            if flat.min() < 0 or flat.max() >= n:
                raise bad(name, f"indices must lie in [0, {n}), got [{flat.min()}, {flat.max()}]")
        return (o.reshape(T).astype(np.int64), a.reshape(T).astype(np.int64), r)
    o2, a2 = o.reshape(T, -1), a.reshape(T, -1)
    for name, arr, d in (("observations", o2, spec.obs_dim), ("actions", a2, spec.act_dim)):
        if arr.shape[1] != d:
            what = "obs_dim" if name == "observations" else "act_dim"
            raise bad(name, f"{what} is {arr.shape[1]}, {spec.env_id} has {d}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            t = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
            raise bad(name, f"contains NaN or Inf at step {t}")
        if arr.dtype == np.float64:
            cast.add(name)
    o32, a32 = o2.astype(np.float32), a2.astype(np.float32)
    for name, arr in (("observations", o32), ("actions", a32)):
        if not np.isfinite(arr).all():
            raise bad(name, "holds values beyond float32's range")
    if spec.action_low is not None and spec.action_high is not None:
        lo, hi = np.asarray(spec.action_low), np.asarray(spec.action_high)
        tol = 1e-5 * np.maximum(1.0, hi - lo)
        out = ((a32 < lo - tol) | (a32 > hi + tol)).any(axis=1)
        if out.any():
            t = int(np.flatnonzero(out)[0])
            raise bad("actions", f"step {t}: {a32[t].tolist()} outside the action bounds "
                                 f"[{lo.tolist()}, {hi.tolist()}] of {spec.env_id}")
    return o32, a32, r


def write_shard(out: str | Path, shard: Shard, spec: SpaceSpec) -> Shard:
    """Write ``shard`` to ``out`` and read it back as ``fml inspect --check-env`` does
    (:func:`~fmlirl.common.shards.load_shard` against ``spec``): what the clients will load."""
    save_shard(out, shard)
    return load_shard(out, spec)


# -- plain npz episode arrays ----------------------------------------------------------------

ARRAY_FIELDS = {
    "observations": ("observations", "obs"),
    "actions": ("actions", "acts"),
    "rewards": ("rewards", "rews"),
    "terminations": ("terminations", "terminals"),
    "truncations": ("truncations", "timeouts"),
    "lengths": ("lengths", "episode_lengths"),
    "env_id": ("env_id",),
}
"""``fml import arrays``: each field and the names it may have in the file (D4RL's
``terminals`` and ``timeouts``, imitation's ``obs`` and ``acts``)."""


def read_arrays(path: str | Path) -> tuple[list[Episode], str | None]:
    """The episodes of a plain npz file and its ``env_id`` (a 0-d string, or None).

    Flat layout: ``observations`` (N, ...) and ``actions`` (N, ...), one row per step, episodes
    one after another, cut by ``lengths`` (K,) or, without it, after every step whose
    ``terminations`` or ``truncations`` (N,) is true (steps after the last such one are one more
    episode, not terminated). Padded layout: ``observations`` (K, L, ...) and ``actions``
    (K, L, ...) with ``lengths`` (K,); ``terminations`` then (K, L). ``rewards`` optional, same
    layout. An episode is terminated where ``terminations`` is true at its last step."""
    path = Path(path)
    arrays = _npz(path, set().union(*ARRAY_FIELDS.values()))
    got: dict[str, np.ndarray] = {}
    for field_name, names in ARRAY_FIELDS.items():
        present = [n for n in names if n in arrays]
        if len(present) > 1:
            raise ImportDataError(path, None, present[1], f"the same field as {present[0]!r}")
        if present:
            got[field_name] = arrays[present[0]]
    for required in ("observations", "actions"):
        if required not in got:
            raise ImportDataError(path, None, required, f"missing (the file has {sorted(arrays)}; "
                                  f"names accepted: {', '.join(ARRAY_FIELDS[required])})")
    env_id = None
    if "env_id" in got:
        e = got["env_id"]
        if e.dtype.kind != "U" or e.shape != ():
            raise ImportDataError(path, None, "env_id", f"must be a 0-d string, got {e.dtype}{e.shape}")
        env_id = str(e)
    obs, act = got["observations"], got["actions"]
    lengths = got.get("lengths")
    if lengths is not None:
        if lengths.dtype.kind not in "iu" or lengths.ndim != 1 or len(lengths) == 0:
            raise ImportDataError(path, None, "lengths", f"must be K >= 1 integers, got "
                                  f"{lengths.dtype}{lengths.shape}")
        if (lengths < 1).any():
            k = int(np.flatnonzero(lengths < 1)[0])
            raise ImportDataError(path, k, "lengths", f"length {int(lengths[k])} < 1")
    # padded: (K, L, ...) with one length per row (finite: (K, L)); flat rows sum to the lengths
    if lengths is not None and obs.ndim >= 2 and len(obs) == len(lengths) \
            and (obs.ndim >= 3 or int(lengths.sum()) != len(obs)):
        if act.shape[:2] != obs.shape[:2]:
            raise ImportDataError(path, None, "actions", f"shape {act.shape}: the padded "
                                  f"observations are {obs.shape}")
        return _padded_episodes(path, got, lengths), env_id
    N = len(obs)
    for name in ("actions", "rewards", "terminations", "truncations"):
        if name in got and len(got[name]) != N:
            raise ImportDataError(path, None, name, f"{len(got[name])} rows for {N} observations "
                                  "(one row per step)")
    term = _flags(path, got, "terminations", N)
    trunc = _flags(path, got, "truncations", N)
    if lengths is not None:
        if int(lengths.sum()) != N:
            raise ImportDataError(path, None, "lengths", f"sum to {int(lengths.sum())}, the file "
                                  f"has {N} steps")
        ends = np.cumsum(lengths)
    elif "terminations" in got or "truncations" in got:
        ends = np.flatnonzero(term | trunc) + 1
        if not len(ends) or ends[-1] != N:
            ends = np.append(ends, N)
    else:
        raise ImportDataError(path, None, "lengths", "no episode boundaries: give lengths, or "
                              "terminations and truncations")
    rewards = got.get("rewards")
    episodes, start = [], 0
    for k, end in enumerate(ends.tolist()):
        sl = slice(start, end)
        mid = np.flatnonzero(term[sl][:-1])
        if len(mid):
            raise ImportDataError(path, k, "terminations", f"true at step {int(mid[0])}, before "
                                  f"the episode's last step {end - start - 1} (an episode ends "
                                  "where it terminates)")
        episodes.append(Episode(obs[sl], act[sl], None if rewards is None else rewards[sl],
                                bool(term[end - 1])))
        start = end
    return episodes, env_id


def _padded_episodes(path: Path, got: dict[str, np.ndarray], lengths: np.ndarray) -> list[Episode]:
    obs, act = got["observations"], got["actions"]
    K, L = obs.shape[:2]
    if int(lengths.max()) > L:
        k = int(np.argmax(lengths))
        raise ImportDataError(path, k, "lengths", f"length {int(lengths[k])} > the padded length {L}")
    for name in ("rewards", "terminations", "truncations"):
        if name in got and got[name].shape != (K, L):
            raise ImportDataError(path, None, name, f"must have shape ({K}, {L}) like the padded "
                                  f"observations, got {got[name].shape}")
    term = got.get("terminations")
    if term is not None and term.dtype != np.bool_:
        raise ImportDataError(path, None, "terminations", f"must be bool, got {term.dtype}")
    rewards = got.get("rewards")
    out = []
    for k, T in enumerate(lengths.tolist()):
        if term is not None and term[k, : T - 1].any():
            t = int(np.flatnonzero(term[k, : T - 1])[0])
            raise ImportDataError(path, k, "terminations", f"true at step {t}, before the "
                                  f"episode's last step {T - 1}")
        out.append(Episode(obs[k, :T], act[k, :T], None if rewards is None else rewards[k, :T],
                           bool(term[k, T - 1]) if term is not None else False))
    return out


def _flags(path: Path, got: dict[str, np.ndarray], name: str, n: int) -> np.ndarray:
    if name not in got:
        return np.zeros(n, dtype=bool)
    f = got[name]
    if f.shape != (n,) or f.dtype.kind not in "biu" or (f.dtype.kind != "b" and not np.isin(f, (0, 1)).all()):
        raise ImportDataError(path, None, name, f"must be {n} bools (or 0/1), got {f.dtype}{f.shape}")
    return f.astype(bool)


def _npz(path: Path, wanted: set[str], skip: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """The arrays of an npz file (the names in ``wanted``; others are listed as present but
    not read), never unpickled: an object array among them is refused naming it."""
    if not path.is_file():
        raise ImportDataError(path, None, None, "no such file")
    if not zipfile.is_zipfile(path):
        raise ImportDataError(path, None, None, _not_npz(path))
    out: dict[str, np.ndarray] = {}
    skipped = set(skip)
    try:
        with np.load(path, allow_pickle=False) as npz:
            for name in npz.files:
                if name in skipped or name not in wanted:
                    out.setdefault(name, np.zeros(0))  # present, unread
                    continue
                try:
                    out[name] = npz[name]
                except ValueError as e:
                    if "pickle" in str(e).lower() or "object" in str(e).lower():
                        raise ImportDataError(path, None, name, "holds Python objects: it cannot "
                                              "be read without pickle, which is refused") from None
                    raise ImportDataError(path, None, name, f"unreadable ({e})") from None
    except ImportDataError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ImportDataError(path, None, None, f"not a readable .npz file ({e})") from None
    return {k: v for k, v in out.items() if k in wanted and k not in skipped}


def _not_npz(path: Path) -> str:
    with path.open("rb") as f:
        head = f.read(2)
    if head[:1] == b"\x80":
        return ("is a Python pickle; fmlirl never unpickles (an object in it could run code): "
                "save the data as arrays (numpy.savez) or, for imitation's oldest .pkl "
                "trajectories, load them with imitation and save them again with "
                "imitation.data.serialize.save")
    return "is not an .npz file (a zip of .npy arrays)"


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
    a = _npz(path, {"obs", "acts", "indices", "terminal", "rews"}, skip=("infos",))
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
