"""``fml import minari|imitation|arrays`` and ``fml export minari``: demonstrations in and out.

    fml import minari DATASET [--out SHARD.npz] [--env ENV]
    fml import imitation PATH --env ENV [--out SHARD.npz]
    fml import arrays EPISODES.npz [--out SHARD.npz] [--env ENV]
    fml export minari SHARD.npz --out DIR [--dataset-id ID] [--format hdf5|arrow]

The readers live in :mod:`fmlirl.common.importers`; here the env id is settled (``--env`` over
what the data records), the shard is written and read back against the env's spaces as
``fml inspect --check-env`` does, and its summary printed. Errors are one line (exit 2).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from gymnasium import error as gym_error

from fmlirl.common.config import ConfigError
from fmlirl.common.importers import (
    Episode,
    dataset_id_for,
    episodes_to_shard,
    export_minari,
    read_arrays,
    read_imitation,
    read_minari,
    write_shard,
)
from fmlirl.common.shards import ShardError, SpaceSpec, load_shard, summary
from fmlirl.irl.factory import is_finite, space_spec


def add_import_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", required=True)
    m = sub.add_parser("minari", help="a Minari dataset on disk (HDF5 or Arrow; the minari extra)")
    m.add_argument("dataset", help="a dataset id under the Minari root (MINARI_DATASETS_PATH, "
                   "default ~/.minari/datasets) or a dataset directory; nothing is downloaded")
    i = sub.add_parser("imitation", help="trajectories saved by imitation.data.serialize.save "
                       "(a datasets directory: the imitation extra, pyarrow; or the older .npz)")
    i.add_argument("path")
    a = sub.add_parser("arrays", help="plain npz episode arrays (docs/data.md)")
    a.add_argument("path")
    for q in (m, i, a):
        q.add_argument("--out", help="the shard to write (default: ./<name>.shard.npz)")
        q.add_argument("--env", required=q is i,
                       help="the env id (default: the one the data records)" if q is not i else
                       "the env id (imitation's files record none)")
        q.add_argument("--expertise", help="meta.expertise of the shard (a label: expert, ...)")
    p.set_defaults(func=run_import)


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", required=True)
    m = sub.add_parser("minari", help="a shard as a Minari dataset (the minari extra)")
    m.add_argument("shard")
    m.add_argument("--out", required=True, help="the dataset directory to create (under the "
                   "Minari root as <root>/<dataset id>, minari.load_dataset finds it by id)")
    m.add_argument("--dataset-id", help="the dataset's id (default: the directory's name, "
                   "with -v0 when it has no version)")
    m.add_argument("--format", dest="data_format", choices=("hdf5", "arrow"), default="hdf5",
                   help="Minari's storage (default hdf5)")
    p.set_defaults(func=run_export)


def _space(env_id: str, source: str | Path) -> SpaceSpec:
    try:
        return space_spec(env_id)
    except (gym_error.Error, ValueError) as e:
        raise ShardError(source, "meta", f"env_id {env_id!r} is not a known environment "
                         f"({e})") from None


def _max_episode_steps(env_id: str) -> int | None:
    if is_finite(env_id):
        return None
    try:
        import gymnasium as gym

        return gym.spec(env_id).max_episode_steps
    except gym_error.Error:
        return None


def run_import(args: argparse.Namespace) -> int:
    source = args.dataset if args.format == "minari" else args.path
    recorded: str | None = None
    meta: dict[str, Any] = {"import_format": args.format}
    episodes: list[Episode]
    if args.format == "minari":
        episodes, recorded, extra = read_minari(source)
        meta.update(extra)
    elif args.format == "arrays":
        episodes, recorded = read_arrays(source)
    else:
        episodes = read_imitation(source, _max_episode_steps(args.env))
    env_id = args.env or recorded
    if not env_id:
        raise ConfigError(f"{source}: the data records no env id: give --env")
    notes = []
    if args.env and recorded and args.env != recorded:
        notes.append(f"env: the data records {recorded!r}; imported for --env {args.env!r}")
    spec = _space(env_id, source)
    if args.expertise:
        meta["expertise"] = args.expertise
    shard, cast_notes = episodes_to_shard(episodes, spec, source, meta)
    notes += cast_notes
    if notes:
        shard.meta["import_notes"] = notes
    name = Path(str(source).rstrip("/")).name.removesuffix(".npz") or "imported"
    out = Path(args.out) if args.out else Path(f"{name}.shard.npz")
    written = write_shard(out, shard, spec)
    for note in notes:
        print(f"fml: note: {note}", file=sys.stderr)
    print(summary(written))
    return 0


def run_export(args: argparse.Namespace) -> int:
    shard = load_shard(args.shard)
    env_id = shard.meta["env_id"]
    spec = _space(env_id, args.shard)
    load_shard(args.shard, spec)
    obs_space, act_space, gym_id = _spaces(env_id, spec)
    dataset_id = args.dataset_id or dataset_id_for(args.out)
    out = export_minari(shard, args.out, dataset_id, obs_space, act_space, gym_id,
                        args.data_format)
    print(f"fml export minari: {shard.num_trajectories} episodes, {shard.num_steps} steps of "
          f"{env_id} -> {out} (dataset id {dataset_id}, {args.data_format})")
    return 0


def _spaces(env_id: str, spec: SpaceSpec) -> tuple[Any, Any, str | None]:
    """The observation and action spaces of ``env_id`` and its gymnasium id (None for a finite
    MDP of fmlirl's own, which gymnasium does not know)."""
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except gym_error.Error:
        return gym.spaces.Discrete(spec.obs_dim), gym.spaces.Discrete(spec.act_dim), None
    try:
        return env.observation_space, env.action_space, env_id
    finally:
        env.close()
