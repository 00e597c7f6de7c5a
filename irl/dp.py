"""Differential privacy of a client's demonstrations: DP-SGD on the expert term of the reward
gradient, and its accountant.

In ML-IRL the demonstrations enter a client's learning ONLY through the expert term of the
likelihood gradient (eq. 10-11), ``E_expert[grad R_theta(tau)]``: SAC trains on the agent's own
rollouts, labelled by the reward net. Each reward step therefore replaces that term by the
Gaussian mechanism on a Poisson sample of the privacy units (trajectories, or transitions):

    g_E = (sum_{u in sample} clip_C(grad_u) + N(0, sigma^2 C^2 I)) / (q * n)

with ``q`` the sampling rate, ``n`` the number of trajectories, ``clip_C`` scaling a unit's
gradient to norm at most C. Everything the client computes afterwards (its reward, critic and
actor, the metrics of its reward steps) is post-processing of these releases, so the whole run
is (epsilon, delta)-DP for each unit of a client's demonstrations, with epsilon from the
composition of its Poisson-subsampled Gaussian mechanisms (:func:`spent`, :func:`epsilon_of`).

**Neighbours: replace one.** Two datasets are neighbours when they differ in ONE unit replaced by
another (any trajectory, of any length, for a trajectory; any (s, a) at the same step, for a
transition): the number of trajectories ``n`` is the same in both, so what depends on it alone
(the normaliser above, the ``--weighting demos`` weight, the shard size a client sends at join)
reveals nothing the neighbour relation protects. The accountant is dp-accounting's for that
relation: PLD with ``NeighboringRelation.REPLACE_ONE`` (a pessimistic discretisation of the
dominating pair ``(1-q) N(0) + q N(-C)`` against ``(1-q) N(0) + q N(C)``); RDP, which
dp-accounting has only for add-or-remove with Poisson sampling, through group privacy (a
replacement is a removal and an addition: (eps, delta) add-or-remove gives (2 eps, (1 + e^eps)
delta), :func:`_replace_rdp`), looser than PLD. The noise comes from a generator seeded from
the OS's entropy per learner, never from the run seed (which the server knows and could
otherwise replay).

:class:`PrivacyBudget` is a client's own ledger (``fml-client --max-epsilon``): every noisy step
it took, in a strict-JSON file, and a refusal of any step beyond its budget.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import secrets
from collections.abc import Sequence
from pathlib import Path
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
    """The indices of a Poisson sample of ``n`` units: each in with probability ``q`` (on the
    CPU, where ``generator`` draws)."""
    if dp.sample_rate >= 1:
        return torch.arange(n, device="cpu")
    return torch.nonzero(torch.rand(n, generator=generator, dtype=torch.float64, device="cpu")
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
                         generator=generator, dtype=torch.float64, device="cpu").to(rows.device)
    return (rows.sum(0) + noise) / (dp.sample_rate * trajectories)


# ---------------------------------------------------------------------------------------------
# The accountant (Google's dp-accounting), for replace-one neighbours.

NEIGHBOURS: Literal["replace-one"] = "replace-one"
"""The neighbour relation every epsilon here is for (the ledgers log it)."""
Mechanisms = Sequence[tuple[float, float, int]]
"""(noise multiplier, sample rate, steps) of each mechanism a unit has been through."""


def _event(mechanisms: Mechanisms):  # type: ignore[no-untyped-def]
    import dp_accounting  # start-up: ~3 s to import, needed only by runs with DP

    events = []
    for sigma, q, steps in mechanisms:
        step = dp_accounting.GaussianDpEvent(sigma)
        if q < 1:
            step = dp_accounting.PoissonSampledDpEvent(q, step)
        events.append(dp_accounting.SelfComposedDpEvent(step, steps))
    return dp_accounting.ComposedDpEvent(events)


def _quiet() -> None:
    # RDP's search logs a warning for every order it cannot bound (near 1): not news.
    logging.getLogger("absl").setLevel(logging.ERROR)


def _replace_rdp(mechanisms: Mechanisms, delta: float) -> float:
    """Epsilon at ``delta`` for replace-one neighbours from RDP's add-or-remove accountant (which
    has no replace-one for Poisson sampling); without sampling, exactly (the Gaussian mechanism at
    sensitivity 2C); with it, by group privacy: if the composition is (e, d)-DP for
    add-or-remove, a replacement (a removal then an addition) is (2 e, (1 + e^e) d)-DP. Returns
    2 e(d) for a d with d (1 + e^{e(d)}) <= delta (found by iterating E -> e(delta / (1 + e^E))
    from below, then checked)."""
    _quiet()
    from dp_accounting import rdp  # start-up: as in _event

    acc = rdp.RdpAccountant()
    if all(q >= 1 for _, q, _ in mechanisms):
        # Without sampling a replacement moves the sum by at most 2C: exactly the Gaussian
        # mechanism of sensitivity C at half the noise multiplier, no group privacy needed.
        acc.compose(_event([(s / 2, q, k) for s, q, k in mechanisms]))
        return float(acc.get_epsilon(delta))
    acc.compose(_event(mechanisms))

    def at(e: float) -> float:  # add-or-remove epsilon at the delta that E = e leaves
        return float(acc.get_epsilon(delta / (1 + math.exp(min(e, 700.0)))))

    e = at(0.0)
    for _ in range(200):
        if not math.isfinite(e):
            return math.inf
        bound = e * (1 + 1e-9) + 1e-12
        got = at(bound)
        if got <= bound:  # d = delta / (1 + e^bound) and e(d) <= bound: d (1 + e^{e(d)}) <= delta
            return 2 * got
        e = got
    return math.inf


def epsilon_of(mechanisms: Mechanisms, delta: float, accountant: Accountant = "rdp") -> float:
    """Epsilon at ``delta`` of the composition of ``mechanisms`` ((sigma, q, steps) each), for
    replace-one neighbours (0 without a step; infinity if a step has no noise). The steps of
    one (sigma, q) are composed together, wherever they are in the list."""
    merged: dict[tuple[float, float], int] = {}
    for s, q, k in mechanisms:
        if k > 0:
            merged[(float(s), float(q))] = merged.get((float(s), float(q)), 0) + int(k)
    return _epsilon(tuple((s, q, k) for (s, q), k in merged.items()), float(delta), accountant)


@functools.lru_cache(maxsize=256)
def _epsilon(mechanisms: tuple[tuple[float, float, int], ...], delta: float,
             accountant: Accountant) -> float:
    if not mechanisms:
        return 0.0
    if any(s <= 0 for s, _, _ in mechanisms):
        return math.inf
    if accountant == "rdp":
        return _replace_rdp(mechanisms, delta)
    _quiet()
    import dp_accounting
    from dp_accounting import pld  # start-up: as in _event

    acc = pld.PLDAccountant(dp_accounting.NeighboringRelation.REPLACE_ONE)
    acc.compose(_event(mechanisms))
    return float(acc.get_epsilon(delta))


def spent(dp: DPConfig, steps: int, delta: float, accountant: Accountant = "rdp") -> float:
    """Epsilon at ``delta`` after ``steps`` reward steps of the mechanism ``dp`` (0 steps: 0;
    no noise: infinity), for replace-one neighbours."""
    return epsilon_of([(dp.noise_multiplier, dp.sample_rate, steps)], delta, accountant)


class BudgetError(ValueError):
    """A privacy target that the run's settings cannot meet."""


def calibrate(epsilon: float, delta: float, sample_rate: float, steps: int,
              accountant: Accountant = "rdp") -> float:
    """The smallest noise multiplier (to 1e-3 relative) whose ``steps`` reward steps at
    ``sample_rate`` spend at most ``epsilon`` at ``delta``; :class:`BudgetError` if even
    :data:`MAX_NOISE` does not. Epsilon falls as the noise grows: a doubling bracket, then
    bisection on log sigma."""
    def eps(sigma: float) -> float:
        return epsilon_of([(sigma, sample_rate, steps)], delta, accountant)

    what = (f"epsilon {epsilon:g} at delta {delta:g} over {steps} reward steps at sample rate "
            f"{sample_rate:g}")
    hi = 1.0
    while eps(hi) > epsilon:
        hi *= 2
        if hi > MAX_NOISE:
            raise BudgetError(f"{what} needs a noise multiplier beyond {MAX_NOISE:g}")
    lo = hi / 2
    while lo > 1e-3 and eps(lo) <= epsilon:
        hi, lo = lo, lo / 2
    while hi / lo > 1.001:
        mid = math.sqrt(lo * hi)
        if eps(mid) <= epsilon:
            hi = mid
        else:
            lo = mid
    return hi


# ---------------------------------------------------------------------------------------------
# A client's own budget.

class BudgetSpentError(Exception):
    """A step that would take a client beyond its own ``--max-epsilon``, or that its ledger
    cannot account for."""


class LedgerError(ValueError):
    """A ledger file that is not one (bad JSON, a field missing or out of range, another
    shard's)."""


class Spend(BaseModel):
    """The noisy steps a client took with one mechanism."""

    model_config = ConfigDict(extra="forbid")

    noise_multiplier: float = Field(gt=0)
    sample_rate: float = Field(gt=0, le=1)
    clip: float = Field(gt=0)
    steps: int = Field(ge=0)


class LedgerFile(BaseModel):
    """What a client's ledger file holds (strict JSON): every mechanism its demonstrations went
    through and how many noisy reward steps each, the budget, and the epsilon spent as last
    written (recomputable from the rest)."""

    model_config = ConfigDict(extra="forbid")

    version: Literal[1] = 1
    neighbours: Literal["replace-one"] = NEIGHBOURS
    data_sha256: str
    unit: Unit | None = None
    max_epsilon: float = Field(gt=0)
    delta: float = Field(gt=0, lt=1)
    accountant: Accountant
    mechanisms: list[Spend] = []
    steps: int = Field(0, ge=0)
    epsilon: float = Field(0.0, ge=0)


def _strict_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


class PrivacyBudget:
    """A client's own privacy ledger, kept in ``path`` (written whole, atomically, before a
    step it counts is taken): the noisy steps its demonstrations went through in every run,
    whatever the server says, and a refusal (:class:`BudgetSpentError`) of any step that would take
    epsilon at ``delta`` (this client's accountant, replace-one neighbours) beyond
    ``max_epsilon``. ``data_sha256`` ties the ledger to the shard it protects."""

    def __init__(self, path: Path, max_epsilon: float, delta: float, accountant: Accountant,
                 data_sha256: str) -> None:
        self.path = path
        self.state = LedgerFile(data_sha256=data_sha256, max_epsilon=max_epsilon, delta=delta,
                                accountant=accountant)
        if path.exists():
            try:
                old = LedgerFile.model_validate(json.loads(
                    path.read_text(), parse_constant=_strict_constant))
            except ValueError as e:  # JSONDecodeError and ValidationError are ValueErrors
                raise LedgerError(f"{path}: not a privacy ledger: {e}") from None
            if old.data_sha256 != data_sha256:
                raise LedgerError(f"{path}: the ledger of another shard (sha256 "
                                  f"{old.data_sha256[:12]}..., this one {data_sha256[:12]}...)")
            self.state = old.model_copy(update={"max_epsilon": max_epsilon, "delta": delta,
                                                "accountant": accountant})

    @property
    def steps(self) -> int:
        """Noisy reward steps counted so far, over every mechanism."""
        return self.state.steps

    def epsilon(self, dp: DPConfig | None = None, steps: int = 0) -> float:
        """Epsilon spent so far, or after ``steps`` more steps of ``dp``."""
        mech = [(m.noise_multiplier, m.sample_rate, m.steps) for m in self.state.mechanisms]
        if dp is not None and steps:
            mech.append((dp.noise_multiplier, dp.sample_rate, steps))
        return epsilon_of(mech, self.state.delta, self.state.accountant)

    def check(self, dp: DPConfig, steps: int) -> float:
        """The epsilon that ``steps`` more steps of ``dp`` would leave; :class:`BudgetSpentError` if
        beyond the budget, without noise, or in another unit than the ledger's."""
        s = self.state
        if not dp.enabled:
            raise BudgetSpentError(f"the run has no differential privacy (dp.noise_multiplier 0): "
                              f"any step spends an unbounded epsilon, beyond --max-epsilon "
                              f"{s.max_epsilon:g}")
        if s.unit is not None and dp.unit != s.unit and s.steps:
            raise BudgetSpentError(f"the run protects a {dp.unit}; this ledger ({self.path}) counts "
                              f"steps per {s.unit} and cannot add the two")
        eps = self.epsilon(dp, steps)
        if eps > s.max_epsilon:
            raise BudgetSpentError(f"{steps} more noisy steps (noise multiplier "
                              f"{dp.noise_multiplier:.4g}, sample rate {dp.sample_rate:g}) would "
                              f"spend epsilon {eps:.4g} at delta {s.delta:g}, beyond --max-epsilon "
                              f"{s.max_epsilon:g} (spent so far: {self.epsilon():.4g} over "
                              f"{s.steps} steps, {self.path})")
        return eps

    def charge(self, dp: DPConfig, steps: int) -> None:
        """Count ``steps`` steps of ``dp`` (after :meth:`check`) and write the ledger; a negative
        ``steps`` gives back steps charged but not taken."""
        if steps > 0:
            self.check(dp, steps)
        mechanisms = list(self.state.mechanisms)
        key = (dp.noise_multiplier, dp.sample_rate, dp.clip)
        i = next((i for i, m in enumerate(mechanisms)
                  if (m.noise_multiplier, m.sample_rate, m.clip) == key), None)
        if i is None:
            mechanisms.append(Spend(noise_multiplier=dp.noise_multiplier,
                                    sample_rate=dp.sample_rate, clip=dp.clip, steps=0))
            i = len(mechanisms) - 1
        m = mechanisms[i]
        if m.steps + steps < 0:
            raise ValueError(f"cannot give back {-steps} steps of {m.steps}")
        mechanisms[i] = m.model_copy(update={"steps": m.steps + steps})
        self.state = self.state.model_copy(update={
            "mechanisms": mechanisms, "unit": self.state.unit or dp.unit,
            "steps": self.state.steps + steps})
        self.state = self.state.model_copy(update={"epsilon": self.epsilon()})
        self._write()

    def _write(self) -> None:
        text = json.dumps(self.state.model_dump(mode="json"), indent=1, allow_nan=False) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
