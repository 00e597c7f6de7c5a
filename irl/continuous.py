"""F-ML-IRL's local bi-level loop for continuous control: SAC below, a reward MLP above.

One local step (one ML-IRL iteration, :meth:`ContinuousLearner.local_step`): ``env_steps``
environment steps, each followed by SAC updates whose batch rewards are relabelled by the CURRENT
reward net at sampling time (the lower level, eq. 7-9); then ``agent_trajectories`` trajectories
from the stochastic policy; then one reward step ascending
E_expert[sum_t w_t r(s_t, a_t)] - E_agent[sum_t w_t r(s_t, a_t)] (the upper level, eq. 10-12;
w_t = gamma^t or 1). Expert and agent sums use the same rule: the first ``horizon`` real steps of
each trajectory, (s_t, a_t) aligned, stopping at a real termination. The SAC networks, optimisers
and replay buffer persist across local steps and rounds.

This module is one client, top to bottom. :mod:`fmlirl.irl.lockstep` runs the same steps for a
batch of clients at once (what ``fml simulate`` does), with the same bits per client.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.device import CPU, cpu_clone, moved, normal, on_cpu, to_device, to_numpy
from fmlirl.irl.dp import noise_generator, poisson_sample, release
from fmlirl.irl.sac import SAC, ReplayBuffer, evaluate_rollouts

EVAL_SEED = 1_000_003  # evaluation episodes use fixed env seeds, disjoint from training seeds


class RewardNet(nn.Module):
    """r(s) or r(s, a) (normalised action): ReLU MLP, output clamped to [-c, c]; with
    ``absorbing``, also the reward r_abs of the absorbing state after a real termination,
    clamped alike, from the parameter ``absorbing`` in the state dict (starting at 0): with
    ``absorbing_kind`` scalar, r_abs is that parameter (shape (1,)); with input, it is the net's
    output at DAC's absorbing input, the zero state-action with an indicator feature of its own,
    and the parameter is that feature's first-layer weights (shape (width of the first
    layer,)), so r_abs moves with the net's biases, its level."""

    def __init__(self, in_dim: int, hidden: Sequence[int], clamp: float,
                 absorbing: bool = False,
                 absorbing_kind: Literal["scalar", "input"] = "scalar") -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, o in itertools.pairwise([in_dim, *hidden]):
            layers += [nn.Linear(i, o), nn.ReLU()]
        layers.append(nn.Linear([in_dim, *hidden][-1], 1))
        self.net = nn.Sequential(*layers)
        self.clamp = clamp
        self.absorbing_kind = absorbing_kind
        width = 1 if absorbing_kind == "scalar" else [*hidden, 1][0]
        self.absorbing = nn.Parameter(torch.zeros(width)) if absorbing else None

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1).clamp(-self.clamp, self.clamp)

    def absorbing_reward(self) -> Tensor:
        """r_abs, shape (1,) (only with ``absorbing``)."""
        assert self.absorbing is not None, "this reward has no absorbing state"
        if self.absorbing_kind == "scalar":
            return self.absorbing.clamp(-self.clamp, self.clamp)
        first = self.net[0]  # its output at the absorbing input: x = 0, indicator 1
        assert isinstance(first, nn.Linear)
        h = self.net[1:]((first.bias + self.absorbing).unsqueeze(0))
        return h.squeeze(-1).clamp(-self.clamp, self.clamp)


def reward_nets_forward(nets: Sequence[RewardNet], x: Tensor) -> Tensor:
    """r of n reward nets of one shape at once, (n, B), row i of x (n, B, in) through net i, no
    gradient needed: the hidden layers as batched matmuls (each row gets the same bits whatever
    n, so also a net alone, n = 1), the output layer (width 1) as a product and a sum over each
    row (a batched matmul of width 1 rounds differently for one net than for several)."""
    linears = [[m for m in net.net if isinstance(m, nn.Linear)] for net in nets]
    h = x
    for k in range(len(linears[0])):
        if len(nets) > 1:
            w = torch.stack([lin[k].weight for lin in linears])
            b = torch.stack([lin[k].bias for lin in linears])
        else:
            w, b = linears[0][k].weight.unsqueeze(0), linears[0][k].bias.unsqueeze(0)
        if k < len(linears[0]) - 1:
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2)).relu()
        else:
            h = torch.mul(h, w).sum(-1).add(b)
    return h.clamp(-nets[0].clamp, nets[0].clamp)


class Rollouts:
    """K trajectories of one learner's stochastic policy, being collected from its K sampling
    envs: observations and normalised actions (K, H, .), the mask of real steps (K, H), every
    env's current observation and whether it still runs. Each trajectory starts from a reset
    seeded by the learner's seed and its count of resets so far."""

    def __init__(self, learner: ContinuousLearner) -> None:
        K, H = len(learner.sample_envs), learner.horizon
        self.horizon = H
        self.obs = np.zeros((K, H, learner.obs_dim), dtype=np.float32)
        self.act = np.zeros((K, H, learner.act_dim), dtype=np.float32)
        self.mask = np.zeros((K, H), dtype=np.float32)
        first = learner.seed * 7 + 100_000 + learner.sample_resets
        self.current = np.stack([np.ravel(env.reset(seed=first + i)[0])
                                 for i, env in enumerate(learner.sample_envs)]).astype(np.float32)
        learner.sample_resets += K
        self.alive = np.ones(K, dtype=bool)
        self.terminated = np.zeros(K, dtype=bool)
        """Which trajectories ended in a real termination (not the time limit or the horizon)."""

    def running(self, t: int) -> bool:
        """Whether step t is still to be taken: within the horizon and some env still running."""
        return t < self.horizon and bool(self.alive.any())

    def absorbing_mask(self) -> Tensor:
        """(K, H): 1 at the steps after a real termination, up to the horizon (where the
        trajectory sits in the absorbing state), else 0."""
        return to_device(torch.from_numpy((self.mask == 0) & self.terminated[:, None])).float()

    def step(self, learner: ContinuousLearner, t: int, actions: np.ndarray) -> None:
        """Record step t (the current observations, ``actions`` (K, act)), then step every env
        that still runs; a real termination or the time limit ends its trajectory."""
        self.obs[:, t], self.act[:, t], self.mask[:, t] = self.current, actions, self.alive
        for k in np.flatnonzero(self.alive):
            o, _, terminated, truncated, _ = learner.sample_envs[k].step(learner.sac.to_env(actions[k]))
            learner.env_steps += 1
            self.current[k] = np.ravel(o)
            self.terminated[k] = bool(terminated)
            if terminated or truncated:
                self.alive[k] = False

    def tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        """(obs, act, mask) as tensors on the learners' device, what
        `ContinuousLearner.reward_step` takes."""
        return (to_device(torch.from_numpy(self.obs)), to_device(torch.from_numpy(self.act)),
                to_device(torch.from_numpy(self.mask)))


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
        with torch.random.fork_rng(devices=[]), on_cpu():  # initialised on the CPU, then moved
            torch.manual_seed(init_seed + 7919)
            net = RewardNet(in_dim, cfg.reward_hidden, cfg.reward_clamp,
                            absorbing=cfg.terminations == "absorbing",
                            absorbing_kind=cfg.absorbing_reward)
        self.reward_net = moved(net)
        if cfg.terminations == "absorbing" and config.dp.enabled:
            raise ValueError("irl.terminations absorbing is not available with differential "
                             "privacy yet (the released expert term has no absorbing part)")
        self.reward_opt: torch.optim.Optimizer = (
            torch.optim.Adam(self.reward_net.parameters(), lr=cfg.reward_lr,
                             weight_decay=cfg.reward_weight_decay)
            if cfg.reward_optimizer == "adam" else
            torch.optim.SGD(self.reward_net.parameters(), lr=cfg.reward_lr,
                            weight_decay=cfg.reward_weight_decay))
        self.current_obs = np.ravel(self.env.reset(seed=seed)[0]).astype(np.float32)
        self.sample_envs = [gym.make(env_id) for _ in range(cfg.agent_trajectories)]
        self.sample_resets = 0
        self._load_expert(shards)
        self.falling_states = falling_states(env_id, self.sac)
        """(obs, normalised act) of a fixed random policy's episodes: `diagnostics`' yardstick."""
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
        obs, act, mask, ended = [], [], [], []
        for s in shards:
            pad = ((0, 0), (0, L - s.observations.shape[1]), (0, 0))
            obs.append(np.pad(s.observations, pad))
            act.append(np.pad(self.sac.from_env(s.actions), pad))
            mask.append(np.pad(s.mask(), pad[:2]))
            # ended in a real termination within the horizon (a shard without terminals: never)
            last = np.clip(s.lengths - 1, 0, None)
            fell = (s.terminals[np.arange(len(s.lengths)), last] if s.terminals is not None
                    else np.zeros(len(s.lengths), dtype=bool))
            ended.append(fell & (s.lengths <= self.horizon))
        self.expert_obs = torch.as_tensor(np.concatenate(obs)[:, : self.horizon], dtype=torch.float32)
        self.expert_act = torch.as_tensor(np.concatenate(act)[:, : self.horizon], dtype=torch.float32)
        self.expert_mask = torch.as_tensor(np.concatenate(mask)[:, : self.horizon], dtype=torch.float32)
        fell_within = to_device(torch.from_numpy(np.concatenate(ended)))[:, None]
        self.expert_absorbing = ((self.expert_mask == 0) & fell_within).float()
        """(K, H): the demonstrations' steps in the absorbing state (after a real termination)."""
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

    # -- one local step, top to bottom ------------------------------------------------------
    def local_step(self) -> dict[str, float]:
        """One ML-IRL iteration (Algorithm 1, one local step of client i): the lower level, SAC
        under the current reward (eq. 7-9); K trajectories of the resulting policy; the upper
        level, one reward step up the likelihood gradient, expert minus agent (eq. 10-12)."""
        self.train_policy(self.config.irl.env_steps)
        rollouts = self.sample_trajectories()
        diagnostics = self.diagnostics(rollouts)  # of the reward the policy was trained on
        metrics = self.reward_step(*rollouts.tensors(), rollouts.absorbing_mask())
        self.steps += 1
        return {**diagnostics, **metrics, **self.sac.metrics()}

    def train_policy(self, steps: int) -> None:
        """The lower level: ``steps`` env steps of SAC, each followed by ``updates_per_step``
        updates on a replay batch whose rewards are relabelled by the current reward at sampling
        time (soft Q-learning under r_theta, eq. 7-9). The first ``start_steps`` env steps of the
        learner's life (its ``env_steps``, agent trajectories included) take random actions."""
        cfg = self.config.sac
        for _ in range(steps):
            if self.env_steps < cfg.start_steps:
                action = self.random_action()
            else:
                noise = normal((1, self.act_dim), self.sac.generator)
                obs = to_device(torch.from_numpy(self.current_obs))[None]
                action = to_numpy(self.sac.sample_actions(obs, noise))[0]
            self.step_env(action)
            if self.env_steps >= cfg.start_steps and len(self.buffer) >= cfg.batch_size:
                for _ in range(cfg.updates_per_step):
                    batch = self.buffer.sample(cfg.batch_size, self.sac.generator)
                    with torch.no_grad():  # relabel with the current reward at sampling time
                        reward = self.policy_reward(batch.obs, batch.act)
                        if (value := self.absorbing_value()) is not None:  # falls lead there
                            reward = reward + batch.terminal * value
                        batch = batch._replace(reward=reward)
                    self.sac.update(batch)

    def sample_trajectories(self) -> Rollouts:
        """K trajectories of the current stochastic policy (``tensors()``: obs, act (K, H, .),
        mask (K, H)), the agent's side of the reward gradient; all K envs step together until
        each ended."""
        rollouts, t = Rollouts(self), 0
        while rollouts.running(t):
            noise = normal((len(self.sample_envs), self.act_dim), self.sac.generator)
            actions = self.sac.sample_actions(to_device(torch.from_numpy(rollouts.current)), noise)
            rollouts.step(self, t, to_numpy(actions))
            t += 1
        return rollouts

    def reward_step(self, a_obs: Tensor, a_act: Tensor, a_mask: Tensor,
                    a_absorbing: Tensor | None = None) -> dict[str, float]:
        """The upper level on K agent trajectories (K, H, .), mask (K, H): one ML-IRL reward
        step. A hook: GAIL and f-IRL (:mod:`fmlirl.irl.baselines`) replace it. With
        ``irl.terminations`` absorbing, both sums also count r_abs at each step in the absorbing
        state (``a_absorbing`` (K, H) for the agent's, the demonstrations' own for theirs).

        Under DP the gradient is the agent term's minus the released expert gradient
        (:meth:`expert_gradient`), and nothing computed from the demonstrations in the clear
        is reported (no expert reward, no reward gap)."""
        r_expert = None if self.config.dp.enabled else (
            self.reward_net(self.reward_input(self.expert_obs, self.expert_act))
            * self.step_weights(self.expert_mask)).sum(1).mean()
        r_agent = (self.reward_net(self.reward_input(a_obs, a_act))
                   * self.step_weights(a_mask)).sum(1).mean()
        if self.reward_net.absorbing is not None:
            r_abs = self.reward_net.absorbing_reward()
            if a_absorbing is None:
                raise ValueError("absorbing terminations need the agent's absorbing mask")
            r_agent = r_agent + (r_abs * self.step_weights(a_absorbing)).sum(1).mean()
            if r_expert is not None:
                r_expert = r_expert + (r_abs * self.step_weights(self.expert_absorbing)).sum(1).mean()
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

    # -- what the steps above use ---------------------------------------------------------------
    def reward_of(self, obs: Tensor, act: Tensor) -> Tensor:
        """The learned reward of (s, normalised a) for any leading shape (..., .) -> (...): the
        reward net (GAIL: its `policy_reward`, the discriminator's reward)."""
        return self.reward_net(self.reward_input(obs, act))

    def diagnostics(self, rollouts: Rollouts) -> dict[str, float]:
        """What the learned reward pays and how the agent's trajectories end, for this step's
        rollouts (before the reward step): the mean reward per real step on the agent's states
        (``irl/reward_agent_step``), on the demonstrations (``irl/reward_expert_step``; not under
        DP: computed from the demonstrations in the clear) and on `FALLING_EPISODES` fixed
        episodes of a uniformly random policy (``irl/reward_falling_step``; on a task with
        terminations, a policy that falls: if that pays more than the agent's states, falling
        early is the better deal), and the fraction of the K trajectories that ended in a real
        termination (``irl/agent_terminated``)."""
        obs, act, mask = rollouts.tensors()
        with torch.no_grad():
            out = {"irl/reward_agent_step": _per_step(self.reward_of(obs, act), mask),
                   "irl/reward_falling_step": float(self.reward_of(*self.falling_states).mean()),
                   "irl/agent_terminated": float(rollouts.terminated.mean())}
            if self.reward_net.absorbing is not None:
                out["irl/reward_absorbing"] = float(self.reward_net.absorbing_reward())
            if not self.config.dp.enabled:
                out["irl/reward_expert_step"] = _per_step(
                    self.reward_of(self.expert_obs, self.expert_act), self.expert_mask)
        return out

    def random_action(self) -> np.ndarray:
        """A uniformly random normalised action (SAC's warm-up), from the learner's generator."""
        return (torch.rand(self.act_dim, generator=self.sac.generator, device=CPU) * 2 - 1).numpy()

    def step_env(self, action: np.ndarray) -> None:
        """One training env step with the normalised ``action``, stored in the replay buffer
        (terminal only on a real termination, never on the time limit); the env is reset when
        its episode ends."""
        next_obs, reward, terminated, truncated, _ = self.env.step(self.sac.to_env(action))
        next_obs = np.ravel(next_obs).astype(np.float32)
        self.buffer.add(self.current_obs, action, float(reward), next_obs, bool(terminated))
        self.current_obs = (np.ravel(self.env.reset()[0]).astype(np.float32)
                            if terminated or truncated else next_obs)
        self.env_steps += 1

    def policy_reward(self, obs: Tensor, act: Tensor) -> Tensor:
        """The reward SAC learns from, (B,), for a batch (B, .) of (s, normalised a): the reward
        net, evaluated as a batch of one (:func:`reward_nets_forward`, the bits the lockstep
        engine gives it). GAIL (:mod:`fmlirl.irl.baselines`) relabels with its discriminator."""
        return reward_nets_forward([self.reward_net], self.reward_input(obs, act).unsqueeze(0))[0]

    def absorbing_value(self) -> Tensor | None:
        """What a terminal transition bootstraps with under absorbing terminations, (1,):
        gamma V_abs with V_abs = r_abs / (1 - gamma), the absorbing state's value (one action,
        no entropy); None with literal terminations (a terminal transition bootstraps nothing)."""
        if self.reward_net.absorbing is None:
            return None
        gamma = self.config.sac.gamma
        return self.reward_net.absorbing_reward() * (gamma / (1.0 - gamma))

    def relabel_net(self) -> RewardNet | None:
        """The net `policy_reward` evaluates, which the lockstep engine evaluates for a batch of
        learners in one pass; None where `policy_reward` is something else (GAIL)."""
        return self.reward_net

    def lockstep_key(self) -> tuple[str, str, str]:
        """Learners with the same key can run their local steps in lockstep
        (:mod:`fmlirl.irl.lockstep`): the same class, task and configuration."""
        return (type(self).__qualname__, self.env_id, self.config.model_dump_json())

    def expert_gradient(self) -> list[Tensor]:
        """DP's release of the expert term's gradient, E_expert[grad sum_t w_t r(s_t, a_t)],
        per reward parameter (irl/dp.py): per-unit gradients of a Poisson sample (torch.func),
        each clipped, summed, noised."""
        dp = self.config.dp
        obs, act = self.expert_obs, self.expert_act
        w = self.step_weights(self.expert_mask)
        if dp.unit == "transition":  # one unit per real step, as a trajectory of length 1
            real = w.reshape(-1) != 0
            obs = obs.reshape(-1, 1, obs.shape[-1])[real]
            act = act.reshape(-1, 1, act.shape[-1])[real]
            w = w.reshape(-1, 1)[real]
        idx = to_device(poisson_sample(obs.shape[0], dp, self.dp_generator))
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

    def set_reward_lr(self) -> float:
        """The learning rate of the coming reward step, reward_lr / k^sigma for the k-th step of
        this learner's life (k = steps + 1; eq. (12) with ``irl.reward_lr_decay`` = sigma), set
        on the reward optimiser; returns it."""
        cfg = self.config.irl
        lr = cfg.reward_lr / (self.steps + 1) ** cfg.reward_lr_decay
        for group in self.reward_opt.param_groups:
            group["lr"] = lr
        return lr

    # -- the learner interface: groups, evaluation ----------------------------------------------
    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        out: Groups = {}
        for n in names or self.group_names:
            if n == "reward":
                out[n] = {k: cpu_clone(v) for k, v in self.reward_net.state_dict().items()}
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


FALLING_EPISODES = 10
FALLING_SEED = 2_000_003
FALLING_MAX_STEPS = 200
"""`falling_states`: episodes, their env seeds (disjoint from training and evaluation seeds),
and the most steps kept of one (a task without terminations never falls)."""


def falling_states(env_id: str, sac: SAC) -> tuple[Tensor, Tensor]:
    """The states and normalised actions of `FALLING_EPISODES` episodes of uniformly random
    actions (at most `FALLING_MAX_STEPS` steps each), the same for every learner of a task: on a
    locomotion task a policy that falls within tens of steps. Its own env and numpy generator:
    no learner state or torch generator is touched."""
    env = gym.make(env_id)
    rng = np.random.default_rng(FALLING_SEED)
    obs_rows, act_rows = [], []
    try:
        for ep in range(FALLING_EPISODES):
            o = np.ravel(env.reset(seed=FALLING_SEED + ep)[0])
            for _ in range(FALLING_MAX_STEPS):
                a = rng.uniform(-1.0, 1.0, sac.act_dim)
                obs_rows.append(o)
                act_rows.append(a)
                o, _, terminated, truncated, _ = env.step(sac.to_env(a))
                o = np.ravel(o)
                if terminated or truncated:
                    break
    finally:
        env.close()
    return (torch.as_tensor(np.array(obs_rows), dtype=torch.float32),
            torch.as_tensor(np.array(act_rows), dtype=torch.float32))


def _per_step(r: Tensor, mask: Tensor) -> float:
    """The mean of r over the real steps of ``mask`` (same shape)."""
    return float((r * mask).sum() / mask.sum().clamp(min=1.0))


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
