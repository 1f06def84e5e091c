"""Structured logs (not telemetry): one event a line, via structlog, that journald understands.

Formats (``FORMATS``; ``log.format`` in the config, ``movexd --log-format``):

- ``console``: ``ts=2026-05-01T12:00:00.123Z level=error event=fault kind=stale_joint ...``,
  key=value pairs with plain values: a string is bare unless it holds a space, quote, ``=`` or
  bracket (then JSON-quoted), numbers are rounded to 6 significant digits, maps and lists are
  compact JSON, booleans and None are ``true``/``false``/``null``. Never a Python repr.
- ``json``: the same fields as one JSON object a line.

Every line carries ``ts``, the UTC time in ISO 8601 with milliseconds. Under systemd (the
output stream is the journal: ``$JOURNAL_STREAM`` names its device and inode) each line carries
its syslog priority, so ``journalctl -p err`` shows faults: through ``systemd.journal.send``
when that module is importable (with ``PRIORITY`` and the event as journal fields), otherwise as
an ``<N>`` prefix that journald strips and reads (``SyslogLevelPrefix=``, on by default).

Never log from the control tick itself: log from the asyncio side or the telemetry writer.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping, MutableMapping
from datetime import UTC, datetime
from enum import Enum
from pathlib import PurePath
from typing import Any, TextIO

import structlog

__all__ = ["configure", "get_logger", "FORMATS", "DEFAULT_FORMAT", "PRIORITIES", "plain_value",
           "render_console", "render_json", "utc_iso_ms", "under_journald", "print_error",
           "mark_uncaught_errors"]

FORMATS = ("console", "json")
DEFAULT_FORMAT = "console"
_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR, "critical": logging.CRITICAL}
# syslog(3) priorities, as journald stores them.
PRIORITIES = {"debug": 7, "info": 6, "warning": 4, "error": 3, "critical": 2}
_FIRST = ("ts", "level", "event", "logger")
_SIGNIFICANT = 6

# What a bare configure(level) keeps: the format chosen by the last call that named one.
_chosen: dict[str, str] = {}


def utc_iso_ms(ns: int) -> str:
    """UTC ISO 8601 with milliseconds and a Z, from ns since the epoch."""
    secs, rem = divmod(int(ns), 1_000_000_000)
    return datetime.fromtimestamp(secs, UTC).strftime("%Y-%m-%dT%H:%M:%S") + \
        f".{rem // 1_000_000:03d}Z"


def _round(v: float) -> float | str:
    if not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    r = float(f"{v:.{_SIGNIFICANT}g}") if abs(v) < 1e6 else round(v, 3)
    return r + 0.0  # -0.0 -> 0.0


def plain_value(v: Any) -> Any:
    """``v`` as plain JSON data: floats rounded, paths and enums as text, no reprs."""
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, float):
        return _round(v)
    if isinstance(v, Enum):
        return plain_value(v.value)
    if isinstance(v, PurePath):
        return str(v)
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    if isinstance(v, Mapping):
        return {str(k): plain_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, set, frozenset)):
        return [plain_value(x) for x in v]
    if isinstance(v, BaseException):
        return f"{type(v).__name__}: {v}"
    item = getattr(v, "item", None)  # numpy scalars
    if callable(item):
        try:
            return plain_value(item())
        except (TypeError, ValueError):
            pass
    return str(v)


def _bare(s: str) -> bool:
    return bool(s) and not any(c.isspace() or c in '"=\\[]{}' for c in s) and s.isprintable()


def _console_value(v: Any) -> str:
    v = plain_value(v)
    if isinstance(v, str):
        return v if _bare(v) else json.dumps(v, ensure_ascii=False)
    if isinstance(v, float):
        text = repr(v)
        return text[:-2] if text.endswith(".0") else text
    return json.dumps(v, ensure_ascii=False, separators=(",", ":"))


def _ordered(event: Mapping[str, Any]) -> list[tuple[str, Any]]:
    head = [(k, event[k]) for k in _FIRST if k in event]
    return head + [(k, v) for k, v in event.items() if k not in _FIRST]


def render_console(event: Mapping[str, Any]) -> str:
    return " ".join(f"{k}={_console_value(v)}" for k, v in _ordered(event))


def render_json(event: Mapping[str, Any]) -> str:
    return json.dumps({k: plain_value(v) for k, v in _ordered(event)}, ensure_ascii=False,
                      separators=(",", ":"))


def under_journald(stream: Any, environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` is the journal's stream socket (systemd.exec(5), $JOURNAL_STREAM)."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    dev, _, ino = value.partition(":")
    try:
        st = os.fstat(stream.fileno())
        return bool(dev and ino) and (st.st_dev, st.st_ino) == (int(dev), int(ino))
    except (AttributeError, OSError, ValueError):
        return False


def _journal_send() -> Callable[..., Any] | None:
    try:  # python3-systemd, optional: not a dependency of the daemon
        journal = importlib.import_module("systemd.journal")
    except ImportError:
        return None
    return getattr(journal, "send", None)


class _Sink:
    """Where rendered lines go: a stream (with ``<N>`` prefixes under journald) or the journal."""

    def __init__(self, stream: TextIO, prefix: bool, send: Callable[..., Any] | None) -> None:
        self.stream, self.prefix, self.send = stream, prefix, send

    def write(self, line: str, priority: int, event: Mapping[str, Any]) -> None:
        if self.send is not None:
            fields = {"PRIORITY": str(priority), "SYSLOG_IDENTIFIER": "movexd",
                      "MOVEXD_EVENT": str(event.get("event", ""))}
            if "logger" in event:
                fields["MOVEXD_LOGGER"] = str(event["logger"])
            self.send(line, **fields)
            return
        self.stream.write(f"<{priority}>{line}\n" if self.prefix else line + "\n")
        self.stream.flush()


class _Pipeline:
    """Stamp, render and write one event dict; shared by structlog and stdlib logging."""

    def __init__(self, fmt: str, sink: _Sink, clock: Callable[[], int]) -> None:
        self.render = render_json if fmt == "json" else render_console
        self.sink, self.clock = sink, clock

    def emit(self, event: MutableMapping[str, Any]) -> None:
        level = str(event.get("level", "info")).lower()
        event["level"] = level
        event["ts"] = utc_iso_ms(self.clock())
        self.sink.write(self.render(event), PRIORITIES.get(level, 6), event)

    def __call__(self, _logger: Any, _name: str,
                 event: MutableMapping[str, Any]) -> tuple[Any, ...]:
        self.emit(event)
        return (), {}


class _Silent:
    """structlog's logger once the pipeline has written the line itself."""

    def msg(self, *args: Any, **kwargs: Any) -> None:
        return None

    debug = info = warning = warn = error = critical = exception = fatal = log = msg


class _StdlibHandler(logging.Handler):
    """Library logs (python-can, asyncio) through the same pipeline."""

    _movexd = True

    def __init__(self, pipeline: _Pipeline) -> None:
        super().__init__()
        self.pipeline = pipeline

    def emit(self, record: logging.LogRecord) -> None:
        try:
            event: dict[str, Any] = {"event": record.getMessage(),
                                     "level": record.levelname.lower(), "logger": record.name}
            if record.exc_info:
                event["exception"] = logging.Formatter().formatException(record.exc_info)
            self.pipeline.emit(event)
        except Exception:  # noqa: BLE001 - logging must never take the daemon down
            self.handleError(record)


def configure(level: str | int = "info", *, fmt: str | None = None,
              stream: TextIO | None = None, journald: bool | None = None,
              journal_send: Callable[..., Any] | None = None,
              clock: Callable[[], int] = time.time_ns) -> None:
    """Configure structlog (and stdlib logging, for libraries) to write one line per event.

    ``level``: a name (debug/info/warning/error/critical) or a ``logging`` constant. ``fmt``:
    one of ``FORMATS``; None keeps the one chosen by an earlier call (else ``DEFAULT_FORMAT``).
    ``stream``: default stderr. ``journald``: None detects it from ``$JOURNAL_STREAM``; under
    it, lines go to ``journal_send`` (default ``systemd.journal.send`` if importable) or get
    ``<N>`` priority prefixes. ``clock``: ns since the epoch, for the ``ts`` field.
    """
    if isinstance(level, str):
        try:
            numeric = _LEVELS[level.lower()]
        except KeyError:
            raise ValueError(f"log level {level!r} is not one of {', '.join(_LEVELS)}") from None
    else:
        numeric = int(level)
    if fmt is not None:
        if fmt not in FORMATS:
            raise ValueError(f"log format {fmt!r} is not one of {', '.join(FORMATS)}")
        _chosen["fmt"] = fmt
    out = stream if stream is not None else sys.stderr
    if journald is None:
        journald = under_journald(out)
    send = (journal_send or _journal_send()) if journald else None
    pipeline = _Pipeline(_chosen.get("fmt", DEFAULT_FORMAT), _Sink(out, journald, send), clock)
    structlog.configure(
        processors=[structlog.contextvars.merge_contextvars, structlog.processors.add_log_level,
                    structlog.processors.format_exc_info, pipeline],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=lambda *_: _Silent(),
        cache_logger_on_first_use=False,
    )
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_movexd", False):
            root.removeHandler(h)
    root.addHandler(_StdlibHandler(pipeline))
    root.setLevel(numeric)


def print_error(text: str, stream: TextIO | None = None, *, priority: int = 3) -> None:
    """A message for a person on stderr (a bad config, a failed start). Under journald each
    of its lines is marked ``priority`` (err), so ``journalctl -p err`` shows it too."""
    out = stream if stream is not None else sys.stderr
    prefix = f"<{priority}>" if under_journald(out) else ""
    out.write("".join(f"{prefix}{line}\n" for line in text.splitlines() or [""]))
    out.flush()


def mark_uncaught_errors() -> None:
    """Under journald, tracebacks of uncaught exceptions (main or any thread) as priority crit:
    Python writes them to stderr unmarked, which the journal would file as info."""
    if not under_journald(sys.stderr):
        return

    def report(exc_type: Any, exc: Any, tb: Any) -> None:
        import traceback
        print_error("".join(traceback.format_exception(exc_type, exc, tb)), priority=2)

    sys.excepthook = report

    def thread_report(args: Any) -> None:
        if args.exc_type is not SystemExit:
            report(args.exc_type, args.exc_value, args.exc_traceback)

    threading.excepthook = thread_report


def get_logger(name: str | None = None, **fields: Any) -> Any:
    log = structlog.get_logger()
    if name:
        log = log.bind(logger=name)
    return log.bind(**fields) if fields else log
