"""Aggregation of named parameter groups: the server side of dual aggregation, eq. (13)-(15).

A *group* is a plain ``name -> tensor`` map (a state_dict): ``reward`` (theta), ``critic`` (the
soft Q-function) and ``actor`` (the policy network that stands in for the Boltzmann policy of the
Q-function, eq. (14), in continuous control). Aggregation is a pure function of the clients'
groups and their weights: the same function serves the in-process simulation and the server.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import StrEnum

import torch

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
    """Streaming weighted mean of one group, for a server that folds updates in as they arrive.

    Keeps one float64 accumulator per tensor, so memory is about one model whatever the number of
    clients. Weights are relative (``result()`` divides by their sum); with the integer weights of
    :func:`aggregation_weights` the result is the same whatever the order of the updates.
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
        for name, ref in self._ref.items():
            t = group[name]
            if t.shape != ref.shape or t.dtype != ref.dtype:
                raise ValueError(f"tensor {name!r}: got {t.dtype}{tuple(t.shape)}, "
                                 f"expected {ref.dtype}{tuple(ref.shape)}")
            if ref.is_floating_point():
                self._acc[name] += weight * t.detach().to(torch.float64)
            elif not torch.equal(t, ref):
                raise ValueError(f"non-float tensor {name!r} differs between clients")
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
    """Weighted mean of same-named tensors, eq. (13) and (15), with weights w_i > 0.

    Floating tensors are averaged in float64 and cast back to their dtype. Integer and bool
    tensors (counters, buffers) cannot be averaged: they must agree across clients and pass
    through unchanged.
    """
    if len(groups) != len(weights) or not groups:
        raise ValueError(f"{len(groups)} groups but {len(weights)} weights")
    acc = RunningMean()
    for i, (g, w) in enumerate(zip(groups, weights, strict=True)):
        try:
            acc.add(g, w)
        except ValueError as e:
            raise ValueError(f"client {i}: {e}") from None
    return acc.result()


def aggregate(
    client_groups: Sequence[Mapping[str, Mapping[str, torch.Tensor]]],
    weights: Sequence[float],
    names: Sequence[str],
) -> Groups:
    """Aggregate the groups ``names`` over clients: one :func:`weighted_mean` per group."""
    return {n: weighted_mean([cg[n] for cg in client_groups], weights) for n in names}
