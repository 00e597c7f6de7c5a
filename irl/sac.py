"""Soft actor-critic (SAC) with a fixed entropy temperature: the lower level for continuous control.

Actions live in a normalised box [-1, 1]^act_dim everywhere inside this module (actor output,
replay buffer, critic input); `SAC.to_env` / `SAC.from_env` convert to and from the env's bounds.
All randomness after construction (action noise, uniform warm-up actions, buffer sampling) comes
from `SAC.generator`, so runs are reproducible without touching torch's global RNG.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor, nn
from tqdm import tqdm

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
# Gaussian normaliser plus the constant of the tanh correction log(1 - tanh(u)^2), per action dim.
_LOGP_CONST = 0.5 * math.log(2.0 * math.pi) + 2.0 * math.log(2.0)
EVAL_SEED_OFFSET = 10_000  # train_sac evaluates on env seeds disjoint from the training env's seed


class SACConfig(BaseModel):
    """Hyper-parameters of SAC; defaults follow the ML-IRL reference code (fixed alpha)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    hidden: tuple[int, ...] = Field((256, 256), description="hidden widths of actor and each Q")
    actor_lr: float = Field(1e-3, gt=0, description="Adam learning rate of the actor")
    critic_lr: float = Field(1e-3, gt=0, description="Adam learning rate of the twin critic")
    alpha: float = Field(0.2, ge=0, description="fixed entropy temperature (no auto-tuning)")
    gamma: float = Field(0.99, ge=0, le=1, description="discount factor")
    tau: float = Field(0.005, gt=0, le=1, description="polyak rate: target <- (1-tau) target + tau online")
    batch_size: int = Field(100, ge=1, description="transitions per gradient update")
    buffer_size: int = Field(1_000_000, ge=1, description="replay buffer capacity (transitions)")
    start_steps: int = Field(1000, ge=0, description="uniform-random env steps before learning starts")
    updates_per_step: int = Field(1, ge=1, description="gradient updates per env step after start_steps")

    @field_validator("hidden")
    @classmethod
    def _positive_widths(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or min(v) < 1:
            raise ValueError("hidden must be a non-empty tuple of positive widths")
        return v


class Batch(NamedTuple):
    """A minibatch of transitions; `act` is normalised, `reward` and `terminal` have shape (B,)."""

    obs: Tensor
    act: Tensor
    reward: Tensor
    next_obs: Tensor
    terminal: Tensor


class ReplayBuffer:
    """FIFO buffer of transitions in one float32 table, grown by doubling up to `capacity`.

    A row is [obs | act | reward | next_obs | terminal], so a sample is a single gather.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.obs_dim, self.act_dim, self.capacity = obs_dim, act_dim, capacity
        self._width = 2 * obs_dim + act_dim + 2
        self._table = torch.empty((min(capacity, 1024), self._width), dtype=torch.float32)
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
            grown = torch.empty((min(2 * self._next, self.capacity), self._width), dtype=torch.float32)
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
        """Sample `batch_size` transitions uniformly with replacement (views of one gather)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self._size, (batch_size,), generator=generator)
        rows = self._table.index_select(0, idx)
        o, a = self.obs_dim, self.act_dim
        return Batch(rows[:, :o], rows[:, o : o + a], rows[:, o + a], rows[:, o + a + 1 : -1], rows[:, -1])


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy; one head outputs [mean | log_std]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        widths = (obs_dim, *hidden)
        self._linears = tuple(nn.Linear(i, o) for i, o in itertools.pairwise(widths))
        self.body = nn.ModuleList(self._linears)  # registers the layers; _linears is a typed view
        self.head = nn.Linear(widths[-1], 2 * act_dim)

    def _mean_log_std(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        h = obs
        for layer in self._linears:  # F.linear skips nn.Module.__call__ overhead in the hot path
            h = F.linear(h, layer.weight, layer.bias).relu_()  # addmm backward needs no output
        mean, log_std = F.linear(h, self.head.weight, self.head.bias).chunk(2, dim=-1)
        return mean, log_std

    def mean_action(self, obs: Tensor) -> Tensor:
        """The deterministic action tanh(mean)."""
        return torch.tanh(self._mean_log_std(obs)[0])

    def forward(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """Reparameterised sample tanh(mean + std * noise) and its log-probability (shape (B,))."""
        mean, log_std = self._mean_log_std(obs)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = torch.addcmul(mean, log_std.exp(), noise)
        # log p(a) = log N(u) - log(1 - tanh(u)^2), with log N(u) = -noise^2/2 - log_std - log(2pi)/2
        # and log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), the numerically stable form.
        per_dim = 2.0 * (u + F.softplus(-2.0 * u)) - 0.5 * noise.square() - log_std
        logp = per_dim.sum(-1) - noise.shape[-1] * _LOGP_CONST
        return torch.tanh(u), logp


def _twin_q_forward(x: Tensor, ws: Sequence[Tensor], bs: Sequence[Tensor]) -> tuple[Tensor, list[Tensor]]:
    """Ensemble of ReLU MLPs with scalar output on an input x (B, in) shared by all E members.

    Returns Q (E, B) and each layer's input (the expanded x, then the post-ReLU activations),
    which is what backward needs.
    """
    h = x.unsqueeze(0).expand(ws[0].shape[0], -1, -1)
    layer_inputs = [h]
    for w, b in zip(ws[:-1], bs[:-1], strict=True):
        h = torch.baddbmm(b, h, w).relu_()  # in place: baddbmm's backward needs no output
        layer_inputs.append(h)
    return torch.baddbmm(bs[-1], h, ws[-1]).squeeze(-1), layer_inputs


_relu_backward_ = torch.ops.aten.threshold_backward.grad_input  # out= variant, used in place


def _input_grad_sparse(grad_q: Tensor, layer_inputs: Sequence[Tensor], ws: Sequence[Tensor]) -> Tensor:
    """Gradient w.r.t. the shared input only, back-propagating each member over just the rows
    whose output gradient is nonzero: after a min over the twin Qs that is about half."""
    grad_x = torch.zeros_like(layer_inputs[0][0])
    for e in range(grad_q.shape[0]):
        rows = grad_q[e].nonzero().squeeze(1)
        g = grad_q[e].index_select(0, rows).unsqueeze(1) * ws[-1][e].t()
        for k in range(len(ws) - 1, 0, -1):
            _relu_backward_(g, layer_inputs[k][e].index_select(0, rows), 0.0, grad_input=g)
            g = g.mm(ws[k - 1][e].t())
        grad_x.index_add_(0, rows, g)
    return grad_x


class _TwinQFunction(torch.autograd.Function):
    """`_twin_q_forward` as one autograd node with a hand-written backward.

    Same maths as autograd through the ops, but it masks by ReLU in place (no new tensor),
    computes only the gradients that are required, and for an input-only gradient (the actor
    loss) skips the rows that the min over members zeroed. Inputs: x, weights..., biases...
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, *params: Tensor) -> Tensor:
        n = len(params) // 2
        q, layer_inputs = _twin_q_forward(x, params[:n], params[n:])
        ctx.save_for_backward(*layer_inputs, *params[:n])
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor | None, ...]:
        saved = ctx.saved_tensors
        n = len(saved) // 2
        layer_inputs, ws = saved[:n], saved[n:]
        need = ctx.needs_input_grad
        need_x, need_w, need_b = need[0], need[1 : 1 + n], need[1 + n :]
        grad_w: list[Tensor | None] = [None] * n
        grad_b: list[Tensor | None] = [None] * n
        if not any(need_w) and not any(need_b):
            return (_input_grad_sparse(grad_q, layer_inputs, ws) if need_x else None, *grad_w, *grad_b)
        if need_w[-1]:  # (E, 1, B) x (E, B, h), stored as (E, h, 1)
            grad_w[-1] = torch.bmm(grad_q.unsqueeze(1), layer_inputs[-1]).transpose(1, 2)
        if need_b[-1]:
            grad_b[-1] = grad_q.sum(1).view(-1, 1, 1)
        g = grad_q.unsqueeze(-1) * ws[-1].transpose(1, 2)  # gradient w.r.t. the last hidden layer
        for k in range(n - 1, 0, -1):
            _relu_backward_(g, layer_inputs[k], 0.0, grad_input=g)  # g is ours: mask in place
            if need_w[k - 1]:
                grad_w[k - 1] = torch.bmm(layer_inputs[k - 1].transpose(1, 2), g)
            if need_b[k - 1]:
                grad_b[k - 1] = g.sum(1, keepdim=True)
            if k > 1 or need_x:
                g = torch.bmm(g, ws[k - 1].transpose(1, 2))
        grad_x = g.sum(0) if need_x else None
        return (grad_x, *grad_w, *grad_b)


class TwinQ(nn.Module):
    """Twin Q(s, a) as a 2-member ensemble: layer k has weight (2, in, out) and bias (2, 1, out),
    so both Q networks run in one batched matmul (torch.baddbmm) per layer."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], members: int = 2) -> None:
        super().__init__()
        widths = (in_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, o in itertools.pairwise(widths):
            bound = 1.0 / math.sqrt(i)  # same distribution as nn.Linear's default init
            self.weights.append(nn.Parameter(torch.empty(members, i, o).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, o).uniform_(-bound, bound)))
        # Plain tuples of the same parameters: ParameterList indexing costs ~80 us per update.
        self._ws, self._bs = tuple(self.weights), tuple(self.biases)

    def forward(self, obs_act: Tensor, frozen: bool = False) -> Tensor:
        """Q values of shape (2, B) for inputs [obs | normalised act] of shape (B, in_dim).
        `frozen` treats the parameters as constants (gradients flow to the input only)."""
        ws, bs = self._ws, self._bs
        if not torch.is_grad_enabled():
            return _twin_q_forward(obs_act, ws, bs)[0]
        if frozen:
            ws, bs = tuple(w.detach() for w in ws), tuple(b.detach() for b in bs)
        q: Tensor = _TwinQFunction.apply(obs_act, *ws, *bs)
        return q


class FusedAdam:
    """Adam (PyTorch defaults: betas (0.9, 0.999), eps 1e-8) over a fixed parameter list.

    It calls the kernel behind `torch.optim.Adam(fused=True)` directly: the torch.optim
    wrapper costs ~150 us per step here, more than the kernel. `step` takes the gradients
    (e.g. from torch.autograd.grad), so `.grad` is never set and needs no zeroing.
    """

    def __init__(self, params: list[Tensor], lr: float) -> None:
        self.params, self.lr = params, lr
        self.exp_avg = [torch.zeros_like(p) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params]
        self.step_count = torch.zeros((), dtype=torch.float32)  # shared: all params step together

    def step(self, grads: list[Tensor] | tuple[Tensor, ...]) -> None:
        """One Adam step of every parameter with the given gradients (same order as params)."""
        self.step_count += 1.0
        torch._fused_adam_(
            self.params, list(grads), self.exp_avg, self.exp_avg_sq, [],
            [self.step_count] * len(self.params),
            lr=self.lr, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8,
            amsgrad=False, maximize=False,
        )  # fmt: skip


def _split_seed(seed: int) -> tuple[int, int]:
    """Two independent seeds (init, sampling), so init draws and noise draws are not correlated."""
    init_seed, sample_seed = np.random.SeedSequence(seed).generate_state(2)
    return int(init_seed), int(sample_seed)


class SAC:
    """SAC agent: twin Q with min-of-targets, fixed alpha, polyak-averaged target critic."""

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
        with torch.random.fork_rng(devices=[]):  # seeded init without disturbing the global RNG
            torch.manual_seed(init_seed)
            self.actor = Actor(obs_dim, act_dim, config.hidden)
            self.critic = TwinQ(obs_dim + act_dim, config.hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.generator = torch.Generator().manual_seed(sample_seed)
        self._actor_params: list[Tensor] = list(self.actor.parameters())
        self._critic_params: list[Tensor] = list(self.critic.parameters())
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.actor_opt = FusedAdam(self._actor_params, config.actor_lr)
        self.critic_opt = FusedAdam(self._critic_params, config.critic_lr)
        self._last: tuple[Tensor, ...] | None = None  # detached tensors of the last update

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Normalised action(s) in [-1, 1]: shape (act_dim,) for 1-D obs, (n, act_dim) for 2-D."""
        x = torch.as_tensor(obs, dtype=torch.float32)
        single = x.dim() == 1
        x = x.unsqueeze(0) if single else x
        with torch.no_grad():
            if deterministic:
                a = self.actor.mean_action(x)
            else:
                a, _ = self.actor(x, torch.randn(x.shape[0], self.act_dim, generator=self.generator))
        out: np.ndarray = a.numpy()
        return out[0] if single else out

    def to_env(self, action: np.ndarray) -> np.ndarray:
        """Map a normalised action in [-1, 1] to the env's bounds (affine)."""
        return self.action_low + (np.asarray(action) + 1.0) * 0.5 * (self.action_high - self.action_low)

    def from_env(self, action: np.ndarray) -> np.ndarray:
        """Map an env-bounded action to [-1, 1] (clipped), the inverse of `to_env`."""
        scaled = 2.0 * (np.asarray(action) - self.action_low) / (self.action_high - self.action_low)
        return np.clip(scaled - 1.0, -1.0, 1.0)

    def update(self, batch: Batch) -> None:
        """One SAC gradient step (critic, then actor on the updated critic, then polyak), using
        `batch.reward` as given; the bootstrap is masked by (1 - terminal)."""
        cfg = self.config
        obs, act, reward, next_obs, terminal = batch
        noise = torch.randn((2, obs.shape[0], self.act_dim), generator=self.generator)
        with torch.no_grad():
            next_act, next_logp = self.actor(next_obs, noise[1])
            q_next = self.critic_target(torch.cat([next_obs, next_act], 1)).amin(0)
            target = reward + cfg.gamma * (1.0 - terminal) * (q_next - cfg.alpha * next_logp)
        q = self.critic(torch.cat([obs, act], 1))
        critic_loss = (q - target).square().mean(1).sum()  # MSE of Q1 plus MSE of Q2
        self.critic_opt.step(torch.autograd.grad(critic_loss, self._critic_params))

        pi, logp = self.actor(obs, noise[0])
        q_pi = self.critic(torch.cat([obs, pi], 1), frozen=True).amin(0)
        actor_loss = (cfg.alpha * logp - q_pi).mean()
        # The critic is frozen and only the actor is differentiated: no critic weight gradients.
        self.actor_opt.step(torch.autograd.grad(actor_loss, self._actor_params))

        with torch.no_grad():  # target <- target + tau (online - target), one fused call
            torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)
        self._last = (critic_loss.detach(), actor_loss.detach(), q.detach(), logp.detach())

    def metrics(self) -> dict[str, float]:
        """Scalars of the last update (empty before the first); the only place that syncs."""
        if self._last is None:
            return {}
        critic_loss, actor_loss, q, logp = self._last
        return {
            "sac/critic_loss": critic_loss.item(),
            "sac/actor_loss": actor_loss.item(),
            "sac/q_mean": q.mean().item(),
            "sac/entropy": -logp.mean().item(),
        }

    def critic_state(self) -> dict[str, Tensor]:
        """Clones of the online critic's parameters, by name."""
        return {k: v.detach().clone() for k, v in self.critic.named_parameters()}

    def load_critic(self, state: dict[str, Tensor]) -> None:
        """Load the online critic AND copy it into the target critic: after a federated sync the
        target restarts from the averaged Q. Adam moments are left untouched."""
        self.critic.load_state_dict(state)
        self.critic_target.load_state_dict(state)

    def actor_state(self) -> dict[str, Tensor]:
        """Clones of the actor's parameters, by name."""
        return {k: v.detach().clone() for k, v in self.actor.named_parameters()}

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
    env = gym.make(env_id)
    returns = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            total, done = 0.0, False
            while not done:
                action = sac.to_env(sac.act(np.ravel(obs), deterministic=deterministic))
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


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
                action = (torch.rand(act_dim, generator=sac.generator) * 2.0 - 1.0).numpy()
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
