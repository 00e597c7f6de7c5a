"""Differential privacy of a client's demonstrations: DP-SGD on the expert term of the reward
gradient, and its accountant.

In ML-IRL the demonstrations enter a client's learning ONLY through the expert term of the
likelihood gradient (eq. 10-11), ``E_expert[grad R_theta(tau)]``: SAC trains on the agent's own
rollouts, labelled by the reward net. Each reward step therefore replaces that term by the
Gaussian mechanism on a Poisson sample of the privacy units (trajectories, or transitions):

    g_E = (sum_{u in sample} clip_C(grad_u) + N(0, sigma^2 C^2 I)) / (q * n)

with ``q`` the sampling rate, ``n`` the number of trajectories (the expected normaliser, public
like the shard size the client reports at join), ``clip_C`` scaling a unit's gradient to norm at
most C. Everything the client computes afterwards (its reward, critic and actor, the metrics of
its reward steps) is post-processing of these releases, so the whole run is (epsilon, delta)-DP
for each unit of a client's demonstrations, with epsilon from the composition of
``rounds x local_steps`` Poisson-subsampled Gaussian mechanisms (:func:`spent`). The noise comes
from a generator seeded from the OS's entropy per learner, never from the run seed (which the
server knows and could otherwise replay).
"""

from __future__ import annotations

import logging
import math
import secrets
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

Unit = Literal["trajectory", "transition"]
Accountant = Literal["rdp", "pld"]
MAX_NOISE = 1e4
"""Noise multipliers beyond this are not searched: a target that needs more cannot be met."""


class DPConfig(BaseModel):
    """The mechanism every client runs on its expert term (part of the learner's settings, so it
    reaches clients at join): off while ``noise_multiplier`` is 0. Set through
    ``privacy.dp_epsilon`` (the noise multiplier is then calibrated to the run) or directly."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    noise_multiplier: float = Field(0.0, ge=0, description="sigma: the noise's std in units of "
                                    "the clip; 0 = no DP (calibrated from privacy.dp_epsilon)")
    clip: float = Field(1.0, gt=0, description="C: each privacy unit's gradient of the expert "
                        "term is scaled to norm at most C")
    sample_rate: float = Field(1.0, gt=0, le=1, description="q: each reward step uses a Poisson "
                               "sample of the units, each in with probability q")
    unit: Unit = Field("trajectory", description="what is protected: a whole demonstration, or "
                       "one transition of it")

    @property
    def enabled(self) -> bool:
        return self.noise_multiplier > 0


def noise_generator() -> torch.Generator:
    """A generator for the noise and the sampling, seeded from the OS's entropy."""
    return torch.Generator().manual_seed(secrets.randbits(63))


def poisson_sample(n: int, dp: DPConfig, generator: torch.Generator) -> torch.Tensor:
    """The indices of a Poisson sample of ``n`` units: each in with probability ``q``."""
    if dp.sample_rate >= 1:
        return torch.arange(n)
    return torch.nonzero(torch.rand(n, generator=generator, dtype=torch.float64)
                         < dp.sample_rate).flatten()


def release(sampled: torch.Tensor, trajectories: int, dp: DPConfig,
            generator: torch.Generator) -> torch.Tensor:
    """The private estimate of the expert term from the sampled units' terms ``sampled``
    (k, d): each row clipped to norm C, summed, plus N(0, (sigma C)^2 I), over ``q *
    trajectories`` (a trajectory's term is the sum of its transitions', so over transitions the
    same normaliser estimates the mean over trajectories). float64, (d,)."""
    rows = sampled.to(torch.float64)
    norms = rows.norm(dim=1, keepdim=True)
    rows = rows * torch.clamp(dp.clip / torch.clamp(norms, min=1e-12), max=1.0)
    noise = torch.normal(0.0, dp.noise_multiplier * dp.clip, (rows.shape[1],),
                         generator=generator, dtype=torch.float64)
    return (rows.sum(0) + noise) / (dp.sample_rate * trajectories)


# ---------------------------------------------------------------------------------------------
# The accountant (Google's dp-accounting).

def _event(noise_multiplier: float, sample_rate: float, steps: int):  # type: ignore[no-untyped-def]
    import dp_accounting  # start-up: ~3 s to import, needed only by runs with DP

    step = dp_accounting.GaussianDpEvent(noise_multiplier)
    if sample_rate < 1:
        step = dp_accounting.PoissonSampledDpEvent(sample_rate, step)
    return dp_accounting.SelfComposedDpEvent(step, steps)


def _accountant(kind: Accountant):  # type: ignore[no-untyped-def]
    # RDP's search logs a warning for every order it cannot bound (near 1): not news.
    logging.getLogger("absl").setLevel(logging.ERROR)
    from dp_accounting import pld, rdp  # start-up: as in _event

    if kind == "rdp":
        return rdp.RdpAccountant()
    return pld.PLDAccountant()


def spent(dp: DPConfig, steps: int, delta: float, accountant: Accountant = "rdp") -> float:
    """Epsilon at ``delta`` after ``steps`` reward steps of the mechanism ``dp`` (0 steps: 0;
    no noise: infinity)."""
    if steps <= 0:
        return 0.0
    if not dp.enabled:
        return math.inf
    acc = _accountant(accountant)
    acc.compose(_event(dp.noise_multiplier, dp.sample_rate, steps))
    return float(acc.get_epsilon(delta))


class BudgetError(ValueError):
    """A privacy target that the run's settings cannot meet."""


def calibrate(epsilon: float, delta: float, sample_rate: float, steps: int,
              accountant: Accountant = "rdp") -> float:
    """The smallest noise multiplier (to 1e-3 relative) whose ``steps`` reward steps at
    ``sample_rate`` spend at most ``epsilon`` at ``delta``; :class:`BudgetError` if even
    :data:`MAX_NOISE` does not."""
    import dp_accounting  # start-up: as in _event

    def make(sigma: float):  # type: ignore[no-untyped-def]
        return _event(sigma, sample_rate, steps)

    try:
        sigma = dp_accounting.calibrate_dp_mechanism(
            lambda: _accountant(accountant), make, epsilon, delta,
            bracket_interval=dp_accounting.LowerEndpointAndGuess(1e-3, 1.0), tol=1e-3)
    except (ValueError, RuntimeError) as e:
        raise BudgetError(f"no noise multiplier up to {MAX_NOISE:g} gives epsilon {epsilon:g} at "
                          f"delta {delta:g} over {steps} reward steps at sample rate "
                          f"{sample_rate:g}: {e}") from None
    sigma = float(sigma)
    if sigma > MAX_NOISE:
        raise BudgetError(f"epsilon {epsilon:g} at delta {delta:g} over {steps} reward steps at "
                          f"sample rate {sample_rate:g} needs a noise multiplier of {sigma:.4g}, "
                          f"beyond {MAX_NOISE:g}")
    # calibrate_dp_mechanism returns a value within tol of the boundary, from above; make sure.
    while spent(DPConfig(noise_multiplier=sigma, sample_rate=sample_rate), steps, delta,
                accountant) > epsilon:
        sigma *= 1.001
    return sigma
