"""The SAC update with hand-written gradients: the fast implementation (``sac.impl = "fast"``).

The same maths as :class:`fmlirl.irl.sac_reference.ReferenceUpdate` (plain autograd, the readable
specification), on the same networks, noise, Adam and target average: only how the gradients are
computed differs. docs/sac-speed.md has the measurements against stable-baselines3.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor

from fmlirl.irl.sac_nets import LOG_STD_MAX, LOG_STD_MIN, LOGP_CONST, Agent, Batch, TwinQ, UpdateResult

# `FastUpdate` computes every gradient by hand, into tensors allocated once, and reads the
# parameters through views made once. Why: at 256x256 / batch 256 the matmuls already run near
# the CPU's peak, and what was left on top of them was (a) ~250 ATen ops per update, most of
# them small, plus two autograd graphs; a small op costs several times more inside the update
# than in a hot loop (1-3 us) because the matmuls in between evict the dispatch code and
# metadata from the caches; and (b) page faults: glibc hands freed 0.25-0.5 MB blocks back to the OS, so
# fresh activation tensors fault in again (20-400 faults per update). The hand-written update
# issues ~135 ops, builds no graph and allocates only small tensors. docs/sac-speed.md has
# the measurements.
#
# The maths is the reference update's (fmlirl.irl.sac_reference, plain autograd; the tests check
# the two against each other).
# Layouts: critic activations are (E, B, h) for E = 2 members; the actor runs once over the
# 2B rows [obs; next_obs] (both use the pre-update actor) and only the obs half is
# back-propagated; the actor head's output is computed transposed, (2 act, 2B), because a
# (6 x 256) x (256 x 512) matmul is twice as fast here as (512 x 256) x (256 x 6).



def relu_backward_(g: Tensor, h: Tensor) -> None:
    """g <- g * (h > 0) in place, for h = relu(x): the gradient through a ReLU. h becomes its sign
    (1 where it was positive, 0 where not): each caller is done with the activation. (-0.0 where
    g < 0 and h = 0: the same value as 0, so every later result is too.)"""
    g.mul_(h.sign_())


class _CriticViews:
    """Detached views of one twin critic's parameters in the layouts the update reads. They stay
    valid because parameters are only ever changed in place (Adam, polyak, load_state_dict)."""

    def __init__(self, q: TwinQ, obs_dim: int) -> None:
        ws = [w.detach() for w in q.ws]
        bs = [b.detach() for b in q.bs]
        members = range(ws[0].shape[0])
        self.hidden = list(zip(ws[:-1], bs[:-1], strict=True))  # (E, in, out), (E, 1, out)
        self.w_t = [w.transpose(1, 2) for w in ws]  # for input gradients, (E, out, in)
        self.w_out = [ws[-1][e, :, 0] for e in members]  # output layer per member, (h,)
        self.w_out_row = ws[-1].transpose(1, 2)  # (E, 1, h)
        self.b_out = bs[-1].view(-1, 1)  # (E, 1)
        self.w_member_t = [[w[e].t() for w in ws] for e in members]  # member e's (out, in)
        self.w_act_t = [ws[0][e, obs_dim:].t() for e in members]  # first layer, action rows only


class CriticLayers(Protocol):
    """What `twin_q_into` reads of a critic ensemble: hidden layers (E, in, out) and (E, 1, out),
    each member's output weights (h,), the output biases (E, 1)."""

    hidden: list[tuple[Tensor, Tensor]]
    w_out: list[Tensor]
    b_out: Tensor


class CriticActs:
    """Activations of one twin-critic forward pass: hidden layers (E, B, h_k) and Q (E, B), with
    per-member and transposed views (E = 2 N members for a batch of N clients)."""

    def __init__(self, members: int, batch: int, hidden: tuple[int, ...]) -> None:
        self.h = [torch.empty(members, batch, w) for w in hidden]
        self.h_member = [[h[e] for h in self.h] for e in range(members)]
        self.h_t = [h.transpose(1, 2) for h in self.h]
        self.last_t_member = [self.h[-1][e].t() for e in range(members)]
        self.q = torch.empty(members, batch)
        self.q_member = [self.q[e] for e in range(members)]


def twin_q_into(x: Tensor, net: CriticLayers, acts: CriticActs) -> Tensor:
    """Q (E, B) of the ensemble `net` on x (E, B, in) (an input (B, in) expanded, or one per
    member); it writes the activations into `acts`."""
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

    def __init__(self, sac: Agent, batch: int) -> None:
        o, a, hidden = sac.obs_dim, sac.act_dim, sac.config.hidden
        members = sac.critic.ws[0].shape[0]
        self.batch = batch
        # Actor over the 2B rows [obs; next_obs]; *_obs are the first B rows, the ones back-propagated.
        actor = sac.actor
        self.a_w = [layer.weight.detach() for layer in actor.layers]  # (out, in)
        self.a_w_t = [w.t() for w in self.a_w]
        self.a_b = [layer.bias.detach() for layer in actor.layers]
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
        self.a_grads = sac.actor_flat.grads  # views of the flat gradient, in the parameters' order
        # Critic inputs [obs | act]: of the critic loss, of the target, of the actor loss.
        self.x_q, self.x_next, self.x_pi = (torch.empty(batch, o + a) for _ in range(3))
        self.x_q_members = self.x_q.expand(members, -1, -1)
        self.x_q_members_t = self.x_q_members.transpose(1, 2)
        self.x_next_members = self.x_next.expand(members, -1, -1)
        self.x_pi_members = self.x_pi.expand(members, -1, -1)
        self.critic = _CriticViews(sac.critic, o)
        self.target = _CriticViews(sac.critic_target, o)
        self.q_acts = CriticActs(members, batch, hidden)  # the loss' pass, kept for its backward
        self.s_acts = CriticActs(members, batch, hidden)  # the target's, then the actor loss' pass
        # Critic gradients: per hidden layer (E, B, h_k); the parameters' gradients in their order.
        self.dq = torch.empty(members, batch)
        self.dq_col = self.dq.unsqueeze(-1)
        self.dq_member = [self.dq[e] for e in range(members)]
        self.c_g = [torch.empty(members, batch, w) for w in hidden]
        self.c_grads = sac.critic_flat.grads
        n = len(hidden) + 1
        self.c_gw, self.c_gb = self.c_grads[:n], self.c_grads[n:]
        self.c_gw_out_member = [self.c_gw[-1][e, :, 0] for e in range(members)]
        self.c_gb_out = self.c_gb[-1].view(-1, 1)
        # One member's gradients in the actor loss' backward.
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
    torch.sub(per_dim.sum(0), noise.shape[0] * LOGP_CONST, out=buf.logp)


def _critic_backward(buf: _UpdateBuffers, dq: Tensor) -> None:
    """Gradients of the critic loss w.r.t. every critic parameter (into buf.c_grads), given
    dq = d loss / d Q (E, B) and the activations of the loss' forward pass (buf.q_acts)."""
    acts, net = buf.q_acts, buf.critic
    for h_t, d, g_w in zip(acts.last_t_member, buf.dq_member, buf.c_gw_out_member, strict=True):
        torch.mv(h_t, d, out=g_w)  # output layer, member by member (see twin_q_into)
    torch.sum(dq, 1, keepdim=True, out=buf.c_gb_out)
    layer_in_t = [buf.x_q_members_t, *acts.h_t]
    g = torch.mul(buf.dq_col, net.w_out_row, out=buf.c_g[-1])  # d loss / d last hidden layer
    for k in range(len(net.hidden) - 1, -1, -1):
        relu_backward_(g, acts.h[k])
        torch.bmm(layer_in_t[k], g, out=buf.c_gw[k])
        torch.sum(g, 1, keepdim=True, out=buf.c_gb[k])
        if k > 0:
            g = torch.bmm(g, net.w_t[k], out=buf.c_g[k - 1])


def _min_q_act_grad(buf: _UpdateBuffers, q: Tensor) -> Tensor:
    """d mean_b(-min_e Q_e(obs_b, pi_b)) / d pi into buf.g_act, from the actor loss' forward pass
    (buf.s_acts, Q values `q`); returns min_e Q_e. Each member is back-propagated over all B
    rows with the rows where it is not the minimum zeroed: zeros add nothing, and every matmul
    keeps its shape, so a batch of clients (:mod:`fmlirl.irl.sac_batched`) gets the same bits.
    (Selecting the rows would halve this matmul work, but a matmul's rounding depends on its
    number of rows, and the selection differs per member and client.)"""
    acts, net = buf.s_acts, buf.critic
    q_min = q.amin(0)
    is_min = q == q_min
    # -1/B on each row's minimum, split evenly between tied members (as autograd's amin does).
    scale = torch.reciprocal(is_min.sum(0).mul_(-q.shape[1]))
    g_act = buf.g_act.zero_()
    for e in range(q.shape[0]):
        g = torch.outer(is_min[e] * scale, net.w_out[e], out=buf.rows_g[-1])
        for k in range(len(net.hidden) - 1, -1, -1):
            relu_backward_(g, acts.h_member[e][k])
            if k > 0:
                g = torch.mm(g, net.w_member_t[e][k], out=buf.rows_g[k - 1])
        if g_act.shape[1] == 1:  # width 1: a product and a row sum, as the batched update
            g_act.add_(torch.mul(g, net.w_act_t[e].t()).sum(1, keepdim=True))
        else:
            g_act.add_(g.mm(net.w_act_t[e]))
    return q_min


def _actor_backward(buf: _UpdateBuffers, c: float | Tensor) -> None:
    """Gradients of the actor loss mean_b(alpha logp_b - min Q(obs_b, pi_b)) w.r.t. the actor's
    parameters (into buf.a_grads), given d loss / d pi in buf.g_act and c = alpha / B = d loss /
    d logp_b (a float for a fixed alpha; a tensor of it for a tuned one, see `soft_value`)."""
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
        relu_backward_(g, buf.a_in_obs[k + 1])
        torch.mm(buf.a_g_t[k], buf.a_in_obs[k], out=grads[2 * k])
        torch.sum(g, 0, out=grads[2 * k + 1])
        if k > 0:
            g = torch.mm(g, buf.a_w[k], out=buf.a_g[k - 1])


def soft_value(q_next: Tensor, logp_next: Tensor, alphas: list[float], tuned: bool,
               batch: int) -> tuple[Tensor, float | Tensor]:
    """The target's soft value q_next - alpha next_logp, and c = alpha / B for `_actor_backward`,
    for one agent (``q_next`` (B,)) or a batch of n ((n, B)), ``alphas`` one per agent.

    A fixed alpha (shared by the batch) keeps the fused ``torch.sub(..., alpha=)`` of the
    committed cells and a float c. Tuned temperatures, one per agent, enter as float32 tensors
    shaped to broadcast over (B,) / (act, B) or (n, B) / (n, act, B), by plain products: the same
    bits for an agent alone and in a batch."""
    if not tuned:
        return torch.sub(q_next, logp_next, alpha=alphas[0]), alphas[0] / batch
    n = len(alphas)
    alpha = torch.tensor(alphas, dtype=torch.float32)
    c = torch.tensor([a / batch for a in alphas], dtype=torch.float32)
    if logp_next.dim() == 1:
        return torch.sub(q_next, alpha[0] * logp_next), c[0]
    return torch.sub(q_next, alpha.view(n, 1) * logp_next), c.view(n, 1, 1)


class FastUpdate:
    """SAC's update by the hand-written kernels above, into buffers allocated once per batch size
    (rebuilt by a copy of the agent: they hold views of its parameters)."""

    def __init__(self, sac: Agent) -> None:
        self.sac = sac
        self._buffers: _UpdateBuffers | None = None

    def __call__(self, batch: Batch, noise: Tensor) -> UpdateResult:
        """One update with the (2, B, act) ``noise`` (noise[0] for obs, noise[1] for next_obs)."""
        with torch.no_grad():
            return self._update(batch, noise)

    def _update(self, batch: Batch, noise: Tensor) -> UpdateResult:
        sac = self.sac
        cfg = sac.config
        obs, act, reward, next_obs, terminal = batch
        B = obs.shape[0]
        buf = self._buffers
        if buf is None or buf.batch != B:
            buf = self._buffers = _UpdateBuffers(sac, B)
        _actor_forward(buf, obs, next_obs, noise.view(2 * B, -1).t())

        torch.cat([next_obs, buf.pi_next_t], 1, out=buf.x_next)
        q_next = twin_q_into(buf.x_next_members, buf.target, buf.s_acts).amin(0)
        soft_v, c = soft_value(q_next, buf.logp_next, [sac.alpha], sac.tuned, B)
        target = torch.addcmul(reward, terminal.mul(-cfg.gamma).add_(cfg.gamma), soft_v)

        torch.cat([obs, act], 1, out=buf.x_q)
        q = twin_q_into(buf.x_q_members, buf.critic, buf.q_acts)
        diff = q - target
        _critic_backward(buf, torch.mul(diff, 2.0 / B, out=buf.dq))  # d/dQ of the summed MSEs
        sac.critic_opt.step()

        torch.cat([obs, buf.pi_obs_t], 1, out=buf.x_pi)
        q_pi = twin_q_into(buf.x_pi_members, buf.critic, buf.s_acts)  # the updated critic
        q_pi_min = _min_q_act_grad(buf, q_pi)
        _actor_backward(buf, c)
        sac.actor_opt.step()
        sac.polyak()
        # q and logp live in buffers that the next update overwrites.
        return UpdateResult(diff, q_pi_min, q, buf.logp_obs)
