"""What every update of a run must look like, fixed by its settings before any update arrives.

The groups come from the learner the settings describe (:func:`fmlirl.irl.shapes.group_shapes`:
the spaces and the settings, never the demonstrations), not from the first update, which could
otherwise impose its shapes on a run. From them: the aggregated groups (the mode's), what an
update carries on the wire (the groups as coded by ``compression``, or under secure aggregation
each group's masked vector and its integer tensors), the most bytes an update may have, and
each group's raw size (the ``wire_ratio`` of the round rows).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from fmlirl.common.aggregation import Groups, groups_for_mode
from fmlirl.common.compression import CompressionConfig, groups_wire_spec
from fmlirl.common.secagg import MASKED, Template, float_count
from fmlirl.common.wire_limits import WireLimits
from fmlirl.common.wire_tensors import DTYPES, GroupsSpec, serialize_groups
from fmlirl.irl.config import LearnerConfig
from fmlirl.irl.shapes import group_shapes
from fmlirl.server.rounds import OpenRound, Update
from fmlirl.server.settings import ServerSettings


def expected_groups(env_id: str, config: LearnerConfig) -> GroupsSpec:
    """What every client's groups look like for ``env_id`` and ``config``: group -> tensor name ->
    (dtype, shape), computed from the settings and the spaces (:mod:`fmlirl.irl.shapes`). The
    server checks every update against it, so no client, the first one included, can impose
    other shapes on a run."""
    return group_shapes(env_id, config)


def _zeros(spec: GroupsSpec, names: Sequence[str]) -> dict[str, dict[str, torch.Tensor]]:
    """The groups ``names`` of ``spec`` as tensors of zeros."""
    def zeros(dtype: str | torch.dtype, shape: Sequence[int]) -> torch.Tensor:
        return torch.zeros(tuple(shape), dtype=DTYPES[dtype] if isinstance(dtype, str) else dtype)

    return {g: {n: zeros(d, sh) for n, (d, sh) in spec[g].items()} for g in names}


def update_bytes_bound(spec: GroupsSpec, names: Sequence[str]) -> int:
    """The most bytes a valid update of groups ``names`` can serialize to: the groups of ``spec``
    as zeros, serialized (an update of the same names, dtypes and shapes has the same size), with
    room to spare for the varints of the header."""
    return len(serialize_groups(_zeros(spec, names))) + 4096


def raw_bytes(spec: GroupsSpec, names: Sequence[str]) -> dict[str, int]:
    """Bytes of each group's raw parameters: one copy, no encoding."""
    return {g: sum(t.numel() * t.element_size() for t in ts.values())
            for g, ts in _zeros(spec, names).items()}


@dataclass
class UpdateSpec:
    """A run's expectations of an update (:func:`of` the settings)."""

    spec: GroupsSpec
    """Every group of the run's learner."""
    names: tuple[str, ...]
    """The aggregated groups, in the learner's order."""
    expected: GroupsSpec
    """The aggregated groups' spec: one object for the run (the decoder caches its plan of what
    matches by identity)."""
    template: Template
    """The aggregated groups as (torch dtype, shape) per tensor."""
    masked: GroupsSpec
    """Under secure aggregation, an update: each group's masked vector (int64 words, one per
    floating coordinate) and its integer tensors in the clear."""
    secure: bool
    compression: CompressionConfig
    limits: WireLimits
    raw_bytes: dict[str, int]

    @staticmethod
    def of(settings: ServerSettings, limits: WireLimits | None = None) -> UpdateSpec:
        spec = expected_groups(settings.env, settings.learner())
        names = groups_for_mode(settings.aggregate, tuple(spec))
        template = {g: {n: (DTYPES[d] if isinstance(d, str) else d, tuple(sh))
                        for n, (d, sh) in spec[g].items()} for g in names}
        masked: GroupsSpec = {
            g: {MASKED: ("int64", [float_count(template, g)]),
                **{n: v for n, v in spec[g].items() if not template[g][n][0].is_floating_point}}
            for g in names}
        expected: GroupsSpec = {g: spec[g] for g in names}
        secure = settings.privacy.secure_aggregation
        wire = masked if secure else groups_wire_spec(expected, settings.compression)
        # An upload chunk is at most the chunk size announced at join, and a whole update at most
        # the run's groups serialized (plus room for names and headers): both checked before
        # anything is buffered.
        limits = limits or WireLimits(max_chunk_bytes=settings.chunk_size,
                                      max_payload_bytes=update_bytes_bound(wire, names))
        return UpdateSpec(spec, tuple(names), expected, template, masked, secure,
                          settings.compression, limits, raw_bytes(spec, names))

    def validate(self, payload: bytes, metrics: Mapping[str, float], num_local_steps: int,
                 local_steps: int, model: Groups) -> Update:
        """:meth:`OpenRound.validate` against this run: under secure aggregation each group's
        masked vector and its integer tensors, else the groups as ``compression`` codes them,
        decoded against ``model`` (the round's own)."""
        expected, codecs = ((self.masked, None) if self.secure
                            else (self.expected, self.compression))
        return OpenRound.validate(payload, metrics, num_local_steps, self.names, local_steps,
                                  expected, self.limits, codecs, model)

    def state_spec(self) -> dict[str, list[list[Any]]]:
        """The aggregated groups' spec as the checkpoint records it."""
        return {g: [[n, str(d), list(sh)] for n, (d, sh) in self.spec[g].items()]
                for g in self.names}
