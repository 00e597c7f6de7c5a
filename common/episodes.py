"""Episodes into a shard: the checks every import of demonstrations shares, and plain npz
episode arrays (``fml import arrays``).

Every reader (here and :mod:`fmlirl.common.importers`) yields :class:`Episode` objects (one
episode's steps, in the order the env gave them: observation t is the one action t was taken
in), and :func:`episodes_to_shard` checks each episode against the environment's spaces and
builds the shard, so a bad episode is refused with one line naming the file, the episode and the
field (:class:`ImportDataError`). A step is *terminal* only where the episode really terminated;
a time limit (a truncation) is not. npz files are read with ``allow_pickle=False``.
"""

from __future__ import annotations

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
    arrays = read_npz(path, set().union(*ARRAY_FIELDS.values()))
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


def read_npz(path: Path, wanted: set[str], skip: Iterable[str] = ()) -> dict[str, np.ndarray]:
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


