"""The wire's tensor codec: model groups as protobuf messages, and back, checked (no gRPC here).

A tensor travels as ``(name, dtype, shape, raw little-endian bytes)`` (``fmlirl.v1.Tensor``),
never pickled; a *group* (``reward``, ``critic``, ``actor``: a state_dict) as ``fmlirl.v1.Group``;
the groups of one upload or one round as a serialized ``GroupSet`` (the payload that
:mod:`fmlirl.common.wire_chunks` cuts into chunks, sent as ``PayloadChunk`` messages:
:func:`chunk_payload`).

Everything that arrives is untrusted: decoding validates dtype, shape and byte count (and, for
model groups, names, shapes, dtypes and finiteness against what is expected) before allocating,
and every problem raises :class:`WireError` naming the tensor and what is wrong.
:class:`ParsedGroupSet` is what a reader of a payload needs of its message (names, sizes, the
decoded tensors) without handling a protobuf object itself.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from google.protobuf.message import DecodeError

from fmlirl.common.wire_chunks import ChunkLike, iter_chunks
from fmlirl.common.wire_limits import DEFAULT_CHUNK_SIZE, WireError, WireLimits, show
from fmlirl.proto.v1 import federation_pb2 as pb

DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "float64": torch.float64,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "int64": torch.int64,
    "int32": torch.int32,
    "int16": torch.int16,
    "int8": torch.int8,
    "uint8": torch.uint8,
    "bool": torch.bool,
}
"""The dtypes allowed on the wire, by their wire name."""

_DTYPE_NAMES: dict[torch.dtype, str] = {v: k for k, v in DTYPES.items()}

TensorSpec = tuple[str | torch.dtype, Sequence[int]]
"""What a tensor must look like: ``(dtype, shape)``; dtype as a wire name or a torch dtype."""

GroupsSpec = Mapping[str, Mapping[str, TensorSpec]]
"""What a set of groups must look like: ``group -> tensor name -> (dtype, shape)``."""


def _check_name(name: str, what: str, limits: WireLimits) -> None:
    if not name:
        raise WireError(f"{what} has an empty name")
    if len(name) > limits.max_name_length:
        raise WireError(f"{what} {show(name)}: name is {len(name)} characters, "
                        f"limit {limits.max_name_length}")


def dtype_name(dtype: str | torch.dtype) -> str:
    """The wire name of ``dtype``; raises :class:`WireError` for dtypes outside the allow-list."""
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise WireError(f"dtype {dtype!r} is not allowed (allowed: {', '.join(DTYPES)})")
        return dtype
    if dtype not in _DTYPE_NAMES:
        raise WireError(f"dtype {dtype} is not allowed (allowed: {', '.join(DTYPES)})")
    return _DTYPE_NAMES[dtype]


# ---------------------------------------------------------------------------------------------
# Tensors.

def encode_tensor(name: str, t: torch.Tensor) -> pb.Tensor:
    """``t`` as a ``Tensor`` message: wire dtype name, shape and little-endian raw bytes."""
    if not isinstance(t, torch.Tensor):
        raise WireError(f"tensor {show(name)}: expected a torch.Tensor, got {type(t).__name__}")
    if not name:
        raise WireError("cannot encode a tensor with an empty name")
    try:
        wire_dtype = dtype_name(t.dtype)
    except WireError as exc:
        raise WireError(f"tensor {show(name)}: {exc}") from None
    if t.layout != torch.strided or t.is_quantized or t.device.type == "meta":
        raise WireError(f"tensor {show(name)}: only dense tensors with data can be encoded "
                        f"(layout {t.layout}, device {t.device})")
    dense = t.detach().cpu().contiguous()
    raw = dense.reshape(-1).view(torch.uint8)
    itemsize = dense.element_size()
    if sys.byteorder == "big" and itemsize > 1:
        raw = raw.reshape(-1, itemsize).flip(1).reshape(-1)
    return pb.Tensor(name=name, dtype=wire_dtype, shape=list(dense.shape), data=raw.numpy().tobytes())


def _check_shape(shape: list[int], label: str, limits: WireLimits) -> int:
    """Validate a tensor's dimensions against ``limits``; return its element count."""
    if len(shape) > limits.max_ndim:
        raise WireError(f"{label}: {len(shape)} dimensions, limit {limits.max_ndim}")
    for i, d in enumerate(shape):
        if d < 0:
            raise WireError(f"{label}: dimension {i} is negative ({d}) in shape {shape}")
    span = 1
    for d in shape:
        span *= max(d, 1)
        if span > limits.max_tensor_elements:
            raise WireError(f"{label}: shape {shape} exceeds the limit of "
                            f"{limits.max_tensor_elements} elements")
    return 0 if 0 in shape else span


def _check_tensor_header(msg: pb.Tensor, label: str,
                         limits: WireLimits) -> tuple[torch.dtype, list[int], int, bytes]:
    """Validate dtype, shape and byte count of ``msg`` without allocating; return them and the data."""
    if msg.dtype not in DTYPES:
        raise WireError(f"{label}: dtype {show(msg.dtype)} is not allowed "
                        f"(allowed: {', '.join(DTYPES)})")
    dtype = DTYPES[msg.dtype]
    shape = list(msg.shape)
    numel = _check_shape(shape, label, limits)
    itemsize = dtype.itemsize
    data = msg.data
    if len(data) != numel * itemsize:
        raise WireError(f"{label}: data has {len(data)} bytes but shape {shape} of {msg.dtype} "
                        f"needs {numel * itemsize}")
    return dtype, shape, numel, data


def _decode_checked(data: bytes, dtype: torch.dtype, shape: list[int], numel: int) -> torch.Tensor:
    """Build the tensor from bytes whose size :func:`_check_tensor_header` has checked."""
    if numel == 0:
        return torch.empty(shape, dtype=dtype)
    # One copy into fresh, aligned, writable memory that the tensor owns.
    raw = torch.from_numpy(np.frombuffer(data, dtype=np.uint8).copy())
    itemsize = raw.numel() // numel
    if sys.byteorder == "big" and itemsize > 1:
        raw = raw.reshape(-1, itemsize).flip(1).reshape(-1).contiguous()
    return raw.view(dtype).reshape(shape)


def decode_tensor(msg: pb.Tensor, limits: WireLimits) -> torch.Tensor:
    """The CPU tensor carried by ``msg``; checks everything before allocating.

    Raises :class:`WireError` for an empty or overlong name, a dtype outside the allow-list, a
    negative dimension, too many dimensions or elements, or a byte count that does not match.
    """
    label = f"tensor {show(msg.name)}"
    _check_name(msg.name, "tensor", limits)
    dtype, shape, numel, data = _check_tensor_header(msg, label, limits)
    return _decode_checked(data, dtype, shape, numel)


_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def _check_finite(t: torch.Tensor, label: str) -> None:
    if not t.is_floating_point() or t.numel() == 0:
        return
    # numpy's isfinite is one vectorised pass; torch's (CPU, 2.13) is several kernels and about
    # 20 times slower, which made this check the largest part of the server's fold.
    finite = (np.isfinite(t.numpy()).all() if t.dtype in _NUMPY_FLOATS
              else torch.isfinite(t).all())
    if bool(finite):
        return
    n_nan = int(torch.isnan(t).sum())
    n_inf = int(torch.isinf(t).sum())
    raise WireError(f"{label}: {n_nan} NaN and {n_inf} Inf values")


# ---------------------------------------------------------------------------------------------
# Groups.

def encode_groups(groups: Mapping[str, Mapping[str, torch.Tensor]]) -> list[pb.Group]:
    """``group -> name -> tensor`` as ``Group`` messages, in the mapping's order."""
    out = []
    for gname, tensors in groups.items():
        if not gname:
            raise WireError("cannot encode a group with an empty name")
        out.append(pb.Group(name=gname, tensors=[encode_tensor(n, t) for n, t in tensors.items()]))
    return out


def group_spec(groups: Mapping[str, Mapping[str, torch.Tensor]]) -> dict[str, dict[str, TensorSpec]]:
    """The ``expected`` argument of :func:`decode_groups` that matches ``groups`` exactly."""
    return {g: {n: (dtype_name(t.dtype), tuple(t.shape)) for n, t in ts.items()}
            for g, ts in groups.items()}


_NUMPY_OF: dict[str, type[np.generic]] = {
    "float32": np.float32, "float64": np.float64, "float16": np.float16, "int64": np.int64,
    "int32": np.int32, "int16": np.int16, "int8": np.int8, "uint8": np.uint8, "bool": np.bool_}
"""The wire dtypes numpy reads directly (not bfloat16)."""


@dataclass(frozen=True)
class _Planned:
    """An expected tensor that passes ``limits``: what a message must carry to match it."""

    dtype: str
    shape: tuple[int, ...]
    numel: int
    nbytes: int
    numpy: type[np.generic] | None
    floating: bool
    source: object
    """The spec's own ``(dtype, shape)`` entry: a spec changed after its plan was made (an entry
    replaced) no longer matches, and its tensors take the checks."""


_PLANS: dict[tuple[int, WireLimits], tuple[GroupsSpec, dict[str, dict[str, _Planned]]]] = {}


def _plan(expected: GroupsSpec, limits: WireLimits) -> dict[str, dict[str, _Planned]]:
    """For each expected tensor that the limits allow, what matches it (cached per spec).

    A tensor message that matches its entry exactly passes every check of
    :func:`_check_tensor_header` and of the spec, so :func:`decode_groups` decodes it without
    them; anything else takes the checks, which name what is wrong."""
    key = (id(expected), limits)
    hit = _PLANS.get(key)
    if hit is not None and hit[0] is expected:
        return hit[1]
    plan: dict[str, dict[str, _Planned]] = {}
    for g, ts in expected.items():
        entries: dict[str, _Planned] = {}
        for n, (dt, shp) in ts.items():
            name = dtype_name(dt)
            shape = [int(d) for d in shp]
            try:
                _check_name(n, "tensor", limits)
                numel = _check_shape(shape, "tensor", limits)
            except WireError:
                continue  # the checks refuse it, with their message
            torch_dtype = DTYPES[name]
            entries[n] = _Planned(name, tuple(shape), numel, numel * torch_dtype.itemsize,
                                  _NUMPY_OF.get(name) if sys.byteorder == "little" else None,
                                  torch_dtype.is_floating_point, ts[n])
        plan[g] = entries
    if len(_PLANS) >= 16:
        _PLANS.clear()
    _PLANS[key] = (expected, plan)
    return plan


def decode_groups(msgs: Iterable[pb.Group], limits: WireLimits, expected: GroupsSpec | None = None,
                  *, require_finite: bool = True) -> dict[str, dict[str, torch.Tensor]]:
    """``Group`` messages back to ``group -> name -> tensor``.

    Always rejects empty, overlong or duplicate names and anything over ``limits``. With
    ``expected``, also rejects unknown or missing groups, missing or extra tensors, and wrong
    dtypes or shapes, all before allocating, and returns each group's tensors in the order of
    ``expected``. With ``require_finite`` (the default), rejects NaN and Inf in floating tensors.
    """
    out: dict[str, dict[str, torch.Tensor]] = {}
    n_tensors = 0
    n_elements = 0
    plan = _plan(expected, limits) if expected is not None else None
    for gmsg in msgs:
        gname = gmsg.name
        _check_name(gname, "group", limits)
        glabel = f"group {show(gname)}"
        if gname in out:
            raise WireError(f"{glabel} appears twice")
        if len(out) >= limits.max_groups:
            raise WireError(f"more than {limits.max_groups} groups")
        want: Mapping[str, TensorSpec] | None = None
        if expected is not None:
            if gname not in expected:
                raise WireError(f"unknown {glabel} (expected: {', '.join(sorted(expected))})")
            want = expected[gname]
        decoded: dict[str, torch.Tensor] = {}
        out[gname] = decoded
        planned = plan.get(gname, {}) if plan is not None else {}
        for tmsg in gmsg.tensors:
            n_tensors += 1
            if n_tensors > limits.max_tensors:
                raise WireError(f"more than {limits.max_tensors} tensors")
            # The common case, a tensor exactly as expected, with no per-field checks: one copy
            # of its bytes, typed, and one finiteness pass (the server decodes every update).
            tname = tmsg.name
            p = planned.get(tname)
            if (p is not None and p.numpy is not None and p.numel > 0 and tname not in decoded
                    and want is not None and want.get(tname) is p.source
                    and tmsg.dtype == p.dtype and tuple(tmsg.shape) == p.shape):
                data = tmsg.data
                if len(data) == p.nbytes:
                    n_elements += p.numel
                    if n_elements > limits.max_total_elements:
                        raise WireError(f"more than {limits.max_total_elements} elements in all "
                                        "groups")
                    arr = np.frombuffer(data, dtype=p.numpy).copy()
                    if require_finite and p.floating and not np.isfinite(arr).all():
                        _check_finite(torch.from_numpy(arr), f"{glabel}, tensor {show(tname)}")
                    decoded[tname] = torch.from_numpy(arr).reshape(p.shape)
                    continue
            _check_name(tmsg.name, f"{glabel}: tensor", limits)
            label = f"{glabel}, tensor {show(tmsg.name)}"
            if tmsg.name in decoded:
                raise WireError(f"{label} appears twice")
            if want is not None and tmsg.name not in want:
                raise WireError(f"{label} is not expected (expected: {', '.join(sorted(want))})")
            dtype, shape, numel, data = _check_tensor_header(tmsg, label, limits)
            if want is not None:
                want_dtype, want_shape = want[tmsg.name]
                if tmsg.dtype != dtype_name(want_dtype):
                    raise WireError(f"{label}: dtype {tmsg.dtype}, expected {dtype_name(want_dtype)}")
                if shape != list(want_shape):
                    raise WireError(f"{label}: shape {shape}, expected {list(want_shape)}")
            n_elements += numel
            if n_elements > limits.max_total_elements:
                raise WireError(f"more than {limits.max_total_elements} elements in all groups")
            t = _decode_checked(data, dtype, shape, numel)
            if require_finite:
                _check_finite(t, label)
            decoded[tmsg.name] = t
        if want is not None:
            missing = sorted(set(want) - set(decoded))
            if missing:
                raise WireError(f"{glabel} lacks tensors: {', '.join(missing)}")
            # In the spec's order, whatever order the peer sent: consumers (RunningMean) may
            # rely on it.
            out[gname] = {n: decoded[n] for n in want}
    if expected is not None:
        missing_groups = sorted(set(expected) - set(out))
        if missing_groups:
            raise WireError(f"missing groups: {', '.join(missing_groups)}")
    return out


def serialize_groups(groups: Mapping[str, Mapping[str, torch.Tensor]]) -> bytes:
    """The payload bytes of ``groups``: a serialized ``GroupSet`` (deterministic).

    Protobuf caps one message at 2 GiB, so this is the ceiling of one payload.
    """
    return pb.GroupSet(groups=encode_groups(groups)).SerializeToString(deterministic=True)


def deserialize_groups(payload: bytes, limits: WireLimits, expected: GroupsSpec | None = None,
                       *, require_finite: bool = True) -> dict[str, dict[str, torch.Tensor]]:
    """Inverse of :func:`serialize_groups`, with the checks of :func:`decode_groups`."""
    if len(payload) > limits.max_payload_bytes:
        raise WireError(f"payload of {len(payload)} bytes exceeds the limit of "
                        f"{limits.max_payload_bytes}")
    try:
        msg = pb.GroupSet.FromString(payload)
    except DecodeError as exc:
        raise WireError(f"payload is not a valid GroupSet: {exc}") from None
    return decode_groups(msg.groups, limits, expected, require_finite=require_finite)


# ---------------------------------------------------------------------------------------------
# Reading a serialized message without re-encoding it.

def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def field_sizes(message: bytes, number: int) -> list[int]:
    """The encoded sizes of the length-delimited fields ``number`` at the top level of a
    serialized message, in order: for a repeated sub-message, each element's ``ByteSize()``
    as it arrived, without re-encoding the message (upb's ``ByteSize`` serializes it: for a
    model-sized update a copy of the model each call). ``message`` must be one that parsed;
    raises :class:`WireError` otherwise."""
    sizes: list[int] = []
    i, end = 0, len(message)
    try:
        while i < end:
            tag, i = _varint(message, i)
            wire = tag & 7
            if wire == 0:
                _, i = _varint(message, i)
            elif wire == 1:
                i += 8
            elif wire == 5:
                i += 4
            elif wire == 2:
                n, i = _varint(message, i)
                if tag >> 3 == number:
                    sizes.append(n)
                i += n
            else:
                raise WireError(f"wire type {wire} at byte {i}")
    except IndexError:
        raise WireError("message ends inside a field") from None
    if i != end:
        raise WireError("message ends inside a field")
    return sizes


class ParsedGroupSet:
    """A payload parsed as a ``GroupSet`` but not decoded: its group names, each group's size as
    it arrived and its tensors' names, and :meth:`decode` (the checks of :func:`decode_groups`).
    Raises :class:`WireError` with protobuf's reason when the bytes are not a ``GroupSet``."""

    def __init__(self, payload: bytes) -> None:
        try:
            self._msg = pb.GroupSet.FromString(payload)
        except DecodeError as exc:
            raise WireError(str(exc)) from None
        self._payload = payload

    @property
    def names(self) -> list[str]:
        """The groups' names, in the order received."""
        return [g.name for g in self._msg.groups]

    def tensor_names(self) -> dict[str, list[str]]:
        """Each group's tensor names in the order received."""
        return {gm.name: [t.name for t in gm.tensors] for gm in self._msg.groups}

    def group_bytes(self) -> dict[str, int]:
        """Each group's serialized size as it arrived (what ``ByteSize`` gives, read from the
        payload without re-encoding it)."""
        groups = self._msg.groups
        try:
            sizes = field_sizes(self._payload, pb.GroupSet.GROUPS_FIELD_NUMBER)
        except WireError:
            sizes = []
        if len(sizes) != len(groups):
            sizes = [gm.ByteSize() for gm in groups]
        return {gm.name: n for gm, n in zip(groups, sizes, strict=True)}

    def decode(self, limits: WireLimits, expected: GroupsSpec | None = None, *,
               require_finite: bool = True) -> dict[str, dict[str, torch.Tensor]]:
        """The groups as tensors, with the checks of :func:`decode_groups`."""
        return decode_groups(self._msg.groups, limits, expected, require_finite=require_finite)


# ---------------------------------------------------------------------------------------------
# Chunks as messages.

def chunk_message(chunk: ChunkLike) -> pb.PayloadChunk:
    """``chunk`` as a ``PayloadChunk`` message."""
    return pb.PayloadChunk(index=chunk.index, total=chunk.total, total_size=chunk.total_size,
                           sha256=chunk.sha256, data=chunk.data)


def chunk_payload(payload: bytes, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[pb.PayloadChunk]:
    """Cut ``payload`` into ``PayloadChunk`` messages of at most ``chunk_size`` bytes
    (:func:`~fmlirl.common.wire_chunks.cut_payload`'s chunks, as messages)."""
    return [chunk_message(c) for c in iter_chunks(payload, chunk_size)]


def chunk_groups(groups: Mapping[str, Mapping[str, torch.Tensor]],
                 chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[pb.PayloadChunk]:
    """:func:`serialize_groups` then :func:`chunk_payload`."""
    return chunk_payload(serialize_groups(groups), chunk_size)
