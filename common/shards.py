"""Demonstration shards: one ``.npz`` file of expert trajectories per client.

Fields (K trajectories, padded to length L):

``observations``
    float32 (K, L, obs_dim) for continuous tasks; int64 (K, L) state indices for finite MDPs.
``actions``
    float32 (K, L, act_dim) in the environment's action units; int64 (K, L) for finite MDPs.
``lengths``
    int64 (K,), each in [1, L]: steps t < lengths[k] are real, the rest is padding.
``terminals`` (optional)
    bool (K, L): the episode really terminated after step t (not a time limit).
``rewards`` (optional)
    float32 (K, L) true rewards, for reporting only: learning never reads them.
``meta``
    a JSON object as a 0-d string: ``env_id`` (required), ``expertise``, ``mean_return``, ``source``.

Files are read member by member with ``allow_pickle=False``: an object array is refused, never
unpickled, and every declared size is checked against a limit before anything is allocated.
"""

from __future__ import annotations

import json
import math
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from importlib.resources import as_file, files
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.lib import format as npformat

REQUIRED = ("observations", "actions", "lengths", "meta")
OPTIONAL = ("terminals", "rewards")


class ShardError(ValueError):
    """A shard that cannot be used; the message names the file and the field."""

    def __init__(self, path: str | Path, field_name: str | None, problem: str) -> None:
        where = f"{path}" + (f": field '{field_name}'" if field_name else "")
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.field = field_name


@dataclass(frozen=True)
class SpaceSpec:
    """What a shard must match: the environment's id and spaces."""

    env_id: str
    kind: Literal["finite", "continuous"]
    obs_dim: int  # number of states for a finite MDP
    act_dim: int  # number of actions for a finite MDP
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Shard:
    observations: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    meta: dict[str, Any]
    terminals: np.ndarray | None = None
    rewards: np.ndarray | None = None
    path: str = field(default="<memory>")

    @property
    def num_trajectories(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def is_finite(self) -> bool:
        return self.observations.ndim == 2

    def mask(self) -> np.ndarray:
        """bool (K, L): True on real steps."""
        L = self.observations.shape[1]
        return np.arange(L)[None, :] < self.lengths[:, None]


def save_shard(path: str | Path, shard: Shard) -> None:
    """Write a shard (compressed npz, no object arrays)."""
    arrays: dict[str, np.ndarray] = {
        "observations": shard.observations,
        "actions": shard.actions,
        "lengths": shard.lengths.astype(np.int64),
        "meta": np.array(json.dumps(shard.meta, sort_keys=True)),
    }
    if shard.terminals is not None:
        arrays["terminals"] = shard.terminals.astype(bool)
    if shard.rewards is not None:
        arrays["rewards"] = shard.rewards.astype(np.float32)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def bundled_shards(env_id: str) -> list[Path]:
    """The shards installed with the package for ``env_id`` (``fmlirl.data``: one per expertise
    level, best first), from a checkout and from a wheel alike; empty if none are bundled."""
    with as_file(files("fmlirl.data")) as root:  # a real directory: the package is not zipped
        return sorted((Path(root) / env_id).glob("*.npz"))


def bundled_envs() -> list[str]:
    """The env ids with bundled shards."""
    with as_file(files("fmlirl.data")) as root:
        return sorted({p.parent.relative_to(root).as_posix() for p in Path(root).rglob("*.npz")
                       if not {"paper", "checkpoints"} & set(p.relative_to(root).parts)})


MAX_SHARD_BYTES = 1 << 30
"""Default limit on the uncompressed size a shard's zip directory may declare (all members)."""

_READ_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError,
    struct.error, OverflowError, KeyError)
"""What zipfile, zlib and numpy raise on corrupt, truncated, encrypted or exotic files."""


def load_shard(path: str | Path, spec: SpaceSpec | None = None, *,
               max_bytes: int = MAX_SHARD_BYTES) -> Shard:
    """Read and validate a shard; raise :class:`ShardError` naming the file and field.

    The file is read member by member as a zip of ``.npy`` arrays: every declared size (the zip's
    uncompressed sizes, each array's shape and dtype) is checked against ``max_bytes`` and
    against the bytes the member holds before anything is allocated, and no member is ever
    unpickled.
    """
    path = Path(path)
    if not path.is_file():
        raise ShardError(path, None, "no such file")
    names, raw = _read_npz(path, max_bytes)
    for name in REQUIRED:
        if name not in raw:
            raise ShardError(path, name, f"missing (the file has {sorted(names)})")
    unknown = names - set(REQUIRED) - set(OPTIONAL)
    if unknown:
        raise ShardError(path, sorted(unknown)[0], "unknown field")
    return _validate(path, raw, spec)


def _read_npz(path: Path, max_bytes: int) -> tuple[set[str], dict[str, np.ndarray]]:
    """The field names of the .npz at ``path`` and its known fields, read within ``max_bytes``."""
    try:
        zf = zipfile.ZipFile(path)
    except _READ_ERRORS as e:
        raise ShardError(path, None, f"not a readable .npz file ({e})") from None
    with zf:
        members: dict[str, zipfile.ZipInfo] = {}
        for info in zf.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if name in members:
                raise ShardError(path, name, "appears twice in the archive")
            members[name] = info
        declared = sum(info.file_size for info in members.values())
        if declared > max_bytes:
            raise ShardError(path, None, f"declares {declared} uncompressed bytes, "
                                         f"limit {max_bytes}")
        raw: dict[str, np.ndarray] = {}
        for name in (*REQUIRED, *OPTIONAL):
            if name in members:
                try:
                    raw[name] = _read_member(zf, members[name], path, name)
                except ShardError:
                    raise
                except _READ_ERRORS as e:
                    raise ShardError(path, name, f"corrupt or truncated data ({e})") from None
    return set(members), raw


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, name: str) -> np.ndarray:
    """One ``.npy`` member: its header is checked against the member's size before reading."""
    with zf.open(info) as f:
        if f.read(len(npformat.MAGIC_PREFIX)) != npformat.MAGIC_PREFIX:
            raise ShardError(path, name, "is not a .npy array")
    with zf.open(info) as f:
        version = npformat.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = npformat.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = npformat.read_array_header_2_0(f)
        else:
            raise ShardError(path, name, f"unsupported .npy format version {version}")
    if dtype.hasobject:
        raise ShardError(path, name, f"holds Python objects (dtype {dtype}): it cannot be read "
                                     "without pickle, which is refused")
    if any(d < 0 for d in shape):
        raise ShardError(path, name, f"declares a negative dimension in shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > info.file_size:
        raise ShardError(path, name, f"declares shape {shape} of {dtype} ({nbytes} bytes), but the "
                                     f"archive member holds {info.file_size} bytes")
    with zf.open(info) as f:
        return np.asarray(npformat.read_array(f, allow_pickle=False))


def _validate(path: Path, raw: dict[str, np.ndarray], spec: SpaceSpec | None) -> Shard:
    meta = _parse_meta(path, raw["meta"])
    obs, act, lengths = raw["observations"], raw["actions"], raw["lengths"]
    finite = obs.ndim == 2
    if finite:
        if obs.dtype != np.int64:
            raise ShardError(path, "observations", f"finite-MDP states must be int64, got {obs.dtype}")
        if act.dtype != np.int64 or act.shape != obs.shape:
            raise ShardError(path, "actions", f"must be int64 of shape {obs.shape}, "
                                              f"got {act.dtype}{act.shape}")
    elif obs.ndim == 3:
        if obs.dtype != np.float32:
            raise ShardError(path, "observations", f"must be float32, got {obs.dtype}")
        if act.dtype != np.float32 or act.ndim != 3 or act.shape[:2] != obs.shape[:2]:
            raise ShardError(path, "actions", f"must be float32 of shape {obs.shape[:2]} + "
                                              f"(act_dim,), got {act.dtype}{act.shape}")
    else:
        raise ShardError(path, "observations", f"must have 2 (finite) or 3 dims, got shape {obs.shape}")
    K, L = obs.shape[:2]
    if K == 0 or L == 0:
        raise ShardError(path, "observations", f"holds no steps (shape {obs.shape})")
    if not finite and (obs.shape[2] == 0 or act.shape[2] == 0):
        # A zero-width array holds no bytes whatever K and L declare: refuse it before the
        # (K, L) masks derived from it are allocated.
        raise ShardError(path, "observations" if obs.shape[2] == 0 else "actions",
                         f"has no features (shape {(obs if obs.shape[2] == 0 else act).shape})")
    if lengths.dtype.kind not in "iu" or lengths.shape != (K,):
        raise ShardError(path, "lengths", f"must be integers of shape ({K},), "
                                          f"got {lengths.dtype}{lengths.shape}")
    lengths = lengths.astype(np.int64)
    if (lengths < 1).any() or (lengths > L).any():
        bad = int(np.flatnonzero((lengths < 1) | (lengths > L))[0])
        raise ShardError(path, "lengths", f"lengths[{bad}] = {lengths[bad]} outside [1, {L}]")
    if not finite:
        for name, arr in (("observations", obs), ("actions", act)):
            if not np.isfinite(arr).all():
                raise ShardError(path, name, "contains NaN or Inf")
    terminals = raw.get("terminals")
    if terminals is not None and (terminals.dtype != np.bool_ or terminals.shape != (K, L)):
        raise ShardError(path, "terminals", f"must be bool of shape ({K}, {L}), "
                                            f"got {terminals.dtype}{terminals.shape}")
    rewards = raw.get("rewards")
    if rewards is not None:
        if rewards.dtype.kind != "f" or rewards.shape != (K, L):
            raise ShardError(path, "rewards", f"must be float of shape ({K}, {L}), "
                                              f"got {rewards.dtype}{rewards.shape}")
        if not np.isfinite(rewards).all():
            raise ShardError(path, "rewards", "contains NaN or Inf")
    shard = Shard(obs, act, lengths, meta, terminals, rewards, str(path))
    if spec is not None:
        check_against(shard, spec)
    return shard


def _parse_meta(path: Path, meta: np.ndarray) -> dict[str, Any]:
    if meta.dtype.kind != "U" or meta.shape != ():
        raise ShardError(path, "meta", f"must be a 0-d JSON string, got {meta.dtype}{meta.shape}")
    try:
        parsed = json.loads(str(meta))
    except (ValueError, RecursionError) as e:  # JSONDecodeError, overlong ints, deep nesting
        raise ShardError(path, "meta", f"is not valid JSON ({type(e).__name__}: "
                                       f"{str(e)[:200]})") from None
    if not isinstance(parsed, dict) or not isinstance(parsed.get("env_id"), str):
        raise ShardError(path, "meta", "must be a JSON object with a string 'env_id'")
    return parsed


def check_against(shard: Shard, spec: SpaceSpec) -> None:
    """Check a shard against an environment's id and spaces."""
    path = shard.path
    if shard.meta["env_id"] != spec.env_id:
        raise ShardError(path, "meta", f"env_id is {shard.meta['env_id']!r}, "
                                       f"but the environment is {spec.env_id!r}")
    mask = shard.mask()
    if spec.kind == "finite":
        if not shard.is_finite:
            raise ShardError(path, "observations", f"{spec.env_id} is a finite MDP: expected "
                                                   "int64 (K, L) state indices")
        for name, arr, n in (("observations", shard.observations, spec.obs_dim),
                             ("actions", shard.actions, spec.act_dim)):
            real = arr[mask]
            if real.min() < 0 or real.max() >= n:
                raise ShardError(path, name, f"indices must lie in [0, {n}), "
                                             f"got [{real.min()}, {real.max()}]")
        return
    if shard.is_finite:
        raise ShardError(path, "observations", f"{spec.env_id} is continuous: expected "
                                               "float32 (K, L, obs_dim)")
    if shard.observations.shape[2] != spec.obs_dim:
        raise ShardError(path, "observations", f"obs_dim is {shard.observations.shape[2]}, "
                                               f"{spec.env_id} has {spec.obs_dim}")
    if shard.actions.shape[2] != spec.act_dim:
        raise ShardError(path, "actions", f"act_dim is {shard.actions.shape[2]}, "
                                          f"{spec.env_id} has {spec.act_dim}")
    if spec.action_low is not None and spec.action_high is not None:
        real = shard.actions[mask]
        lo, hi = np.asarray(spec.action_low), np.asarray(spec.action_high)
        tol = 1e-5 * np.maximum(1.0, hi - lo)
        if (real < lo - tol).any() or (real > hi + tol).any():
            raise ShardError(path, "actions", f"outside the action bounds [{lo}, {hi}] "
                                              f"of {spec.env_id}")


def summary(shard: Shard) -> str:
    """A human-readable summary, for ``fml inspect``."""
    kind = "finite MDP" if shard.is_finite else "continuous"
    lines = [
        f"file:          {shard.path}",
        f"env_id:        {shard.meta['env_id']}  ({kind})",
        f"trajectories:  {shard.num_trajectories}  (padded length {shard.observations.shape[1]})",
        f"steps:         {shard.num_steps}  (lengths {shard.lengths.min()}..{shard.lengths.max()})",
        f"observations:  {shard.observations.dtype}{tuple(shard.observations.shape)}",
        f"actions:       {shard.actions.dtype}{tuple(shard.actions.shape)}",
    ]
    if shard.terminals is not None:
        lines.append(f"terminations:  {int(shard.terminals.sum())}")
    if shard.rewards is not None:
        returns = (shard.rewards * shard.mask()).sum(axis=1)
        lines.append(f"true return:   {returns.mean():.3f} +/- {returns.std():.3f} (undiscounted, "
                     "from the stored rewards)")
    for key in sorted(k for k in shard.meta if k != "env_id"):
        lines.append(f"meta.{key}: {shard.meta[key]}")
    return "\n".join(lines)
