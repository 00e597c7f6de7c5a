"""SAC's update by plain autograd: the readable specification (``sac.impl = "reference"``).

Spinning Up's order, on the agent's own networks, Adam and target: the critic steps on the
summed mean squared errors of both members against the soft Bellman target; the actor then
steps on alpha log pi - min_e Q_e under the UPDATED critic (frozen); the target critic follows
by Polyak averaging. Both the target's next action and the actor's action come from the actor as
it was before this update. :mod:`fmlirl.irl.sac_fast` computes the same with hand-written
gradients, and the tests check one against the other.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fmlirl.irl.sac_nets import Agent, Batch, UpdateResult


class ReferenceUpdate:
    """One SAC update by autograd."""

    def __init__(self, sac: Agent) -> None:
        self.sac = sac

    def __call__(self, batch: Batch, noise: Tensor) -> UpdateResult:
        """One update with the (2, B, act) ``noise`` (noise[0] for obs, noise[1] for next_obs)."""
        sac, cfg = self.sac, self.sac.config
        obs, act, reward, next_obs, terminal = batch
        with torch.no_grad():
            next_act, next_logp = sac.actor(next_obs, noise[1])
            q_next = sac.critic_target(torch.cat([next_obs, next_act], 1)).amin(0)
            target = reward + cfg.gamma * (1 - terminal) * (q_next - sac.alpha * next_logp)

        q = sac.critic(torch.cat([obs, act], 1))  # (2, B)
        critic_loss = (q - target).square().mean(1).sum()
        _set_grads(sac.critic_flat.grads, critic_loss, sac.critic_flat.params)
        sac.critic_opt.step()

        pi, logp = sac.actor(obs, noise[0])
        q_pi_min = sac.critic(torch.cat([obs, pi], 1), frozen=True).amin(0)  # the updated critic
        actor_loss = (sac.alpha * logp - q_pi_min).mean()
        _set_grads(sac.actor_flat.grads, actor_loss, sac.actor_flat.params)
        sac.actor_opt.step()
        sac.polyak()
        return UpdateResult((q - target).detach(), q_pi_min.detach(), q.detach(), logp.detach())


def _set_grads(into: list[Tensor], loss: Tensor, params: list[torch.nn.Parameter]) -> None:
    """d loss / d params, written into the flat gradient's views."""
    with torch.no_grad():
        for g, d in zip(into, torch.autograd.grad(loss, params), strict=True):
            g.copy_(d)
