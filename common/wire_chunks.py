"""The wire's chunking: a payload cut into chunks of at most ``chunk_size`` bytes, and put back.

A payload larger than the gRPC message limit still travels: it is cut into chunks, each
repeating the payload's chunk count, byte size and SHA-256; a :class:`Reassembler` puts them back
together, checking every declared size against :class:`~fmlirl.common.wire_limits.WireLimits`
before it buffers anything. A chunk is plain fields (:class:`Chunk`, or anything with the same
attributes: a ``fmlirl.v1.PayloadChunk`` message is one), so this module imports no protobuf and
the server's upload assembly works on bytes; :func:`fmlirl.common.wire_tensors.chunk_payload`
makes the messages a client sends.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

from fmlirl.common.wire_limits import DEFAULT_CHUNK_SIZE, WireError, WireLimits

_SHA256_BYTES = 32
_MAX_UINT32 = (1 << 32) - 1


class ChunkLike(Protocol):
    """The fields of one chunk of a payload (:class:`Chunk`, or a ``PayloadChunk`` message)."""

    @property
    def index(self) -> int: ...
    @property
    def total(self) -> int: ...
    @property
    def total_size(self) -> int: ...
    @property
    def sha256(self) -> bytes: ...
    @property
    def data(self) -> bytes: ...


@dataclass(frozen=True, slots=True)
class Chunk:
    """One chunk of a payload as plain fields: its index, the chunk count, the payload's size
    and SHA-256, and its bytes (the fields of ``fmlirl.v1.PayloadChunk``)."""

    index: int = 0
    total: int = 0
    total_size: int = 0
    sha256: bytes = b""
    data: bytes = b""

    @staticmethod
    def of(chunk: ChunkLike) -> Chunk:
        """The fields of ``chunk`` (a message's bytes are copied out of it once, here)."""
        return Chunk(chunk.index, chunk.total, chunk.total_size, chunk.sha256, chunk.data)


def iter_chunks(payload: bytes, chunk_size: int = DEFAULT_CHUNK_SIZE) -> Iterator[Chunk]:
    """:func:`cut_payload`, one chunk at a time."""
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    size = len(payload)
    total = max(1, -(-size // chunk_size))
    if total > _MAX_UINT32:
        raise WireError(f"payload of {size} bytes needs {total} chunks of {chunk_size} bytes")
    digest = hashlib.sha256(payload).digest()
    view = memoryview(payload)
    for i in range(total):
        yield Chunk(i, total, size, digest, bytes(view[i * chunk_size:(i + 1) * chunk_size]))


def cut_payload(payload: bytes, chunk_size: int = DEFAULT_CHUNK_SIZE) -> list[Chunk]:
    """Cut ``payload`` into :class:`Chunk` objects of at most ``chunk_size`` bytes.

    Every chunk carries its index, the chunk count, the payload's size and its SHA-256. An empty
    payload is one empty chunk.
    """
    return list(iter_chunks(payload, chunk_size))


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

    def _check_header(self, chunk: ChunkLike) -> None:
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

    def add(self, chunk: ChunkLike) -> bool:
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
