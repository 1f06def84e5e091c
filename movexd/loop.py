"""The fixed-rate tick: absolute deadlines, no drift, no catch-up bursts, overrun faults.

* :class:`DeadlineScheduler` is the pure logic, driven by an injected clock: deadline k is
  ``start + k·period`` (so there is no drift whatever the wake-up jitter); a wake-up serves the
  latest deadline that has passed and *skips* the ones before it (counted as missed), so a
  stalled loop resumes at the normal rate instead of firing a burst of stale ticks. A tick that
  skipped at least one deadline is an overrun; ``overrun_fault_count`` consecutive overruns
  call the fault callback (once, until :meth:`DeadlineScheduler.reset_fault`).
* :class:`AsyncioTickSource` drives it from a CLOCK_MONOTONIC timerfd armed with absolute,
  periodic expirations (``TFD_TIMER_ABSTIME``) and registered with ``loop.add_reader``: the
  asyncio loop owns the tick, and ``asyncio.sleep``'s millisecond rounding in the epoll
  selector is out of the path. :class:`ThreadTickSource` runs the same timerfd in a dedicated
  thread instead (the tick then runs in that thread). The bench (tools/bench) measures both.
* :func:`apply_realtime` asks for SCHED_FIFO, mlockall and a CPU, and reports what it got.
"""

from __future__ import annotations

import asyncio
import ctypes
import errno
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

# --- pure scheduling logic -----------------------------------------------------------------


@dataclass(slots=True)
class Tick:
    index: int          # k: the deadline served is start + k·period
    deadline_ns: int
    now_ns: int         # wake-up time (monotonic)
    lateness_ns: int    # now − deadline, ≥ 0
    missed: int         # deadlines skipped just before this one
    overrun: bool       # missed > 0


class DeadlineScheduler:
    """Absolute-deadline tick accounting with an injected clock (monotonic ns)."""

    def __init__(self, period_ns: int, start_ns: int, overrun_fault_count: int = 5,
                 on_fault: Callable[[int], None] | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be positive, got {period_ns}")
        if overrun_fault_count < 1:
            raise ValueError(f"overrun_fault_count must be ≥ 1, got {overrun_fault_count}")
        self.period_ns = int(period_ns)
        self.start_ns = int(start_ns)
        self.overrun_fault_count = overrun_fault_count
        self.on_fault = on_fault
        self.next_index = 0
        self.ticks = 0
        self.overruns = 0           # ticks that skipped at least one deadline
        self.missed = 0             # deadlines skipped in total
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.faulted = False

    @property
    def next_deadline_ns(self) -> int:
        return self.start_ns + self.next_index * self.period_ns

    def wake(self, now_ns: int) -> Tick | None:
        """Account for a wake-up at now_ns; None if no deadline is due yet (early wake)."""
        k = (now_ns - self.start_ns) // self.period_ns  # latest deadline at or before now
        if k < self.next_index:
            return None
        missed = k - self.next_index
        deadline = self.start_ns + k * self.period_ns
        self.next_index = k + 1
        self.ticks += 1
        overrun = missed > 0
        if overrun:
            self.overruns += 1
            self.missed += missed
            self.consecutive_overruns += 1
            if self.consecutive_overruns > self.max_consecutive_overruns:
                self.max_consecutive_overruns = self.consecutive_overruns
            if self.consecutive_overruns >= self.overrun_fault_count and not self.faulted:
                self.faulted = True
                if self.on_fault is not None:
                    self.on_fault(self.consecutive_overruns)
        else:
            self.consecutive_overruns = 0
        return Tick(k, deadline, now_ns, now_ns - deadline, missed, overrun)

    def reset_fault(self) -> None:
        self.faulted = False
        self.consecutive_overruns = 0

    def stats(self) -> dict[str, int]:
        return {"ticks": self.ticks, "overruns": self.overruns, "missed": self.missed,
                "consecutive_overruns": self.consecutive_overruns,
                "max_consecutive_overruns": self.max_consecutive_overruns}


# --- timerfd (ctypes; os.timerfd_* arrives only in Python 3.13) ----------------------------

CLOCK_MONOTONIC = 1
TFD_TIMER_ABSTIME = 1
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = os.O_CLOEXEC


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_libc = ctypes.CDLL(None, use_errno=True)


def _ts(ns: int) -> _Timespec:
    return _Timespec(ns // 1_000_000_000, ns % 1_000_000_000)


class TimerFd:
    """A CLOCK_MONOTONIC timerfd firing at start + k·period (absolute, kernel-counted)."""

    def __init__(self, nonblocking: bool = True) -> None:
        flags = TFD_CLOEXEC | (TFD_NONBLOCK if nonblocking else 0)
        fd = _libc.timerfd_create(CLOCK_MONOTONIC, flags)
        if fd < 0:
            e = ctypes.get_errno()
            raise OSError(e, f"timerfd_create: {os.strerror(e)}")
        self.fd: int = fd

    def fileno(self) -> int:
        return self.fd

    def arm(self, start_ns: int, period_ns: int) -> None:
        spec = _Itimerspec(_ts(period_ns), _ts(start_ns))
        if _libc.timerfd_settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"timerfd_settime: {os.strerror(e)}")

    def read(self) -> int:
        """Expirations since the last read (0 if none yet on a non-blocking fd)."""
        try:
            return int.from_bytes(os.read(self.fd, 8), "little")
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


# --- real-time settings --------------------------------------------------------------------

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29


@dataclass
class RealtimeGrant:
    """What the kernel granted; each refusal is explained in ``notes``."""

    sched_fifo_priority: int | None = None
    cpu: int | None = None
    mlockall: bool = False
    timerslack_ns: int | None = None
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {"sched_fifo_priority": self.sched_fifo_priority, "cpu": self.cpu,
                "mlockall": self.mlockall, "timerslack_ns": self.timerslack_ns,
                "notes": list(self.notes)}


def apply_realtime(*, fifo_priority: int | None, cpu: int | None, mlockall: bool,
                   whole_process: bool = False) -> RealtimeGrant:
    """Request SCHED_FIFO (calling thread, or every thread with whole_process), a CPU and
    mlockall; never raises for a refusal, reports it."""
    g = RealtimeGrant()
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            g.cpu = cpu
        except (OSError, ValueError) as e:
            g.notes.append(f"cpu {cpu} refused: {e}")
    if mlockall:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            g.mlockall = True
        else:
            g.notes.append(f"mlockall refused: {os.strerror(ctypes.get_errno())} "
                           "(raise LimitMEMLOCK / RLIMIT_MEMLOCK)")
    if fifo_priority is not None:
        try:
            targets = [0]
            if whole_process:
                targets = [int(t) for t in os.listdir("/proc/self/task")]
            for tid in targets:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
            g.sched_fifo_priority = fifo_priority
        except (OSError, AttributeError) as e:
            g.notes.append(f"SCHED_FIFO {fifo_priority} refused: {e} (needs CAP_SYS_NICE or "
                           "RLIMIT_RTPRIO; running SCHED_OTHER)")
    # a 1 ns timer slack for this thread: SCHED_OTHER sleeps otherwise wake ~50 µs late
    if _libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        g.timerslack_ns = 1
    return g


def helper_fifo(tid: int, priority: int) -> bool:
    """Put thread ``tid`` on SCHED_FIFO at ``priority`` (below the tick's); True if granted.

    The daemon's helper threads (link and IMU readers, telemetry writer, asyncio) run real-time
    just below the tick: the tick needs the GIL, and a helper preempted by an ordinary process
    while holding it would stall the tick (priority inversion through the GIL).
    """
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


# --- tick sources --------------------------------------------------------------------------

TickCallback = Callable[[Tick], None]


class AsyncioTickSource:
    """Ticks from a timerfd registered with the running asyncio loop (the default source)."""

    def __init__(self, period_ns: int, on_tick: TickCallback, *, overrun_fault_count: int = 5,
                 on_fault: Callable[[int], None] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.period_ns = period_ns
        self.on_tick = on_tick
        self.on_fault = on_fault
        self.overrun_fault_count = overrun_fault_count
        self.clock = clock
        self.scheduler: DeadlineScheduler | None = None
        self._timer: TimerFd | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.kernel_expirations = 0

    def start(self, start_ns: int | None = None) -> DeadlineScheduler:
        """Arm the timer (first deadline one period from now by default); call from the loop."""
        loop = asyncio.get_running_loop()
        now = self.clock()
        start = now + self.period_ns if start_ns is None else start_ns
        self.scheduler = DeadlineScheduler(self.period_ns, start, self.overrun_fault_count,
                                           self.on_fault)
        self._timer = TimerFd(nonblocking=True)
        self._timer.arm(start, self.period_ns)
        self._loop = loop
        loop.add_reader(self._timer.fileno(), self._on_readable)
        return self.scheduler

    def _on_readable(self) -> None:
        assert self._timer is not None and self.scheduler is not None
        n = self._timer.read()
        if n == 0:
            return
        self.kernel_expirations += n
        tick = self.scheduler.wake(self.clock())
        if tick is not None:
            self.on_tick(tick)

    def stop(self) -> None:
        if self._timer is not None:
            if self._loop is not None:
                self._loop.remove_reader(self._timer.fileno())
            self._timer.close()
            self._timer = None


class ThreadTickSource:
    """Ticks from a timerfd read by a dedicated thread; on_tick runs in that thread.

    Real-time settings (if given) apply to the timing thread only.
    """

    def __init__(self, period_ns: int, on_tick: TickCallback, *, overrun_fault_count: int = 5,
                 on_fault: Callable[[int], None] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns,
                 fifo_priority: int | None = None, cpu: int | None = None,
                 spin_ns: int = 0) -> None:
        if not 0 <= spin_ns < period_ns // 2:
            raise ValueError(f"spin_ns must be 0..{period_ns // 2 - 1}, got {spin_ns}")
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self.on_tick = on_tick
        self.on_fault = on_fault
        self.overrun_fault_count = overrun_fault_count
        self.clock = clock
        self.fifo_priority = fifo_priority
        self.cpu = cpu
        self.grant: RealtimeGrant | None = None
        self.scheduler: DeadlineScheduler | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._timer: TimerFd | None = None
        self._ready = threading.Event()

    def start(self, start_ns: int | None = None) -> DeadlineScheduler:
        now = self.clock()
        start = now + self.period_ns if start_ns is None else start_ns
        self.scheduler = DeadlineScheduler(self.period_ns, start, self.overrun_fault_count,
                                           self.on_fault)
        self._timer = TimerFd(nonblocking=False)
        # With spin_ns, the timer fires that much before each deadline and the thread spins up
        # to it: the wake is exact and the CPU and caches are warm when the tick starts.
        self._timer.arm(start - self.spin_ns, self.period_ns)
        self._thread = threading.Thread(target=self._run, name="movexd-tick", daemon=True)
        self._thread.start()
        self._ready.wait(1.0)
        return self.scheduler

    def _run(self) -> None:
        if self.fifo_priority is not None or self.cpu is not None:
            self.grant = apply_realtime(fifo_priority=self.fifo_priority, cpu=self.cpu,
                                        mlockall=False)
        self._ready.set()
        timer, sched = self._timer, self.scheduler
        assert timer is not None and sched is not None
        while not self._stop.is_set():
            try:
                n = int.from_bytes(os.read(timer.fd, 8), "little")
            except OSError as e:
                if e.errno in (errno.EINTR, errno.EAGAIN):
                    continue
                return  # closed by stop()
            if n and not self._stop.is_set():
                if self.spin_ns:
                    due = sched.next_deadline_ns
                    clock = self.clock
                    now = clock()
                    if now < due <= now + self.spin_ns:
                        while clock() < due:
                            pass
                tick = sched.wake(self.clock())
                if tick is not None:
                    self.on_tick(tick)

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)  # the timer fires within one period and wakes it
        if self._timer is not None:
            self._timer.close()
            self._timer = None
