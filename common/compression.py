"""Update compression, per group: what a client's update looks like on the wire, and back.

A codec turns one group (a state_dict) into the tensors that travel and back again:

- ``none``: the tensors themselves (the default);
- ``float16``: every floating tensor as float16 (2 bytes an element);
- ``int8``: every floating tensor as int8 with one scale per tensor, ``x ~ q * s`` with
  ``s = max|x| / 127`` and ``q = round(x / s)`` in [-127, 127] (1 byte an element; the group's
  scales travel as one float32 tensor, :data:`SCALES`, in the order of the floating tensors).

What is coded is the update's *delta* from the round's global model when there is one (every
round after the first: the client started the round from it and the server holds it), else, in
the first round, the parameters themselves: a delta is small, so the same bits resolve it far
more finely. Integer and bool tensors travel unchanged. Decoding adds the delta back to the
same reference in the same dtype, so the client (which also knows what it sent), the server
and the in-process simulation, which all call :func:`decode_group`, hold the same bits.

Everything decoded is untrusted: :func:`decode_group` checks the scales (finite, >= 0, one per
floating tensor) and the reconstructed tensors' finiteness, and raises :class:`CodecError`
naming the group and tensor. The shapes and dtypes a peer must send come from
:func:`wire_spec`, which the server hands to :func:`fmlirl.common.wire.decode_groups` like any
spec. No protobuf here: the learning core (the in-process simulation) uses this module too.

Only what clients send is compressed (the server's broadcast of the global model stays exact):
see docs/communication.md.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

Codec = Literal["none", "float16", "int8"]
"""How one group's update is coded on the wire."""

SCALES = "#int8-scales"
"""The name of the int8 codec's scales tensor (a name no state_dict key can have: module paths
have no ``#``)."""

INT8_MAX = 127
_FLOATS: dict[str, torch.dtype] = {"float16": torch.float16, "bfloat16": torch.bfloat16,
                                   "float32": torch.float32, "float64": torch.float64}
_NAME_IN_ERRORS = 80

Group = dict[str, torch.Tensor]
TensorSpec = tuple[str | torch.dtype, Sequence[int]]
"""``(dtype, shape)``, dtype as a wire name or a torch dtype (as in :mod:`fmlirl.common.wire`)."""


class CodecError(ValueError):
    """An update cannot be coded, or a coded update does not decode to finite values."""


def show(name: str) -> str:
    """A name quoted for an error message, cut short if a peer sent something huge."""
    return repr(name if len(name) <= _NAME_IN_ERRORS else name[:_NAME_IN_ERRORS] + "...")


class CompressionConfig(BaseModel):
    """The codec of each group's update (``none``: sent as is)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    reward: Codec = Field("none", description="codec of the reward group's updates: none | "
                          "float16 | int8 (per-tensor scale)")
    critic: Codec = Field("none", description="codec of the critic group's updates: none | "
                          "float16 | int8 (per-tensor scale)")
    actor: Codec = Field("none", description="codec of the actor group's updates: none | "
                         "float16 | int8 (per-tensor scale)")

    def codec(self, group: str) -> Codec:
        """The codec of ``group`` (groups without a field of their own are sent as is)."""
        codecs: dict[str, Codec] = {"reward": self.reward, "critic": self.critic,
                                    "actor": self.actor}
        return codecs.get(group, "none")

    def active(self) -> bool:
        """Whether any group is compressed."""
        return any(c != "none" for c in (self.reward, self.critic, self.actor))


def _is_float(dtype: str | torch.dtype) -> bool:
    if isinstance(dtype, str):
        return dtype in _FLOATS
    return dtype.is_floating_point


def wire_spec(spec: Mapping[str, TensorSpec], codec: Codec) -> dict[str, TensorSpec]:
    """What a group of ``spec`` looks like on the wire under ``codec``: tensor name ->
    (dtype, shape), the int8 codec's scales last."""
    if codec == "none":
        return dict(spec)
    out: dict[str, TensorSpec] = {}
    n_float = 0
    for name, (dtype, shape) in spec.items():
        if _is_float(dtype):
            out[name] = (codec, tuple(shape))
            n_float += 1
        else:
            out[name] = (dtype, tuple(shape))
    if codec == "int8" and n_float:
        out[SCALES] = ("float32", (n_float,))
    return out


def groups_wire_spec(spec: Mapping[str, Mapping[str, TensorSpec]],
                     config: CompressionConfig) -> dict[str, dict[str, TensorSpec]]:
    """:func:`wire_spec` of every group, each under its codec."""
    return {g: wire_spec(ts, config.codec(g)) for g, ts in spec.items()}


def _delta(name: str, t: torch.Tensor, reference: Mapping[str, torch.Tensor] | None) -> torch.Tensor:
    t = t.detach()
    if reference is None:
        return t
    ref = reference.get(name)
    if ref is None or ref.shape != t.shape or ref.dtype != t.dtype:
        raise CodecError(f"tensor {show(name)}: the reference model has "
                        f"{'no such tensor' if ref is None else f'{ref.dtype}{tuple(ref.shape)}'}, "
                        f"the update {t.dtype}{tuple(t.shape)}")
    return t - ref.detach()


def encode_group(group: Mapping[str, torch.Tensor], codec: Codec,
                 reference: Mapping[str, torch.Tensor] | None = None) -> Group:
    """``group`` as the tensors that travel under ``codec``: floating tensors as their delta
    from ``reference`` (the round's global model; None: the values themselves), coded.

    Raises :class:`CodecError` when a float16 delta is beyond float16's range (it would arrive as
    Inf and be refused) or a value is not finite.
    """
    if codec == "none":
        return dict(group)
    out: Group = {}
    scales: list[float] = []
    for name, t in group.items():
        if not t.is_floating_point():
            out[name] = t
            continue
        d = _delta(name, t, reference)
        if not bool(torch.isfinite(d).all()):
            raise CodecError(f"tensor {show(name)}: non-finite values cannot be coded")
        if codec == "float16":
            h = d.to(torch.float16)
            if not bool(torch.isfinite(h).all()):
                raise CodecError(f"tensor {show(name)}: |delta| up to {float(d.abs().max()):.4g} "
                                f"is beyond float16's range ({torch.finfo(torch.float16).max:g})")
            out[name] = h
        else:
            peak = float(d.abs().max()) if d.numel() else 0.0
            scale = torch.tensor(peak / INT8_MAX, dtype=torch.float32)
            s = scale.to(d.dtype)
            q = (torch.round(d / s) if peak > 0 else torch.zeros_like(d))
            out[name] = q.clamp(-INT8_MAX, INT8_MAX).to(torch.int8)
            scales.append(float(scale))
    if codec == "int8" and scales:
        out[SCALES] = torch.tensor(scales, dtype=torch.float32)
    return out


def decode_group(wire: Mapping[str, torch.Tensor], codec: Codec,
                 spec: Mapping[str, TensorSpec],
                 reference: Mapping[str, torch.Tensor] | None = None,
                 label: str = "group") -> Group:
    """The group coded by :func:`encode_group`, in ``spec``'s dtypes and order.

    ``wire`` must already match :func:`wire_spec` (``decode_groups`` checks names, dtypes and
    shapes); this checks the scales and that every reconstructed tensor is finite, raising
    :class:`CodecError` naming ``label`` and the tensor.
    """
    if codec == "none":
        return {n: wire[n] for n in spec}
    scales: torch.Tensor | None = None
    if codec == "int8" and SCALES in wire:
        scales = wire[SCALES]
        if not bool(torch.isfinite(scales).all()) or bool((scales < 0).any()):
            raise CodecError(f"{label}: the int8 scales must be finite and >= 0")
    out: Group = {}
    k = 0
    for name, (dtype, _) in spec.items():
        w = wire[name]
        if not _is_float(dtype):
            out[name] = w
            continue
        target = _FLOATS[dtype] if isinstance(dtype, str) else dtype
        if codec == "float16":
            d = w.to(target)
        else:
            if scales is None or k >= scales.numel():
                raise CodecError(f"{label}: no int8 scale for tensor {show(name)}")
            d = w.to(target) * scales[k].to(target)
            k += 1
        if reference is not None:
            d = d + reference[name].detach().to(target)
        if not bool(torch.isfinite(d).all()):
            raise CodecError(f"{label}, tensor {show(name)}: the decoded values are not all finite")
        out[name] = d
    return out


def roundtrip(group: Mapping[str, torch.Tensor], codec: Codec,
              reference: Mapping[str, torch.Tensor] | None = None) -> Group:
    """What the server holds of ``group`` after it travelled under ``codec``: exactly the
    bits of a networked run (the in-process simulation aggregates these)."""
    if codec == "none":
        return dict(group)
    spec = {n: (t.dtype, tuple(t.shape)) for n, t in group.items()}
    return decode_group(encode_group(group, codec, reference), codec, spec, reference)


def roundtrip_groups(groups: Mapping[str, Mapping[str, torch.Tensor]], config: CompressionConfig,
                     reference: Mapping[str, Mapping[str, torch.Tensor]] | None = None) -> dict[str, Group]:
    """:func:`roundtrip` of every group under its codec; ``reference``: the round's global
    model (None or empty in the first round)."""
    return {g: roundtrip(ts, config.codec(g), reference.get(g) if reference else None)
            for g, ts in groups.items()}


def encode_groups_for_wire(groups: Mapping[str, Mapping[str, torch.Tensor]],
                           config: CompressionConfig,
                           reference: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
                           ) -> dict[str, Group]:
    """:func:`encode_group` of every group under its codec."""
    return {g: encode_group(ts, config.codec(g), reference.get(g) if reference else None)
            for g, ts in groups.items()}
