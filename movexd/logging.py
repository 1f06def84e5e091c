"""Structured logs (not telemetry): one event per line with key=value fields, via structlog.

Lines go to stdout; under systemd, stdout is the journal, so no journald binding is needed.
Never log from the control tick itself: log from the asyncio side or the telemetry writer.
"""

from __future__ import annotations

import logging
import sys
from typing import Any, TextIO

import structlog

__all__ = ["configure", "get_logger"]

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR, "critical": logging.CRITICAL}


def configure(level: str | int = "info", *, stream: TextIO | None = None,
              timestamps: bool | None = None) -> None:
    """Configure structlog (and stdlib logging, for libraries) to write key=value lines.

    ``level`` is a name (debug/info/warning/error/critical) or a ``logging`` constant.
    ``timestamps`` defaults to on unless running under journald (``$JOURNAL_STREAM``), which
    stamps lines itself.
    """
    if isinstance(level, str):
        try:
            numeric = _LEVELS[level.lower()]
        except KeyError:
            raise ValueError(f"log level {level!r} is not one of {', '.join(_LEVELS)}") from None
    else:
        numeric = int(level)
    out = stream if stream is not None else sys.stdout
    if timestamps is None:
        import os
        timestamps = "JOURNAL_STREAM" not in os.environ

    processors: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
    ]
    if timestamps:
        processors.append(structlog.processors.TimeStamper(fmt="iso", utc=True))
    processors += [
        structlog.processors.format_exc_info,
        _one_line,
        structlog.processors.KeyValueRenderer(
            key_order=["timestamp", "level", "event"], drop_missing=True, sort_keys=False),
    ]
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )
    # Libraries (python-can, asyncio) log through stdlib: route them to the same stream.
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_movexd", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(out)
    handler._movexd = True  # type: ignore[attr-defined]
    handler.setFormatter(logging.Formatter("level=%(levelname)s logger=%(name)s event=%(message)r"))
    root.addHandler(handler)
    root.setLevel(numeric)


def _one_line(_logger: Any, _name: str, event: dict[str, Any]) -> dict[str, Any]:
    # A multi-line value (a traceback) would split one event across journal entries.
    for key, value in event.items():
        if isinstance(value, str) and "\n" in value:
            event[key] = value.replace("\n", "\\n")
    return event


def get_logger(name: str | None = None, **fields: Any) -> Any:
    log = structlog.get_logger()
    if name:
        log = log.bind(logger=name)
    return log.bind(**fields) if fields else log
