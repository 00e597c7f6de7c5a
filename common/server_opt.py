"""Server-side optimisers on the aggregated groups (FedOpt: FedAvgM and FedAdam).

Eq. (13) and (15) set the global model to the clients' weighted mean. A server optimiser reads
that mean as a step instead: with x the global model the round opened with and x_bar the
round's aggregate (whatever rule made it: the mean, a robust rule, the unmasked secure sum),
the pseudo-gradient is Delta = x_bar - x, and the new global model is

- ``none``: x + Delta = x_bar (the paper; the default),
- ``avgm``: v = beta1 v + Delta; x + lr v (server momentum, FedAvgM),
- ``adam``: Adam on Delta with bias correction; x + lr m_hat / (sqrt(v_hat) + eps) (FedAdam;
  Reddi et al., "Adaptive Federated Optimization", ICLR 2021).

Why it matters here (docs/diagnosis.md): with Adam on every client, each client's reward step
has about the same size whatever its likelihood gap, so clients whose experts the shared policy
has already passed pull the reward down as hard as those whose experts are far ahead pull it
up. With plain gradient steps on the clients (``irl.reward_optimizer = sgd``) the mean of their
deltas is the pooled gradient, each client counting in proportion to its gap, and an Adam on the
server restores a step of a set size.

Only the listed groups (default: the reward) are stepped; the others keep the plain aggregate.
The first round has no global model to step from (the clients' initial models are their own),
so its aggregate is taken as it is and becomes the start. Integer tensors pass through. The
state (moments and the step count) is plain tensors: the server checkpoints it with the global
model, and ``fml simulate`` keeps it for the run. It is a function of the aggregates only: it
sees nothing a client did not already send, and works under secure aggregation and DP (it is
post-processing of the released mean).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

Groups = dict[str, dict[str, torch.Tensor]]

_SEP = "/"


class ServerOptConfig(BaseModel):
    """The server's optimiser on the aggregated groups; ``none`` is the paper's plain mean."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["none", "avgm", "adam"] = Field(
        "none", description="none: the global model is the aggregate (eq. 13/15); avgm: server "
        "momentum on the aggregate's step (FedAvgM); adam: Adam on it (FedAdam)")
    groups: tuple[str, ...] = Field(("reward",), description="the groups the optimiser steps; "
                                    "the others take the plain aggregate")
    lr: float = Field(1.0, gt=0, description="server learning rate: avgm's step on the momentum, "
                      "adam's step size (about the largest change of a coordinate per round)")
    beta1: float = Field(0.9, ge=0, lt=1, description="avgm's momentum; adam's first-moment decay")
    beta2: float = Field(0.99, ge=0, lt=1, description="adam's second-moment decay")
    eps: float = Field(1e-8, gt=0, description="adam's denominator floor")

    def active(self) -> bool:
        return self.kind != "none"


class ServerOptimizer:
    """One run's server optimiser: :meth:`step` after every round's aggregation."""

    def __init__(self, config: ServerOptConfig | None = None) -> None:
        self.config = config or ServerOptConfig()
        self.steps = 0
        self.m: dict[str, torch.Tensor] = {}
        self.v: dict[str, torch.Tensor] = {}

    def step(self, aggregate: Groups, model: Mapping[str, Mapping[str, torch.Tensor]] | None
             ) -> Groups:
        """The new global groups from the round's ``aggregate`` and the global ``model`` the
        round opened with (None or empty in the first round: the aggregate is returned as is).
        Groups not in the config, and non-float tensors, are the aggregate's."""
        cfg = self.config
        if not cfg.active() or not model:
            return aggregate
        stepped = [g for g in cfg.groups if g in aggregate and g in model]
        if not stepped:
            return aggregate
        self.steps += 1
        out = dict(aggregate)
        for g in stepped:
            group = dict(aggregate[g])
            for name, t in aggregate[g].items():
                if not t.is_floating_point():
                    continue
                if name not in model[g] or model[g][name].shape != t.shape:
                    raise ValueError(f"group {g!r}: the global model has no tensor {name!r} of "
                                     f"shape {tuple(t.shape)} to step from")
                x = model[g][name].detach().to(torch.float64)
                group[name] = (x + self._update(f"{g}{_SEP}{name}",
                                                t.detach().to(torch.float64) - x)).to(t.dtype)
            out[g] = group
        return out

    def _update(self, key: str, delta: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        m = self.m.get(key)
        if cfg.kind == "avgm":
            m = delta.clone() if m is None else cfg.beta1 * m + delta
            self.m[key] = m
            return cfg.lr * m
        v = self.v.get(key)
        m = (1 - cfg.beta1) * delta if m is None else cfg.beta1 * m + (1 - cfg.beta1) * delta
        v = ((1 - cfg.beta2) * delta * delta if v is None
             else cfg.beta2 * v + (1 - cfg.beta2) * delta * delta)
        self.m[key], self.v[key] = m, v
        m_hat = m / (1 - cfg.beta1 ** self.steps)
        v_hat = v / (1 - cfg.beta2 ** self.steps)
        return cfg.lr * m_hat / (v_hat.sqrt() + cfg.eps)

    # -- persistence ------------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The moments as a flat ``name -> tensor`` map (``m/<group>/<tensor>``, ``v/...``) and
        the step count (``steps``): what a checkpoint stores."""
        out = {f"m{_SEP}{k}": t for k, t in self.m.items()}
        out.update({f"v{_SEP}{k}": t for k, t in self.v.items()})
        out["steps"] = torch.tensor([self.steps], dtype=torch.int64)
        return out

    def load_state_tensors(self, flat: Mapping[str, torch.Tensor]) -> None:
        """Restore what :meth:`state_tensors` wrote (an empty map: a fresh optimiser)."""
        self.m = {k[2:]: t.to(torch.float64) for k, t in flat.items() if k.startswith(f"m{_SEP}")}
        self.v = {k[2:]: t.to(torch.float64) for k, t in flat.items() if k.startswith(f"v{_SEP}")}
        steps = flat.get("steps")
        self.steps = int(steps.reshape(-1)[0]) if steps is not None else 0
        bad = [f"{which}/{k}" for which, d in (("m", self.m), ("v", self.v)) for k, t in d.items()
               if not bool(torch.isfinite(t).all())]
        if bad or self.steps < 0 or (self.steps == 0 and (self.m or self.v)):
            raise ValueError(f"server optimiser state is not usable (steps {self.steps}, "
                             f"non-finite {bad[:3]})")

    def describe(self) -> dict[str, object]:
        return {**self.config.model_dump(mode="json"), "steps": self.steps}

