"""The cycle thread: the link, the IMU and a supervision timer in one poll; read, step, send.

One thread does the whole hot path, with no hand-off: it reads and decodes what the link and the
IMU delivered itself (non-blocking, into preallocated state), fills the step's inputs, runs the
pure step (movexd/step.py), writes the command, appends the record. Nothing else touches the
torque path: requests from the control socket are posted here and applied at the start of the
next cycle.

Clocking (``link.clock``):

* ``board`` (default): the board samples both encoders on its timer and streams the pair; a
  cycle starts when a pair is in and answers that sample at once. A one-shot timer at
  ``period + grace`` after the last cycle supervises it: when it fires first, the cycle runs
  without a new pair (staleness counts it; the safety layer decides what to send) and the
  board's lateness is counted. Our own lateness is an overrun: a cycle that starts more than a
  period after its pair arrived, or that finds more than one pair waiting (a sample we never
  answered).
* ``host``: for boards that only answer commands. A periodic timer at absolute deadlines drives
  the cycle, which answers the latest pair (the reply to the previous command), with the
  DeadlineScheduler's overrun accounting (a wake that skipped a deadline) and the optional
  spin to the deadline.

In both, ``loop.overrun_fault_count`` late cycles (N) within the last 2·N latch the overrun
fault: a run of them, and also a starved process that gets a cycle or two in between its
stalls (a count of consecutive ones alone would miss that).
"""

from __future__ import annotations

import concurrent.futures
import errno
import os
import select
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable
from typing import Any

from firmware_protocol.client import Stm32Client
from firmware_protocol.transport.base import TransportClosed

from .config import Config
from .imu import ImuError, phi_and_rate
from .loop import DeadlineScheduler, TimerFd, apply_realtime
from .mcu import McuSession
from .safety import FaultKind, Refused
from .step import StepInputs, Stepper

RECENT = 2000  # records kept for `movexctl monitor`
_POLLIN = select.POLLIN | select.POLLERR | select.POLLHUP


class BenchRecorder:
    """Preallocated per-cycle timings for `make bench` (off unless asked for).

    ref: board-clocked, when the pair's last byte was read; host-clocked, the deadline. wake:
    when the cycle started. cost: the cycle's work (step, command, record). latency: from the
    pair's last byte to the command written (-1: no new pair). Every second, the CPU time of
    the process and of each of its threads (``cpu``: (t_ns, process cpu ns, cycles so far,
    {thread name: cpu ns}))."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.ref = array("q", bytes(8 * capacity))
        self.wake = array("q", bytes(8 * capacity))
        self.cost = array("q", bytes(8 * capacity))
        self.latency = array("q", bytes(8 * capacity))
        self.cpu: list[tuple[int, int, int, dict[str, int]]] = []
        self._next_cpu_ns = 0

    def add(self, ref: int, wake: int, cost: int, latency: int) -> None:
        i = self.n
        if i < self.capacity:
            self.ref[i] = ref
            self.wake[i] = wake
            self.cost[i] = cost
            self.latency[i] = latency
            self.n = i + 1

    def maybe_sample_cpu(self, now_ns: int, cycles: int) -> None:
        if now_ns >= self._next_cpu_ns:
            self._next_cpu_ns = now_ns + 1_000_000_000
            self.cpu.append((now_ns, time.process_time_ns(), cycles, thread_cpu_ns()))


def thread_cpu_ns() -> dict[str, int]:
    """CPU time (user + system, ns) of every thread of this process, by thread name."""
    out: dict[str, int] = {}
    for t in threading.enumerate():
        tid = t.ident
        if tid is None:
            continue
        try:
            ns = time.clock_gettime_ns(time.pthread_getcpuclockid(tid))
        except (OSError, ValueError, OverflowError):
            continue
        out[t.name] = out.get(t.name, 0) + ns
    return out


class CycleLoop:
    def __init__(self, cfg: Config, stepper: Stepper, session: McuSession, client: Stm32Client,
                 imu: Any = None, *, telemetry: Any = None, bench: BenchRecorder | None = None,
                 on_faults: Callable[[list[dict[str, Any]]], None] | None = None,
                 on_imu_lost: Callable[[str], None] | None = None,
                 on_link_lost: Callable[[str], None] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.cfg = cfg
        self.stepper = stepper
        self.session = session
        self.client = client
        self.imu = imu
        self.telemetry = telemetry
        self.bench = bench
        self.on_faults = on_faults  # called in this thread with new fault records: hand off
        self.on_imu_lost = on_imu_lost
        self.on_link_lost = on_link_lost
        # after each step, with (raw_l, raw_r) of a new pair and the IMU state of a new sample
        # (else None): a standing calibration takes its samples there
        self.after_step: Callable[[tuple[float, float] | None, Any], None] | None = None
        self.clock = clock
        self.board_clocked = session.board_clocked
        self.period_ns = cfg.loop.period_ns
        self.grace_ns = self.period_ns // 2
        self.inbox: deque[tuple[Callable[[], Any], concurrent.futures.Future[Any]]] = deque()
        self.recent: deque[tuple[Any, ...]] = deque(maxlen=RECENT)
        self.inp = StepInputs()
        self.last_cycle_ns = 0
        self.cycles = 0
        self.overruns = 0          # cycles late on our side (see the module docstring)
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.missed = 0            # samples (board) or deadlines (host) never answered
        self.board_late = 0        # board-clocked: supervision fired before the pair came
        self.imu_lost: str | None = None
        self.link_lost: str | None = None
        self._overrun_faulted = False
        self._late_window = deque([False] * (2 * cfg.loop.overrun_fault_count),
                                  maxlen=2 * cfg.loop.overrun_fault_count)
        self._late_in_window = 0
        self._seen_pairs = 0
        self._imu_seq = 0
        self.scheduler: DeadlineScheduler | None = None
        self.grant: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._timer: TimerFd | None = None

    # ------------------------------------------------------------------ requests
    def post(self, fn: Callable[[], Any]) -> concurrent.futures.Future[Any]:
        """Run fn in the cycle thread at the start of the next cycle; its result or exception."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self.inbox.append((fn, fut))
        return fut

    def post_request(self, op: str, args: dict[str, Any] | None = None,
                     record: dict[str, Any] | None = None) -> concurrent.futures.Future[Any]:
        """A request to the step (Stepper.apply), recorded for the replay with the time of the
        cycle that applied it (``record``: its arguments as plain data, if not ``args``)."""
        a = dict(args or {})
        return self.post(lambda: self.apply_request(op, a, record))

    def apply_request(self, op: str, args: dict[str, Any],
                      record: dict[str, Any] | None = None) -> Any:
        """In the cycle thread: Stepper.apply, recorded (accepted or refused) for the replay."""
        try:
            out = self.stepper.apply(op, args)
        except Refused:
            self._record_input("request", op=op, args=record or args, ok=False)
            raise
        self._record_input("request", op=op, args=record or args, ok=True)
        return out

    def _record_input(self, what: str, **data: Any) -> None:
        if self.telemetry is not None:
            self.telemetry.step_input(what, time_ns=self.inp.now_ns or self.clock(), **data)

    def _drain_inbox(self) -> None:
        inbox = self.inbox
        # only what was posted before this cycle: a request posted from a request runs at the
        # next cycle instead of looping inside this one
        for _ in range(len(inbox)):
            fn, fut = inbox.popleft()
            if not fut.set_running_or_notify_cancel():
                # the requester gave up (and told its client so): applying it late would
                # change what the client was told did not happen
                continue
            try:
                fut.set_result(fn())
            except BaseException as e:  # noqa: BLE001 - handed back to the requester
                fut.set_exception(e)

    # ------------------------------------------------------------------ life cycle
    def start(self) -> CycleLoop:
        self.client.set_external_reader()  # requests wait for this thread to read replies
        if not self.board_clocked:
            self._timer = TimerFd(nonblocking=True)
        self._thread = threading.Thread(target=self._run, name="movexd-cycle", daemon=True)
        self._thread.start()
        self._ready.wait(2.0)
        return self

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()  # the board-clocked loop sees it within its supervision deadline
        if self._timer is not None:
            # wake the host-clocked loop at once
            self._timer.arm(time.monotonic_ns() + 1000, 0)
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        self.client.set_external_reader(False)

    def stats(self) -> dict[str, Any]:
        out = {"ticks": self.cycles, "overruns": self.overruns, "missed": self.missed,
               "consecutive_overruns": self.consecutive_overruns,
               "max_consecutive_overruns": self.max_consecutive_overruns,
               "clock": "board" if self.board_clocked else "host"}
        if self.board_clocked:
            out["board_late"] = self.board_late
        return out

    def reset_overrun_fault(self) -> None:
        self._overrun_faulted = False
        self.consecutive_overruns = 0
        w = self._late_window
        w.extend([False] * w.maxlen)  # type: ignore[operator]
        self._late_in_window = 0

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        cfg = self.cfg
        if cfg.loop.sched_fifo_priority is not None or cfg.loop.cpu is not None:
            self.grant = apply_realtime(fifo_priority=cfg.loop.sched_fifo_priority,
                                        cpu=cfg.loop.cpu, mlockall=False)
        self._ready.set()
        try:
            if self.board_clocked:
                self._run_board()
            else:
                self._run_host()
        except OSError as e:
            if not self._stop.is_set():
                raise
            if e.errno not in (errno.EBADF, errno.EINTR):
                raise

    def _run_board(self) -> None:
        """Wake on the link only: the IMU is read (non-blocking) when a cycle starts, so its
        samples never cost a wake of their own; the supervision deadline is poll's timeout."""
        poll = select.poll()
        link_fd = self.client.fileno()
        if link_fd is not None:
            poll.register(link_fd, _POLLIN)
        clock = self.clock
        period, grace = self.period_ns, self.grace_ns
        due = clock() + period + grace
        stop = self._stop
        while not stop.is_set():
            left = due - clock()
            if left > 0:
                # ms resolution: a supervision deadline, not a schedule
                wait = -(-left // 1_000_000) if link_fd is not None else 1
                try:
                    poll.poll(wait)
                except InterruptedError:
                    continue
                if stop.is_set():
                    return
            pairs = self._read_link()
            if pairs:
                now = clock()
                rx = self.client.pair.rx_ns
                # our lateness: a pair we never answered, or one that waited over a period
                late = pairs > 1 or now - rx > period
                if pairs > 1:
                    self.missed += pairs - 1
                self._count_overrun(late, now)
                self._read_imu()
                self._cycle(now, now, new_pair=True, ref_ns=rx)
                due = clock() + period + grace
            elif clock() >= due:
                # the supervision deadline passed without a pair: the cycle runs anyway
                self.board_late += 1
                self._read_imu()
                now = clock()
                self._cycle(now, now, new_pair=False, ref_ns=0)
                due = now + period

    def _run_host(self) -> None:
        """A periodic timer at absolute deadlines; the link and the IMU are read when it fires
        (the pair there is the reply to the previous command)."""
        timer = self._timer
        assert timer is not None
        cfg = self.cfg
        now = self.clock()
        # its own fault rule stays off (a count it can never reach): the window rule judges
        # both clockings alike
        sched = self.scheduler = DeadlineScheduler(self.period_ns, now + self.period_ns, 10**9)
        spin = cfg.loop.spin_us * 1000
        timer.arm(now + self.period_ns - spin, self.period_ns)
        fd = timer.fileno()
        os.set_blocking(fd, True)
        clock = self.clock
        while not self._stop.is_set():
            try:
                n = int.from_bytes(os.read(fd, 8), "little")
            except OSError as e:
                if e.errno in (errno.EINTR, errno.EAGAIN):
                    continue
                return  # closed by stop()
            if not n or self._stop.is_set():
                continue
            if spin:
                due = sched.next_deadline_ns
                t = clock()
                if t < due <= t + spin:
                    while clock() < due:
                        pass
            tick = sched.wake(clock())
            if tick is None:
                continue
            self.missed = sched.missed
            self._count_overrun(tick.overrun, tick.now_ns)
            self._read_imu()
            self._read_link()
            pair = self.client.pair
            self._cycle(tick.deadline_ns, tick.now_ns, new_pair=pair.seq != self._seen_pairs,
                        ref_ns=tick.deadline_ns)

    def _read_link(self) -> int:
        if self.link_lost is not None:
            return 0
        try:
            return self.client.read_available()
        except TransportClosed as e:
            self.link_lost = str(e)
            if self.on_link_lost is not None:
                self.on_link_lost(self.link_lost)
            return 0

    def _read_imu(self) -> None:
        if self.imu is None or self.imu_lost is not None:
            return
        try:
            self.imu.read_available()
        except ImuError as e:
            self.imu_lost = str(e)
            if self.on_imu_lost is not None:
                self.on_imu_lost(self.imu_lost)

    def _count_overrun(self, late: bool, now: int) -> None:
        w = self._late_window
        if w[0]:
            self._late_in_window -= 1
        w.append(late)
        if not late:
            self.consecutive_overruns = 0
            return
        self._late_in_window += 1
        self.overruns += 1
        self.consecutive_overruns += 1
        if self.consecutive_overruns > self.max_consecutive_overruns:
            self.max_consecutive_overruns = self.consecutive_overruns
        n = self.cfg.loop.overrun_fault_count
        if self._late_in_window >= n and not self._overrun_faulted:
            self._overrun_faulted = True
            self.inp.faults.append((FaultKind.OVERRUN, f"{self._late_in_window} loop overruns "
                                    f"within the last {w.maxlen} cycles (limit "
                                    f"loop.overrun_fault_count={n} within twice as many)"))

    def _cycle(self, now: int, wake: int, *, new_pair: bool, ref_ns: int) -> None:
        """One cycle: requests, the board's news, this cycle's inputs, the step, the command."""
        inp = self.inp
        inp.now_ns = now  # first: the requests applied now are recorded with this cycle's time
        if self.inbox:
            self._drain_inbox()
        st = self.stepper
        found = self.session.cycle(now)
        if found:
            inp.faults.extend(found)
        if inp.faults:
            for kind, detail in inp.faults:
                self._record_input("fault", kind=kind.value, detail=detail)
        pair = self.client.pair
        if new_pair and pair.seq:
            self._seen_pairs = pair.seq
            inp.joint_new = True
            inp.raw_l, inp.raw_r = pair.position_l_rad, pair.position_r_rad
            inp.vel_l, inp.vel_r = pair.velocity_l_rad_s, pair.velocity_r_rad_s
            inp.tau_meas_l, inp.tau_meas_r = pair.torque_l_nm, pair.torque_r_nm
            inp.sample_ns = pair.sample_ns
            inp.rx_ns = pair.rx_ns
        else:
            inp.joint_new = False
        imu = self.imu
        if imu is not None and imu.state.seq != self._imu_seq:
            state = imu.state
            self._imu_seq = state.seq
            inp.imu_new = True
            why = state.invalid_reason()
            inp.imu_invalid = why
            if why is None:
                inp.phi, inp.dphi = phi_and_rate(state, st.cal.mounting)
        else:
            inp.imu_new = False
        inp.mcu_armed = self.session.armed
        inp.overruns = self.overruns
        rec = st.step(inp)
        inp.faults.clear()
        hook = self.after_step
        if hook is not None:
            hook((inp.raw_l, inp.raw_r) if inp.joint_new else None,
                 imu.state if inp.imu_new and imu is not None else None)
        self.session.send(st.safety.armed, st.tau_l, st.tau_r)
        sent = self.clock()
        self.recent.append(rec)
        tel = self.telemetry
        if tel is not None:
            tel.record(rec)
        if st.new_faults:
            faults = st.new_faults[:]
            st.new_faults.clear()
            if self.on_faults is not None:
                self.on_faults(faults)
        self.cycles += 1
        self.last_cycle_ns = now
        b = self.bench
        if b is not None:
            b.add(ref_ns, wake, self.clock() - wake,
                  sent - pair.rx_ns if new_pair and pair.seq else -1)
            b.maybe_sample_cpu(sent, self.cycles)
