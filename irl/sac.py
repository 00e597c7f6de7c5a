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
from collections.abc import Callable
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
    start_steps: int = Field(1000, ge=0, description="env steps with uniform-random actions and no "
                             "updates before learning starts; an IRL learner counts all its learning "
                             "env steps, its agent trajectories' included")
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

    def mean_log_std(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        h = obs
        for layer in self._linears:  # F.linear skips nn.Module.__call__ overhead
            h = F.linear(h, layer.weight, layer.bias).relu_()  # addmm backward needs no output
        mean, log_std = F.linear(h, self.head.weight, self.head.bias).chunk(2, dim=-1)
        return mean, log_std

    def mean_action(self, obs: Tensor) -> Tensor:
        """The deterministic action tanh(mean)."""
        return torch.tanh(self.mean_log_std(obs)[0])

    def forward(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """Reparameterised sample tanh(mean + std * noise) and its log-probability (shape (B,)).
        `SAC.update` computes the same sample and log-probability with its own kernels."""
        mean, log_std = self.mean_log_std(obs)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = torch.addcmul(mean, log_std.exp(), noise)
        # log p(a) = log N(u) - log(1 - tanh(u)^2), with log N(u) = -noise^2/2 - log_std - log(2pi)/2
        # and log(1 - tanh(u)^2) = 2 log 2 - 2 log(2 cosh u), log(2 cosh u) = logaddexp(u, -u)
        # (numerically stable for any u).
        per_dim = 2.0 * torch.logaddexp(u, -u) - 0.5 * noise.square() - log_std
        logp = per_dim.sum(-1) - noise.shape[-1] * _LOGP_CONST
        return torch.tanh(u), logp


class TwinQ(nn.Module):
    """Twin Q(s, a) as a 2-member ensemble: layer k has weight (2, in, out) and bias (2, 1, out),
    so both Q networks run in one batched matmul per layer."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], members: int = 2) -> None:
        super().__init__()
        widths = (in_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, o in itertools.pairwise(widths):
            bound = 1.0 / math.sqrt(i)  # same distribution as nn.Linear's default init
            self.weights.append(nn.Parameter(torch.empty(members, i, o).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, o).uniform_(-bound, bound)))
        # Plain tuples of the same parameters: ParameterList indexing is slow in hot paths.
        self._ws, self._bs = tuple(self.weights), tuple(self.biases)

    def forward(self, obs_act: Tensor, frozen: bool = False) -> Tensor:
        """Q values of shape (2, B) for inputs [obs | normalised act] of shape (B, in_dim), by plain
        autograd. `frozen` treats the parameters as constants (gradients flow to the input only).
        `SAC.update` does not call this: it runs the same maths with a hand-written backward."""
        ws, bs = self._ws, self._bs
        if frozen:
            ws, bs = tuple(w.detach() for w in ws), tuple(b.detach() for b in bs)
        h = obs_act
        for k, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = torch.matmul(h, w) + b  # (B, in) or (E, B, in) by (E, in, out): all members at once
            if k < len(ws) - 1:
                h = h.relu()
        return h.squeeze(-1)


# ---------------------------------------------------------------------------------------------
# The SAC update without autograd.
#
# `SAC.update` computes every gradient by hand, into tensors allocated once, and reads the
# parameters through views made once. Why: at 256x256 / batch 256 the matmuls already run near
# the CPU's peak, and what was left on top of them was (a) ~250 ATen ops per update, most of
# them small, plus two autograd graphs; a small op costs several times more inside the update
# than in a hot loop (1-3 us) because the matmuls in between evict the dispatch code and
# metadata from the caches; and (b) page faults: glibc hands freed 0.25-0.5 MB blocks back to the OS, so
# fresh activation tensors fault in again (20-400 faults per update). The hand-written update
# issues ~135 ops, builds no graph and allocates only small tensors. docs/sac-speed.md has
# the measurements.
#
# The maths is standard SAC as written in `SAC.update` (tested against plain autograd SAC).
# Layouts: critic activations are (E, B, h) for E = 2 members; the actor runs once over the
# 2B rows [obs; next_obs] (both use the pre-update actor) and only the obs half is
# back-propagated; the actor head's output is computed transposed, (2 act, 2B), because a
# (6 x 256) x (256 x 512) matmul is twice as fast here as (512 x 256) x (256 x 6).

_relu_backward_ = torch.ops.aten.threshold_backward.grad_input  # out= variant, used in place


class _CriticViews:
    """Detached views of one twin critic's parameters in the layouts the update reads. They stay
    valid because parameters are only ever changed in place (Adam, polyak, load_state_dict)."""

    def __init__(self, q: TwinQ, obs_dim: int) -> None:
        ws = [w.detach() for w in q._ws]
        bs = [b.detach() for b in q._bs]
        members = range(ws[0].shape[0])
        self.hidden = list(zip(ws[:-1], bs[:-1], strict=True))  # (E, in, out), (E, 1, out)
        self.w_t = [w.transpose(1, 2) for w in ws]  # for input gradients, (E, out, in)
        self.w_out = [ws[-1][e, :, 0] for e in members]  # output layer per member, (h,)
        self.w_out_row = ws[-1].transpose(1, 2)  # (E, 1, h)
        self.b_out = bs[-1].view(-1, 1)  # (E, 1)
        self.w_member_t = [[w[e].t() for w in ws] for e in members]  # member e's (out, in)
        self.w_act_t = [ws[0][e, obs_dim:].t() for e in members]  # first layer, action rows only


class _CriticActs:
    """Activations of one twin-critic forward pass: hidden layers (E, B, h_k) and Q (E, B), with
    per-member and transposed views."""

    def __init__(self, members: int, batch: int, hidden: tuple[int, ...]) -> None:
        self.h = [torch.empty(members, batch, w) for w in hidden]
        self.h_member = [[h[e] for h in self.h] for e in range(members)]
        self.h_t = [h.transpose(1, 2) for h in self.h]
        self.last_t_member = [self.h[-1][e].t() for e in range(members)]
        self.q = torch.empty(members, batch)
        self.q_member = [self.q[e] for e in range(members)]


def _twin_q_into(x: Tensor, net: _CriticViews, acts: _CriticActs) -> Tensor:
    """Q (E, B) of the ensemble `net` on x, an input (B, in) expanded to (E, B, in); it writes
    the activations into `acts`."""
    h = x
    for (w, b), out in zip(net.hidden, acts.h, strict=True):
        h = torch.baddbmm(b, h, w, out=out).relu_()
    # The width-1 output layer as one matrix-vector product per member: a (E, B, h) x (E, h, 1)
    # batched matmul takes ~3x longer.
    for h_e, w_e, q_e in zip(acts.h_member, net.w_out, acts.q_member, strict=True):
        torch.mv(h_e[-1], w_e, out=q_e)
    return acts.q.add_(net.b_out)


class _UpdateBuffers:
    """Everything `SAC.update` writes, allocated once per batch size, and the views it reads."""

    def __init__(self, sac: SAC, batch: int) -> None:
        o, a, hidden = sac.obs_dim, sac.act_dim, sac.config.hidden
        members = sac.critic._ws[0].shape[0]
        self.batch = batch
        # Actor over the 2B rows [obs; next_obs]; *_obs are the first B rows, the ones back-propagated.
        actor = sac.actor
        self.a_w = [layer.weight.detach() for layer in actor._linears]  # (out, in)
        self.a_w_t = [w.t() for w in self.a_w]
        self.a_b = [layer.bias.detach() for layer in actor._linears]
        self.head_w = actor.head.weight.detach()  # (2 act, h)
        self.head_b = actor.head.bias.detach().view(-1, 1)
        self.obs2 = torch.empty(2 * batch, o)
        self.a_h = [torch.empty(2 * batch, w) for w in hidden]
        self.a_in_obs = [self.obs2[:batch], *(h[:batch] for h in self.a_h)]  # layer inputs
        self.head_out = torch.empty(2 * a, 2 * batch)  # transposed: [mean; raw log_std] x rows
        self.mean, self.raw = self.head_out[:a], self.head_out[a:]
        self.raw_obs = self.raw[:, :batch]
        self.log_std, self.std_noise, self.pi = (torch.empty(a, 2 * batch) for _ in range(3))
        self.log_std_obs, self.std_noise_obs = self.log_std[:, :batch], self.std_noise[:, :batch]
        self.pi_obs, self.pi_next = self.pi[:, :batch], self.pi[:, batch:]
        self.pi_obs_t, self.pi_next_t = self.pi_obs.t(), self.pi_next.t()
        self.logp = torch.empty(2 * batch)
        self.logp_obs, self.logp_next = self.logp[:batch], self.logp[batch:]
        # Actor gradients: w.r.t. the action (from the critic), the head output, hidden layers.
        self.g_act = torch.empty(batch, a)
        self.g_act_t = self.g_act.t()
        self.g_head = torch.empty(2 * a, batch)
        self.g_mean, self.g_log_std = self.g_head[:a], self.g_head[a:]
        self.g_head_t = self.g_head.t()
        self.a_g = [torch.empty(batch, w) for w in hidden]
        self.a_g_t = [g.t() for g in self.a_g]
        self.a_grads = [torch.empty_like(p) for p in sac._actor_params]  # parameters' order
        # Critic inputs [obs | act]: of the critic loss, of the target, of the actor loss.
        self.x_q, self.x_next, self.x_pi = (torch.empty(batch, o + a) for _ in range(3))
        self.x_q_members = self.x_q.expand(members, -1, -1)
        self.x_q_members_t = self.x_q_members.transpose(1, 2)
        self.x_next_members = self.x_next.expand(members, -1, -1)
        self.x_pi_members = self.x_pi.expand(members, -1, -1)
        self.critic = _CriticViews(sac.critic, o)
        self.target = _CriticViews(sac.critic_target, o)
        self.q_acts = _CriticActs(members, batch, hidden)  # the loss' pass, kept for its backward
        self.s_acts = _CriticActs(members, batch, hidden)  # the target's, then the actor loss' pass
        # Critic gradients: per hidden layer (E, B, h_k); the parameters' gradients in their order.
        self.dq = torch.empty(members, batch)
        self.dq_col = self.dq.unsqueeze(-1)
        self.dq_member = [self.dq[e] for e in range(members)]
        self.c_g = [torch.empty(members, batch, w) for w in hidden]
        self.c_grads = [torch.empty_like(p) for p in sac._critic_params]
        n = len(hidden) + 1
        self.c_gw, self.c_gb = self.c_grads[:n], self.c_grads[n:]
        self.c_gw_out_member = [self.c_gw[-1][e, :, 0] for e in range(members)]
        self.c_gb_out = self.c_gb[-1].view(-1, 1)
        # Rows of one member in the actor loss' backward (at most B of them).
        self.rows_h = [torch.empty(batch, w) for w in hidden]
        self.rows_g = [torch.empty(batch, w) for w in hidden]


def _actor_forward(buf: _UpdateBuffers, obs: Tensor, next_obs: Tensor, noise: Tensor) -> None:
    """Actions and log-probabilities (into buf.pi, buf.logp) for the rows [obs; next_obs]; `noise`
    is (act, 2B). Same maths as `Actor.forward`."""
    h = torch.cat([obs, next_obs], out=buf.obs2)
    for w_t, b, out in zip(buf.a_w_t, buf.a_b, buf.a_h, strict=True):
        h = torch.addmm(b, h, w_t, out=out).relu_()
    torch.addmm(buf.head_b, buf.head_w, h.t(), out=buf.head_out)
    log_std = torch.clamp(buf.raw, LOG_STD_MIN, LOG_STD_MAX, out=buf.log_std)
    u = buf.mean + torch.mul(log_std.exp(), noise, out=buf.std_noise)
    torch.tanh(u, out=buf.pi)
    per_dim = torch.logaddexp(u, -u).mul_(2.0).sub_(log_std).sub_(noise.square().mul_(0.5))
    torch.sub(per_dim.sum(0), noise.shape[0] * _LOGP_CONST, out=buf.logp)


def _critic_backward(buf: _UpdateBuffers, dq: Tensor) -> None:
    """Gradients of the critic loss w.r.t. every critic parameter (into buf.c_grads), given
    dq = d loss / d Q (E, B) and the activations of the loss' forward pass (buf.q_acts)."""
    acts, net = buf.q_acts, buf.critic
    for h_t, d, g_w in zip(acts.last_t_member, buf.dq_member, buf.c_gw_out_member, strict=True):
        torch.mv(h_t, d, out=g_w)  # output layer, member by member (see _twin_q_into)
    torch.sum(dq, 1, keepdim=True, out=buf.c_gb_out)
    layer_in_t = [buf.x_q_members_t, *acts.h_t]
    g = torch.mul(buf.dq_col, net.w_out_row, out=buf.c_g[-1])  # d loss / d last hidden layer
    for k in range(len(net.hidden) - 1, -1, -1):
        _relu_backward_(g, acts.h[k], 0.0, grad_input=g)  # in place: g is our buffer
        torch.bmm(layer_in_t[k], g, out=buf.c_gw[k])
        torch.sum(g, 1, keepdim=True, out=buf.c_gb[k])
        if k > 0:
            g = torch.bmm(g, net.w_t[k], out=buf.c_g[k - 1])


def _min_q_act_grad(buf: _UpdateBuffers, q: Tensor) -> Tensor:
    """d mean_b(-min_e Q_e(obs_b, pi_b)) / d pi into buf.g_act, from the actor loss' forward pass
    (buf.s_acts, Q values `q`); returns min_e Q_e. Each member is back-propagated only over the
    rows where it is the minimum (about half), which halves the matmul work."""
    acts, net = buf.s_acts, buf.critic
    q_min = q.amin(0)
    is_min = q == q_min
    # -1/B on each row's minimum, split evenly between tied members (as autograd's amin does).
    scale = torch.reciprocal(is_min.sum(0).mul_(-q.shape[1]))
    g_act = buf.g_act.zero_()
    for e in range(q.shape[0]):
        rows = is_min[e].nonzero().squeeze(1)
        m = rows.shape[0]
        g = torch.outer(scale.index_select(0, rows), net.w_out[e], out=buf.rows_g[-1][:m])
        for k in range(len(net.hidden) - 1, -1, -1):
            h_rows = torch.index_select(acts.h_member[e][k], 0, rows, out=buf.rows_h[k][:m])
            _relu_backward_(g, h_rows, 0.0, grad_input=g)
            if k > 0:
                g = torch.mm(g, net.w_member_t[e][k], out=buf.rows_g[k - 1][:m])
        g_act.index_add_(0, rows, g.mm(net.w_act_t[e]))
    return q_min


def _actor_backward(buf: _UpdateBuffers, alpha: float) -> None:
    """Gradients of the actor loss mean_b(alpha logp_b - min Q(obs_b, pi_b)) w.r.t. the actor's
    parameters (into buf.a_grads), given d loss / d pi in buf.g_act."""
    c = alpha / buf.batch  # d loss / d logp_b
    pi = buf.pi_obs
    # pi = tanh(u): d pi/du = 1 - pi^2, and d logp/du = d 2 log(2 cosh u)/du = 2 tanh(u) = 2 pi.
    torch.addcmul(pi * (2.0 * c), buf.g_act_t, 1.0 - pi * pi, out=buf.g_mean)  # = d loss/du
    # u = mean + exp(log_std) noise, logp has -log_std, and clamp passes gradient where it is
    # the identity (LOG_STD_MIN <= raw <= LOG_STD_MAX, i.e. where it left raw unchanged).
    g_log_std = torch.mul(buf.g_mean, buf.std_noise_obs).sub_(c)
    torch.mul(g_log_std, buf.log_std_obs == buf.raw_obs, out=buf.g_log_std)
    grads, n = buf.a_grads, len(buf.a_w)  # grads: (w, b) per body layer, then the head's
    torch.mm(buf.g_head, buf.a_in_obs[-1], out=grads[2 * n])
    torch.sum(buf.g_head, 1, out=grads[2 * n + 1])
    g = torch.mm(buf.g_head_t, buf.head_w, out=buf.a_g[-1])
    for k in range(n - 1, -1, -1):
        _relu_backward_(g, buf.a_in_obs[k + 1], 0.0, grad_input=g)
        torch.mm(buf.a_g_t[k], buf.a_in_obs[k], out=grads[2 * k])
        torch.sum(g, 0, out=grads[2 * k + 1])
        if k > 0:
            g = torch.mm(g, buf.a_w[k], out=buf.a_g[k - 1])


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
        self._last: tuple[Tensor, ...] | None = None  # tensors of the last update, for metrics()
        self._buffers: _UpdateBuffers | None = None  # built by the first update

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
        `batch.reward` as given; the bootstrap is masked by (1 - terminal).

        The maths, in autograd terms (`tests/irl/test_sac.py` checks it against exactly this):
            next_act, next_logp = actor(next_obs, noise[1])        # no gradient
            target = reward + gamma (1 - terminal) (min_e Q_targ_e(next_obs, next_act) - alpha next_logp)
            critic step on sum_e mean_b (Q_e(obs, act) - target)^2
            pi, logp = actor(obs, noise[0])                        # the same, pre-update actor
            actor step on mean_b (alpha logp - min_e Q_e(obs, pi)), Q the updated critic, frozen
            Q_targ <- Q_targ + tau (Q - Q_targ)
        The gradients are hand-written (see the comment above `_CriticViews` for why)."""
        with torch.no_grad():
            self._update(batch)

    def _update(self, batch: Batch) -> None:
        cfg = self.config
        obs, act, reward, next_obs, terminal = batch
        B = obs.shape[0]
        buf = self._buffers
        if buf is None or buf.batch != B:
            buf = self._buffers = _UpdateBuffers(self, B)
        noise = torch.randn((2, B, self.act_dim), generator=self.generator)
        _actor_forward(buf, obs, next_obs, noise.view(2 * B, -1).t())

        torch.cat([next_obs, buf.pi_next_t], 1, out=buf.x_next)
        q_next = _twin_q_into(buf.x_next_members, buf.target, buf.s_acts).amin(0)
        soft_v = torch.sub(q_next, buf.logp_next, alpha=cfg.alpha)
        target = torch.addcmul(reward, terminal.mul(-cfg.gamma).add_(cfg.gamma), soft_v)

        torch.cat([obs, act], 1, out=buf.x_q)
        q = _twin_q_into(buf.x_q_members, buf.critic, buf.q_acts)
        diff = q - target
        _critic_backward(buf, torch.mul(diff, 2.0 / B, out=buf.dq))  # d/dQ of the summed MSEs
        self.critic_opt.step(buf.c_grads)

        torch.cat([obs, buf.pi_obs_t], 1, out=buf.x_pi)
        q_pi = _twin_q_into(buf.x_pi_members, buf.critic, buf.s_acts)  # the updated critic
        q_pi_min = _min_q_act_grad(buf, q_pi)
        _actor_backward(buf, cfg.alpha)
        self.actor_opt.step(buf.a_grads)

        torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)  # polyak
        # What metrics() needs; q and logp live in buffers that the next update overwrites.
        self._last = (diff, q_pi_min, q, buf.logp_obs)

    def metrics(self) -> dict[str, float]:
        """Scalars of the last update (empty before the first); the only place that syncs."""
        if self._last is None:
            return {}
        diff, q_pi_min, q, logp = self._last
        return {
            "sac/critic_loss": diff.square().mean(1).sum().item(),
            "sac/actor_loss": (self.config.alpha * logp - q_pi_min).mean().item(),
            "sac/q_mean": q.mean().item(),
            "sac/entropy": -logp.mean().item(),
        }

    def __getstate__(self) -> dict[str, Any]:
        # The update buffers hold views of this instance's parameters: a copy (deepcopy, pickle)
        # would get views of the original's, so it rebuilds them on its first update instead.
        state = self.__dict__.copy()
        state["_buffers"] = None
        return state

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
