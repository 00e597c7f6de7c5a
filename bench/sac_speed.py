"""Time one SAC gradient update of ours against stable-baselines3's, same sizes, same threads.

Run: python -m fmlirl.irl.bench_sac [--batch-size 256] [--hidden 256] [--threads N] [--env ID]
The last printed line is `ratio=<ours/SB3>` (lower is better for us).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from fmlirl.irl.sac import SAC, ReplayBuffer, SACConfig

_FILL = 10_000  # random transitions in each replay buffer before timing
_BLOCK = 10  # updates per timed block; blocks of ours and SB3's alternate


class _SpacesOnly(gym.Env[np.ndarray, np.ndarray]):
    """An env that only carries Box spaces: SB3's `train` never steps the env, it needs the dims."""

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)


def _time_block(fn: Callable[[], object], n: int) -> list[float]:
    """Wall-clock seconds of each of `n` calls of `fn`."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _sb3_model(batch_size: int, hidden: int, obs_dim: int, act_dim: int, data: Any) -> Any:
    """An SB3 SAC with fixed alpha 0.2, matching our defaults, and a filled replay buffer."""
    from stable_baselines3 import SAC as SB3SAC  # optional extra: stable-baselines3 (fmlirl[bench])
    from stable_baselines3.common.logger import Logger  # optional extra: as above

    with torch.random.fork_rng(devices=[]):  # SB3's init draws from torch's global RNG
        torch.manual_seed(0)
        model = SB3SAC(
            "MlpPolicy",
            _SpacesOnly(obs_dim, act_dim),
            policy_kwargs={"net_arch": [hidden, hidden]},
            batch_size=batch_size,
            learning_starts=0,
            ent_coef=0.2,
            learning_rate=1e-3,
            buffer_size=_FILL,
            device="cpu",
        )
    model.set_logger(Logger(folder=None, output_formats=[]))  # train() records losses
    obs, act, rew, next_obs = data
    buffer = model.replay_buffer
    assert buffer is not None
    for i in range(_FILL):
        buffer.add(
            obs[i : i + 1], next_obs[i : i + 1], act[i : i + 1], rew[i : i + 1],
            np.zeros(1), [{}],
        )  # fmt: skip
    return model


def sac_speed(
    batch_size: int = 256,
    hidden: int = 256,
    obs_dim: int = 11,
    act_dim: int = 3,
    iters: int = 300,
    warmup: int = 30,
    threads: int | None = None,
) -> dict[str, float]:
    """Median milliseconds of one gradient update (including the buffer sample) of ours and of
    SB3's SAC, measured in alternating blocks; returns ours_ms, sb3_ms, ratio, threads."""
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        rng = np.random.default_rng(0)
        data = (
            rng.standard_normal((_FILL, obs_dim)).astype(np.float32),
            rng.uniform(-1.0, 1.0, (_FILL, act_dim)).astype(np.float32),
            rng.standard_normal(_FILL).astype(np.float32),
            rng.standard_normal((_FILL, obs_dim)).astype(np.float32),
        )
        config = SACConfig(hidden=(hidden, hidden), batch_size=batch_size, alpha=0.2)
        ours = SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), config, seed=0)
        buffer = ReplayBuffer(obs_dim, act_dim, _FILL)
        for o, a, r, o2 in zip(*data, strict=True):
            buffer.add(o, a, float(r), o2, False)
        sb3 = _sb3_model(batch_size, hidden, obs_dim, act_dim, data)

        def ours_step() -> None:
            ours.update(buffer.sample(batch_size, ours.generator))

        def sb3_step() -> None:
            sb3.train(gradient_steps=1, batch_size=batch_size)

        _time_block(ours_step, warmup)
        _time_block(sb3_step, warmup)
        ours_t: list[float] = []
        sb3_t: list[float] = []
        while len(ours_t) < iters:  # alternate so machine noise hits both equally
            n = min(_BLOCK, iters - len(ours_t))
            ours_t += _time_block(ours_step, n)
            sb3_t += _time_block(sb3_step, n)
        ours_ms = 1e3 * float(np.median(ours_t))
        sb3_ms = 1e3 * float(np.median(sb3_t))
        return {
            "ours_ms": ours_ms,
            "sb3_ms": sb3_ms,
            "ratio": ours_ms / sb3_ms,
            "threads": float(torch.get_num_threads()),
        }
    finally:
        torch.set_num_threads(previous_threads)


def main(argv: list[str] | None = None) -> int:
    """CLI: print a table of ms per update and, as the last line, `ratio=<ours/SB3>`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden", type=int, default=256, help="width of both hidden layers")
    parser.add_argument("--iters", type=int, default=300, help="timed updates of each")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: current)")
    parser.add_argument("--env", default="Hopper-v5", help="gymnasium env to take dims from")
    args = parser.parse_args(argv)
    env = gym.make(args.env)
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    env.close()
    if obs_shape is None or act_shape is None:
        parser.error(f"{args.env} has no flat Box spaces")
    obs_dim, act_dim = int(np.prod(obs_shape)), int(np.prod(act_shape))
    r = sac_speed(args.batch_size, args.hidden, obs_dim, act_dim, args.iters, threads=args.threads)
    import stable_baselines3  # optional extra: stable-baselines3 (fmlirl[bench])

    print(f"env={args.env} obs={obs_dim} act={act_dim} hidden={args.hidden}x{args.hidden} "
          f"batch={args.batch_size} iters={args.iters} threads={int(r['threads'])} "
          f"torch={torch.__version__} sb3={stable_baselines3.__version__}")  # fmt: skip
    print(f"{'impl':<8}{'ms/update':>12}")
    print(f"{'ours':<8}{r['ours_ms']:>12.3f}")
    print(f"{'sb3':<8}{r['sb3_ms']:>12.3f}")
    print(f"ratio={r['ratio']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
