"""Poisoned clients, for robustness experiments in the in-process simulation only.

An attacked client trains honestly, then replaces each outgoing group x by a transform of its
honest update delta = x - reference, where the reference is the model the client started the
round from (the previous global model; the common initialisation in round 1):

- ``scale``: reference + s * delta (a boosted update),
- ``sign_flip``: reference - s * delta (pushes the federation the other way),
- ``random``: reference + Gaussian noise whose per-coordinate std is s * RMS(delta), so that its
  norm is about s times the honest update's (when delta is 0, s * RMS(reference), else s).

Only floating tensors are changed. The production client has no such option: the attack
reaches the in-process simulation as one of its update transforms
(:class:`~fmlirl.irl.federation.UpdateTransform`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from fmlirl.common.aggregation import Group, Groups
from fmlirl.irl.factory import client_seed

AttackKind = Literal["none", "scale", "sign_flip", "random"]


class AttackConfig(BaseModel):
    """Which clients send poisoned updates, and how (an experiment option of ``fml simulate``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: AttackKind = Field("none", description="poisoned update: none | scale (ref + s*delta) | "
                             "sign_flip (ref - s*delta) | random (ref + noise, std s*RMS(delta))")
    clients: tuple[int, ...] = Field((), description="indices of the poisoned clients")
    strength: float = Field(10.0, gt=0, description="s: the factor of the attack")

    @field_validator("clients", mode="before")
    @classmethod
    def _one_index(cls, v: object) -> object:
        """Accept a single index (``--attack.clients 0``) as a one-element tuple."""
        return (v,) if isinstance(v, int) else v

    def active(self) -> bool:
        return self.kind != "none" and bool(self.clients)


def _rms(tensors: Mapping[str, torch.Tensor]) -> float:
    n = sum(t.numel() for t in tensors.values())
    sq = sum(float((t.to(torch.float64) ** 2).sum()) for t in tensors.values())
    return math.sqrt(sq / n) if n else 0.0


def poison_group(group: Mapping[str, torch.Tensor], reference: Mapping[str, torch.Tensor],
                 kind: AttackKind, strength: float, generator: torch.Generator) -> Group:
    """The poisoned version of one group (see the module docstring); dtypes are kept."""
    if kind == "none":
        return dict(group)
    floats = [n for n, t in group.items() if t.is_floating_point()]
    delta = {n: group[n].to(torch.float64) - reference[n].to(torch.float64) for n in floats}
    out: Group = dict(group)
    if kind == "random":
        std = strength * (_rms(delta) or _rms({n: reference[n] for n in floats}) or 1.0)
    for n in floats:
        ref = reference[n].to(torch.float64)
        if kind == "scale":
            x = ref + strength * delta[n]
        elif kind == "sign_flip":
            x = ref - strength * delta[n]
        elif kind == "random":
            x = ref + std * torch.randn(ref.shape, generator=generator, dtype=torch.float64)
        else:
            raise ValueError(f"unknown attack {kind!r}")
        out[n] = x.to(group[n].dtype)
    return out


def poison(groups: Groups, reference: Groups, config: AttackConfig,
           generator: torch.Generator) -> Groups:
    """Every group of ``groups`` poisoned relative to the same group of ``reference``."""
    return {g: poison_group(ts, reference[g], config.kind, config.strength, generator)
            for g, ts in groups.items()}


class Poisoner:
    """The attack of ``config`` as an update transform of the simulation
    (:func:`fmlirl.irl.federation.simulate`): client i's noise in round m comes from a
    generator seeded by its client seed and m."""

    def __init__(self, config: AttackConfig, run_seed: int) -> None:
        self.config, self.run_seed = config, run_seed
        self.clients = frozenset(config.clients) if config.active() else frozenset()

    def __call__(self, client: int, round_: int, update: Groups, start: Groups) -> Groups:
        generator = torch.Generator().manual_seed(client_seed(self.run_seed, client) * 100_003 + round_)
        return poison(update, start, self.config, generator)

    def describe(self) -> dict[str, Any]:
        return {"attack": self.config.model_dump(mode="json")}
