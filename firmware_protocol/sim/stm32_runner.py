"""Put the simulated STM32 on a link: in-process (a thread on any transport) or as a process
(``movex-sim stm32``) on a pty, a serial port, a python-can bus, or behind an slcan adapter.

The runner is event driven rather than a free-running 2 kHz loop: it waits on the link until a
frame arrives or until the model's next deadline (which lies on the model's 0.5 ms MCU tick
grid: next STATUS/TIME_SYNC, the command-timeout tick, a delayed frame). The model's timing is
exactly that of a 2 kHz tick, but the thread wakes only ~70 times a second plus once per
frame. In-process that matters: the daemon's 500 Hz tick shares the GIL with this thread, and a
thread waking 2000 times a second would cost it wake-ups and GIL hand-offs for nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from ..codec import Fault, ResetCause
from ..transport.base import Transport, TransportClosed
from .gait import FourierGait, StillStance, TrajectorySource
from .stm32 import Frame, Stm32Model

MAX_WAIT_S = 0.05

# ------------------------------------------------------------------------------ injections


@dataclass(frozen=True)
class Injection:
    at_s: float  # seconds after the runner started
    kind: str
    arg: str | None = None

    def apply(self, model: Stm32Model, now_ns: int) -> list[tuple[int, bytes]]:
        return INJECTIONS[self.kind][1](model, now_ns, self.arg)


def _num(arg: str | None, default: float) -> float:
    return default if arg is None else float(arg)


def _identity_version(m: Stm32Model, arg: str | None) -> None:
    if arg:
        major, _, minor = arg.partition(".")
        m.inject_identity(proto_version=(int(major), int(minor or 0)))
    else:
        m.inject_identity(proto_version=(m.proto_version[0] + 1, 0))


def _angles_ok(m: Stm32Model) -> None:
    m.inject_wire_angle(None, "LR")
    m.inject_wire_garbage(None, "LR")


_Fn = Callable[[Stm32Model, int, str | None], list[tuple[int, bytes]]]


def _none(fn: Callable[[], Any]) -> list[tuple[int, bytes]]:
    fn()
    return []


INJECTIONS: dict[str, tuple[str, _Fn]] = {
    "encoder-stop": ("stop sending JOINT_STATE frames",
                     lambda m, t, a: _none(lambda: m.inject_joint_states_stop())),
    "encoder-resume": ("send JOINT_STATE frames again",
                       lambda m, t, a: _none(lambda: m.inject_joint_states_stop(False))),
    "encoder-freeze": ("freeze the encoder reading (=L|R|LR, default LR)",
                       lambda m, t, a: _none(lambda: m.inject_encoder_freeze(t, a or "LR"))),
    "encoder-unfreeze": ("the encoder follows the joint again (=L|R|LR, default LR)",
                         lambda m, t, a: _none(lambda: m.inject_encoder_freeze(t, a or "LR",
                                                                               False))),
    "encoder-jump": ("step the right encoder by =RAD (default 0.5)",
                     lambda m, t, a: _none(lambda: m.inject_encoder_jump(t, _num(a, 0.5), "R"))),
    "velocity-flip": ("report the velocity of joint =L|R|LR (default R) with the wrong sign",
                      lambda m, t, a: _none(lambda: m.inject_velocity_sign(-1, a or "R"))),
    "velocity-ok": ("report velocities with their right sign again",
                    lambda m, t, a: _none(lambda: m.inject_velocity_sign(1, "LR"))),
    "angle-range": ("report a right angle of =RAD (default 3.0) instead of the real one",
                    lambda m, t, a: _none(lambda: m.inject_wire_angle(_num(a, 3.0), "R"))),
    "angle-garbage": ("put raw garbage (i16 min) in the right position field, CRC valid",
                      lambda m, t, a: _none(lambda: m.inject_wire_garbage(-32768, "R"))),
    "angle-ok": ("report real angles again", lambda m, t, a: _none(lambda: _angles_ok(m))),
    "crc-burst": ("corrupt the CRC of the next =N outgoing frames (default 20)",
                  lambda m, t, a: _none(lambda: m.inject_tx_crc_corruption(int(_num(a, 20))))),
    "drop-tx": ("drop outgoing frames with probability =P (default 1.0)",
                lambda m, t, a: _none(lambda: m.inject_tx_drop(probability=_num(a, 1.0)))),
    "drop-rx": ("lose incoming frames with probability =P (default 1.0)",
                lambda m, t, a: _none(lambda: m.inject_rx_drop(probability=_num(a, 1.0)))),
    "delay-tx": ("delay outgoing frames by =MS (default 5)",
                 lambda m, t, a: _none(lambda: m.inject_tx_delay(int(_num(a, 5.0) * 1e6)))),
    "reboot": ("reset the MCU (=POWER_ON|PIN|IWDG|SOFTWARE|BROWNOUT, default IWDG)",
               lambda m, t, a: m.inject_reboot(t, ResetCause[(a or "IWDG").upper()])),
    "estop": ("press the e-stop button (held: CLEAR refused)",
              lambda m, t, a: m.inject_estop_button(t, True)),
    "estop-release": ("release the e-stop button", lambda m, t, a: m.inject_estop_button(t, False)),
    "hw-fault": ("raise a persistent hardware fault =CODE (default OVERTEMP)",
                 lambda m, t, a: m.inject_hardware_fault(t, Fault[(a or "OVERTEMP").upper()])),
    "hw-fault-clear": ("remove the hardware fault =CODE (default OVERTEMP)",
                       lambda m, t, a: m.inject_hardware_fault(
                           t, Fault[(a or "OVERTEMP").upper()], active=False)),
    "schema-mismatch": ("announce another schema CRC-32 =HEX (default the real one xor 1)",
                        lambda m, t, a: _none(lambda: m.inject_identity(
                            schema_crc32=int(a, 16) if a else m.schema_crc32 ^ 1))),
    "version-mismatch": ("announce protocol version =MAJOR.MINOR (default next major)",
                         lambda m, t, a: _none(lambda: _identity_version(m, a))),
}


def parse_injection(text: str) -> Injection:
    """'KIND[=ARG]@SECONDS' (e.g. 'encoder-stop@5.0', 'reboot=IWDG@3'); '@0' when omitted."""
    spec, _, at = text.partition("@")
    kind, _, arg = spec.partition("=")
    if kind not in INJECTIONS:
        raise ValueError(f"unknown injection {kind!r} in {text!r}; allowed: "
                         + ", ".join(INJECTIONS))
    try:
        at_s = float(at) if at else 0.0
    except ValueError:
        raise ValueError(f"injection {text!r}: time {at!r} is not a number of seconds") from None
    if not at_s >= 0:
        raise ValueError(f"injection {text!r}: time must be >= 0 s")
    inj = Injection(at_s, kind, arg or None)
    try:  # validate the argument now, on a throwaway model, not minutes into a run
        inj.apply(Stm32Model(now_ns=0, trajectory=StillStance()), 0)
    except (ValueError, KeyError) as e:
        raise ValueError(f"injection {text!r}: bad argument {arg!r} ({e})") from None
    return inj


# ------------------------------------------------------------------------------ the runner


class Stm32SimRunner:
    """Serves a Stm32Model on a transport, in a thread (start/stop) or in the caller (run)."""

    def __init__(self, transport: Transport, model: Stm32Model | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 injections: Iterable[Injection] = (), close_transport: bool = True) -> None:
        self.transport = transport
        self.clock_ns = clock_ns
        self.model = model if model is not None else Stm32Model(now_ns=clock_ns())
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t_start_ns = clock_ns()
        self._injections = sorted(injections, key=lambda i: i.at_s)
        self._close_transport = close_transport
        self._last_ns = 0
        self.error: BaseException | None = None

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run fn(model, now_ns, *args) under the runner's lock and send what it returns (a
        list of frames, e.g. from inject_reboot); returns fn's result."""
        with self.lock:
            now = self._now()
            result = fn(self.model, now, *args)
        if isinstance(result, list):
            self._send(result)
        return result

    def status(self) -> dict[str, Any]:
        """The board as an observer would see it now (the model is advanced to now first):
        state, applied torque, faults, command timeout, MCU time; plain JSON-able values."""
        from ..codec import Param

        with self.lock:
            now = self._now()
            out = self.model.tick(now)
            m = self.model
            tau_l, tau_r = m.applied_torque_nm
            snap = {"t_ns": now, "state": m.state.name,
                    "applied_torque_nm": [tau_l, tau_r],
                    "first_fault": m.first_fault.name,
                    "latched_faults": sorted(f.name for f in m.latched_faults),
                    "last_command_ns": m.last_command_ns,
                    "cmd_timeout_ms": m.config(Param.CMD_TIMEOUT_MS),
                    "reset_cause": m.reset_cause.name, "rx_errors": m.rx_errors,
                    "hellos": m.hellos,
                    "mcu_time_us": m.mcu_time_us(now)}
        self._send(out)
        return snap

    snapshot = status  # the bench's name for it

    def board_stats(self, reset: bool = False) -> dict[str, Any]:
        """What the board measured on its own clock since the last reset (see BoardStats):
        samples, cycles_without_command, board_latency_us {p50, p99, max, n}, max_gap_ms, ...;
        with reset=True a new window starts now (e.g. once the steady part begins)."""
        from ..codec import Param

        with self.lock:
            now = self._now()
            out = self.model.tick(now)
            m = self.model
            snap = m.board_stats(now)
            now_b = m.clock.board_ns(now)
            period_us = m.config(Param.STREAM_PERIOD_US)
            if reset:
                m.reset_board_stats(now)
        self._send(out)
        d = snap.as_dict(now_b)  # outside the lock: summaries take a few ms
        return {"t_ns": now, "clock": "board" if period_us else "host",
                "stream_period_us": period_us, "clock_drift_ppm": m.clock.drift_ppm, **d}

    def start(self) -> Stm32SimRunner:
        self._thread = threading.Thread(target=self.run, name="stm32-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._close_transport:
            self.transport.close()

    def _now(self) -> int:
        now = max(self.clock_ns(), self._last_ns)
        self._last_ns = now
        return now

    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        many = getattr(self.transport, "send_many", None)
        if many is not None and len(frames) > 1:
            many(frames)  # one write, as a board's DMA would send them back to back
            return
        for can_id, data in frames:
            self.transport.send(can_id, data)

    def run(self) -> None:
        """Serve until stop() or the link closes."""
        t = self.transport
        m = self.model
        try:
            while not self._stop.is_set():
                with self.lock:
                    deadline = m.next_deadline_ns()
                if self._injections:
                    deadline = min(deadline,
                                   self._t_start_ns + int(self._injections[0].at_s * 1e9))
                wait = (deadline - self.clock_ns()) * 1e-9
                wait = MAX_WAIT_S if wait > MAX_WAIT_S else 0.0 if wait < 0 else wait
                rx = t.receive(wait)
                with self.lock:
                    out = []
                    # A board handles each frame as it arrives (an interrupt). If this thread
                    # ran late, frames already waiting were received at their own times, not
                    # now: otherwise a starved simulator would time out on commands it had.
                    while rx is not None:
                        at = min(max(rx.rx_ns, self._last_ns), self.clock_ns())
                        self._last_ns = at
                        out += m.receive(at, rx.can_id, rx.data)
                        rx = t.receive(0.0)
                    now = self._now()
                    out += m.tick(now)
                    while self._injections and (
                            now >= self._t_start_ns + int(self._injections[0].at_s * 1e9)):
                        out += self._injections.pop(0).apply(m, now)
                self._send(out)
        except TransportClosed:
            pass
        except BaseException as e:  # surfaced to tests/CLI instead of dying silently
            self.error = e
            raise


# ------------------------------------------------------------------------------ the process


def _build_parser() -> argparse.ArgumentParser:
    kinds = "\n".join(f"  {k:17s} {d}" for k, (d, _) in INJECTIONS.items())
    p = argparse.ArgumentParser(
        prog="movex-sim stm32",
        description="Simulated STM32 motor board on a UART, a CAN bus or an emulated slcan "
                    "adapter. With 'pty', the first stdout line is the device path to open.",
        epilog="fault injections (--inject KIND[=ARG]@SECONDS, repeatable):\n" + kinds
        + "\n\nstdin, one JSON line answered per line: 'status' (state, applied torque, first "
          "fault, MCU time), 'stats' / 'stats reset' (the board's measurements on its own clock: "
          "board_latency_us, cycles_without_command, max_gap_ms, ...; reset starts a new window) "
          "and 'inject KIND[=ARG]' (at once).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    link = p.add_mutually_exclusive_group(required=True)
    link.add_argument("--uart", metavar="PORT|pty", help="serve UART framing on a serial port, "
                      "or on a new pty pair ('pty')")
    link.add_argument("--can", metavar="INTERFACE:CHANNEL", help="serve on a python-can bus, "
                      "e.g. socketcan:vcan0, slcan:/dev/ttyACM0, virtual:movex")
    link.add_argument("--slcan", metavar="pty|PORT", help="act as an slcan (LAWICEL) serial CAN "
                      "adapter with the board behind it, on a new pty ('pty') or a port")
    p.add_argument("--baud", type=int, default=1_000_000, help="UART baud (default 1000000)")
    p.add_argument("--cmd-timeout-ms", type=int, default=None,
                   help="initial command timeout (5..50 ms; default the DBC's 20 ms)")
    p.add_argument("--stride-s", type=float, default=1.0, help="gait stride period (default 1 s)")
    p.add_argument("--still", action="store_true", help="stand still instead of walking")
    p.add_argument("--gait-t0-ns", type=int, default=None,
                   help="gait time origin as time.monotonic_ns() (share it with the IMU "
                        "simulator so both report one gait; default: now)")
    p.add_argument("--clock-drift-ppm", type=float, default=0.0, metavar="PPM",
                   help="the board's crystal against this host's clock, -1000..1000 ppm "
                        "(+ = board fast; default 0): its sample timer and MCU time run on it")
    p.add_argument("--reset-cause", default="POWER_ON",
                   choices=[c.name for c in ResetCause], help="reset cause reported at start")
    p.add_argument("--inject", action="append", default=[], metavar="KIND[=ARG]@SECONDS",
                   help="schedule a fault (see below)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run under SCHED_FIFO priority N when permitted (a real MCU is never "
                        "descheduled; on a busy host this keeps the simulated one on time)")
    p.add_argument("--duration", type=float, default=None,
                   help="exit after this many seconds (default: run until SIGTERM)")
    p.epilog = (p.epilog or "") + (
        "\n\nstdin (when a pipe): a line 'status' is answered on stdout with one JSON line "
        "(t_ns, state, applied_torque_nm, first_fault, latched_faults, last_command_ns, "
        "cmd_timeout_ms, reset_cause, rx_errors); other lines get {\"error\": ...}.")
    return p


def stdin_commands(runner: Stm32SimRunner, lines: Iterable[str],
                   reply: Callable[[str], None]) -> None:
    """The bench's stdin channel, one JSON line answered per command line:

        status               {"state", "applied_torque_nm": [l, r], "first_fault",
                              "mcu_time_us", "t_ns"}
        stats [reset]        Stm32SimRunner.board_stats(reset): the board's measurements
        inject KIND[=ARG]    apply an injection now (kinds as --inject): {"injected", "t_ns"}

    t_ns is time.monotonic_ns() on this host when the command took effect (one clock for every
    process here), so a harness can time the daemon's reaction from its telemetry.
    """
    for line in lines:
        words = line.split()
        if not words:
            continue
        verb = words[0].lower()
        try:
            if verb == "status" and len(words) == 1:
                out: dict[str, Any] = runner.snapshot()
            elif verb == "stats" and words[1:] in ([], ["reset"]):
                out = runner.board_stats(reset=len(words) == 2)
            elif verb == "inject" and len(words) == 2:
                inj = parse_injection(words[1].partition("@")[0])
                at: list[int] = []

                def apply(m: Stm32Model, now: int, inj: Injection = inj,
                          at: list[int] = at) -> list[Frame]:
                    at.append(now)
                    return inj.apply(m, now)

                runner.call(apply)
                out = {"injected": words[1], "t_ns": at[0]}
            else:
                out = {"error": f"unknown command {line.strip()!r}; expected 'status', "
                                "'stats', 'stats reset' or 'inject KIND[=ARG]'"}
        except ValueError as e:
            out = {"error": str(e)}
        reply(json.dumps(out))


def _fine_timer_slack() -> None:
    """Wake on time: a normal thread's 50 us timer slack would jitter the sample timer."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK, 1 ns
    except (OSError, AttributeError):
        pass


def _open_pty_server() -> tuple[int, str, int]:
    from ..transport.uart import open_pty_pair

    master, slave, path = open_pty_pair()
    return master, path, slave


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        injections = [parse_injection(s) for s in args.inject]
        traj: TrajectorySource = (StillStance() if args.still
                                  else FourierGait(stride_s=args.stride_s))
    except ValueError as e:
        print(f"movex-sim stm32: {e}", file=sys.stderr)
        return 2
    keep: list[int] = []  # slave fds we hold open so the pty stays up between clients
    announce: str | None = None
    transport: Transport
    try:
        if args.uart is not None:
            from ..transport.uart import UartTransport

            if args.uart == "pty":
                master, announce, slave = _open_pty_server()
                keep.append(slave)
                transport = UartTransport(master, name=f"uart-pty:{announce}")
            else:
                transport = UartTransport.open(args.uart, args.baud)
                announce = args.uart
        elif args.slcan is not None:
            from .slcan import SlcanAdapterTransport

            if args.slcan == "pty":
                master, announce, slave = _open_pty_server()
                keep.append(slave)
            else:
                import serial

                ser = serial.Serial(args.slcan, baudrate=args.baud, timeout=0)
                master, announce = ser.fileno(), args.slcan
                keep.append(-1)
                _ser_keep = ser  # noqa: F841  (kept alive for the fd)
            transport = SlcanAdapterTransport(master, name=f"slcan-adapter:{announce}")
        else:
            from ..link import LinkSpecError, parse_link
            from ..transport.can import CanTransport

            try:
                spec = parse_link(args.can)
            except LinkSpecError as e:
                print(f"movex-sim stm32: --can: {e}", file=sys.stderr)
                return 2
            if spec.kind != "can":
                print("movex-sim stm32: --can takes INTERFACE:CHANNEL; use --uart for a UART",
                      file=sys.stderr)
                return 2
            transport = CanTransport(interface=spec.interface, channel=spec.channel)
            announce = str(spec)
    except Exception as e:  # noqa: BLE001 - any open failure is reported plainly
        print(f"movex-sim stm32: cannot open the link: {e}", file=sys.stderr)
        return 1

    from ..codec import Param

    boot_config = {}
    if args.cmd_timeout_ms is not None:
        boot_config[Param.CMD_TIMEOUT_MS] = args.cmd_timeout_ms
    try:
        model = Stm32Model(now_ns=time.monotonic_ns(), trajectory=traj,
                           reset_cause=ResetCause[args.reset_cause], boot_config=boot_config,
                           trajectory_t0_ns=args.gait_t0_ns,
                           clock_drift_ppm=args.clock_drift_ppm)
    except ValueError as e:
        what = "--clock-drift-ppm" if "drift" in str(e) else "--cmd-timeout-ms"
        print(f"movex-sim stm32: {what}: {e}", file=sys.stderr)
        transport.close()
        return 2
    if args.rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (PermissionError, OSError, ValueError) as e:
            print(f"movex-sim stm32: SCHED_FIFO {args.rt_priority} not available ({e}); "
                  "running with normal priority", file=sys.stderr)
    _fine_timer_slack()
    runner = Stm32SimRunner(transport, model, injections=injections)

    def _on_signal(signum: int, frame: Any) -> None:
        runner._stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(announce, flush=True)

    def _reply(text: str) -> None:
        print(text, flush=True)

    # only from a pipe: a background job reading its terminal would be stopped (SIGTTIN)
    if sys.stdin is not None and not sys.stdin.closed and not sys.stdin.isatty():
        threading.Thread(target=stdin_commands, args=(runner, sys.stdin, _reply), daemon=True,
                         name="stm32-sim-stdin").start()
    if args.duration is not None:
        threading.Timer(args.duration, runner._stop.set).start()
    try:
        runner.run()
    finally:
        transport.close()
        for fd in keep:
            if fd >= 0:
                os.close(fd)
    return 0
