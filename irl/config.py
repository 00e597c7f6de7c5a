"""Settings: the learner (one frozen, documented model per backend) and a run of Algorithm 1.

``fml simulate`` and ``fml-server`` turn these fields into ``--section.field`` flags, TOML keys
and ``FMLIRL_*`` variables (:mod:`fmlirl.common.config`), and the server sends the learner
sections to every client at join, so the same name means the same thing everywhere.
:class:`RunSettings` is the run's shape (M, T, aggregation, seed, ...) plus the learner, under a
named preset (:mod:`fmlirl.irl.presets`) that sizes every setting the user leaves out to the task.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from fmlirl.common.aggregation import AggregateMode, RobustConfig, Weighting, groups_for_mode
from fmlirl.common.compression import CompressionConfig
from fmlirl.common.config import merge_trees
from fmlirl.common.secagg import PrivacyConfig
from fmlirl.common.server_opt import ServerOptConfig
from fmlirl.irl.dp import DPConfig, calibrate, spent
from fmlirl.irl.mdp import GRIDWORLD_ID
from fmlirl.irl.presets import DEFAULT_PRESET, PRESETS, Preset, preset_values
from fmlirl.irl.sac import SACConfig


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class FiniteConfig(_Frozen):
    """Finite-MDP F-ML-IRL, exactly the paper's theory (eq. 7-12)."""

    gamma: float | None = Field(
        None, gt=0, lt=1, description="discount; default per env (gridworld 0.9, toy-text 0.99)")
    reward: Literal["auto", "tabular", "state", "linear"] = Field(
        "auto", description="r(s,a;theta): one parameter per (s,a), per state, or linear in the "
        "env's features; auto = linear for the gridworld, state for toy-text")
    gradient: Literal["exact", "sampled"] = Field(
        "exact", description="eq. (10) from occupancy measures, or eq. (11) from sampled "
        "trajectories")
    trajectories: int = Field(
        10, ge=1, description="expert and agent trajectories per sampled gradient (eq. 11)")
    step_size: float = Field(
        2.0, gt=0, description="alpha_0 of the reward step (eq. 12), in units of (1 - gamma): "
        "the gradient (10) grows with the effective horizon 1 / (1 - gamma)")
    l2: float = Field(
        0.0, ge=0, description="L2 penalty (lambda/2)||theta||^2 on the likelihood; it gives the "
        "objective a maximiser when no reward reproduces the empirical expert occupancy")
    step_decay: float = Field(
        0.0, ge=0, lt=1, description="sigma of alpha_0 / (mT + k + 1)^sigma; 0 = constant")


Method = Literal["mlirl", "gail", "fkl", "rkl", "js", "bc"]
FIRL_METHODS: tuple[str, ...] = ("fkl", "rkl", "js")


class ContinuousConfig(_Frozen):
    """Continuous-control F-ML-IRL: SAC lower level, reward MLP upper level (ML-IRL's recipe).

    ``method`` swaps the upper level for a baseline of the paper's Section V, on the same SAC,
    reward net and env-step budget (:mod:`fmlirl.irl.baselines`); the ``disc_``, ``gail_``,
    ``firl_`` and ``bc_`` fields only matter to those methods.
    """

    method: Method = Field(
        "mlirl", description="mlirl (F-ML-IRL's upper level); gail (state-only discriminator, "
        "SAC generator); fkl, rkl, js (f-IRL with that divergence; reward r(s) unless "
        "reward_input is given); bc (behaviour cloning of the SAC actor, no env steps)")
    env_steps: int = Field(
        5000, ge=1, description="environment steps (each with SAC updates) per local step")
    agent_trajectories: int = Field(
        10, ge=1, description="agent trajectories sampled per reward step")
    horizon: int | None = Field(
        None, ge=1, description="steps summed per trajectory in the reward loss; default: the "
        "shard's padded length")
    reward_input: Literal["s", "sa"] = Field("sa", description="reward r(s) or r(s, a)")
    reward_hidden: tuple[int, ...] = Field((64, 64), description="reward MLP hidden sizes")
    reward_lr: float = Field(1e-4, gt=0, description="reward Adam learning rate")
    reward_lr_decay: float = Field(
        0.0, ge=0, lt=1, description="sigma of eq. (12)'s decaying reward step: the k-th reward "
        "step of a learner's life (k = mT + t + 1) has learning rate reward_lr / k^sigma; 0 = "
        "constant (Theorem 1 assumes sigma in (0, 1))")
    reward_weight_decay: float = Field(1e-3, ge=0, description="reward Adam weight decay (L2)")
    reward_optimizer: Literal["adam", "sgd"] = Field(
        "adam", description="the reward step's optimiser: adam (the reference code's: every "
        "client's step is normalised by its own moments, so a client whose gap is small moves the "
        "reward as far as one whose gap is large) or sgd (plain gradient ascent, eq. 12: a step "
        "proportional to the likelihood gradient, so the average of the clients' steps is the "
        "step of their pooled gradient, and it shrinks as the agent matches the experts)")
    reward_clamp: float = Field(10.0, gt=0, description="reward output clamped to [-c, c]")
    terminations: Literal["literal", "absorbing"] = Field(
        "literal", description="what a real termination (a fall) is worth: literal = the "
        "trajectory's reward sum stops there and SAC does not bootstrap past it (the reward's sign "
        "then decides whether falling pays); absorbing = after a termination the trajectory stays "
        "in an absorbing state whose reward r_abs is learned with the reward (a parameter of its "
        "group): the expert and agent sums count it for the rest of the horizon, SAC bootstraps "
        "a terminal transition with r_abs / (1 - gamma) (DAC's absorbing states, f-IRL's fixed "
        "horizon); mlirl only, not with DP")
    absorbing_reward: Literal["scalar", "input"] = Field(
        "scalar", description="under absorbing terminations, what r_abs is: scalar = one "
        "parameter of its own (it does not move when the net's level does); input = the reward "
        "net's output at DAC's absorbing input (the zero state-action with an indicator feature), "
        "so a shift of the net's level shifts r_abs too and does not change whether falling pays")
    discount_reward: bool = Field(
        False, description="weight reward sums by gamma^t as in eq. (10)-(11); off = the "
        "reference code's undiscounted sums")
    eval_episodes: int = Field(5, ge=1, description="true-reward episodes per evaluation")
    disc_steps: int | None = Field(
        None, ge=1, description="discriminator updates per local step (gail, f-IRL); default: "
        "1200 for f-IRL, env_steps // 10 for gail (the references' 100 per 1000 env steps)")
    disc_batch: int | None = Field(
        None, ge=1, description="expert and agent states per discriminator update, each; "
        "default: 800 for f-IRL, 256 for gail (the references)")
    disc_hidden: int = Field(128, ge=1, description="discriminator width (tanh; 2 hidden layers)")
    disc_lr: float = Field(3e-4, gt=0, description="discriminator Adam learning rate")
    gail_grad_penalty: float = Field(
        4.0, ge=0, description="weight of the gradient penalty E(||grad D(x)|| - 1)^2 on "
        "expert-agent interpolates")
    gail_reward_scale: float = Field(
        0.2, gt=0, description="GAIL's SAC reward: this times gail_reward's form of D(s)")
    gail_reward: Literal["-log(1-D)", "log D", "logit"] = Field(
        "-log(1-D)", description="GAIL's SAC reward as a function of D(s): -log(1 - D) (never "
        "negative: on a task that ends early it does not pay the agent to end; imitation's GAIL), "
        "log D (the f-IRL reference's, never positive: it pays to end early), or logit = log D - "
        "log(1 - D) (AIRL's form, signed)")
    gail_agent_states: Literal["buffer", "trajectories"] = Field(
        "buffer", description="agent states the GAIL discriminator sees: the replay buffer (the "
        "reference, off-policy) or the local step's fresh agent trajectories")
    firl_expert_resample: int = Field(
        0, ge=0, description="f-IRL: expert trajectories resampled (with replacement) and pooled "
        "with the agent trajectories in the covariance, as the reference code does (10 there); "
        "0 = the covariance over agent trajectories only (Ni et al.'s Theorem 4.1); the "
        "bench tiers use 10")
    bc_steps: int = Field(100, ge=1, description="bc: actor gradient steps per local step")
    bc_batch: int = Field(1000, ge=1, description="bc: expert (s, a) pairs per gradient step "
                          "(all of them if fewer)")
    bc_lr: float = Field(1e-3, gt=0, description="bc: actor Adam learning rate")

    @model_validator(mode="after")
    def _absorbing_is_mlirls(self) -> ContinuousConfig:
        if self.terminations == "absorbing" and self.method != "mlirl":
            raise ValueError(f"irl.terminations absorbing is an F-ML-IRL option; method is "
                             f"{self.method!r}")
        if self.absorbing_reward == "input" and self.terminations != "absorbing":
            raise ValueError("irl.absorbing_reward input needs irl.terminations absorbing")
        return self

    @model_validator(mode="before")
    @classmethod
    def _firl_reward_is_state_only(cls, data: Any) -> Any:
        """f-IRL matches state marginals with a state-only reward r(s) (the reference): that is
        its default reward_input; an explicit reward_input is kept."""
        if isinstance(data, dict) and data.get("method") in FIRL_METHODS \
                and "reward_input" not in data:
            return {**data, "reward_input": "s"}
        return data


class LearnerConfig(_Frozen):
    finite: FiniteConfig = FiniteConfig()
    irl: ContinuousConfig = ContinuousConfig()
    sac: SACConfig = SACConfig()
    dp: DPConfig = Field(DPConfig(), description="DP-SGD on the expert term of every reward step "
                         "(irl/dp.py); calibrated from privacy.dp_epsilon")
    # Applied by whoever aggregates (fml simulate, fml-server), not by a client's learner; it
    # sits with the learner sections so that a tier variant can set it (--set server_opt.kind=adam).
    server_opt: ServerOptConfig = Field(ServerOptConfig(), description="the server's optimiser "
                                        "on the aggregated groups (common/server_opt.py): none "
                                        "(the paper's mean), avgm (FedAvgM) or adam (FedAdam)")


DEFAULT_ENV = GRIDWORLD_ID


class RunSettings(LearnerConfig):
    """A run of Algorithm 1, in one process (``fml simulate``) or over the network
    (``fml-server``): its shape and the learner sections, under a preset.

    The preset fills in every field (and every learner field) that was not given, per task;
    what was given, from any source, wins field by field.
    """

    preset: Preset = Field(DEFAULT_PRESET, description="per-task settings for every field not "
                           "given: cpu (minutes on a laptop CPU), paper (the paper's Section V), "
                           "none (the fields' own defaults); the presets are listed below")
    env: str = Field(DEFAULT_ENV, description="environment id (a gymnasium id or "
                     "fmlirl/Gridworld-v0); every client's shard must match it")
    rounds: int = Field(40, ge=1, description="communication rounds M")
    local_steps: int = Field(5, ge=1, description="local steps T between aggregations")
    aggregate: AggregateMode = Field(AggregateMode.DUAL, description="which groups are averaged "
                                     "(centralized: one learner on all shards pooled, fml "
                                     "simulate only)")
    weighting: Weighting = Field(Weighting.UNIFORM, description="client weights: uniform (1/N) "
                                 "or by demonstration count (over the arrived updates)")
    robust: RobustConfig = Field(RobustConfig(), description="robust aggregation per group "
                                 "(median, trimmed mean, update clipping); default: the mean")
    compression: CompressionConfig = Field(CompressionConfig(), description="codec of each "
                                           "group's updates on the wire (float16, int8 with a "
                                           "per-tensor scale, of the delta from the round's "
                                           "model); default: none")
    privacy: PrivacyConfig = Field(PrivacyConfig(), description="privacy of the updates: "
                                   "secure aggregation (the server sees only sums)")
    seed: int = Field(0, description="run seed; client i uses seed*1000+i")
    eval_every: int = Field(1, ge=1, description="evaluate the true return every this many "
                            "rounds (and after the last)")

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        given = {k: v.model_dump(exclude_unset=True) if k in LearnerConfig.model_fields
                 and isinstance(v, BaseModel) else v for k, v in data.items()}
        name, env = given.get("preset", DEFAULT_PRESET), given.get("env", DEFAULT_ENV)
        if name not in PRESETS or not isinstance(env, str):
            return given  # the field validation names the bad value
        return merge_trees(preset_values(name, env), given)

    @model_validator(mode="after")
    def _secure_aggregation_hides_single_updates(self) -> RunSettings:
        if not self.privacy.secure_aggregation:
            return self
        robust = [f"robust.{g} = {self.robust.rule(g)}" for g in ("reward", "critic", "actor")
                  if self.robust.rule(g) != "mean"]
        if self.robust.clip_factor > 0:
            robust.append(f"robust.clip_factor = {self.robust.clip_factor:g}")
        if robust:
            raise ValueError(f"privacy.secure_aggregation hides every single update from the "
                             f"server, and {', '.join(robust)} needs them (a median, trimmed "
                             "mean or the median update norm); use one or the other "
                             "(robust.clip_norm, applied by each client, works with it)")
        if self.compression.active():
            raise ValueError("privacy.secure_aggregation sums fixed-point integers; "
                             f"compression ({self.compression.model_dump_json()}) does not go "
                             "into that field yet (docs/communication.md): use one or the other")
        k = self.privacy.secagg_neighbours
        if k and (k < 2 or k % 2):
            raise ValueError(f"privacy.secagg_neighbours must be 0 or even and >= 2, got {k}")
        return self

    @model_validator(mode="after")
    def _server_opt_steps_an_aggregated_group(self) -> RunSettings:
        if not self.server_opt.active():
            return self
        aggregated = groups_for_mode(self.aggregate, ("reward", "critic", "actor"))
        if not set(self.server_opt.groups) & set(aggregated):
            raise ValueError(f"server_opt.groups {list(self.server_opt.groups)}: aggregate="
                             f"{self.aggregate.value} aggregates {list(aggregated) or 'nothing'}, "
                             "so the server optimiser would step nothing")
        return self

    @model_validator(mode="after")
    def _calibrate_dp(self) -> RunSettings:
        """With ``privacy.dp_epsilon``: the noise multiplier that meets it over the run's
        ``rounds x local_steps`` reward steps (or, when dp.noise_multiplier is given, a check
        that it does); refused when the target cannot be met or the method has another upper
        level (its demonstrations enter elsewhere)."""
        p, dp = self.privacy, self.dp
        if not (p.dp_epsilon > 0 or dp.enabled):
            return self
        if self.irl.method != "mlirl":
            raise ValueError(f"differential privacy covers ML-IRL's expert term; irl.method = "
                             f"{self.irl.method} uses the demonstrations elsewhere")
        if p.dp_epsilon <= 0:
            return self  # a mechanism without a target: the ledger reports what it spends
        steps = self.rounds * self.local_steps
        if not dp.enabled:
            sigma = calibrate(p.dp_epsilon, p.dp_delta, dp.sample_rate, steps, p.dp_accountant)
            return self.model_copy(update={"dp": dp.model_copy(update={"noise_multiplier": sigma})})
        eps = spent(dp, steps, p.dp_delta, p.dp_accountant)
        if eps > p.dp_epsilon:
            raise ValueError(f"dp.noise_multiplier = {dp.noise_multiplier:g} spends epsilon "
                             f"{eps:.4g} over {steps} reward steps, beyond privacy.dp_epsilon = "
                             f"{p.dp_epsilon:g}; leave it 0 to calibrate it")
        return self

    def learner(self) -> LearnerConfig:
        """The learner sections: what every client's learner is built from."""
        return LearnerConfig.model_validate(self.model_dump(include=set(LearnerConfig.model_fields)))

    def learner_json(self) -> str:
        """The learner sections as JSON, as the server sends them to every client."""
        return self.learner().model_dump_json()

    @classmethod
    def of(cls, learner: LearnerConfig, **run: Any) -> RunSettings:
        """Exactly ``learner`` and the given run fields, no preset (benchmarks, tests): a field
        not given keeps its default."""
        sections = learner.model_dump(exclude_unset=True)
        return cls.model_validate({**sections, "preset": "none", **run})
