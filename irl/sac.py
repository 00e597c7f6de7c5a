"""Soft actor-critic (SAC): the lower level for continuous control.

The entropy temperature alpha is fixed (the ML-IRL reference code) unless
``SACConfig.target_entropy`` is set; then SAC's automatic entropy tuning adapts it after each
update so that the policy's entropy tracks the target, whatever the reward's scale.

Actions live in a normalised box [-1, 1]^act_dim everywhere inside this module (actor output,
replay buffer, critic input); `SAC.to_env` / `SAC.from_env` convert to and from the env's bounds.
All randomness after construction (action noise, uniform warm-up actions, buffer sampling) comes
from `SAC.generator`, so runs are reproducible without touching torch's global RNG.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import Tensor
from tqdm import tqdm

from fmlirl.irl.device import CPU, cpu_clone, moved, normal, on_cpu, to_device, to_numpy
from fmlirl.irl.flat import FlatAdam, FlatParameters
from fmlirl.irl.sac_fast import FastUpdate
from fmlirl.irl.sac_nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Actor,
    Batch,
    TwinQ,
    UpdateResult,
    actor_tensors,
    stacked_actions,
)
from fmlirl.irl.sac_reference import ReferenceUpdate

__all__ = ["LOG_STD_MAX", "LOG_STD_MIN", "SAC", "Actor", "Batch", "ReplayBuffer", "Rollouts",
           "SACConfig", "TwinQ", "evaluate", "evaluate_rollouts", "train_sac"]
EVAL_SEED_OFFSET = 10_000  # train_sac evaluates on env seeds disjoint from the training env's seed


class SACConfig(BaseModel):
    """Hyper-parameters of SAC; defaults follow the ML-IRL reference code (fixed alpha)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    hidden: tuple[int, ...] = Field((256, 256), description="hidden widths of actor and each Q")
    actor_lr: float = Field(1e-3, gt=0, description="Adam learning rate of the actor")
    critic_lr: float = Field(1e-3, gt=0, description="Adam learning rate of the twin critic")
    alpha: float = Field(0.2, ge=0, description="entropy temperature: fixed, or the tuned one's "
                         "starting value (see target_entropy)")
    target_entropy: float | Literal["auto"] | None = Field(
        None, description="None: alpha stays fixed (the reference code). A number: automatic "
        "entropy tuning, a gradient step on log alpha after every update towards a policy "
        "entropy of this many nats; 'auto': -act_dim (Haarnoja et al. 2018, SB3, CleanRL)")
    alpha_lr: float = Field(3e-4, gt=0, description="Adam learning rate of log alpha (tuning only)")
    gamma: float = Field(0.99, ge=0, le=1, description="discount factor")
    tau: float = Field(0.005, gt=0, le=1, description="polyak rate: target <- (1-tau) target + tau online")
    batch_size: int = Field(100, ge=1, description="transitions per gradient update")
    buffer_size: int = Field(1_000_000, ge=1, description="replay buffer capacity (transitions)")
    start_steps: int = Field(1000, ge=0, description="env steps with uniform-random actions and no "
                             "updates before learning starts; an IRL learner counts all its learning "
                             "env steps, its agent trajectories' included")
    updates_per_step: int = Field(1, ge=1, description="gradient updates per env step after start_steps")
    impl: Literal["fast", "reference"] = Field(
        "fast", description="how an update computes its gradients: fast (hand-written, "
        "fmlirl.irl.sac_fast) or reference (plain autograd, fmlirl.irl.sac_reference); the same "
        "maths, equal to float rounding")

    @field_validator("hidden")
    @classmethod
    def _positive_widths(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or min(v) < 1:
            raise ValueError("hidden must be a non-empty tuple of positive widths")
        return v

    @model_validator(mode="after")
    def _tuned_alpha_positive(self) -> SACConfig:
        if self.target_entropy is not None and self.alpha <= 0:
            raise ValueError("automatic entropy tuning (target_entropy) needs alpha > 0 to start from")
        return self


class TemperatureTuner:
    """SAC's automatic entropy tuning: Adam on log alpha with the loss
    -log_alpha (logp + target_entropy), logp the policy's log-probabilities of the last update
    (its gradient is entropy - target: alpha falls while the policy is broader than the target).
    Plain floats: the temperature is local learner state that never leaves a client."""

    BETAS, EPS = (0.9, 0.999), 1e-8

    def __init__(self, alpha: float, target_entropy: float, lr: float) -> None:
        self.log_alpha, self.target_entropy, self.lr = math.log(alpha), target_entropy, lr
        self.m = self.v = 0.0
        self.t = 0

    @property
    def alpha(self) -> float:
        return math.exp(self.log_alpha)

    def step(self, logp: Tensor) -> float:
        """One Adam step from the batch's log-probabilities; returns the new alpha."""
        grad = -(float(logp.mean()) + self.target_entropy)
        b1, b2 = self.BETAS
        self.t += 1
        self.m = b1 * self.m + (1 - b1) * grad
        self.v = b2 * self.v + (1 - b2) * grad * grad
        m_hat, v_hat = self.m / (1 - b1 ** self.t), self.v / (1 - b2 ** self.t)
        self.log_alpha -= self.lr * m_hat / (math.sqrt(v_hat) + self.EPS)
        return self.alpha


class ReplayBuffer:
    """FIFO buffer of transitions in one float32 table, grown by doubling up to `capacity`.

    A row is [obs | act | reward | next_obs | terminal], so a sample is a single gather. The
    table stays on the CPU whatever the learners' device (irl/device.py): `sample` moves the
    gathered batch there.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.obs_dim, self.act_dim, self.capacity = obs_dim, act_dim, capacity
        self._width = 2 * obs_dim + act_dim + 2
        self._table = torch.empty((min(capacity, 1024), self._width), dtype=torch.float32, device=CPU)
        self._np = self._table.numpy()  # shares memory: numpy slice writes are cheaper per add
        self._next = 0  # row the next transition is written to
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self, obs: np.ndarray, act: np.ndarray, reward: float, next_obs: np.ndarray, terminal: bool
    ) -> None:
        """Store one transition (`act` normalised to [-1, 1]), overwriting the oldest when full."""
        if self._next == self._table.shape[0] and self._next < self.capacity:
            grown = torch.empty((min(2 * self._next, self.capacity), self._width), dtype=torch.float32,
                                device=CPU)
            grown[: self._next] = self._table
            self._table, self._np = grown, grown.numpy()
        o, a = self.obs_dim, self.act_dim
        row = self._np[self._next]
        row[:o] = obs
        row[o : o + a] = act
        row[o + a] = reward
        row[o + a + 1 : 2 * o + a + 1] = next_obs
        row[-1] = float(terminal)
        self._next = (self._next + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Sample `batch_size` transitions uniformly with replacement (views of one gather, on
        the learners' device)."""
        return self.split(to_device(self.sample_rows(batch_size, generator)))

    def sample_rows(self, batch_size: int, generator: torch.Generator,
                    out: Tensor | None = None) -> Tensor:
        """The rows of `sample` (batch_size, width) on the CPU, gathered into ``out`` if given."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self._size, (batch_size,), generator=generator, device=CPU)
        return torch.index_select(self._table, 0, idx, out=out) if out is not None \
            else self._table.index_select(0, idx)

    def split(self, rows: Tensor) -> Batch:
        """A `Batch` of views of rows (..., width) of this buffer's layout."""
        o, a = self.obs_dim, self.act_dim
        return Batch(rows[..., :o], rows[..., o : o + a], rows[..., o + a],
                     rows[..., o + a + 1 : -1], rows[..., -1])


def _split_seed(seed: int) -> tuple[int, int]:
    """Two independent seeds (init, sampling), so init draws and noise draws are not correlated."""
    init_seed, sample_seed = np.random.SeedSequence(seed).generate_state(2)
    return int(init_seed), int(sample_seed)


def normalise_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An action in the env's bounds [low, high] as the learners see it, in [-1, 1] (clipped):
    what the reward net and SAC read (`SAC.from_env`; a loaded reward, irl/reward_file.py)."""
    scaled = 2.0 * (np.asarray(action) - low) / (high - low)
    return np.clip(scaled - 1.0, -1.0, 1.0)


class SAC:
    """SAC agent: twin Q with min-of-targets, polyak-averaged target critic, alpha fixed or tuned.

    Each network's parameters live in one flat vector (:class:`~fmlirl.irl.flat.FlatParameters`),
    so an Adam step and the target's average are one vector operation each; ``config.impl``
    picks how an update computes its gradients (the fast or the reference implementation).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        config: SACConfig,
        seed: int,
    ) -> None:
        self.obs_dim, self.act_dim, self.config = obs_dim, act_dim, config
        self.action_low = np.asarray(action_low, dtype=np.float64).reshape(act_dim)
        self.action_high = np.asarray(action_high, dtype=np.float64).reshape(act_dim)
        if not (np.all(np.isfinite(self.action_low)) and np.all(np.isfinite(self.action_high))):
            raise ValueError("SAC needs finite action bounds")
        init_seed, sample_seed = _split_seed(seed)
        # seeded init on the CPU (the same networks on every device) without disturbing the
        # global RNG, then moved to the learners' device
        with torch.random.fork_rng(devices=[]), on_cpu():
            torch.manual_seed(init_seed)
            actor = Actor(obs_dim, act_dim, config.hidden)
            critic = TwinQ(obs_dim + act_dim, config.hidden)
        self.actor, self.critic = moved(actor), moved(critic)
        self.critic.refresh()
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.generator = torch.Generator().manual_seed(sample_seed)
        self._flatten()
        self.actor_opt = FlatAdam(self.actor_flat, config.actor_lr)
        self.critic_opt = FlatAdam(self.critic_flat, config.critic_lr)
        self.alpha = config.alpha
        """The entropy temperature the next update uses (config.alpha unless tuned)."""
        self.tuner: TemperatureTuner | None = None
        if config.target_entropy is not None:
            target = -float(act_dim) if config.target_entropy == "auto" else config.target_entropy
            self.tuner = TemperatureTuner(config.alpha, target, config.alpha_lr)
        self.last_update: UpdateResult | None = None
        """Tensors of the last update (views of buffers the next one overwrites), for metrics()."""

    def _flatten(self) -> None:
        """Move each network's parameters into its flat vector; (re)build the update."""
        self.actor_flat = FlatParameters(list(self.actor.parameters()))
        self.critic_flat = FlatParameters(list(self.critic.parameters()))
        self.target_flat = FlatParameters(list(self.critic_target.parameters()))
        impl = FastUpdate if self.config.impl == "fast" else ReferenceUpdate
        self._update = impl(self)

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Normalised action(s) in [-1, 1]: shape (act_dim,) for 1-D obs, (n, act_dim) for 2-D."""
        x = torch.as_tensor(obs, dtype=torch.float32)
        single = x.dim() == 1
        x = x.unsqueeze(0) if single else x
        with torch.no_grad():
            if deterministic:
                a = self.actor.mean_action(x)
            else:
                a, _ = self.actor(x, normal((x.shape[0], self.act_dim), self.generator))
        out = to_numpy(a)
        return out[0] if single else out

    def sample_actions(self, obs: Tensor, noise: Tensor) -> Tensor:
        """Actions tanh(mean + std * noise) of the stochastic policy, (K, act), for obs (K, obs)
        and the caller's noise (K, act), no gradient: what training and the agent's trajectories
        act with, computed as a batch of one (:func:`fmlirl.irl.sac_nets.stacked_actions`) so
        that a client acting alone and in a batch of clients gets the same bits."""
        with torch.no_grad():
            actor = [t.unsqueeze(0) for t in actor_tensors(self.actor)]
            return stacked_actions(actor, obs.unsqueeze(0), noise.unsqueeze(0))[0]

    def to_env(self, action: np.ndarray) -> np.ndarray:
        """Map a normalised action in [-1, 1] to the env's bounds (affine)."""
        return self.action_low + (np.asarray(action) + 1.0) * 0.5 * (self.action_high - self.action_low)

    def from_env(self, action: np.ndarray) -> np.ndarray:
        """Map an env-bounded action to [-1, 1] (clipped), the inverse of `to_env`."""
        return normalise_action(action, self.action_low, self.action_high)

    def update(self, batch: Batch) -> None:
        """One SAC gradient step (critic, then actor on the updated critic, then polyak), using
        `batch.reward` as given; the bootstrap is masked by (1 - terminal).

        The maths (:mod:`fmlirl.irl.sac_reference` writes it in plain autograd):
            next_act, next_logp = actor(next_obs, noise[1])        # no gradient
            target = reward + gamma (1 - terminal) (min_e Q_targ_e(next_obs, next_act) - alpha next_logp)
            critic step on sum_e mean_b (Q_e(obs, act) - target)^2
            pi, logp = actor(obs, noise[0])                        # the same, pre-update actor
            actor step on mean_b (alpha logp - min_e Q_e(obs, pi)), Q the updated critic, frozen
            Q_targ <- Q_targ + tau (Q - Q_targ)
            then, with automatic entropy tuning, one step on log alpha (`TemperatureTuner`)
        ``noise`` (2, B, act) is drawn first from `generator`, whichever implementation runs."""
        noise = normal((2, batch.obs.shape[0], self.act_dim), self.generator)
        self.last_update = self._update(batch, noise)
        if self.tuner is not None:
            self.alpha = self.tuner.step(self.last_update.logp)

    @property
    def tuned(self) -> bool:
        """Whether alpha is tuned (``config.target_entropy`` set) rather than fixed."""
        return self.tuner is not None

    def polyak(self) -> None:
        """Q_targ <- Q_targ + tau (Q - Q_targ), every parameter at once."""
        self.target_flat.data.lerp_(self.critic_flat.data, self.config.tau)

    def metrics(self) -> dict[str, float]:
        """Scalars of the last update (empty before the first); the only place that syncs."""
        if self.last_update is None:
            return {}
        diff, q_pi_min, q, logp = self.last_update
        out = {
            "sac/critic_loss": diff.square().mean(1).sum().item(),
            "sac/actor_loss": (self.alpha * logp - q_pi_min).mean().item(),
            "sac/q_mean": q.mean().item(),
            "sac/entropy": -logp.mean().item(),
        }
        if self.tuner is not None:
            out["sac/alpha"] = self.alpha
        return out

    def __getstate__(self) -> dict[str, Any]:
        # A copy (deepcopy, pickle) gets the networks' values but not the flat vectors they are
        # views of, nor the update's buffers: __setstate__ moves them into new vectors.
        state = self.__dict__.copy()
        for key in ("actor_flat", "critic_flat", "target_flat", "_update"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._flatten()
        self.actor_opt.rebind(self.actor_flat)
        self.critic_opt.rebind(self.critic_flat)

    def critic_state(self) -> dict[str, Tensor]:
        """Clones of the online critic's parameters, by name, on the CPU."""
        return {k: cpu_clone(v) for k, v in self.critic.named_parameters()}

    def load_critic(self, state: dict[str, Tensor]) -> None:
        """Load the online critic AND copy it into the target critic: after a federated sync the
        target restarts from the averaged Q. Adam moments are left untouched."""
        self.critic.load_state_dict(state)
        self.critic_target.load_state_dict(state)

    def actor_state(self) -> dict[str, Tensor]:
        """Clones of the actor's parameters, by name, on the CPU."""
        return {k: cpu_clone(v) for k, v in self.actor.named_parameters()}

    def load_actor(self, state: dict[str, Tensor]) -> None:
        """Load the actor's parameters in place (Adam moments are left untouched)."""
        self.actor.load_state_dict(state)


def _box_dims(env: gym.Env) -> tuple[int, int, np.ndarray, np.ndarray]:
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(act_space, gym.spaces.Box) or obs_space.shape is None:
        raise ValueError("SAC needs a Box action space and a flat observation space")
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    return obs_dim, act_dim, act_space.low, act_space.high


def evaluate(env_id: str, sac: SAC, episodes: int, seed: int, deterministic: bool = True) -> list[float]:
    """True-reward returns of `episodes` episodes on a fresh env, reset with seed, seed+1, ...
    Deterministic uses the mean action; otherwise noise comes from `sac.generator`."""
    return evaluate_rollouts(env_id, sac, episodes, seed, deterministic).returns


class Rollouts(NamedTuple):
    """Evaluation episodes: each one's true return and length, and ``components``, the mean over
    episodes of each episode's sum of every numeric ``info["reward_*"]`` term the env reports
    (MuJoCo v5: e.g. ``reward_dist`` and ``reward_ctrl`` for Reacher, ``reward_forward`` and
    ``reward_ctrl`` for HalfCheetah); empty for an env that reports none."""

    returns: list[float]
    lengths: list[int]
    components: dict[str, float]


def evaluate_rollouts(env_id: str, sac: SAC, episodes: int, seed: int,
                      deterministic: bool = True) -> Rollouts:
    """`evaluate`'s episodes with their lengths and the env's reward components."""
    env = gym.make(env_id)
    returns, lengths = [], []
    sums: dict[str, float] = {}
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            total, done, steps = 0.0, False, 0
            while not done:
                action = sac.to_env(sac.act(np.ravel(obs), deterministic=deterministic))
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                for key, value in info.items():
                    if key.startswith("reward_") and isinstance(value, (int, float, np.number)):
                        sums[key] = sums.get(key, 0.0) + float(value)
                steps += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
    return Rollouts(returns, lengths, {k: v / max(episodes, 1) for k, v in sorted(sums.items())})


def train_sac(
    env_id: str,
    total_steps: int,
    config: SACConfig,
    seed: int,
    eval_every: int = 0,
    eval_episodes: int = 5,
    progress: bool = True,
    callback: Callable[[int, SAC], None] | None = None,
) -> tuple[SAC, list[tuple[int, float]]]:
    """Plain SAC on the env's true reward for `total_steps` env steps.

    The first `config.start_steps` actions are uniform in [-1, 1]; after that each step does
    `updates_per_step` updates. Truncation (time limit) bootstraps, termination does not.
    Every `eval_every` steps (0: never) the mean deterministic return over `eval_episodes`
    episodes (env seeds from seed + EVAL_SEED_OFFSET) is recorded as (step, mean return).
    `callback(step, sac)` runs after every env step and its updates.
    """
    env = gym.make(env_id)
    obs_dim, act_dim, low, high = _box_dims(env)
    sac = SAC(obs_dim, act_dim, low, high, config, seed)
    buffer = ReplayBuffer(obs_dim, act_dim, config.buffer_size)
    history: list[tuple[int, float]] = []
    obs = np.ravel(env.reset(seed=seed)[0])
    bar = tqdm(range(1, total_steps + 1), disable=not progress, desc=f"SAC {env_id}")
    try:
        for step in bar:
            if step <= config.start_steps:
                action = (torch.rand(act_dim, generator=sac.generator, device=CPU) * 2.0 - 1.0).numpy()
            else:
                action = sac.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(sac.to_env(action))
            next_obs = np.ravel(next_obs)
            buffer.add(obs, action, float(reward), next_obs, bool(terminated))
            obs = np.ravel(env.reset()[0]) if terminated or truncated else next_obs
            if step > config.start_steps and len(buffer) >= config.batch_size:
                for _ in range(config.updates_per_step):
                    sac.update(buffer.sample(config.batch_size, sac.generator))
            if eval_every > 0 and step % eval_every == 0:
                mean_return = float(np.mean(evaluate(env_id, sac, eval_episodes, seed + EVAL_SEED_OFFSET)))
                history.append((step, mean_return))
                bar.set_postfix(eval_return=f"{mean_return:.1f}")
            if callback is not None:
                callback(step, sac)
    finally:
        bar.close()
        env.close()
    return sac, history
