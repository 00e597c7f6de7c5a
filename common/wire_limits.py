"""The wire protocol's version, the bounds on what a peer may make us decode or buffer, and the
error every malformed, oversized or unexpected message raises: what the tensor codec
(:mod:`fmlirl.common.wire_tensors`) and the chunking (:mod:`fmlirl.common.wire_chunks`) share.
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_VERSION = 1
"""Version of the wire protocol; sent in ``JoinRequest.protocol_version``."""

DEFAULT_CHUNK_SIZE = 1 << 20
"""Bytes per payload chunk (1 MiB)."""

_NAME_IN_ERRORS = 80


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
