"""structlog, configured by the entry points: JSON lines when not on a terminal, console for people.

``fml-server``, ``fml-client`` and ``fml`` call :func:`configure_logging` with their
``--log-level`` before anything logs; :func:`get_logger` only hands out a logger (structlog binds
it to the configuration at its first event), so importing a module never fixes the level.
"""

from __future__ import annotations

import logging
import sys

import structlog


class _Stderr:
    """``sys.stderr`` as it is at each write: a daemon or a test harness may replace it after
    logging is configured (a file bound at configure time could be closed by then)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def configure_logging(level: str = "info", json: bool | None = None) -> None:
    """Configure structlog for this process (again, if called again)."""
    if json is None:
        json = not sys.stderr.isatty()
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer() if json else structlog.dev.ConsoleRenderer())
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(
            logging.getLevelNamesMapping()[level.upper()]),
        logger_factory=structlog.PrintLoggerFactory(file=_Stderr()),  # type: ignore[arg-type]
        cache_logger_on_first_use=True,
    )


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    """A logger named ``name``, configured as the process is when it first logs."""
    logger: structlog.typing.FilteringBoundLogger = structlog.get_logger(name)
    return logger
