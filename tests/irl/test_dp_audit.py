"""An empirical privacy audit of the finite learner (irl/dp.py on irl/finite.py), on the 3x3
gridworld: can an attacker who sees what a client sends (its reward parameters theta after T
local steps) tell whether a canary demonstration was in its shard?

The two worlds are replace-one neighbours (the relation the accountant is for): 8 expert
demonstrations of 60 steps and a canary that sits in lava for all 60 steps, or the same 8 and,
in its place, one that sits on the goal (their feature sums h(tau) are 10 (1 - 0.9^60) ~ 10
apart per coordinate, as far apart as the gridworld allows; the clip C = 10 does not cut them).
Each trial trains a fresh learner for T = 3 exact reward steps with noise from its own fixed
seed (so the test is deterministic). The attack is a linear discriminant on theta: the direction
and the threshold (the midpoint) come from the first 300 trials of each world, the error rates
from the other 700 each. From them, Clopper-Pearson bounds at 97.5% each (95% jointly) give a
lower bound on epsilon: max(log((1 - delta - FNR+) / FPR+), log((1 - delta - FPR+) / FNR+)).

- Under DP at epsilon 1 (delta 1e-5, noise calibrated by PLD for replace-one), the bound must not
  exceed 1.
- Without DP (the learner reads its demonstrations in the clear), the same attack separates the
  worlds in every trial, and the bound (5.2, the most 700 trials per world can certify) must
  exceed 1: the audit can fail.

Its statistical power is low, and honestly so: 700 trials per world certify at most epsilon 5.2,
and a bound above 1 at the midpoint threshold needs both error rates at most 0.234, which the
best test of a mu-Gaussian-DP mechanism reaches only from mu = 1.45 (epsilon 6.8 at delta 1e-5).
The mechanism under test is mu = 2 sqrt(T) / sigma = 0.27 GDP (sigma 12.9): the best possible
error rate is 0.447 a world, and the attack measures 0.44 and 0.49.
It catches a gross failure (something released without noise, a forgotten clip, noise
calibrated to the wrong relation by a large factor), not a subtle accounting error; a
threshold attack on the last output is also weaker than the best possible one. The numbers are
in docs/privacy.md (``pytest tests/irl/test_dp_audit.py -s`` prints them).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import beta

from fmlirl.common.shards import Shard
from fmlirl.irl import soft
from fmlirl.irl.config import FiniteConfig
from fmlirl.irl.dp import DPConfig, calibrate
from fmlirl.irl.finite import FiniteLearner
from fmlirl.irl.mdp import TINY_GRIDWORLD_ID, make_mdp

H, DEMOS, T, EPSILON, DELTA = 60, 8, 3, 1.0, 1e-5
LAVA, GOAL = 5, 8  # the 3x3 gridworld's lava and goal cells
TRIALS, FIT = 1000, 300  # per world: trials, of which the attack is fitted on the first FIT


def worlds() -> tuple[Shard, Shard]:
    """The shard with the canary (in lava) and its neighbour (the canary replaced)."""
    mdp = make_mdp(TINY_GRIDWORLD_ID)
    policy = soft.boltzmann_policy(soft.soft_optimal_q(mdp.P, 50 * mdp.R, 0.9))
    s, a = mdp.sample_trajectories(policy, DEMOS, H, np.random.default_rng(0))

    def with_one(cell: int) -> Shard:
        return Shard(np.concatenate([s, np.full((1, H), cell)]),
                     np.concatenate([a, np.zeros((1, H), dtype=np.int64)]),
                     np.full(DEMOS + 1, H), {"env_id": TINY_GRIDWORLD_ID})

    return with_one(LAVA), with_one(GOAL)


def outputs(shard: Shard, dp: DPConfig, seed0: int) -> np.ndarray:
    """theta after T local steps of a fresh learner, per trial (TRIALS, d)."""
    lr = FiniteLearner(TINY_GRIDWORLD_ID, [shard], FiniteConfig(), 0, dp=dp)
    out = []
    for k in range(TRIALS):
        lr.theta, lr.q, lr.steps = np.zeros_like(lr.theta), np.zeros_like(lr.q), 0
        if dp.enabled:
            lr.dp_generator = torch.Generator().manual_seed(seed0 + k)
        for _ in range(T):
            lr.local_step()
        out.append(lr.theta.copy())
    return np.array(out)


def upper(errors: int, n: int, alpha: float = 0.025) -> float:
    """Clopper-Pearson upper confidence bound of an error rate."""
    return 1.0 if errors >= n else float(beta.ppf(1 - alpha, errors + 1, n - errors))


def audit(dp: DPConfig) -> dict[str, float]:
    """The attack's error rates on the held-out trials and the lower bound on epsilon."""
    inside, outside = (outputs(w, dp, seed) for w, seed in zip(worlds(), (0, 10**6), strict=True))
    w = inside[:FIT].mean(0) - outside[:FIT].mean(0)
    threshold = float((inside[:FIT].mean(0) + outside[:FIT].mean(0)) @ w / 2)
    n = TRIALS - FIT
    fn = int((inside[FIT:] @ w <= threshold).sum())  # canary in, the attack says out
    fp = int((outside[FIT:] @ w > threshold).sum())
    fnr, fpr = upper(fn, n), upper(fp, n)
    bound = max(0.0, *(math.log((1 - DELTA - a) / b) for a, b in ((fnr, fpr), (fpr, fnr))
                       if 1 - DELTA - a > 0))
    return {"fnr": fn / n, "fpr": fp / n, "fnr_upper": fnr, "fpr_upper": fpr,
            "epsilon_lower_bound": bound}


@pytest.mark.slow  # about 20 s
def test_a_canary_is_not_detectable_beyond_the_claimed_epsilon_and_is_without_dp() -> None:
    sigma = calibrate(EPSILON, DELTA, 1.0, T, "pld")
    private = audit(DPConfig(noise_multiplier=sigma, clip=10.0))
    plain = audit(DPConfig())
    print(f"\naudit, sigma {sigma:.4g} (epsilon {EPSILON:g}, delta {DELTA:g}, replace-one, PLD, "
          f"{T} steps): {private}\nwithout DP: {plain}")
    assert private["epsilon_lower_bound"] <= EPSILON
    assert plain["fnr"] == plain["fpr"] == 0 and plain["epsilon_lower_bound"] > 5 > EPSILON
