"""The local steps of a batch of clients in lockstep: what ``fml simulate`` runs.

:meth:`fmlirl.irl.continuous.ContinuousLearner.local_step` is one client's step, top to bottom.
The functions here run that step for several learners of one ``lockstep_key`` together: every env
step acts for all of them in one batched forward pass, every SAC update is one batched update
(:mod:`fmlirl.irl.sac_batched`), and the reward nets relabel every batch in one pass. Each learner
keeps its own environments, buffer, generators and networks, and draws from its own generator in
the order it would alone, so a learner's results are the same bits alone (the daemon) and in a
batch of one, and the same maths in a batch of N (tests/irl/test_batched.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from fmlirl.irl.continuous import ContinuousLearner, Rollouts, reward_nets_forward
from fmlirl.irl.device import CPU, to_device, to_numpy
from fmlirl.irl.sac import Batch
from fmlirl.irl.sac_batched import BatchedSAC

LOCKSTEP_MAX_WIDTH = 128
"""Widest hidden layer at which `fml simulate` batches its clients' SAC updates. Measured on the
2-core VM (one torch thread, Hopper-v5 dims, docs/throughput.md): one update of 5 clients at
once against 5 alone, 64x64 batch 100: 2.46 against 3.42 ms; 128x128: 6.28 against 6.84 ms;
256x256: 20.9 against 17.4 ms (batch 100) and 41 against 33 ms (batch 256), where the N
clients' activations no longer fit the caches and every elementwise pass goes to memory. Wider
nets run their clients one after another (the same bits either way)."""


def relabel_rewards(learners: Sequence[ContinuousLearner], obs: Tensor, act: Tensor) -> Tensor:
    """Each learner's `policy_reward` (n, B) of its batch (row i of obs, act (n, B, .)): the
    reward nets in one pass (:func:`fmlirl.irl.continuous.reward_nets_forward`, the bits each
    gets alone) where every learner relabels with its reward net, else each its own."""
    nets = [lr.relabel_net() for lr in learners]
    if any(net is None for net in nets):
        return torch.stack([lr.policy_reward(o, a) for lr, o, a in zip(learners, obs, act, strict=True)])
    return reward_nets_forward([net for net in nets if net is not None],
                               learners[0].reward_input(obs, act))


def train_policies(learners: Sequence[ContinuousLearner], steps: int,
                   engine: BatchedSAC | None = None) -> None:
    """`ContinuousLearner.train_policy` of every learner, in lockstep: one env step of each, then
    the updates of those past ``start_steps`` (one batched update for all of them)."""
    engine = engine if engine is not None else BatchedSAC()
    lead = learners[0]
    cfg, act_dim, batch_size = lead.config.sac, lead.act_dim, lead.config.sac.batch_size
    for _ in range(steps):
        acting = [lr for lr in learners if lr.env_steps >= cfg.start_steps]
        actions = {id(lr): lr.random_action() for lr in learners if lr.env_steps < cfg.start_steps}
        if acting:
            obs = to_device(torch.from_numpy(np.stack([lr.current_obs for lr in acting])))[:, None]
            noise = to_device(torch.stack([torch.randn(1, act_dim, generator=lr.sac.generator, device=CPU)
                                           for lr in acting]))
            for lr, a in zip(acting, to_numpy(engine.act([lr.sac for lr in acting], obs, noise)),
                             strict=True):
                actions[id(lr)] = a[0]
        for lr in learners:
            lr.step_env(actions[id(lr)])
        active = [lr for lr in learners
                  if lr.env_steps >= cfg.start_steps and len(lr.buffer) >= batch_size]
        for _ in range(cfg.updates_per_step if active else 0):
            rows = to_device(torch.stack([lr.buffer.sample_rows(batch_size, lr.sac.generator)
                                          for lr in active]))
            batch = lead.buffer.split(rows)
            with torch.no_grad():  # relabel with the current reward at sampling time
                reward = relabel_rewards(active, batch.obs, batch.act)
                values = [lr.absorbing_value() for lr in active]
                if any(v is not None for v in values):  # falls lead to the absorbing state
                    reward = reward + batch.terminal * torch.stack(
                        [v if v is not None else torch.zeros(1) for v in values])
                batch = batch._replace(reward=reward)
            if len(active) == 1:
                active[0].sac.update(Batch(*(t[0] for t in batch)))
            else:
                noise = to_device(torch.stack([
                    torch.randn((2, batch_size, act_dim), generator=lr.sac.generator, device=CPU)
                    for lr in active]))
                engine.update([lr.sac for lr in active], batch, noise)


def agent_trajectories(learners: Sequence[ContinuousLearner], engine: BatchedSAC | None = None,
                       ) -> list[Rollouts]:
    """`ContinuousLearner.sample_trajectories` of every learner, every env of every learner
    stepped in lockstep; a learner stops once its K have ended."""
    engine = engine if engine is not None else BatchedSAC()
    K, act_dim = len(learners[0].sample_envs), learners[0].act_dim
    rollouts = [Rollouts(lr) for lr in learners]
    for t in range(max(lr.horizon for lr in learners)):
        live = [i for i, r in enumerate(rollouts) if r.running(t)]
        if not live:
            break
        noise = to_device(torch.stack([torch.randn(K, act_dim, generator=learners[i].sac.generator,
                                                   device=CPU) for i in live]))
        obs = to_device(torch.from_numpy(np.stack([rollouts[i].current for i in live])))
        acts = to_numpy(engine.act([learners[i].sac for i in live], obs, noise))
        for i, a in zip(live, acts, strict=True):
            rollouts[i].step(learners[i], t, a)
    return rollouts


def lockstep_local_step(learners: Sequence[ContinuousLearner],
                        engine: BatchedSAC | None = None) -> list[dict[str, float]]:
    """One local step (`ContinuousLearner.local_step`) of every learner, in lockstep: SAC steps,
    agent samples, then each learner's own reward step; each one's metrics."""
    engine = engine if engine is not None else BatchedSAC()
    train_policies(learners, learners[0].config.irl.env_steps, engine)
    out = []
    for lr, rollouts in zip(learners, agent_trajectories(learners, engine), strict=True):
        diagnostics = lr.diagnostics(rollouts)
        metrics = lr.reward_step(*rollouts.tensors(), rollouts.absorbing_mask())
        lr.steps += 1
        out.append({**diagnostics, **metrics, **lr.sac.metrics()})
    return out


def lockstep_local_steps(learners: Sequence[ContinuousLearner], steps: int) -> list[dict[str, float]]:
    """``steps`` lockstep local steps; each learner's mean metrics over them (what
    :func:`fmlirl.irl.learner.run_local_steps` returns for one)."""
    engine = BatchedSAC()
    sums: list[dict[str, float]] = [{} for _ in learners]
    for _ in range(steps):
        for total, metrics in zip(sums, lockstep_local_step(learners, engine), strict=True):
            for key, v in metrics.items():
                total[key] = total.get(key, 0.0) + v / steps
    return sums
