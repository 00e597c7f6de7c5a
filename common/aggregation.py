"""Aggregation of named parameter groups: the server side of dual aggregation, eq. (13)-(15).

A *group* is a plain ``name -> tensor`` map (a state_dict): ``reward`` (theta), ``critic`` (the
soft Q-function) and ``actor`` (the policy network that stands in for the Boltzmann policy of the
Q-function, eq. (14), in continuous control). Aggregation is a pure function of the clients'
groups and their weights: the same function serves the in-process simulation and the server.

Robust rules (:class:`RobustConfig`, per group): coordinate-wise ``median``, ``trimmed_mean``,
and norm clipping of every client's update relative to the previous global model. The default
(``mean``, no clipping) is the streaming :class:`RunningMean`, unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

Group = dict[str, torch.Tensor]
Groups = dict[str, Group]


class AggregateMode(StrEnum):
    """Which groups a round averages.

    ``dual`` is the paper's method; ``q_only`` and ``reward_only`` are its ablations (Fig. 4);
    ``none`` leaves every client alone; ``centralized`` is not a federation at all but one learner
    on the pooled shards (the paper's upper bound).
    """

    DUAL = "dual"
    Q_ONLY = "q_only"
    REWARD_ONLY = "reward_only"
    NONE = "none"
    CENTRALIZED = "centralized"


class Weighting(StrEnum):
    """Client weights: ``uniform`` is the paper's 1/N; ``demos`` weights by demonstration count."""

    UNIFORM = "uniform"
    DEMOS = "demos"


# The policy is re-synchronised with the Q-function (eq. 14): wherever the critic is averaged,
# so is the actor that represents its Boltzmann policy.
_GROUPS_BY_MODE: dict[AggregateMode, tuple[str, ...]] = {
    AggregateMode.DUAL: ("reward", "critic", "actor"),
    AggregateMode.Q_ONLY: ("critic", "actor"),
    AggregateMode.REWARD_ONLY: ("reward",),
    AggregateMode.NONE: (),
    AggregateMode.CENTRALIZED: (),
}


def groups_for_mode(mode: AggregateMode | str, available: Sequence[str]) -> tuple[str, ...]:
    """The groups that ``mode`` aggregates, restricted to those a learner has."""
    wanted = _GROUPS_BY_MODE[AggregateMode(mode)]
    return tuple(g for g in wanted if g in available)


def non_finite(groups: Mapping[str, Mapping[str, torch.Tensor]]) -> list[str]:
    """``group/tensor`` of every floating tensor of ``groups`` with a NaN or infinite entry: a
    mean of updates that are each finite can overflow, and such an aggregate is not taken
    (the server's round and ``fml simulate``)."""
    return [f"{g}/{n}" for g, ts in groups.items() for n, t in ts.items()
            if t.is_floating_point() and not bool(torch.isfinite(t).all())]


def client_weights(
    weighting: Weighting | str, demo_counts: Sequence[int]
) -> list[float]:
    """Normalised client weights (they sum to 1)."""
    if not demo_counts:
        raise ValueError("no clients to weight")
    if Weighting(weighting) is Weighting.UNIFORM:
        return [1.0 / len(demo_counts)] * len(demo_counts)
    if any(c <= 0 for c in demo_counts):
        raise ValueError(f"demonstration counts must be positive, got {list(demo_counts)}")
    total = float(sum(demo_counts))
    return [c / total for c in demo_counts]


def aggregation_weights(weighting: Weighting | str, demo_counts: Sequence[int]) -> list[float]:
    """Unnormalised client weights for :class:`RunningMean`: 1 each (uniform) or the
    demonstration counts. Being small integers, ``w * x`` and the running sums of float32
    tensors are exact in float64, so the mean does not depend on the order in which updates
    arrive; normalised weights such as 1/3 are not exact and changed about 0.5% of the float32
    results with the order (measured)."""
    client_weights(weighting, demo_counts)  # the same checks: clients present, counts positive
    if Weighting(weighting) is Weighting.UNIFORM:
        return [1.0] * len(demo_counts)
    return [float(c) for c in demo_counts]


class RunningMean:
    """Streaming weighted mean of one group, eq. (13) (the Q-functions) and (15) (the reward
    parameters): sum_i w_i x_i / sum_i w_i over same-named tensors, folded in as updates arrive.

    Floating tensors are averaged in float64 and cast back to their dtype; integer and bool
    tensors (counters, buffers) cannot be averaged: they must agree across clients and pass
    through unchanged. Keeps one float64 accumulator per tensor, so memory is about one model
    whatever the number of clients. Weights are relative (``result()`` divides by their sum);
    with the integer weights of :func:`aggregation_weights` the result is the same whatever the
    order of the updates.
    """

    def __init__(self) -> None:
        self._acc: dict[str, torch.Tensor] = {}
        self._ref: dict[str, torch.Tensor] = {}
        self._total = 0.0
        self.count = 0

    def add(self, group: Mapping[str, torch.Tensor], weight: float) -> None:
        if weight <= 0:
            raise ValueError(f"weight must be positive, got {weight}")
        if self.count == 0:
            self._ref = {k: v.detach().clone() for k, v in group.items()}
            self._acc = {
                k: torch.zeros(v.shape, dtype=torch.float64)
                for k, v in group.items()
                if v.is_floating_point()
            }
        elif list(group.keys()) != list(self._ref.keys()):
            raise ValueError(f"update has tensors {sorted(group)}, expected {sorted(self._ref)}")
        # Check every tensor before adding any: a refused update must leave the sums as they were.
        for name, ref in self._ref.items():
            t = group[name]
            if t.shape != ref.shape or t.dtype != ref.dtype:
                raise ValueError(f"tensor {name!r}: got {t.dtype}{tuple(t.shape)}, "
                                 f"expected {ref.dtype}{tuple(ref.shape)}")
            if not ref.is_floating_point() and not torch.equal(t, ref):
                raise ValueError(f"non-float tensor {name!r} differs between clients")
        for name, ref in self._ref.items():
            if ref.is_floating_point():
                self._acc[name].add_(group[name].detach(), alpha=weight)  # in float64
        self._total += weight
        self.count += 1

    def result(self) -> Group:
        if self.count == 0:
            raise ValueError("no updates to aggregate")
        return {
            name: (self._acc[name] / self._total).to(ref.dtype) if ref.is_floating_point()
            else ref.clone()
            for name, ref in self._ref.items()
        }


def weighted_mean(groups: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float]) -> Group:
    """:class:`RunningMean` of ``groups`` at once, weights w_i > 0 (a client's error names it)."""
    if len(groups) != len(weights) or not groups:
        raise ValueError(f"{len(groups)} groups but {len(weights)} weights")
    acc = RunningMean()
    for i, (g, w) in enumerate(zip(groups, weights, strict=True)):
        try:
            acc.add(g, w)
        except ValueError as e:
            raise ValueError(f"client {i}: {e}") from None
    return acc.result()


Rule = Literal["mean", "median", "trimmed_mean"]
"""How one group's updates are combined: weighted mean (the paper), coordinate-wise median, or
coordinate-wise trimmed mean."""


class RobustConfig(BaseModel):
    """Byzantine-robust aggregation, per group; the defaults are the paper's plain weighted mean.

    ``median`` and ``trimmed_mean`` are coordinate-wise and ignore the client weights (every
    client counts once, like Flower's FedMedian): a weight is something a client claims, and a
    robust rule must not let one client buy influence. Clipping is applied before the rule: each
    client's update delta_i = x_i - reference is scaled to norm at most tau, where the norm runs
    over all floating tensors of the group and tau is the smaller of ``clip_norm`` and
    ``clip_factor`` x the median of the round's delta norms (each 0 = off). The reference is
    the global model of the previous round; in the first round, when there is none, it is the
    coordinate-wise median of the round's updates. ``mean`` with clipping keeps the weights.
    Integer and bool tensors must agree across clients and pass through unchanged.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    reward: Rule = Field("mean", description="rule for the reward group: mean | median | "
                         "trimmed_mean")
    critic: Rule = Field("mean", description="rule for the critic group: mean | median | "
                         "trimmed_mean")
    actor: Rule = Field("mean", description="rule for the actor group: mean | median | "
                        "trimmed_mean")
    trim_fraction: float = Field(0.2, ge=0.0, lt=0.5, description="trimmed_mean drops "
                                 "floor(f*N) of the N values at each end of every coordinate")
    clip_norm: float = Field(0.0, ge=0.0, description="clip every update delta (vs the previous "
                             "global model) to this L2 norm; 0 = off")
    clip_factor: float = Field(0.0, ge=0.0, description="clip every update delta to this factor "
                               "x the median delta norm of the round; 0 = off")

    def rule(self, group: str) -> Rule:
        """The rule of ``group`` (groups without a field of their own use ``mean``)."""
        rules: dict[str, Rule] = {"reward": self.reward, "critic": self.critic, "actor": self.actor}
        return rules.get(group, "mean")

    def clips(self) -> bool:
        """Whether updates are norm-clipped before the rule."""
        return self.clip_norm > 0 or self.clip_factor > 0

    def streaming(self, group: str) -> bool:
        """Whether ``group`` is the plain streaming weighted mean (nothing buffered)."""
        return self.rule(group) == "mean" and not self.clips()


def _median_of(values: Sequence[float]) -> float:
    """The median of a few numbers (the mean of the middle two for an even count)."""
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def _coordinate_median(stack: torch.Tensor) -> torch.Tensor:
    """Median over dim 0 of a float64 stack; the mean of the middle two for an even count.
    Sorting makes it independent of the clients' order."""
    s = torch.sort(stack, dim=0).values
    n = s.shape[0]
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def trim_count(n: int, fraction: float) -> int:
    """How many values ``trimmed_mean`` drops at each end of n: floor(fraction * n), leaving at
    least one."""
    return min(math.floor(fraction * n), (n - 1) // 2)


def _combine(stack: torch.Tensor, weights: torch.Tensor, rule: Rule, fraction: float) -> torch.Tensor:
    """One coordinate-wise rule over dim 0 of a float64 stack. The weighted mean sums the sorted
    products w_i x_i, so that its bits, too, do not depend on the order of the clients."""
    if rule == "median":
        return _coordinate_median(stack)
    if rule == "trimmed_mean":
        k = trim_count(stack.shape[0], fraction)
        s = torch.sort(stack, dim=0).values
        return s[k:stack.shape[0] - k].sum(dim=0) / (stack.shape[0] - 2 * k)
    w = weights.reshape((-1,) + (1,) * (stack.dim() - 1))
    return torch.sort(w * stack, dim=0).values.sum(dim=0) / weights.sum()


def clip_updates(updates: Sequence[Mapping[str, torch.Tensor]], reference: Mapping[str, torch.Tensor],
                 clip_norm: float, clip_factor: float) -> tuple[list[Group], list[float]]:
    """Scale every update's delta (x_i - reference, all floating tensors together) to L2 norm
    at most tau = min(clip_norm, clip_factor * median norm), each term only when > 0.

    Floating tensors come back in float64; others unchanged. Also returns the delta norms.
    """
    floats = [n for n, t in reference.items() if t.is_floating_point()]
    ref = {n: reference[n].detach().to(torch.float64) for n in floats}
    deltas = [{n: u[n].detach().to(torch.float64) - ref[n] for n in floats} for u in updates]
    norms = [math.sqrt(sum(float((d * d).sum()) for d in dl.values())) for dl in deltas]
    limits = []
    if clip_norm > 0:
        limits.append(clip_norm)
    if clip_factor > 0:
        limits.append(clip_factor * _median_of(norms))
    tau = min(limits) if limits else math.inf
    out: list[Group] = []
    for u, dl, norm in zip(updates, deltas, norms, strict=True):
        scale = tau / norm if norm > tau else 1.0
        clipped = dict(u)
        for n in floats:
            clipped[n] = ref[n] + scale * dl[n] if scale < 1.0 else u[n].detach().to(torch.float64)
        out.append(clipped)
    return out, norms


class GroupAggregator:
    """One round's aggregate of one group, fed one client update at a time, in any order.

    ``mean`` without clipping is exactly :class:`RunningMean` (streaming, about one model of
    memory). The robust rules and clipping buffer the round's updates (N copies of the group)
    and compute the result in :meth:`result`; sorting and order-free statistics make it
    independent of the order of :meth:`add`. Every update is validated on arrival as in
    :class:`RunningMean` (names, shapes, dtypes, equal integer tensors); a refused update
    changes nothing. ``reference`` is the previous round's global group, None in the first round.
    """

    def __init__(self, group: str, robust: RobustConfig | None = None,
                 reference: Mapping[str, torch.Tensor] | None = None) -> None:
        self.robust = robust or RobustConfig()
        self.group = group
        self.rule = self.robust.rule(group)
        self.buffered = not self.robust.streaming(group)
        self.reference = dict(reference) if reference is not None else None
        self._mean = RunningMean()
        self._buffer: list[Group] = []
        self._weights: list[float] = []

    @property
    def count(self) -> int:
        """Updates added so far."""
        return self._mean.count

    def add(self, group: Mapping[str, torch.Tensor], weight: float) -> None:
        """Validate and take one client's group (``weight`` > 0; only ``mean`` uses it)."""
        self._mean.add(group, weight)  # validates; raises before anything is buffered
        if self.buffered:
            self._buffer.append({k: v.detach().clone() for k, v in group.items()})
            self._weights.append(float(weight))

    def result(self) -> Group:
        """The round's aggregate: clipping (if on), then the group's rule."""
        plain = self._mean.result()  # raises when empty; integer tensors come from here
        if not self._buffer:
            return plain
        updates: Sequence[Mapping[str, torch.Tensor]] = self._buffer
        floats = [n for n, t in plain.items() if t.is_floating_point()]
        if self.robust.clips():
            reference = self.reference
            if reference is not None and any(
                    n not in reference or reference[n].shape != plain[n].shape for n in floats):
                raise ValueError(f"group {self.group!r}: the reference model does not match the "
                                 "updates' tensors")
            if reference is None:
                reference = {n: _coordinate_median(torch.stack(
                    [u[n].detach().to(torch.float64) for u in updates])) for n in floats}
            updates, _ = clip_updates(
                updates, {n: reference[n] for n in floats}, self.robust.clip_norm,
                self.robust.clip_factor)
        w = torch.tensor(self._weights, dtype=torch.float64)
        out = dict(plain)
        for n in floats:
            stack = torch.stack([u[n].detach().to(torch.float64) for u in updates])
            out[n] = _combine(stack, w, self.rule, self.robust.trim_fraction).to(plain[n].dtype)
        return out


def aggregate(
    client_groups: Sequence[Mapping[str, Mapping[str, torch.Tensor]]],
    weights: Sequence[float],
    names: Sequence[str],
    robust: RobustConfig | None = None,
    reference: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
) -> Groups:
    """Aggregate the groups ``names`` over clients, one :class:`GroupAggregator` per group.

    ``robust`` picks each group's rule and clipping (default: the plain weighted mean of eq. (13)
    and (15), exactly :class:`RunningMean`); ``reference`` is the previous global model (None in round 1). The
    server feeds the same :class:`GroupAggregator` one update at a time.
    """
    if len(client_groups) != len(weights) or not client_groups:
        raise ValueError(f"{len(client_groups)} clients but {len(weights)} weights")
    out: Groups = {}
    for n in names:
        acc = GroupAggregator(n, robust, None if reference is None else reference.get(n))
        for i, (cg, w) in enumerate(zip(client_groups, weights, strict=True)):
            try:
                acc.add(cg[n], w)
            except ValueError as e:
                raise ValueError(f"client {i}, group {n!r}: {e}") from None
        out[n] = acc.result()
    return out
