"""SIGTERM handled as Ctrl-C is.

``docker stop``, Kubernetes and systemd stop a process with SIGTERM, and Python's default for it
is to die at once: a client would not Leave (the server would wait for it until the round's
deadline) and a server would not write its last status page and curve. :func:`stop_on_sigterm`
turns SIGTERM into :class:`Terminated`, a ``KeyboardInterrupt``, so every path that ends a run
cleanly on Ctrl-C ends it the same way on SIGTERM; the exit status is 143 (128 + 15), as a
process killed by SIGTERM reports, where Ctrl-C's is 130.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (raised in the main thread, where Python runs signal handlers)."""


def stop_on_sigterm() -> None:
    """From now on SIGTERM raises :class:`Terminated` once; a second SIGTERM during the clean-up
    is ignored, so the clean-up finishes (SIGKILL still ends the process)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated

    signal.signal(signal.SIGTERM, handler)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """:func:`stop_on_sigterm` for a block, the previous SIGTERM handler restored after it (for
    a command that also runs inside another program, as ``fml demo`` does in the tests)."""
    previous = signal.getsignal(signal.SIGTERM)
    stop_on_sigterm()
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def exit_status(e: KeyboardInterrupt) -> int:
    """143 for SIGTERM, 130 for Ctrl-C."""
    return 128 + signal.SIGTERM if isinstance(e, Terminated) else 130


def stopped_by(e: KeyboardInterrupt) -> str:
    """The word a one-line exit message uses: 'terminated (SIGTERM)' or 'interrupted'."""
    return "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
