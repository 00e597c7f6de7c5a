"""The paper's Section V baselines on the project's own learners: GAIL, f-IRL (FKL, RKL, JS), BC.

The paper trains every baseline on each client's own data without communication and averages the
clients' returns, so a baseline is a learner run with ``aggregate=none``. GAIL and f-IRL keep the
ML-IRL loop of :class:`~fmlirl.irl.continuous.ContinuousLearner` (same SAC, replay buffer,
relabeling at sampling time, ``env_steps`` SAC steps plus ``agent_trajectories`` agent
trajectories per local step) and replace only its upper level (``reward_step``) and, for
GAIL, the reward SAC learns from (``policy_reward``). Settings follow the reference implementation
(github twni2016/f-IRL, which also holds GAIL and BC); deviations are named where they occur.

- GAIL: a state-only discriminator D(s) (2 x ``disc_hidden`` tanh MLP on observations
  normalised by the expert's mean and std) trained by binary cross-entropy plus a gradient
  penalty; SAC's reward is ``gail_reward_scale`` times ``-log(1 - D(s))`` by default
  (``irl.gail_reward``; the reference's ``log D(s)`` is never positive, so on a task that ends
  early it pays the agent to end; ``logit`` is AIRL's signed form). GAIL learns no reward net in the
  IRL sense: its ``reward`` group is the discriminator (with the normalisation statistics as
  buffers), the only thing a reward transfer can reuse. Unlike the reference, which interleaves
  100 discriminator and 100 SAC updates every 1000 env steps, the ``disc_steps`` updates run in
  one block per local step, and SAC keeps raw observations (the same SAC as every method).
- f-IRL: a state-only discriminator (residual, tanh) estimates log rho_E(s) / rho_theta(s),
  then one reward step on the covariance loss of Ni et al. (2020), Theorem 4.1.
- BC: the SAC actor fitted by maximum likelihood on the expert's (s, a); no environment steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, cast

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fmlirl.common.aggregation import Groups
from fmlirl.common.shards import Shard
from fmlirl.irl.config import FIRL_METHODS, LearnerConfig
from fmlirl.irl.continuous import EVAL_SEED, ContinuousLearner, random_policy_return, true_return_metrics
from fmlirl.irl.device import CPU, cpu_clone, integers, moved, on_cpu, to_device, uniform
from fmlirl.irl.sac import LOG_STD_MAX, LOG_STD_MIN, SAC, Actor

Divergence = Literal["fkl", "rkl", "js"]
DISC_CLAMP = 10.0  # logits clamped to [-10, 10], as in the reference discriminators
_ACTION_EDGE = 1e-6  # expert actions at the box edge would have atanh = inf under tanh squashing


class Discriminator(nn.Module):
    """State-only logit D'(s) = log D(s) - log(1 - D(s)), clamped to [-10, 10].

    Inputs are normalised as (s - mean) / std with fixed buffers, so they are part of the state
    dict. ``residual=False``: Linear, tanh, Linear, tanh, Linear (GAIL's ``mlp_disc``);
    ``residual=True``: Linear, then two blocks x + tanh(Linear(x)), then Linear (f-IRL's
    ``resnet_disc`` with 3 layer blocks, no batch norm).
    """

    obs_mean: Tensor
    obs_std: Tensor

    def __init__(self, obs_dim: int, hidden: int, residual: bool, mean: Tensor | None = None,
                 std: Tensor | None = None) -> None:
        super().__init__()
        self.residual = residual
        self.first = nn.Linear(obs_dim, hidden)
        self.blocks = nn.ModuleList([nn.Linear(hidden, hidden)])
        if residual:
            self.blocks.append(nn.Linear(hidden, hidden))
        self.last = nn.Linear(hidden, 1)
        self.register_buffer("obs_mean", torch.zeros(obs_dim) if mean is None else mean.clone())
        self.register_buffer("obs_std", torch.ones(obs_dim) if std is None else std.clone())

    def normalise(self, obs: Tensor) -> Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def logits_of_normalised(self, x: Tensor) -> Tensor:
        """Clamped logits (...,) of already normalised inputs (the gradient penalty's space)."""
        h = self.first(x)
        if self.residual:
            for block in self.blocks:
                h = h + torch.tanh(block(h))
        else:
            h = torch.tanh(self.blocks[0](torch.tanh(h)))
        out: Tensor = self.last(h).squeeze(-1)
        return out.clamp(-DISC_CLAMP, DISC_CLAMP)

    def forward(self, obs: Tensor) -> Tensor:
        return self.logits_of_normalised(self.normalise(obs))


def discriminator_loss(disc: Discriminator, expert: Tensor, agent: Tensor, eps: Tensor,
                       gp_weight: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(total, bce, gradient penalty, accuracy) of one discriminator batch, expert label 1.

    bce = mean over the 2B rows of BCEWithLogits(D'(s), label); the penalty (Gulrajani et al.
    2017, as in the reference GAIL) is mean_b (||grad_x D'(x_b)||_2 - 1)^2 at the interpolates
    x_b = eps_b e_b + (1 - eps_b) a_b of the normalised expert and agent rows, eps (B, 1) in
    [0, 1]; total = bce + gp_weight * penalty. Accuracy counts D' > 0 as "expert".
    """
    e, a = disc.normalise(expert), disc.normalise(agent)
    logits = disc.logits_of_normalised(torch.cat([e, a]))
    labels = torch.cat([torch.ones(e.shape[0]), torch.zeros(a.shape[0])])
    bce = F.binary_cross_entropy_with_logits(logits, labels)
    accuracy = ((logits > 0).float() == labels).float().mean()
    if gp_weight == 0:
        penalty = torch.zeros(())
    else:
        x = (eps * e + (1 - eps) * a).detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(disc.logits_of_normalised(x).sum(), x, create_graph=True)
        penalty = (grad.norm(2, dim=1) - 1).square().mean()
    return bce + gp_weight * penalty, bce, penalty.detach(), accuracy.detach()


def train_discriminator(disc: Discriminator, opt: torch.optim.Optimizer, expert: Tensor,
                        agent_batch: Callable[[int], Tensor], steps: int, batch: int,
                        gp_weight: float, generator: torch.Generator) -> dict[str, float]:
    """``steps`` Adam steps on :func:`discriminator_loss`; expert rows drawn with replacement
    from ``expert`` (N, obs_dim), agent rows from ``agent_batch(batch)``. Returns the means over
    the steps as ``irl/disc_loss`` (BCE), ``irl/disc_grad_penalty``, ``irl/disc_accuracy``."""
    sums = torch.zeros(3)
    for _ in range(steps):
        e = expert[integers(expert.shape[0], (batch,), generator)]
        a = agent_batch(batch)
        eps = uniform((batch, 1), generator)
        total, bce, penalty, accuracy = discriminator_loss(disc, e, a, eps, gp_weight)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sums += torch.stack([bce.detach(), penalty, accuracy])
    bce_m, gp_m, acc_m = (sums / steps).tolist()
    return {"irl/disc_loss": bce_m, "irl/disc_grad_penalty": gp_m, "irl/disc_accuracy": acc_m}


def firl_h(div: Divergence, logits: Tensor) -> Tensor:
    """h_f(u) = f(u) - u f'(u) at u = rho_E / rho_theta = exp(logits), up to an additive constant
    (which a covariance ignores): FKL f = u log u: h = -u = -exp(logit); RKL f = -log u:
    h = 1 - log u ~ -logit; JS f = u log u - (1 + u) log((1 + u) / 2): h = log 2 - log(1 + u)
    ~ -softplus(logit)."""
    if div == "fkl":
        return -torch.exp(logits)
    if div == "rkl":
        return -logits
    if div == "js":
        return -F.softplus(logits)
    raise ValueError(f"unknown f-divergence {div!r}")


def firl_surrogate(h_sums: Tensor, r_sums: Tensor, horizon: int) -> Tensor:
    """f-IRL's reward loss, whose gradient is Ni et al. (2020), Theorem 4.1, eq. (9):

        grad_theta L_f(theta) = 1/(alpha T) Cov_{tau ~ p_theta}( sum_t h_f(rho_E(s_t) / rho_theta(s_t)),
                                                               sum_t grad_theta r_theta(s_t) ),

    L_f = D_f(rho_E || rho_theta) the f-divergence of the state marginals. With the per-trajectory
    sums h_sums (N,), constant in theta, and r_sums (N,) = sum_t r_theta(s_t), the sample
    covariance mean(h r) - mean(h) mean(r) has exactly the gradient Cov(h, grad r); it is divided
    by T = ``horizon`` as in the reference code (the constant 1/alpha is dropped: with Adam it only
    rescales the step against the weight decay). Minimising it descends the divergence."""
    h = h_sums.detach()
    return ((h * r_sums).mean() - h.mean() * r_sums.mean()) / horizon


def _expert_states(learner: ContinuousLearner) -> Tensor:
    return learner.expert_obs[learner.expert_mask > 0]


def gail_reward(logit: Tensor, form: str, scale: float) -> Tensor:
    """GAIL's SAC reward from the discriminator's logit: ``scale`` times -log(1 - D), log D or
    the logit itself (``irl.gail_reward``), D = sigmoid(logit)."""
    if form == "-log(1-D)":
        r = -F.logsigmoid(-logit)
    elif form == "log D":
        r = F.logsigmoid(logit)
    else:
        r = logit
    return scale * r


class GAILLearner(ContinuousLearner):
    """GAIL with SAC as the generator; SAC's reward is ``gail_reward_scale`` times a form of D(s)
    (``irl.gail_reward``: -log(1 - D) by default).

    Groups: ``reward`` = the discriminator's state dict (weights and the expert normalisation
    buffers), ``critic``, ``actor``. The ML-IRL reward net that the base class builds is unused.
    """

    def __init__(self, env_id: str, shards: Sequence[Shard], config: LearnerConfig,
                 seed: int, init_seed: int | None = None) -> None:
        super().__init__(env_id, shards, config, seed, init_seed)
        cfg = config.irl
        self.expert_states = _expert_states(self)
        mean, std = self.expert_states.mean(0), self.expert_states.std(0, unbiased=False)
        std = torch.where(std == 0, torch.ones_like(std), std)  # constant features: no scaling
        with torch.random.fork_rng(devices=[]), on_cpu():  # initialised on the CPU, then moved
            torch.manual_seed((seed if init_seed is None else init_seed) + 104_729)
            disc = Discriminator(self.obs_dim, cfg.disc_hidden, False, mean.cpu(), std.cpu())
        self.discriminator = moved(disc)
        # The reference GAIL's Adam has beta1 = 0 ("disc_momentum: 0.0") and no weight decay.
        self.disc_opt = torch.optim.Adam(self.discriminator.parameters(), lr=cfg.disc_lr,
                                         betas=(0.0, 0.999))
        self.disc_generator = torch.Generator().manual_seed(seed + 15_485_863)
        self.disc_steps = cfg.disc_steps or max(1, cfg.env_steps // 10)
        self.disc_batch = cfg.disc_batch or 256

    def relabel_net(self) -> None:
        """SAC's rewards come from the discriminator (`policy_reward`), not from a reward net."""
        return None

    def reward_of(self, obs: Tensor, act: Tensor) -> Tensor:
        """GAIL's learned reward is SAC's reward, the discriminator's (`policy_reward`)."""
        return self.policy_reward(obs, act)

    def policy_reward(self, obs: Tensor, act: Tensor) -> Tensor:
        """``gail_reward_scale`` times -log(1 - D(s)), log D(s) or the logit of D(s)
        (``irl.gail_reward``), with D = sigmoid(logit)."""
        cfg = self.config.irl
        return gail_reward(self.discriminator(obs), cfg.gail_reward, cfg.gail_reward_scale)

    def reward_step(self, a_obs: Tensor, a_act: Tensor, a_mask: Tensor,
                    a_absorbing: Tensor | None = None) -> dict[str, float]:
        """``disc_steps`` discriminator updates: expert states against agent states from the
        replay buffer (``gail_agent_states="buffer"``) or from this step's trajectories."""
        cfg = self.config.irl
        with torch.no_grad():  # before the update, like ML-IRL's reward_gap
            expert = (self.policy_reward(self.expert_obs, self.expert_act)
                      * self.step_weights(self.expert_mask))
            agent = self.policy_reward(a_obs, a_act) * self.step_weights(a_mask)
            gap = expert.sum(1).mean() - agent.sum(1).mean()
        if cfg.gail_agent_states == "buffer":
            def agent_batch(n: int) -> Tensor:
                return self.buffer.sample(n, self.disc_generator).obs
        else:
            states = a_obs[a_mask > 0]

            def agent_batch(n: int) -> Tensor:
                return states[integers(states.shape[0], (n,), self.disc_generator)]
        metrics = train_discriminator(self.discriminator, self.disc_opt, self.expert_states,
                                      agent_batch, self.disc_steps, self.disc_batch,
                                      cfg.gail_grad_penalty, self.disc_generator)
        return {**metrics, "irl/reward_gap": float(gap),
                "irl/agent_length": float(a_mask.sum(1).mean())}

    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        names = list(names or self.group_names)
        out = super().get_groups([n for n in names if n != "reward"]) \
            if any(n != "reward" for n in names) else {}
        if "reward" in names:
            out["reward"] = {k: cpu_clone(v) for k, v in self.discriminator.state_dict().items()}
        return {n: out[n] for n in names}

    def set_groups(self, groups: Groups) -> None:
        if "reward" in groups:
            self.discriminator.load_state_dict(groups["reward"])
        rest = {n: g for n, g in groups.items() if n != "reward"}
        if rest:
            super().set_groups(rest)

    def reward_state(self) -> dict[str, Tensor]:
        """The discriminator: SAC's reward is gail_reward_scale times irl.gail_reward's form of
        D(s) = sigmoid(logit(s))."""
        return self.get_groups(["reward"])["reward"]


class FIRLLearner(ContinuousLearner):
    """f-IRL (Ni et al. 2020) with the divergence ``config.irl.method`` in fkl, rkl, js.

    One local step: the usual SAC steps and K agent trajectories; ``disc_steps`` (default 1200)
    BCE updates of a residual tanh discriminator, expert states against this step's agent states
    (Adam, beta1 0.9, weight decay 1e-4, no gradient penalty, no input normalisation: the
    reference); then ONE reward step on :func:`firl_surrogate`, the per-trajectory sums taken over
    the real steps of the first ``horizon`` (undiscounted: f-IRL matches the state marginal). The
    reward is r(s) by default (``reward_input`` "s", the reference). The discriminator stays
    local: it is not a group.
    """

    def __init__(self, env_id: str, shards: Sequence[Shard], config: LearnerConfig,
                 seed: int, init_seed: int | None = None) -> None:
        if config.irl.method not in FIRL_METHODS:
            raise ValueError(f"f-IRL needs method in {FIRL_METHODS}, got {config.irl.method!r}")
        super().__init__(env_id, shards, config, seed, init_seed)
        cfg = config.irl
        self.div = cast(Divergence, cfg.method)  # checked above
        self.expert_states = _expert_states(self)
        with torch.random.fork_rng(devices=[]), on_cpu():  # initialised on the CPU, then moved
            torch.manual_seed((seed if init_seed is None else init_seed) + 104_729)
            disc = Discriminator(self.obs_dim, cfg.disc_hidden, True)
        self.discriminator = moved(disc)
        self.disc_opt = torch.optim.Adam(self.discriminator.parameters(), lr=cfg.disc_lr,
                                         betas=(0.9, 0.999), weight_decay=1e-4)
        self.disc_generator = torch.Generator().manual_seed(seed + 15_485_863)
        self.disc_steps = cfg.disc_steps or 1200
        self.disc_batch = cfg.disc_batch or 800

    def reward_step(self, a_obs: Tensor, a_act: Tensor, a_mask: Tensor,
                    a_absorbing: Tensor | None = None) -> dict[str, float]:
        cfg = self.config.irl
        states = a_obs[a_mask > 0]

        def agent_batch(n: int) -> Tensor:
            return states[integers(states.shape[0], (n,), self.disc_generator)]

        metrics = train_discriminator(self.discriminator, self.disc_opt, self.expert_states,
                                      agent_batch, self.disc_steps, self.disc_batch, 0.0,
                                      self.disc_generator)
        obs, act, mask = a_obs, a_act, a_mask
        if cfg.firl_expert_resample:
            idx = integers(self.num_demos, (cfg.firl_expert_resample,), self.disc_generator)
            obs = torch.cat([obs, self.expert_obs[idx]])
            act = torch.cat([act, self.expert_act[idx]])
            mask = torch.cat([mask, self.expert_mask[idx]])
        with torch.no_grad():
            logits = self.discriminator(obs)
            h_sums = (firl_h(self.div, logits) * mask).sum(1)
            r_expert = (self.reward_net(self.reward_input(self.expert_obs, self.expert_act))
                        * self.step_weights(self.expert_mask)).sum(1).mean()
        r = self.reward_net(self.reward_input(obs, act))
        r_sums = (r * mask).sum(1)
        loss = firl_surrogate(h_sums, r_sums, self.horizon)
        self.reward_opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.sqrt(sum((p.grad.square().sum() for p in self.reward_net.parameters()
                                    if p.grad is not None), torch.zeros(())))
        self.set_reward_lr()
        self.reward_opt.step()
        with torch.no_grad():
            r_agent = (r[: a_obs.shape[0]] * self.step_weights(a_mask)).sum(1).mean()
        return {"irl/reward_loss": loss.item(), "irl/reward_gap": float(r_expert - r_agent),
                "irl/grad_norm": float(grad_norm),
                "irl/agent_length": float(a_mask.sum(1).mean()),
                "irl/agent_log_ratio": float(logits[: a_obs.shape[0]][a_mask > 0].mean()),
                **metrics}


def tanh_gaussian_log_prob(actor: Actor, obs: Tensor, act: Tensor) -> Tensor:
    """log pi(a | s) (B,) of normalised actions a in (-1, 1) under the SAC actor's tanh-squashed
    Gaussian (log_std clamped as in the actor): with u = atanh(a),
    log pi = sum_i [log N(u_i; mean_i, std_i) - log(1 - a_i^2)]. Actions are first clipped to
    [-1 + 1e-6, 1 - 1e-6] so that expert actions on the box edge stay finite."""
    mean, log_std = actor.mean_log_std(obs)
    log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    a = act.clamp(-1 + _ACTION_EDGE, 1 - _ACTION_EDGE)
    u = torch.atanh(a)
    z = (u - mean) * torch.exp(-log_std)
    per_dim = -0.5 * z.square() - log_std - 0.5 * np.log(2 * np.pi) - torch.log1p(-a.square())
    return per_dim.sum(-1)


class BCLearner:
    """Behaviour cloning: the SAC actor (same architecture and initialisation as the IRL
    learners') fitted by maximum likelihood, min -mean log pi(a | s) over the client's expert
    (s, a) pairs (the first ``horizon`` real steps of each trajectory), Adam ``bc_lr``.

    One local step = ``bc_steps`` gradient steps on minibatches of ``bc_batch`` pairs drawn
    without replacement (all pairs if fewer), so it spends no environment steps (``env_steps``
    stays 0; evaluation episodes are counted apart, as everywhere). Groups: ``actor`` only. BC
    learns no reward: ``reward_state`` is empty.
    """

    group_names: tuple[str, ...] = ("actor",)

    def __init__(self, env_id: str, shards: Sequence[Shard], config: LearnerConfig,
                 seed: int, init_seed: int | None = None) -> None:
        if not shards:
            raise ValueError("a learner needs at least one shard")
        self.env_id, self.config, self.seed = env_id, config, seed
        env = gym.make(env_id)
        obs_space, act_space = env.observation_space, env.action_space
        env.close()
        if not isinstance(act_space, gym.spaces.Box) or not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"{env_id}: continuous learning needs Box spaces")
        self.obs_dim = int(np.prod(obs_space.shape))
        self.act_dim = int(np.prod(act_space.shape))
        self.sac = SAC(self.obs_dim, self.act_dim, act_space.low, act_space.high, config.sac, seed)
        if init_seed is not None and init_seed != seed:  # common initial actor, own generator
            init = SAC(self.obs_dim, self.act_dim, act_space.low, act_space.high, config.sac,
                       init_seed)
            self.sac.load_actor(init.actor_state())
        horizon = config.irl.horizon
        obs, act = [], []
        for s in shards:
            mask = s.mask().astype(bool)
            if horizon is not None:
                mask[:, horizon:] = False
            obs.append(s.observations[mask])
            act.append(self.sac.from_env(s.actions[mask]))
        self.expert_obs = torch.as_tensor(np.concatenate(obs), dtype=torch.float32)
        self.expert_act = torch.as_tensor(np.concatenate(act), dtype=torch.float32)
        self.num_demos = sum(s.num_trajectories for s in shards)
        self.opt = torch.optim.Adam(self.sac.actor.parameters(), lr=config.irl.bc_lr)
        self.steps = 0
        self.env_steps = 0

    def nll(self, idx: Tensor | None = None) -> Tensor:
        """Mean negative log-likelihood of the expert pairs ``idx`` (default: all)."""
        obs, act = (self.expert_obs, self.expert_act) if idx is None \
            else (self.expert_obs[idx], self.expert_act[idx])
        return -tanh_gaussian_log_prob(self.sac.actor, obs, act).mean()

    def train_policy(self, steps: int) -> None:
        """``steps`` Adam steps on the NLL (BC's policy training; it has no reward)."""
        self._nll_steps(steps)

    def _nll_steps(self, steps: int) -> Tensor:
        """``steps`` Adam steps on minibatches of the NLL; the sum of their losses."""
        batch = self.config.irl.bc_batch
        n = self.expert_obs.shape[0]
        total = torch.zeros(())
        for _ in range(steps):
            idx = None if n <= batch else to_device(
                torch.randperm(n, generator=self.sac.generator, device=CPU)[:batch])
            loss = self.nll(idx)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            total += loss.detach()
        return total

    def local_step(self) -> dict[str, float]:
        """``bc_steps`` Adam steps on the NLL; ``bc/nll`` is their mean minibatch loss."""
        steps = self.config.irl.bc_steps
        total = self._nll_steps(steps)
        self.steps += 1
        return {"bc/nll": float(total / steps)}

    def get_groups(self, names: Sequence[str] | None = None) -> Groups:
        for n in names or self.group_names:
            if n != "actor":
                raise KeyError(f"unknown group {n!r}; this learner has {self.group_names}")
        return {"actor": self.sac.actor_state()}

    def set_groups(self, groups: Groups) -> None:
        for n, g in groups.items():
            if n != "actor":
                raise KeyError(f"unknown group {n!r}; this learner has {self.group_names}")
            self.sac.load_actor(g)

    def evaluate(self) -> dict[str, float]:
        return true_return_metrics(self.env_id, self.sac, self.config.irl.eval_episodes)

    def random_return(self, episodes: int = 30) -> float:
        return random_policy_return(self.env_id, episodes, EVAL_SEED)

    def reward_state(self) -> dict[str, Tensor]:
        return {}
