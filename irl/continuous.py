"""F-ML-IRL's local bi-level loop for continuous control: SAC below, a reward MLP above.

One local step (one ML-IRL iteration): ``env_steps`` environment steps, each followed by SAC
updates whose batch rewards are relabeled by the CURRENT reward net at sampling time; then
``agent_trajectories`` trajectories from the stochastic policy; then one reward step ascending
E_expert[sum_t w_t r(s_t, a_t)] - E_agent[sum_t w_t r(s_t, a_t)] (eq. 10-12; w_t = gamma^t or 1).
Expert and agent sums use the same rule: the first ``horizon`` real steps of each trajectory,
(s_t, a_t) aligned, stopping at a real termination. The SAC networks, optimisers and replay buffer
persist across local steps and rounds.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.dp import noise_generator, poisson_sample, release
from fmlirl.irl.sac import SAC, Batch, ReplayBuffer, evaluate_rollouts
from fmlirl.irl.sac_batched import BatchedSAC

EVAL_SEED = 1_000_003  # evaluation episodes use fixed env seeds, disjoint from training seeds


class RewardNet(nn.Module):
    """r(s) or r(s, a) (normalised action): ReLU MLP, output clamped to [-c, c]."""

    def __init__(self, in_dim: int, hidden: Sequence[int], clamp: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, o in itertools.pairwise([in_dim, *hidden]):
            layers += [nn.Linear(i, o), nn.ReLU()]
        layers.append(nn.Linear([in_dim, *hidden][-1], 1))
        self.net = nn.Sequential(*layers)
        self.clamp = clamp

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1).clamp(-self.clamp, self.clamp)


class ContinuousLearner:
    """One client's state: SAC (actor, twin critic, targets, buffer), reward net, environments."""

    group_names: tuple[str, ...] = ("reward", "critic", "actor")

    def __init__(self, env_id: str, shards: Sequence[Shard], config: LearnerConfig,
                 seed: int, init_seed: int | None = None) -> None:
        self.env_id, self.config, self.seed = env_id, config, seed
        cfg = config.irl
        self.env = gym.make(env_id)
        obs_space, act_space = self.env.observation_space, self.env.action_space
        if not isinstance(act_space, gym.spaces.Box) or not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"{env_id}: continuous learning needs Box spaces")
        self.obs_dim = int(np.prod(obs_space.shape))
        self.act_dim = int(np.prod(act_space.shape))
        self.sac = SAC(self.obs_dim, self.act_dim, act_space.low, act_space.high, config.sac, seed)
        init_seed = seed if init_seed is None else init_seed
        if init_seed != seed:  # common initial networks, own noise generator
            init = SAC(self.obs_dim, self.act_dim, act_space.low, act_space.high, config.sac,
                       init_seed)
            self.sac.load_actor(init.actor_state())
            self.sac.load_critic(init.critic_state())
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, config.sac.buffer_size)
        in_dim = self.obs_dim + (self.act_dim if cfg.reward_input == "sa" else 0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed + 7919)
            self.reward_net = RewardNet(in_dim, cfg.reward_hidden, cfg.reward_clamp)
        self.reward_opt = torch.optim.Adam(self.reward_net.parameters(), lr=cfg.reward_lr,
                                           weight_decay=cfg.reward_weight_decay)
        self.current_obs = np.ravel(self.env.reset(seed=seed)[0]).astype(np.float32)
        self.sample_envs = [gym.make(env_id) for _ in range(cfg.agent_trajectories)]
        self.sample_resets = 0
        self._load_expert(shards)
        self.steps = 0  # local steps done
        self.env_steps = 0  # learning env steps (SAC steps + agent trajectories)

    # -- data ------------------------------------------------------------------------------
    def _load_expert(self, shards: Sequence[Shard]) -> None:
        if not shards:
            raise ValueError("a learner needs at least one shard")
        L = max(s.observations.shape[1] for s in shards)
        limit = self.env.spec.max_episode_steps if self.env.spec is not None else None
        # Under DP the horizon must not come from the demonstrations: the env's time limit.
        public = limit if self.config.dp.enabled and limit else L
        self.horizon = self.config.irl.horizon or public
        obs, act, mask = [], [], []
        for s in shards:
            pad = ((0, 0), (0, L - s.observations.shape[1]), (0, 0))
            obs.append(np.pad(s.observations, pad))
            act.append(np.pad(self.sac.from_env(s.actions), pad))
            mask.append(np.pad(s.mask(), pad[:2]))
        self.expert_obs = torch.as_tensor(np.concatenate(obs)[:, : self.horizon], dtype=torch.float32)
        self.expert_act = torch.as_tensor(np.concatenate(act)[:, : self.horizon], dtype=torch.float32)
        self.expert_mask = torch.as_tensor(np.concatenate(mask)[:, : self.horizon], dtype=torch.float32)
        self.num_demos = int(self.expert_obs.shape[0])
        if self.config.dp.enabled:  # irl/dp.py: the expert term is released by the Gaussian mechanism
            self.dp_generator = noise_generator()

    def reward_input(self, obs: Tensor, act: Tensor) -> Tensor:
        """What the reward net reads: [s | normalised a], or s for r(s)."""
        return torch.cat([obs, act], -1) if self.config.irl.reward_input == "sa" else obs

    def step_weights(self, mask: Tensor) -> Tensor:
        """The weight w_t of each step in a trajectory's reward sum (K, H): the mask of real
        steps, times gamma^t with ``discount_reward``."""
        if not self.config.irl.discount_reward:
            return mask
        t = torch.arange(mask.shape[1], dtype=torch.float32)
        return mask * self.config.sac.gamma ** t

    # -- lower level: SAC under the current reward -------------------------------------------
    def train_policy(self, steps: int) -> None:
        """``steps`` env steps of SAC, each followed by its updates on the current reward
        (relabelled at sampling time); the first ``start_steps`` env steps of the learner's
        life (its ``env_steps``, agent trajectories included) take uniform random actions.
        (:func:`train_policies` for a batch of one.)"""
        train_policies([self], steps)

    def policy_reward(self, obs: Tensor, act: Tensor) -> Tensor:
        """The reward SAC learns from, (B,), for a batch of (s, normalised a): the reward net.
        A hook: GAIL (:mod:`fmlirl.irl.baselines`) relabels with its discriminator instead."""
        return self.reward_net(self.reward_input(obs, act))

    # -- the learner interface ---------------------------------------------------------------
    def local_step(self) -> dict[str, float]:
        """One ML-IRL iteration: SAC steps, agent samples, one reward gradient step."""
        return lockstep_local_step([self])[0]

    def lockstep_key(self) -> tuple[str, str, str]:
        """Learners with the same key can run their local steps in lockstep
        (:func:`lockstep_local_step`): the same class, task and configuration."""
        return (type(self).__qualname__, self.env_id, self.config.model_dump_json())

    def expert_gradient(self) -> list[Tensor]:
        """DP's release of the expert term's gradient, E_expert[grad sum_t w_t r(s_t, a_t)],
        per reward parameter (irl/dp.py): per-unit gradients of a Poisson sample (torch.func),
        each clipped, summed, noised."""
        from torch.func import functional_call, grad, vmap

        dp = self.config.dp
        obs, act = self.expert_obs, self.expert_act
        w = self.step_weights(self.expert_mask)
        if dp.unit == "transition":  # one unit per real step, as a trajectory of length 1
            real = w.reshape(-1) != 0
            obs = obs.reshape(-1, 1, obs.shape[-1])[real]
            act = act.reshape(-1, 1, act.shape[-1])[real]
            w = w.reshape(-1, 1)[real]
        idx = poisson_sample(obs.shape[0], dp, self.dp_generator)
        params = {k: v.detach() for k, v in self.reward_net.named_parameters()}

        def value(p: dict[str, Tensor], o: Tensor, a: Tensor, wt: Tensor) -> Tensor:
            r = functional_call(self.reward_net, p, (self.reward_input(o, a),))
            return (r * wt).sum()

        if len(idx):
            per = vmap(grad(value), in_dims=(None, 0, 0, 0))(params, obs[idx], act[idx], w[idx])
            rows = torch.cat([per[k].reshape(len(idx), -1) for k in params], 1)
        else:
            rows = torch.zeros((0, sum(v.numel() for v in params.values())))
        flat = release(rows, self.num_demos, dp, self.dp_generator)
        out, offset = [], 0
        for v in params.values():
            out.append(flat[offset:offset + v.numel()].reshape(v.shape).to(v.dtype))
            offset += v.numel()
        return out

    def reward_step(self, a_obs: Tensor, a_act: Tensor, a_mask: Tensor) -> dict[str, float]:
        """The upper level on K agent trajectories (K, H, .), mask (K, H): one ML-IRL reward
        step. A hook: GAIL and f-IRL (:mod:`fmlirl.irl.baselines`) replace it.

        Under DP the gradient is the agent term's minus the released expert gradient
        (:meth:`expert_gradient`), and nothing computed from the demonstrations in the clear
        is reported (no expert reward, no reward gap)."""
        r_expert = None if self.config.dp.enabled else (
            self.reward_net(self.reward_input(self.expert_obs, self.expert_act))
            * self.step_weights(self.expert_mask)).sum(1).mean()
        r_agent = (self.reward_net(self.reward_input(a_obs, a_act))
                   * self.step_weights(a_mask)).sum(1).mean()
        self.reward_opt.zero_grad(set_to_none=True)
        metrics: dict[str, float] = {}
        if r_expert is None:
            r_agent.backward()
            for p, g in zip(self.reward_net.parameters(), self.expert_gradient(), strict=True):
                p.grad = (p.grad if p.grad is not None else torch.zeros_like(p)) - g
        else:
            loss = r_agent - r_expert  # minimised: gradient ascent on the likelihood (10)-(12)
            loss.backward()
            metrics = {"irl/reward_loss": loss.item(), "irl/reward_gap": -loss.item()}
        grad_norm = torch.sqrt(sum((p.grad.square().sum() for p in self.reward_net.parameters()
                                    if p.grad is not None), torch.zeros(())))
        self.set_reward_lr()
        self.reward_opt.step()
        return {**metrics, "irl/grad_norm": float(grad_norm),
                "irl/agent_length": float(a_mask.sum(1).mean())}

    def set_reward_lr(self) -> float:
        """The learning rate of the coming reward step, reward_lr / k^sigma for the k-th step of
        this learner's life (k = steps + 1; eq. (12) with ``irl.reward_lr_decay`` = sigma), set
        on the reward optimiser; returns it."""
        cfg = self.config.irl
        lr = cfg.reward_lr / (self.steps + 1) ** cfg.reward_lr_decay
        for group in self.reward_opt.param_groups:
            group["lr"] = lr
        return lr

    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        out: Groups = {}
        for n in names or self.group_names:
            if n == "reward":
                out[n] = {k: v.detach().clone() for k, v in self.reward_net.state_dict().items()}
            elif n == "critic":
                out[n] = self.sac.critic_state()
            elif n == "actor":
                out[n] = self.sac.actor_state()
            else:
                raise KeyError(f"unknown group {n!r}; this learner has {self.group_names}")
        return out

    def set_groups(self, groups: Groups) -> None:
        for n, g in groups.items():
            if n == "reward":
                self.reward_net.load_state_dict(g)
            elif n == "critic":
                self.sac.load_critic(g)
            elif n == "actor":
                self.sac.load_actor(g)
            else:
                raise KeyError(f"unknown group {n!r}; this learner has {self.group_names}")

    def evaluate(self) -> dict[str, float]:
        return true_return_metrics(self.env_id, self.sac, self.config.irl.eval_episodes)

    def random_return(self, episodes: int = 30) -> float:
        return random_policy_return(self.env_id, episodes, EVAL_SEED)

    def reward_state(self) -> dict[str, Tensor]:
        return self.get_groups(["reward"])["reward"]


def true_return_metrics(env_id: str, sac: SAC, episodes: int) -> dict[str, float]:
    """``eval/true_return`` (mean) and its std over ``episodes`` deterministic episodes on the
    true reward, from the fixed evaluation seeds: what every continuous learner reports;
    ``eval/env_steps`` is what the evaluation cost (never counted in a learner's ``env_steps``);
    ``eval/reward_*`` the mean per-episode sums of the env's reward terms (where it reports them),
    which say where a return comes from (e.g. distance against control cost)."""
    returns, lengths, components = evaluate_rollouts(env_id, sac, episodes, EVAL_SEED)
    return {"eval/true_return": float(np.mean(returns)), "eval/true_return_std": float(np.std(returns)),
            "eval/env_steps": float(sum(lengths)),
            **{f"eval/{k}": v for k, v in components.items() if math.isfinite(v)}}


def random_policy_return(env_id: str, episodes: int, seed: int) -> float:
    """Mean true return of uniformly random actions over ``episodes`` seeded episodes."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    total = 0.0
    try:
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            done = False
            while not done:
                _, r, terminated, truncated, _ = env.step(env.action_space.sample())
                total += float(r)
                done = terminated or truncated
    finally:
        env.close()
    return total / episodes


# -- a batch of clients in lockstep ---------------------------------------------------------------
# The functions below run the local steps of several learners of one `lockstep_key` together: every
# env step acts for all of them in one batched forward pass, and every SAC update is one batched
# update (fmlirl.irl.sac_batched). Each learner keeps its own environments, buffer, generators and
# networks, and draws from its own generator in the order it would alone, so a learner's results
# are the same bits in a batch of one (the daemon, `ContinuousLearner.local_step`) and in a batch
# of N (`fml simulate`): tests/irl/test_batched.py.


LOCKSTEP_MAX_WIDTH = 128
"""Widest hidden layer at which `fml simulate` batches its clients' SAC updates. Measured on the
2-core VM (one torch thread, Hopper-v5 dims, docs/throughput.md): one update of 5 clients at
once against 5 alone, 64x64 batch 100: 2.46 against 3.42 ms; 128x128: 6.28 against 6.84 ms;
256x256: 20.9 against 17.4 ms (batch 100) and 41 against 33 ms (batch 256), where the N
clients' activations no longer fit the caches and every elementwise pass goes to memory. Wider
nets run their clients one after another through the same code (the same bits either way)."""


def _policy_rewards(learners: Sequence[ContinuousLearner], obs: Tensor, act: Tensor) -> Tensor:
    """Each learner's relabelling reward (n, B) of its batch (row i of obs, act (n, B, .)).
    The ML-IRL reward nets run as batched matmuls (the same bits for any n, so also for one
    learner alone); a learner with its own `policy_reward` (GAIL) runs it."""
    if any(type(lr).policy_reward is not ContinuousLearner.policy_reward for lr in learners):
        return torch.stack([lr.policy_reward(o, a) for lr, o, a in zip(learners, obs, act, strict=True)])
    layers = [[m for m in lr.reward_net.net if isinstance(m, nn.Linear)] for lr in learners]
    h = learners[0].reward_input(obs, act)
    for k in range(len(layers[0])):
        w = torch.stack([lin[k].weight for lin in layers]) if len(learners) > 1 \
            else layers[0][k].weight.unsqueeze(0)
        b = torch.stack([lin[k].bias for lin in layers]) if len(learners) > 1 \
            else layers[0][k].bias.unsqueeze(0)
        if k < len(layers[0]) - 1:
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2)).relu()
        else:  # width 1: a product and a sum over each row (a batched matmul of width 1
            # rounds differently for one learner than for several)
            h = torch.mul(h, w).sum(-1).add(b)
    clamp = learners[0].reward_net.clamp
    return h.clamp(-clamp, clamp)


def train_policies(learners: Sequence[ContinuousLearner], steps: int,
                   engine: BatchedSAC | None = None) -> None:
    """`ContinuousLearner.train_policy` of every learner, in lockstep: one env step of each, then
    the updates of those past ``start_steps`` (one batched update for all of them)."""
    engine = engine if engine is not None else BatchedSAC()
    lead = learners[0]
    cfg, act_dim, batch_size = lead.config.sac, lead.act_dim, lead.config.sac.batch_size
    for _ in range(steps):
        acting = [lr for lr in learners if lr.env_steps >= cfg.start_steps]
        actions: dict[int, np.ndarray] = {}
        for lr in learners:
            if lr.env_steps < cfg.start_steps:
                actions[id(lr)] = (torch.rand(act_dim, generator=lr.sac.generator) * 2 - 1).numpy()
        if acting:
            obs = torch.from_numpy(np.stack([lr.current_obs for lr in acting]))[:, None]
            noise = torch.stack([torch.randn(1, act_dim, generator=lr.sac.generator) for lr in acting])
            for lr, a in zip(acting, engine.act([lr.sac for lr in acting], obs, noise).numpy(), strict=True):
                actions[id(lr)] = a[0]
        for lr in learners:
            action = actions[id(lr)]
            next_obs, reward, terminated, truncated, _ = lr.env.step(lr.sac.to_env(action))
            next_obs = np.ravel(next_obs).astype(np.float32)
            lr.buffer.add(lr.current_obs, action, float(reward), next_obs, bool(terminated))
            lr.current_obs = (np.ravel(lr.env.reset()[0]).astype(np.float32)
                       if terminated or truncated else next_obs)
            lr.env_steps += 1
        active = [lr for lr in learners
                  if lr.env_steps >= cfg.start_steps and len(lr.buffer) >= batch_size]
        for _ in range(cfg.updates_per_step if active else 0):
            rows = torch.stack([lr.buffer.sample_rows(batch_size, lr.sac.generator) for lr in active])
            batch = lead.buffer.split(rows)
            with torch.no_grad():  # relabel with the current reward at sampling time
                batch = batch._replace(reward=_policy_rewards(active, batch.obs, batch.act))
            if len(active) == 1:
                active[0].sac.update(Batch(*(t[0] for t in batch)))
            else:
                noise = torch.stack([torch.randn((2, batch_size, act_dim), generator=lr.sac.generator)
                                     for lr in active])
                engine.update([lr.sac for lr in active], batch, noise)


def agent_trajectories(learners: Sequence[ContinuousLearner], engine: BatchedSAC | None = None,
                       ) -> list[tuple[Tensor, Tensor, Tensor]]:
    """K trajectories of each learner's stochastic policy (obs, act (K, H, .), mask (K, H)),
    every env of every learner stepped in lockstep; a learner stops once its K have ended."""
    engine = engine if engine is not None else BatchedSAC()
    lead = learners[0]
    K, obs_dim, act_dim = len(lead.sample_envs), lead.obs_dim, lead.act_dim
    out, cur, alive = [], [], []
    for lr in learners:
        H = lr.horizon
        out.append((np.zeros((K, H, obs_dim), dtype=np.float32), np.zeros((K, H, act_dim), dtype=np.float32),
                    np.zeros((K, H), dtype=np.float32)))
        cur.append(np.stack([np.ravel(e.reset(seed=lr.seed * 7 + 100_000 + lr.sample_resets + i)[0])
                             for i, e in enumerate(lr.sample_envs)]).astype(np.float32))
        lr.sample_resets += K
        alive.append(np.ones(K, dtype=bool))
    for t in range(max(lr.horizon for lr in learners)):
        live = [i for i, lr in enumerate(learners) if t < lr.horizon and alive[i].any()]
        if not live:
            break
        noise = torch.stack([torch.randn(K, act_dim, generator=learners[i].sac.generator) for i in live])
        acts = engine.act([learners[i].sac for i in live],
                          torch.from_numpy(np.stack([cur[i] for i in live])), noise).numpy()
        for i, a in zip(live, acts, strict=True):
            lr, (obs, act, mask) = learners[i], out[i]
            obs[:, t], act[:, t], mask[:, t] = cur[i], a, alive[i]
            for k in np.flatnonzero(alive[i]):
                o, _, terminated, truncated, _ = lr.sample_envs[k].step(lr.sac.to_env(a[k]))
                lr.env_steps += 1
                cur[i][k] = np.ravel(o)
                if terminated or truncated:
                    alive[i][k] = False
    return [(torch.from_numpy(o), torch.from_numpy(a), torch.from_numpy(m)) for o, a, m in out]


def lockstep_local_step(learners: Sequence[ContinuousLearner],
                        engine: BatchedSAC | None = None) -> list[dict[str, float]]:
    """One local step (`ContinuousLearner.local_step`) of every learner, in lockstep: SAC steps,
    agent samples, then each learner's own reward step; each one's metrics."""
    engine = engine if engine is not None else BatchedSAC()
    train_policies(learners, learners[0].config.irl.env_steps, engine)
    out = []
    for lr, traj in zip(learners, agent_trajectories(learners, engine), strict=True):
        metrics = lr.reward_step(*traj)
        lr.steps += 1
        out.append({**metrics, **lr.sac.metrics()})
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
