"""SAC for a batch of clients at once: one update and one action draw for N agents.

N :class:`fmlirl.irl.sac.SAC` agents of one configuration (the clients of a simulation) keep
their own networks, Adam moments, target critics and generators; :class:`BatchedSAC` reads
their parameters stacked along a leading client axis and runs every matmul of the N updates as
one batched matmul. The maths per client is the fast update's (:mod:`fmlirl.irl.sac_fast`),
op for op, and a batched matmul gives each member the bits of its own matmul: each agent ends
every update with the same bits as after its own ``SAC.update`` on the same batch and noise
(tests/irl/test_batched.py checks it over several rounds of a federation).

Two places differ in form only: the actor loss back-propagates every critic member over all B
rows with the rows where it is not the minimum zeroed (the fast update selects those rows,
which saves half of that matmul work but needs a loop over members, and zeros add nothing);
and the output layer of each critic member stays a matrix-vector product per member, as in
the fast update (a batched matmul of width 1 rounds differently from ``mv``).

Layouts: client i's critic member e is batch row i * E + e of every critic tensor (E = 2);
the gradients of the N clients are written into one (N, P) matrix per network, whose row i is
client i's flat gradient for its own Adam (:func:`fmlirl.irl.flat.adam_steps`, one fused call).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from fmlirl.irl.flat import FlatParameters, adam_steps
from fmlirl.irl.sac import SAC
from fmlirl.irl.sac_fast import CriticActs, relu_backward_, soft_value, twin_q_into
from fmlirl.irl.sac_nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    LOGP_CONST,
    Batch,
    UpdateResult,
    actor_tensors,
    stacked_actions,
)


class _Stack:
    """The tensors ``of(agent)`` of n agents, stacked along a new leading axis into buffers
    allocated once; ``refresh`` copies the agents' current values in (one op per tensor)."""

    def __init__(self, agents: Sequence[SAC], of: Callable[[SAC], Sequence[Tensor]]) -> None:
        self.of = of
        self.out = [torch.empty((len(agents), *t.shape)) for t in of(agents[0])]

    def refresh(self, agents: Sequence[SAC]) -> list[Tensor]:
        """The stacked tensors, refreshed (call under ``torch.no_grad()``)."""
        parts = [self.of(a) for a in agents]
        for k, out in enumerate(self.out):
            torch.stack([p[k] for p in parts], out=out)
        return self.out


def _actor_tensors(sac: SAC) -> list[Tensor]:
    return actor_tensors(sac.actor)


def _critic_tensors(sac: SAC) -> list[Tensor]:
    return [*sac.critic.ws, *sac.critic.bs]


def _target_tensors(sac: SAC) -> list[Tensor]:
    return [*sac.critic_target.ws, *sac.critic_target.bs]


def _grad_views(grad: Tensor, flat: FlatParameters) -> list[Tensor]:
    """Views of an (n, P) gradient matrix, one (n, *shape) per parameter of ``flat``."""
    out, offset = [], 0
    for p in flat.params:
        out.append(grad[:, offset: offset + p.numel()].view(grad.shape[0], *p.shape))
        offset += p.numel()
    return out


class _Critic:
    """Views of n twin critics' stacked parameters in the layouts the update reads: hidden layers
    (nE, in, out) and (nE, 1, out), each member's output weights (h,), and transposes."""

    def __init__(self, stacked: list[Tensor], obs_dim: int) -> None:
        layers = len(stacked) // 2
        n, members = stacked[0].shape[:2]
        ws = [w.view(n * members, *w.shape[2:]) for w in stacked[:layers]]
        bs = [b.view(n * members, *b.shape[2:]) for b in stacked[layers:]]
        self.hidden = list(zip(ws[:-1], bs[:-1], strict=True))
        self.w_t = [w.transpose(1, 2) for w in ws]
        self.w_out = [ws[-1][m, :, 0] for m in range(n * members)]
        self.w_out_row = ws[-1].transpose(1, 2)  # (nE, 1, h)
        self.b_out = bs[-1].view(-1, 1)
        self.w_act_t = ws[0][:, obs_dim:].transpose(1, 2)  # first layer's action rows, (nE, h, act)


class _Buffers:
    """Everything an update of n agents at batch size B writes, allocated once."""

    def __init__(self, agents: Sequence[SAC], batch: int) -> None:
        sac = agents[0]
        n, o, a, hidden = len(agents), sac.obs_dim, sac.act_dim, sac.config.hidden
        members = sac.critic.ws[0].shape[0]
        rows = n * members
        self.n, self.batch, self.members = n, batch, members
        self.actor = _Stack(agents, _actor_tensors)
        self.critic = _Stack(agents, _critic_tensors)
        self.target = _Stack(agents, _target_tensors)
        self.critic_views = _Critic(self.critic.out, o)  # views of the stacked buffers
        self.target_views = _Critic(self.target.out, o)
        # Actor over the 2B rows [obs; next_obs] of each client; *_obs the first B.
        self.obs2 = torch.empty(n, 2 * batch, o)
        self.a_h = [torch.empty(n, 2 * batch, w) for w in hidden]
        self.a_in_obs = [self.obs2[:, :batch], *(h[:, :batch] for h in self.a_h)]
        self.head_out = torch.empty(n, 2 * a, 2 * batch)  # transposed, as in the fast update
        self.mean, self.raw = self.head_out[:, :a], self.head_out[:, a:]
        self.raw_obs = self.raw[:, :, :batch]
        self.log_std, self.std_noise, self.pi = (torch.empty(n, a, 2 * batch) for _ in range(3))
        self.log_std_obs, self.std_noise_obs = self.log_std[:, :, :batch], self.std_noise[:, :, :batch]
        self.pi_obs, self.pi_next = self.pi[:, :, :batch], self.pi[:, :, batch:]
        self.per_dim = torch.empty(n, a, 2 * batch)
        self.logp = torch.empty(n, 2 * batch)
        self.logp_obs, self.logp_next = self.logp[:, :batch], self.logp[:, batch:]
        self.g_act = torch.empty(n, batch, a)
        self.g_head = torch.empty(n, 2 * a, batch)
        self.g_mean, self.g_log_std = self.g_head[:, :a], self.g_head[:, a:]
        self.a_g = [torch.empty(n, batch, w) for w in hidden]
        # Critic inputs [obs | act] per client, and copied per member (nE, B, in).
        self.x_q, self.x_next, self.x_pi = (torch.empty(n, batch, o + a) for _ in range(3))
        self.x_members = torch.empty(rows, batch, o + a)
        self.x_q_members = torch.empty(rows, batch, o + a)  # kept for the critic's backward
        self.q_acts = CriticActs(rows, batch, hidden)
        self.s_acts = CriticActs(rows, batch, hidden)
        self.dq = torch.empty(rows, batch)
        self.c_g = [torch.empty(rows, batch, w) for w in hidden]
        # Gradients in (nE, ...) / (n, ...) layouts, then each network's (n, P) matrix.
        widths = (o + a, *hidden, 1)
        self.c_gw = [torch.empty(rows, i, out) for i, out in itertools.pairwise(widths)]
        self.c_gb = [torch.empty(rows, 1, out) for out in widths[1:]]
        self.c_gw_out_member = [self.c_gw[-1][m, :, 0] for m in range(rows)]
        a_widths = (o, *hidden)
        self.a_gw = [torch.empty(n, out, i) for i, out in itertools.pairwise(a_widths)]
        self.a_gb = [torch.empty(n, out) for out in hidden]
        self.head_gw, self.head_gb = torch.empty(n, 2 * a, hidden[-1]), torch.empty(n, 2 * a)
        self.c_grad = torch.empty(n, len(sac.critic_flat))
        self.a_grad = torch.empty(n, len(sac.actor_flat))
        self.c_grad_views = _grad_views(self.c_grad, sac.critic_flat)
        self.a_grad_views = _grad_views(self.a_grad, sac.actor_flat)
        self.rows_g = [torch.empty(rows, batch, w) for w in hidden]


def _actor_forward(buf: _Buffers, actor: list[Tensor], obs: Tensor, next_obs: Tensor,
                   noise: Tensor) -> None:
    """Actions and log-probabilities (into buf.pi, buf.logp) of every client's rows
    [obs; next_obs]; ``noise`` is (n, act, 2B). The fast update's `_actor_forward`, batched."""
    h = torch.cat([obs, next_obs], 1, out=buf.obs2)
    layers = len(actor) // 2 - 1
    for k in range(layers):
        w, b = actor[2 * k], actor[2 * k + 1]
        h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2), out=buf.a_h[k]).relu_()
    head_w, head_b = actor[-2], actor[-1]
    torch.baddbmm(head_b.unsqueeze(-1), head_w, h.transpose(1, 2), out=buf.head_out)
    log_std = torch.clamp(buf.raw, LOG_STD_MIN, LOG_STD_MAX, out=buf.log_std)
    u = buf.mean + torch.mul(log_std.exp(), noise, out=buf.std_noise)
    torch.tanh(u, out=buf.pi)
    # logaddexp one client at a time: its vectorised body and scalar tail round differently,
    # so each client's (act, 2B) block must be a tensor of its own, as in the fast update.
    neg = -u
    per_dim = buf.per_dim
    for i in range(buf.n):
        torch.logaddexp(u[i], neg[i], out=per_dim[i])
    per_dim.mul_(2.0).sub_(log_std).sub_(noise.square().mul_(0.5))
    torch.sub(per_dim.sum(1), noise.shape[1] * LOGP_CONST, out=buf.logp)


def _members(buf: _Buffers, x: Tensor, out: Tensor) -> Tensor:
    """x (n, B, in) repeated for every critic member of its client, into out (nE, B, in)."""
    out.view(buf.n, buf.members, *x.shape[1:]).copy_(x.unsqueeze(1).expand(-1, buf.members, -1, -1))
    return out


def _critic_backward(buf: _Buffers, net: _Critic, dq: Tensor) -> None:
    """Gradients of the critic losses (into buf.c_gw, buf.c_gb) given d loss / d Q (nE, B)."""
    acts = buf.q_acts
    for h_t, d, g_w in zip(acts.last_t_member, dq, buf.c_gw_out_member, strict=True):
        torch.mv(h_t, d, out=g_w)
    torch.sum(dq, 1, keepdim=True, out=buf.c_gb[-1].view(-1, 1))
    layer_in_t = [buf.x_q_members.transpose(1, 2), *acts.h_t]
    g = torch.mul(dq.unsqueeze(-1), net.w_out_row, out=buf.c_g[-1])
    for k in range(len(net.hidden) - 1, -1, -1):
        relu_backward_(g, acts.h[k])
        torch.bmm(layer_in_t[k], g, out=buf.c_gw[k])
        torch.sum(g, 1, keepdim=True, out=buf.c_gb[k])
        if k > 0:
            g = torch.bmm(g, net.w_t[k], out=buf.c_g[k - 1])


def _min_q_act_grad(buf: _Buffers, net: _Critic, q: Tensor) -> Tensor:
    """d mean_b(-min_e Q_e(obs_b, pi_b)) / d pi per client, into buf.g_act (n, B, act), from
    the actor loss' forward pass (buf.s_acts, Q values q (nE, B)); returns min_e Q_e (n, B)."""
    n, members, batch = buf.n, buf.members, buf.batch
    qv = q.view(n, members, batch)
    q_min = qv.amin(1)
    is_min = qv == q_min.unsqueeze(1)
    scale = torch.reciprocal(is_min.sum(1).mul_(-batch))  # split evenly between tied members
    rows = (is_min * scale.unsqueeze(1)).view(n * members, batch, 1)  # zero where not the min
    g = torch.mul(rows, net.w_out_row, out=buf.rows_g[-1])
    for k in range(len(net.hidden) - 1, -1, -1):
        relu_backward_(g, buf.s_acts.h[k])
        if k > 0:
            g = torch.bmm(g, net.w_t[k], out=buf.rows_g[k - 1])
    if net.w_act_t.shape[2] == 1:  # width 1: see the fast update's `_min_q_act_grad`
        per_member = torch.mul(g, net.w_act_t.transpose(1, 2)).sum(2, keepdim=True)
    else:
        per_member = torch.bmm(g, net.w_act_t)
    per_member = per_member.view(n, members, batch, -1)
    g_act = buf.g_act.zero_()
    for e in range(members):
        g_act.add_(per_member[:, e])
    return q_min


def _actor_backward(buf: _Buffers, actor: list[Tensor], c: float | Tensor) -> None:
    """Gradients of the actor losses (into buf.a_gw, a_gb, head_gw, head_gb) given d loss / d pi
    in buf.g_act and c = alpha / B (a float, or one per agent (n, 1, 1) for tuned ones)."""
    pi = buf.pi_obs
    torch.addcmul(pi * (2.0 * c), buf.g_act.transpose(1, 2), 1.0 - pi * pi, out=buf.g_mean)
    g_log_std = torch.mul(buf.g_mean, buf.std_noise_obs).sub_(c)
    torch.mul(g_log_std, buf.log_std_obs == buf.raw_obs, out=buf.g_log_std)
    torch.bmm(buf.g_head, buf.a_in_obs[-1], out=buf.head_gw)
    torch.sum(buf.g_head, 2, out=buf.head_gb)
    g = torch.bmm(buf.g_head.transpose(1, 2), actor[-2], out=buf.a_g[-1])
    for k in range(len(buf.a_gw) - 1, -1, -1):
        relu_backward_(g, buf.a_in_obs[k + 1])
        torch.bmm(g.transpose(1, 2), buf.a_in_obs[k], out=buf.a_gw[k])
        torch.sum(g, 1, out=buf.a_gb[k])
        if k > 0:
            g = torch.bmm(g, actor[2 * k], out=buf.a_g[k - 1])


class BatchedSAC:
    """Updates and action draws of several agents of one configuration at once (see the module
    docstring); buffers are kept per (number of agents, batch size)."""

    def __init__(self) -> None:
        self._buffers: dict[tuple[int, int], _Buffers] = {}
        self._actors: dict[int, _Stack] = {}

    def act(self, agents: Sequence[SAC], obs: Tensor, noise: Tensor) -> Tensor:
        """tanh(mean + std * noise) of every agent's actor, (n, K, act), for obs (n, K, obs) and
        noise (n, K, act) (:func:`fmlirl.irl.sac_nets.stacked_actions`: each agent gets the bits
        of its own `SAC.sample_actions`)."""
        with torch.no_grad():
            if len(agents) == 1:
                actor = [t.unsqueeze(0) for t in _actor_tensors(agents[0])]
            else:
                stack = self._actors.get(len(agents))
                if stack is None:
                    stack = self._actors[len(agents)] = _Stack(agents, _actor_tensors)
                actor = stack.refresh(agents)
            return stacked_actions(actor, obs, noise)

    def update(self, agents: Sequence[SAC], batch: Batch, noise: Tensor) -> None:
        """One SAC update of each agent i on its batch (row i of every (n, B, ...) tensor of
        ``batch``) with its noise ``noise[i]`` (2, B, act); sets each agent's ``last_update``."""
        n, B = len(agents), batch.obs.shape[1]
        buf = self._buffers.get((n, B))
        if buf is None:
            buf = self._buffers[(n, B)] = _Buffers(agents, B)
        with torch.no_grad():
            self._update(agents, buf, batch, noise)

    def _update(self, agents: Sequence[SAC], buf: _Buffers, batch: Batch, noise: Tensor) -> None:
        cfg = agents[0].config
        obs, act, reward, next_obs, terminal = batch
        n, B = buf.n, buf.batch
        actor = buf.actor.refresh(agents)
        buf.target.refresh(agents)
        buf.critic.refresh(agents)
        target, critic = buf.target_views, buf.critic_views
        _actor_forward(buf, actor, obs, next_obs, noise.view(n, 2 * B, -1).transpose(1, 2))

        torch.cat([next_obs, buf.pi_next.transpose(1, 2)], 2, out=buf.x_next)
        q_next = twin_q_into(_members(buf, buf.x_next, buf.x_members), target, buf.s_acts)
        q_next = q_next.view(n, buf.members, B).amin(1)
        soft_v, c = soft_value(q_next, buf.logp_next, [a.alpha for a in agents], agents[0].tuned, B)
        tgt = torch.addcmul(reward, terminal.mul(-cfg.gamma).add_(cfg.gamma), soft_v)

        torch.cat([obs, act], 2, out=buf.x_q)
        q = twin_q_into(_members(buf, buf.x_q, buf.x_q_members), critic, buf.q_acts)
        diff = q.view(n, buf.members, B) - tgt.unsqueeze(1)
        _critic_backward(buf, critic, torch.mul(diff.view(-1, B), 2.0 / B, out=buf.dq))
        for view, g in zip(buf.c_grad_views, (*buf.c_gw, *buf.c_gb), strict=True):
            view.copy_(g.view(view.shape))
        adam_steps([a.critic_opt for a in agents], list(buf.c_grad))

        buf.critic.refresh(agents)  # the updated critic (critic's views see it)
        torch.cat([obs, buf.pi_obs.transpose(1, 2)], 2, out=buf.x_pi)
        q_pi = twin_q_into(_members(buf, buf.x_pi, buf.x_members), critic, buf.s_acts)
        q_pi_min = _min_q_act_grad(buf, critic, q_pi)
        _actor_backward(buf, actor, c)
        actor_grads = [g for pair in zip(buf.a_gw, buf.a_gb, strict=True) for g in pair]
        for view, g in zip(buf.a_grad_views, (*actor_grads, buf.head_gw, buf.head_gb), strict=True):
            view.copy_(g)
        adam_steps([a.actor_opt for a in agents], list(buf.a_grad))
        for i, agent in enumerate(agents):
            agent.polyak()
            agent.last_update = UpdateResult(diff[i], q_pi_min[i], q.view(n, buf.members, B)[i],
                                             buf.logp_obs[i])
            if agent.tuner is not None:
                agent.alpha = agent.tuner.step(buf.logp_obs[i])
