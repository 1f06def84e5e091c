"""The GPIO sync pulse with an injected line driver and clocks: edges on the UTC grid,
alternating, each recorded in telemetry with its times; a failing line stops only the pulse."""

from __future__ import annotations

import threading

import pytest

from movexd.sync_pulse import GpiodLine, SyncPulse, SyncPulseUnavailable
from movexd.telemetry.reader import read_log
from movexd.telemetry.writer import TelemetryWriter


class Clocks:
    def __init__(self) -> None:
        self.mono = 10_000_000_000
        self.offset = 1_780_000_000_300_000_000 - self.mono  # UTC .3 s past a second

    def mono_ns(self) -> int:
        self.mono += 1_000  # every reading takes 1 µs
        return self.mono

    def utc_ns(self) -> int:
        self.mono += 1_000
        return self.mono + self.offset

    def wait(self, s: float) -> bool:  # sleeps exactly, never asked to stop
        self.mono += int(round(s * 1e9))
        return False


class FakeLine:
    def __init__(self, clocks: Clocks, fail_after: int | None = None) -> None:
        self.clocks = clocks
        self.sets: list[tuple[int, int]] = []  # (level, monotonic ns at the set)
        self.fail_after = fail_after
        self.closed = False
        self.name = "fake:17"

    def set(self, level: int) -> None:
        if self.fail_after is not None and len(self.sets) >= self.fail_after:
            raise OSError(5, "Input/output error")
        self.clocks.mono += 5_000  # the ioctl takes 10 µs; the edge is in its middle
        self.sets.append((level, self.clocks.mono))
        self.clocks.mono += 5_000

    def close(self) -> None:
        self.closed = True


def test_edges_alternate_on_the_utc_second_and_are_recorded(tmp_path):
    clocks = Clocks()
    line = FakeLine(clocks)
    w = TelemetryWriter(tmp_path, {})
    pulse = SyncPulse(line, w.sync_edge, interval_s=1.0, clock_mono=clocks.mono_ns,
                      clock_utc=clocks.utc_ns, wait=clocks.wait)
    pulse.run(max_edges=6)
    w.start()
    w.close()
    edges = read_log(w.current_file).sync_edges
    assert [e["level"] for e in edges] == [1, 0, 1, 0, 1, 0]
    assert [e["seq"] for e in edges] == list(range(6)) and edges[0]["line"] == "fake:17"
    for e, (_, at) in zip(edges, line.sets, strict=True):
        assert abs(e["time_ns"] - at) <= 2_000  # within the readings around the set
        assert e["utc_ns"] - e["time_ns"] == clocks.offset
        # on the UTC grid: each edge within microseconds after a whole second
        assert 0 <= e["utc_ns"] % 1_000_000_000 < 20_000
    gaps = [b["utc_ns"] - a["utc_ns"] for a, b in zip(edges, edges[1:], strict=False)]
    assert all(abs(g - 1_000_000_000) < 20_000 for g in gaps)


def test_a_failing_line_stops_the_pulse_only(tmp_path):
    clocks = Clocks()
    line = FakeLine(clocks, fail_after=2)
    got = []
    pulse = SyncPulse(line, lambda *a, **k: got.append(k), clock_mono=clocks.mono_ns,
                      clock_utc=clocks.utc_ns, wait=clocks.wait)
    pulse.run(max_edges=10)
    assert len(got) == 2 and pulse.error.startswith("OSError")
    pulse.stop()
    assert line.closed


def test_thread_starts_and_stops_promptly():
    line = FakeLine(Clocks())
    pulse = SyncPulse(line, lambda *a, **k: None, interval_s=10.0)
    pulse.start()
    t = threading.Thread(target=pulse.stop)
    t.start()
    t.join(3)
    assert not t.is_alive() and line.closed and pulse.stats()["edges"] == 0


def test_bad_interval_and_missing_chip_are_clear():
    with pytest.raises(ValueError, match="allowed 0.1 to 10 s"):
        SyncPulse(FakeLine(Clocks()), print, interval_s=0.01)
    pytest.importorskip("gpiod")
    with pytest.raises(SyncPulseUnavailable, match="cannot drive GPIO line 17 of "
                                                   "/dev/gpiochip-none"):
        GpiodLine("/dev/gpiochip-none", 17)


class FakeGpiodV2:
    """The shape of libgpiod 2's binding, recording what the adapter asks of it."""

    def __init__(self) -> None:
        import types
        self.calls: list = []
        line_mod = types.SimpleNamespace(
            Direction=types.SimpleNamespace(OUTPUT="out"),
            Value=types.SimpleNamespace(INACTIVE="inactive", ACTIVE="active"))
        import sys
        sys.modules.setdefault("gpiod.line", line_mod)  # only if the real one is absent
        self.line_mod = sys.modules["gpiod.line"]

    def LineSettings(self, **kw):  # noqa: N802 (the binding's name)
        return kw

    def request_lines(self, chip, consumer, config):
        self.calls.append(("request", chip, consumer, config))
        outer = self

        class Req:
            def set_value(self, offset, value):
                outer.calls.append(("set", offset, value))

            def release(self):
                outer.calls.append(("release",))
        return Req()


def test_gpiod_v2_adapter_requests_an_output_starting_inactive():
    fake = FakeGpiodV2()
    line = GpiodLine("/dev/gpiochip0", 17, active_low=True, gpiod=fake)
    line.set(1)
    line.set(0)
    line.close()
    v = fake.line_mod.Value
    req = fake.calls[0]
    assert req[1:3] == ("/dev/gpiochip0", "movexd-sync")
    assert req[3][17]["active_low"] is True and req[3][17]["output_value"] == v.INACTIVE
    assert fake.calls[1:] == [("set", 17, v.ACTIVE), ("set", 17, v.INACTIVE), ("release",)]
