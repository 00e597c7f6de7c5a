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

The parts live apart: the protocol's version, limits and error in
:mod:`fmlirl.common.wire_limits`, the tensor codec (protobuf messages) in
:mod:`fmlirl.common.wire_tensors`, the chunking on bytes in :mod:`fmlirl.common.wire_chunks`;
this module is one place to import any of them from.
"""

from __future__ import annotations

from fmlirl.common.wire_chunks import Chunk, ChunkLike, Reassembler, cut_payload, iter_chunks
from fmlirl.common.wire_limits import (
    DEFAULT_CHUNK_SIZE,
    PROTOCOL_VERSION,
    WireError,
    WireLimits,
    show,
)
from fmlirl.common.wire_tensors import (
    DTYPES,
    GroupsSpec,
    ParsedGroupSet,
    TensorSpec,
    chunk_groups,
    chunk_message,
    chunk_payload,
    decode_groups,
    decode_tensor,
    deserialize_groups,
    dtype_name,
    encode_groups,
    encode_tensor,
    field_sizes,
    group_spec,
    serialize_groups,
)

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "DTYPES",
    "PROTOCOL_VERSION",
    "Chunk",
    "ChunkLike",
    "GroupsSpec",
    "ParsedGroupSet",
    "Reassembler",
    "TensorSpec",
    "WireError",
    "WireLimits",
    "chunk_groups",
    "chunk_message",
    "chunk_payload",
    "cut_payload",
    "decode_groups",
    "decode_tensor",
    "deserialize_groups",
    "dtype_name",
    "encode_groups",
    "encode_tensor",
    "field_sizes",
    "group_spec",
    "iter_chunks",
    "serialize_groups",
    "show",
]
