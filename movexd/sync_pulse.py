"""A TTL sync pulse on a GPIO line, each edge recorded in telemetry with its monotonic and UTC
time, for lab equipment that takes a trigger input (EMG such as a Delsys Trigno trigger
module, motion-capture sync inputs, a DAQ's digital input).

The line toggles once every ``interval_s`` at whole multiples of it on the UTC clock (at every
UTC second for 1 s), so each edge also names its own second. The line is set from a thread of
its own at normal priority, never from the tick; an edge's time is the midpoint of monotonic
readings just before and after the set call, so scheduling jitter moves an edge but never
makes its recorded time wrong. A failing line (chip gone, permission) is logged and stops the
pulse; control is not affected.

The line driver is injected (:class:`LineDriver`); :class:`GpiodLine` drives a real line through
libgpiod's Python binding (``gpiod``, version 1 or 2 of its API), imported only when used.
"""

from __future__ import annotations

import importlib
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from movexd.logging import get_logger

__all__ = ["LineDriver", "GpiodLine", "SyncPulse", "SyncPulseUnavailable"]

CONSUMER = "movexd-sync"


class SyncPulseUnavailable(RuntimeError):
    pass


class LineDriver(Protocol):
    def set(self, level: int) -> None: ...

    def close(self) -> None: ...


class GpiodLine:
    """One output line of a GPIO chip through libgpiod, starting inactive."""

    def __init__(self, chip: str, line: int, *, active_low: bool = False,
                 gpiod: Any = None) -> None:
        if gpiod is None:
            try:
                gpiod = importlib.import_module("gpiod")  # optional
            except ImportError as e:
                raise SyncPulseUnavailable(
                    "sync_pulse.enabled needs libgpiod's Python binding (apt install "
                    "python3-libgpiod, or pip install gpiod)") from e
        self.name = f"{chip}:{line}"
        self._offset = line
        try:
            if hasattr(gpiod, "request_lines"):  # libgpiod 2.x binding
                from gpiod.line import Direction, Value
                self._values = (Value.INACTIVE, Value.ACTIVE)
                self._req = gpiod.request_lines(chip, consumer=CONSUMER, config={
                    line: gpiod.LineSettings(direction=Direction.OUTPUT, active_low=active_low,
                                             output_value=Value.INACTIVE)})
                self._set = lambda v: self._req.set_value(self._offset, self._values[v])
                self._close = self._req.release
            else:  # libgpiod 1.x (Debian bookworm's python3-libgpiod)
                c = gpiod.Chip(chip)
                ln = c.get_line(line)
                ln.request(consumer=CONSUMER, type=gpiod.LINE_REQ_DIR_OUT,
                           flags=gpiod.LINE_REQ_FLAG_ACTIVE_LOW if active_low else 0,
                           default_val=0)
                self._set = ln.set_value

                def close() -> None:
                    ln.release()
                    c.close()
                self._close = close
        except (OSError, ValueError) as e:
            raise SyncPulseUnavailable(
                f"cannot drive GPIO line {line} of {chip}: {e} (allowed: an existing chip, "
                "a line it has, not used by another program; the movex user in group gpio)"
            ) from e

    def set(self, level: int) -> None:
        self._set(1 if level else 0)

    def close(self) -> None:
        self._close()


class SyncPulse:
    """Toggles ``driver`` every ``interval_s`` (on the UTC grid), calling
    ``on_edge(level, time_ns=, utc_ns=, seq=, line=)`` (e.g. ``TelemetryWriter.sync_edge``)."""

    def __init__(self, driver: LineDriver, on_edge: Callable[..., Any], *,
                 interval_s: float = 1.0, line_name: str | None = None,
                 clock_mono: Callable[[], int] = time.monotonic_ns,
                 clock_utc: Callable[[], int] = time.time_ns,
                 wait: Callable[[float], bool] | None = None) -> None:
        if not 0.1 <= interval_s <= 10.0:
            raise ValueError(f"interval_s {interval_s!r}: allowed 0.1 to 10 s")
        self.driver = driver
        self.on_edge = on_edge
        self.interval_ns = int(round(interval_s * 1e9))
        self.line_name = line_name or getattr(driver, "name", None)
        self._mono = clock_mono
        self._utc = clock_utc
        self._stop = threading.Event()
        self._wait = wait or self._stop.wait  # returns True when asked to stop
        self._thread: threading.Thread | None = None
        self.level = 0
        self.seq = 0
        self.error: str | None = None
        self._log = get_logger("sync_pulse")

    def next_edge_delay_s(self) -> float:
        """Seconds to the next multiple of the interval on the UTC clock."""
        u = self._utc()
        return (self.interval_ns - u % self.interval_ns) / 1e9

    def edge(self) -> None:
        """Toggle the line now and record the edge."""
        level = 1 - self.level
        m0 = self._mono()
        self.driver.set(level)
        m1 = self._mono()
        u = self._utc()
        m2 = self._mono()
        t = (m0 + m1) // 2
        utc = u - ((m1 + m2) // 2 - t)  # UTC read just after, moved back to the edge
        self.level = level
        self.on_edge(level, time_ns=t, utc_ns=utc, seq=self.seq, line=self.line_name)
        self.seq += 1

    def run(self, max_edges: int | None = None) -> None:
        """Edges until stopped (or ``max_edges``); the thread body, callable directly."""
        n = 0
        while max_edges is None or n < max_edges:
            if self._wait(self.next_edge_delay_s()):
                break
            try:
                self.edge()
            except Exception as e:  # a line that fails stops the pulse, not the daemon
                self.error = f"{type(e).__name__}: {e}"
                self._log.error("sync_pulse_failed", line=self.line_name, error=self.error,
                                effect="no more sync edges; control unaffected")
                break
            n += 1

    def start(self) -> SyncPulse:
        self._thread = threading.Thread(target=self.run, name="movexd-sync-pulse", daemon=True)
        self._thread.start()
        self._log.info("sync_pulse", line=self.line_name, interval_s=self.interval_ns / 1e9)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for step in (lambda: self.driver.set(0), self.driver.close):
            try:
                step()
            except Exception as e:  # a line that already failed: release what can be
                self._log.warning("sync_pulse_close_failed", error=str(e))

    def stats(self) -> dict[str, Any]:
        return {"line": self.line_name, "edges": self.seq, "level": self.level,
                "error": self.error}
