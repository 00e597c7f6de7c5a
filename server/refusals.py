"""Why the coordinator refuses a request: a :class:`Code` (the name of the gRPC status the
servicer answers with) and the reason, in :class:`RefusedError`."""

from __future__ import annotations

from enum import StrEnum


class Code(StrEnum):
    """Why a request was refused; the names of the gRPC status codes used."""

    INVALID_ARGUMENT = "INVALID_ARGUMENT"
    FAILED_PRECONDITION = "FAILED_PRECONDITION"
    NOT_FOUND = "NOT_FOUND"
    RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"
    """The server is at a bound (uploads buffered at once); the caller retries later."""


class RefusedError(Exception):
    """A request the coordinator will not carry out; nothing was changed."""

    def __init__(self, code: Code, message: str) -> None:
        super().__init__(message)
        self.code = code
