"""Wire encoding of model groups for the networked federation: no gRPC here, only messages.

A tensor travels as ``(name, dtype, shape, raw little-endian bytes)`` (``fmlirl.v1.Tensor``),
never pickled; a *group* (``reward``, ``critic``, ``actor``: a state_dict) as ``fmlirl.v1.Group``.
The groups of one upload or one round are serialized as a ``GroupSet`` and cut into
``PayloadChunk``s of at most ``chunk_size`` bytes, each repeating the payload's chunk count, byte
size and SHA-256, so a payload larger than the gRPC message limit still travels; a
:class:`Reassembler` puts them back together, checking every declared size against
:class:`WireLimits` before it buffers anything.

Everything that arrives is untrusted: decoding validates dtype, shape and byte count (and, for
model groups, names, shapes, dtypes and finiteness against what is expected) before allocating,
and every problem raises :class:`WireError` naming the tensor and what is wrong.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from google.protobuf.message import DecodeError

from fmlirl.proto.v1 import federation_pb2 as pb

PROTOCOL_VERSION = 1
"""Version of the wire protocol; sent in ``JoinRequest.protocol_version``."""

DEFAULT_CHUNK_SIZE = 1 << 20
"""Bytes per payload chunk (1 MiB)."""

_SHA256_BYTES = 32
_MAX_UINT32 = (1 << 32) - 1
_NAME_IN_ERRORS = 80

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


class WireError(ValueError):
    """A message on the wire is malformed, too large or not what was expected."""


@dataclass(frozen=True)
class WireLimits:
    """Upper bounds on what a peer may make us decode or buffer; pass them explicitly.

    The defaults suit the IRL models of this project (a few MB per round) with wide margins.
    """

    max_tensor_elements: int = 1 << 28
    """Elements in one tensor (with zero dims counted as 1, so even empty shapes stay sane)."""
    max_total_elements: int = 1 << 29
    """Elements in all tensors of one decode_groups call."""
    max_ndim: int = 32
    max_tensors: int = 4096
    """Tensors in all groups of one payload."""
    max_groups: int = 64
    max_name_length: int = 256
    max_payload_bytes: int = 1 << 30
    """Declared size of a chunked payload; checked before anything is buffered."""
    max_chunk_bytes: int = 4 * DEFAULT_CHUNK_SIZE
    """Bytes in one chunk."""
    max_chunks: int = 1 << 20

    def __post_init__(self) -> None:
        for field, value in vars(self).items():
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"WireLimits.{field} must be a positive int, got {value!r}")


def show(name: str) -> str:
    """A name quoted for an error message, cut short if a peer sent something huge."""
    return repr(name if len(name) <= _NAME_IN_ERRORS else name[:_NAME_IN_ERRORS] + "...")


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
# Chunking.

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


def chunk_payload(payload: bytes, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[pb.PayloadChunk]:
    """Cut ``payload`` into ``PayloadChunk``s of at most ``chunk_size`` bytes.

    Every chunk carries its index, the chunk count, the payload's size and its SHA-256. An empty
    payload is one empty chunk.
    """
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    size = len(payload)
    total = max(1, -(-size // chunk_size))
    if total > _MAX_UINT32:
        raise WireError(f"payload of {size} bytes needs {total} chunks of {chunk_size} bytes")
    digest = hashlib.sha256(payload).digest()
    view = memoryview(payload)
    return [pb.PayloadChunk(index=i, total=total, total_size=size, sha256=digest,
                            data=bytes(view[i * chunk_size:(i + 1) * chunk_size]))
            for i in range(total)]


def chunk_groups(groups: Mapping[str, Mapping[str, torch.Tensor]],
                 chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[pb.PayloadChunk]:
    """:func:`serialize_groups` then :func:`chunk_payload`."""
    return chunk_payload(serialize_groups(groups), chunk_size)


class Reassembler:
    """Puts the chunks of one payload back together, in order, within ``limits``.

    The first chunk (index 0) fixes the payload's chunk count, size and digest, which are
    checked against the limits before anything is buffered; every later chunk must repeat them.
    A chunk with an index already taken is a retry and is ignored (the digest of the whole
    guards its content); an index beyond the next expected one is an error. A chunk that is
    rejected leaves the state as it was, so the sender can send the right one; a digest
    mismatch at the end resets it to expect chunk 0 again. Not thread-safe: one per upload,
    guarded by the caller.
    """

    def __init__(self, limits: WireLimits) -> None:
        self._limits = limits
        self.reset()

    def reset(self) -> None:
        """Forget everything received."""
        self._total: int | None = None
        self._total_size = 0
        self._digest = b""
        self._parts: list[bytes] = []
        self._received = 0

    @property
    def next_index(self) -> int:
        """The index of the chunk expected next (equal to the total once complete)."""
        return len(self._parts)

    @property
    def received_bytes(self) -> int:
        """Bytes buffered so far."""
        return self._received

    @property
    def complete(self) -> bool:
        """Whether every chunk has arrived and the digest matched."""
        return self._total is not None and len(self._parts) == self._total

    def _check_header(self, chunk: pb.PayloadChunk) -> None:
        lim = self._limits
        if self._total is None:
            if chunk.index != 0:
                raise WireError(f"chunk {chunk.index} arrived first; expected chunk 0")
            total, size = chunk.total, chunk.total_size
            if size > lim.max_payload_bytes:
                raise WireError(f"declared payload size {size} exceeds the limit of "
                                f"{lim.max_payload_bytes} bytes")
            if total < 1 or total > lim.max_chunks:
                raise WireError(f"declared chunk count {total} is outside 1..{lim.max_chunks}")
            if total > max(size, 1):
                raise WireError(f"{total} chunks cannot hold {size} bytes without empty chunks")
            if total * lim.max_chunk_bytes < size:
                raise WireError(f"{total} chunks of at most {lim.max_chunk_bytes} bytes cannot "
                                f"hold {size} bytes")
            if len(chunk.sha256) != _SHA256_BYTES:
                raise WireError(f"digest has {len(chunk.sha256)} bytes, expected {_SHA256_BYTES}")
            return
        got = (chunk.total, chunk.total_size, chunk.sha256)
        if got != (self._total, self._total_size, self._digest):
            raise WireError(f"chunk {chunk.index} declares {chunk.total} chunks, {chunk.total_size} "
                            f"bytes, digest {chunk.sha256.hex()[:16]}...; chunk 0 declared "
                            f"{self._total} chunks, {self._total_size} bytes, digest "
                            f"{self._digest.hex()[:16]}...")

    def add(self, chunk: pb.PayloadChunk) -> bool:
        """Take one chunk; return whether the payload is now complete."""
        self._check_header(chunk)
        total = chunk.total
        index = chunk.index
        if index >= total:
            raise WireError(f"chunk index {index} is not below the chunk count {total}")
        if index < len(self._parts):
            return self.complete  # a retried chunk
        if index > len(self._parts):
            raise WireError(f"chunk {index} arrived out of order; expected chunk {len(self._parts)}")
        size = chunk.total_size
        data = chunk.data  # each access copies the bytes out of the message: once
        n = len(data)
        if n > self._limits.max_chunk_bytes:
            raise WireError(f"chunk {index} has {n} bytes, limit {self._limits.max_chunk_bytes}")
        if n == 0 and size > 0:
            raise WireError(f"chunk {index} is empty")
        if self._received + n > size:
            raise WireError(f"chunk {index} overflows the declared payload size of {size} bytes")
        last = index == total - 1
        if last and self._received + n != size:
            raise WireError(f"the last chunk leaves the payload at {self._received + n} bytes; "
                            f"declared {size}")
        if self._total is None:
            self._total, self._total_size, self._digest = total, size, chunk.sha256
        self._parts.append(data)
        self._received += n
        if last:
            digest = hashlib.sha256()
            for part in self._parts:
                digest.update(part)
            if digest.digest() != self._digest:
                self.reset()
                raise WireError("payload digest mismatch: the reassembled bytes are not the ones sent")
        return self.complete

    def result(self) -> bytes:
        """The whole payload; raises :class:`WireError` while incomplete."""
        if not self.complete:
            raise WireError(f"payload incomplete: {self.next_index} of {self._total or '?'} chunks")
        return b"".join(self._parts)
