"""SAC's networks (a tanh-squashed Gaussian actor, a twin Q ensemble) and the tensors of an update.

Both networks run by plain autograd here (``Actor.forward``, ``TwinQ.forward``): what acting,
evaluation and the reference update (:mod:`fmlirl.irl.sac_reference`) use. The fast update
(:mod:`fmlirl.irl.sac_fast`) reads the same parameters through the public ``layers`` / ``ws`` /
``bs`` tuples and computes the same maths with hand-written gradients.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

if TYPE_CHECKING:
    from fmlirl.irl.flat import FlatAdam, FlatParameters

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
LOGP_CONST = 0.5 * math.log(2.0 * math.pi) + 2.0 * math.log(2.0)
"""Per action dimension: the Gaussian's normaliser plus the constant of the tanh correction
log(1 - tanh(u)^2) = 2 log 2 - 2 log(2 cosh u)."""


class Batch(NamedTuple):
    """A minibatch of transitions; `act` is normalised, `reward` and `terminal` have shape (B,)."""

    obs: Tensor
    act: Tensor
    reward: Tensor
    next_obs: Tensor
    terminal: Tensor


class UpdateResult(NamedTuple):
    """What an update leaves for the metrics: Q - target (E, B), min_e Q_e(obs, pi) (B,),
    Q(obs, act) (E, B) and log pi(pi | obs) (B,), all of the critic before its step except
    ``q_pi_min`` (the updated critic's, as the actor loss sees it)."""

    diff: Tensor
    q_pi_min: Tensor
    q: Tensor
    logp: Tensor


class Hyper(Protocol):
    """The hyper-parameters an update reads (:class:`fmlirl.irl.sac.SACConfig` has them)."""

    @property
    def hidden(self) -> tuple[int, ...]: ...
    @property
    def alpha(self) -> float: ...
    @property
    def gamma(self) -> float: ...


class Agent(Protocol):
    """What an update works on (:class:`fmlirl.irl.sac.SAC` is one): the networks, their flat
    parameter vectors and optimisers, and the target's average."""

    obs_dim: int
    act_dim: int
    actor: Actor
    critic: TwinQ
    critic_target: TwinQ
    actor_flat: FlatParameters
    critic_flat: FlatParameters
    actor_opt: FlatAdam
    critic_opt: FlatAdam
    alpha: float

    @property
    def tuned(self) -> bool: ...

    @property
    def config(self) -> Hyper: ...

    def polyak(self) -> None:
        """Q_targ <- Q_targ + tau (Q - Q_targ)."""
        ...


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy; one head outputs [mean | log_std]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        widths = (obs_dim, *hidden)
        self.layers = tuple(nn.Linear(i, o) for i, o in itertools.pairwise(widths))
        """The hidden layers in order (registered as ``body``; a tuple is fast to iterate)."""
        self.body = nn.ModuleList(self.layers)
        self.head = nn.Linear(widths[-1], 2 * act_dim)

    def mean_log_std(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """The head's two halves: the Gaussian's mean and its (unclamped) log std."""
        h = obs
        for layer in self.layers:  # F.linear skips nn.Module.__call__ overhead
            h = F.linear(h, layer.weight, layer.bias).relu_()  # addmm backward needs no output
        mean, log_std = F.linear(h, self.head.weight, self.head.bias).chunk(2, dim=-1)
        return mean, log_std

    def mean_action(self, obs: Tensor) -> Tensor:
        """The deterministic action tanh(mean)."""
        return torch.tanh(self.mean_log_std(obs)[0])

    def forward(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        """Reparameterised sample tanh(mean + std * noise) and its log-probability (shape (B,))."""
        mean, log_std = self.mean_log_std(obs)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = torch.addcmul(mean, log_std.exp(), noise)
        # log p(a) = log N(u) - log(1 - tanh(u)^2), with log N(u) = -noise^2/2 - log_std - log(2pi)/2
        # and log(1 - tanh(u)^2) = 2 log 2 - 2 log(2 cosh u), log(2 cosh u) = logaddexp(u, -u)
        # (numerically stable for any u).
        per_dim = 2.0 * torch.logaddexp(u, -u) - 0.5 * noise.square() - log_std
        logp = per_dim.sum(-1) - noise.shape[-1] * LOGP_CONST
        return torch.tanh(u), logp


def actor_tensors(actor: Actor) -> list[Tensor]:
    """The actor's weights and biases in its parameters' order (body layers, then the head)."""
    return [p for layer in (*actor.layers, actor.head) for p in (layer.weight, layer.bias)]


def stacked_actions(actor: Sequence[Tensor], obs: Tensor, noise: Tensor) -> Tensor:
    """tanh(mean + std * noise) of n actors at once, (n, K, act), for obs (n, K, obs) and noise
    (n, K, act); ``actor`` holds the n actors' `actor_tensors` stacked along a leading axis.
    ``Actor.forward``'s action by batched matmuls: a batched matmul gives each actor the same
    bits whatever n (not those of ``F.linear``, which rounds small matmuls differently), so one
    agent acting alone computes this too, with n = 1 (:meth:`fmlirl.irl.sac.SAC.sample_actions`)."""
    h = obs
    for k in range(len(actor) // 2 - 1):
        h = torch.baddbmm(actor[2 * k + 1].unsqueeze(1), h, actor[2 * k].transpose(1, 2)).relu_()
    out = torch.baddbmm(actor[-1].unsqueeze(1), h, actor[-2].transpose(1, 2))
    mean, log_std = out.chunk(2, dim=-1)
    log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    return torch.tanh(torch.addcmul(mean, log_std.exp(), noise))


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
        self.refresh()

    def refresh(self) -> None:
        """Plain tuples ``ws``, ``bs`` of the parameters (ParameterList indexing is slow in hot
        paths); call again after a move to another device, which may replace the Parameter
        objects (it does for meta)."""
        self.ws, self.bs = tuple(self.weights), tuple(self.biases)

    def forward(self, obs_act: Tensor, frozen: bool = False) -> Tensor:
        """Q values of shape (2, B) for inputs [obs | normalised act] of shape (B, in_dim), by plain
        autograd. `frozen` treats the parameters as constants (gradients flow to the input only)."""
        ws, bs = self.ws, self.bs
        if frozen:
            ws, bs = tuple(w.detach() for w in ws), tuple(b.detach() for b in bs)
        h = obs_act
        for k, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = torch.matmul(h, w) + b  # (B, in) or (E, B, in) by (E, in, out): all members at once
            if k < len(ws) - 1:
                h = h.relu()
        return h.squeeze(-1)
