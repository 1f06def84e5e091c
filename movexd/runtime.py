"""Assembly of the daemon: links, simulators, IMU, telemetry, control socket, systemd, shutdown.

Everything here is I/O at the edges; the decisions live in :mod:`movexd.daemon` and
:mod:`movexd.safety`.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_protocol import codec
from firmware_protocol.client import HandshakeError, RequestError, Stm32Client
from firmware_protocol.transport.base import TransportError

from . import __version__
from .calibration import load_calibration
from .config import Config
from .control import ControlServer
from .control import Refused as ControlRefused
from .control.server import current_peer, socket_in_use
from .controller import ControllerFileError, ControllerSpec, load_controller
from .cycle import BenchRecorder
from .daemon import Daemon
from .imu import ImuError, MountingCalibration
from .instance import DeviceLocks, InstanceLocked, device_key, lock_dir
from .logging import configure as configure_logging
from .logging import get_logger
from .loop import apply_realtime, helper_fifo
from .mcu import McuSession
from .safeio import CONFIG_YAML, FileRefused, read_bounded
from .safety import FaultKind, Mode
from .safety import Refused as SafetyRefused
from .sdnotify import Notifier, WatchdogPinger, watchdog_interval_s
from .signals import install_loop_handlers
from .signals import name as signal_name
from .units import shown

SWITCH_INTERVAL_S = 0.0005
TELEMETRY_MIN_INTERVAL_S = 0.05  # `telemetry` requests: 20 a second in all (monitor: 4)
# requests that change nothing: not operator events (movex-live alone asks 10 times a second)
READ_ONLY_OPS = frozenset({"status", "faults", "telemetry"})

IMU_INJECTIONS = ("imu-stop", "imu-resume", "imu-nan", "imu-invalid", "imu-corrupt",
                  "imu-mute", "imu-unmute", "imu-freeze", "imu-unfreeze", "imu-flip",
                  "imu-unflip")
_IMU_COUNTED = ("imu-nan", "imu-invalid", "imu-corrupt")  # =N: packets to affect


class StartupError(Exception):
    def __init__(self, message: str, exit_code: int = 3) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclasses.dataclass
class SimHardware:
    """The in-process simulators of `movexd --sim`: one gait, one clock origin."""

    stm32: Any
    imu: Any | None
    imu_port: str | None
    # Daemon.post, set once the daemon exists: the test hook ``stall`` runs in the tick thread
    post: Callable[[Callable[[], Any]], Any] | None = None

    def inject(self, kind: str) -> str:
        from firmware_protocol.sim.stm32_runner import parse_injection

        if kind.partition("=")[0] == "stall":
            return self._stall(kind)

        if kind.partition("=")[0] in IMU_INJECTIONS:
            if self.imu is None:
                raise ControlRefused("no simulated IMU in this configuration")
            name, _, arg = kind.partition("=")
            if arg and name not in _IMU_COUNTED:
                raise ControlRefused(f"{name} takes no argument (got {arg!r}); only "
                                     f"{', '.join(_IMU_COUNTED)} take =N packets")
            try:
                n = int(arg) if arg else 1_000_000
            except ValueError:
                n = -1
            if not 1 <= n <= 1_000_000:
                raise ControlRefused(f"{name}={arg}: N must be a whole number of packets from "
                                     "1 to 1000000 (none: until further notice)")
            imu = self.imu
            action = {"imu-stop": imu.stop_stream,
                      "imu-resume": imu.resume_stream,
                      "imu-mute": imu.mute,
                      "imu-unmute": lambda: imu.mute(False),
                      "imu-nan": lambda: imu.inject_nan(n),
                      "imu-invalid": lambda: imu.inject_invalid(n),
                      "imu-corrupt": lambda: imu.inject_corruption(n),
                      "imu-freeze": imu.freeze,
                      "imu-unfreeze": lambda: imu.freeze(False),
                      "imu-flip": imu.flip,
                      "imu-unflip": lambda: imu.flip(False)}[name]
            action()
            return kind
        try:
            inj = parse_injection(kind)
        except ValueError as e:
            raise ControlRefused(f"{e}; IMU kinds: {', '.join(IMU_INJECTIONS)}") from None
        self.stm32.call(lambda m, now: inj.apply(m, now))
        return kind

    def _stall(self, kind: str) -> str:
        """Test hook (not a simulator fault, so not in the help): ``stall=MS[:N]`` makes each
        of the next N ticks (default 1) sleep MS ms in the tick thread, the CPU starvation a
        test needs to see loop overruns and the overrun fault."""
        arg = kind.partition("=")[2]
        ms_text, _, n_text = arg.partition(":")
        try:
            ms, n = float(ms_text), int(n_text or 1)
        except ValueError:
            ms = n = -1
        if not (0 < ms <= 10_000 and 1 <= n <= 1000):
            raise ControlRefused(f"stall={arg!r}: expected stall=MS[:N] with 0 < MS <= 10000 "
                                 "and 1 <= N <= 1000")
        post = self.post
        if post is None:
            raise ControlRefused("stall needs the running daemon")
        left = [n]

        def sleep_once() -> None:
            time.sleep(ms / 1000.0)
            left[0] -= 1
            if left[0] > 0:
                post(sleep_once)  # runs at the next tick (Daemon.post)
        post(sleep_once)
        return kind

    def stop(self) -> None:
        if self.imu is not None:
            self.imu.stop()
        self.stm32.stop()


def _load_controllers(cfg: Config) -> dict[str, ControllerSpec]:
    specs: dict[str, ControllerSpec] = {}
    problems = []
    for name in ("wop", "phi"):
        path = getattr(cfg.controllers, name)
        try:
            spec = load_controller(path)
        except ControllerFileError as e:
            problems.append(f"controllers.{name}: {e}")
            continue
        if spec.mode != name:
            problems.append(f"controllers.{name}: {path} is a {spec.mode} controller; "
                            f"allowed: a {name} controller file")
        specs[name] = spec
    if problems:
        raise StartupError("; ".join(problems), exit_code=2)
    return specs


class Runtime:
    def __init__(self, cfg: Config, args: argparse.Namespace) -> None:
        self.cfg = cfg
        self.args = args
        self.log = get_logger("movexd")
        self.sim: SimHardware | None = None
        self.client: Stm32Client | None = None
        self.imu_session: Any = None
        self.telemetry: Any = None
        self.daemon: Daemon | None = None
        self.server: ControlServer | None = None
        self.notifier = Notifier()
        self.started_ns = time.monotonic_ns()
        self.exit_code = 0
        self.grant: Any = None
        self.locks: DeviceLocks | None = None
        self.sync_pulse: Any = None
        self._ready_sent = False
        self.ready_ms: float | None = None
        self._mcu_answered = False
        self._not_ready_logged = False
        self._telemetry_lock = asyncio.Lock()
        self._signal_tasks: set[asyncio.Task[Any]] = set()
        self._telemetry_next = 0.0

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, cfg: Config, args: argparse.Namespace) -> Runtime:
        configure_logging(cfg.log.level, fmt=cfg.log.format)
        rt = cls(cfg, args)
        specs = _load_controllers(cfg)
        try:
            rt._build(specs)
        except BaseException:
            rt._teardown()
            raise
        return rt

    def _take_locks(self) -> DeviceLocks:
        """Before any hardware is touched: this daemon's devices and socket are its own."""
        cfg, args = self.cfg, self.args
        sock = os.path.abspath(cfg.control.socket)
        resources = [f"control socket {sock}"]
        if not args.sim:  # --sim's simulators live inside this process
            link = cfg.link
            if link.kind == "uart":
                resources.append(f"UART {device_key(link.uart.port)}")
            elif link.can.interface == "slcan":
                resources.append(f"CAN adapter {device_key(link.can.channel)}")
            elif link.can.interface != "virtual":
                resources.append(f"CAN {link.can.interface}:{link.can.channel}")
            if cfg.imu.enabled:
                resources.append(f"IMU {device_key(cfg.imu.port)}")
        try:
            locks = DeviceLocks(lock_dir(sock)).acquire(resources)
            # a daemon older than these locks, or one with its lock directory elsewhere
            if socket_in_use(sock):
                locks.close()
                raise StartupError(f"another daemon is already serving {sock}; nothing was "
                                   "sent to the hardware")
        except InstanceLocked as e:
            raise StartupError(str(e)) from None
        except (OSError, FileExistsError) as e:
            raise StartupError(f"cannot take the device locks: {e}") from None
        for note in locks.notes:
            self.log.warning("device_lock", note=note)
        return locks

    def _build(self, specs: dict[str, ControllerSpec]) -> None:
        cfg, args = self.cfg, self.args
        self.locks = self._take_locks()
        gait_t0 = time.monotonic_ns()
        if args.sim:
            transport = self._start_sim(gait_t0)
        else:
            if args.sim_inject or args.sim_mode != "off" or args.sim_still or \
                    args.sim_drift_ppm:
                raise StartupError("--sim-inject, --sim-mode, --sim-still and --sim-drift-ppm "
                                   "need --sim", exit_code=2)
            transport = self._open_link()
        # no reader thread: until the cycle thread takes the link over, the handshake reads
        # it itself; from then on the cycle thread reads, decodes and answers
        self.client = client = Stm32Client(transport, snapshots=False)
        session = McuSession(client, cfg)
        handshake_error = None
        self._mcu_answered = False
        try:
            ident = session.handshake(timeout_s=2.0)
            self.log.info("mcu_handshake", firmware=".".join(map(str, ident.fw_version)),
                          protocol=".".join(map(str, ident.proto_version)),
                          reset_cause=ident.reset_cause.name,
                          command_timeout_ms=cfg.link.command_timeout_ms,
                          clock=cfg.link.clock, stream_period_us=session.stream_period_us)
        except (HandshakeError, RequestError) as e:
            handshake_error = str(e)
            # a board that answered with another version or schema is up; one that did not
            # answer at all may not be (see _not_ready)
            self._mcu_answered = session.answered
            self.log.error("mcu_handshake_failed", error=handshake_error, link=transport.name)

        # IMU
        imu_reader, imu_error = None, None
        if cfg.imu.enabled:
            port = (self.sim.imu_port if self.sim is not None else None) or cfg.imu.port
            try:
                from .imu import ImuSession

                self.imu_session = ImuSession.open(port, baud=cfg.imu.baud,
                                                   rate_hz=cfg.imu.rate_hz, timeout_s=0.3)
                imu_reader = self.imu_session.cycle_reader()
                self.log.info("imu_streaming", port=port, rate_hz=cfg.imu.rate_hz,
                              baud=cfg.imu.baud)
            except (ImuError, OSError) as e:
                imu_error = str(e)
                self.log.error("imu_unavailable", port=port, error=imu_error,
                               effect="mode phi refused; wop works")
        else:
            imu_error = "imu.enabled is false"

        m = cfg.imu.mounting
        configured = MountingCalibration.from_axes(m.forward, m.right, m.distal)
        cal, note = load_calibration(cfg.calibration.file, configured)
        self.log.info("calibration", note=note)

        # telemetry (never fatal: control without a record is reported, not refused)
        if not args.no_telemetry:
            self.telemetry = self._open_telemetry(specs, client, cal, imu_reader is not None)

        bench = None
        if args.bench_json is not None:
            dur = args.duration or 30.0
            bench = BenchRecorder(int(dur * cfg.loop.rate_hz * 1.2) + 1000)
        self.daemon = d = Daemon(cfg, client, specs, imu_reader=imu_reader, imu_error=imu_error,
                                 calibration=cal, telemetry=self.telemetry,
                                 log=get_logger("tick"), bench=bench, session=session)
        if handshake_error is not None:
            d.stepper.trip(FaultKind.HANDSHAKE, handshake_error, time.monotonic_ns())
            d._faults_found(d.stepper.new_faults[:])  # no loop yet: logged at once
            d.stepper.new_faults.clear()
        if self.sim is not None:
            self.sim.post = d.post

        # Real time: memory locked; every thread SCHED_FIFO a little below the cycle thread.
        # The other threads must be real-time too: the cycle needs the GIL, and a GIL holder
        # preempted by some other process (SCHED_OTHER) would stall it for as long as that
        # process runs (priority inversion through the GIL).
        prio = cfg.loop.sched_fifo_priority
        self.grant = apply_realtime(fifo_priority=None if prio is None else max(1, prio - 10),
                                    cpu=cfg.loop.cpu, mlockall=cfg.loop.mlockall,
                                    whole_process=True)

    def _start_sim(self, gait_t0: int) -> Any:
        from firmware_protocol.sim.gait import FourierGait, StillStance
        from firmware_protocol.sim.stm32 import Stm32Model
        from firmware_protocol.sim.stm32_runner import Stm32SimRunner, parse_injection
        from firmware_protocol.transport.can import CanTransport

        cfg, args = self.cfg, self.args
        if cfg.link.kind != "can" or cfg.link.can.interface != "virtual":
            raise StartupError("--sim needs link.kind: can with link.can.interface: virtual "
                               f"(got {cfg.link.kind}/{cfg.link.can.interface})", exit_code=2)
        stm32_inj, imu_inj = [], []
        for text in args.sim_inject:
            kind = text.partition("@")[0]
            if kind.partition("=")[0] in (*IMU_INJECTIONS, "stall"):
                at = text.partition("@")[2]
                try:
                    imu_inj.append((float(at or 0.0), kind))
                except ValueError:
                    raise StartupError(f"--sim-inject {text!r}: time {at!r} is not a number "
                                       "of seconds", exit_code=2) from None
            else:
                try:
                    stm32_inj.append(parse_injection(text))
                except ValueError as e:
                    raise StartupError(f"--sim-inject: {e}", exit_code=2) from None
        gait = StillStance() if args.sim_still else FourierGait()
        channel = cfg.link.can.channel
        model = Stm32Model(now_ns=time.monotonic_ns(), trajectory=gait, trajectory_t0_ns=gait_t0,
                           clock_drift_ppm=args.sim_drift_ppm)
        runner = Stm32SimRunner(CanTransport(interface="virtual", channel=channel), model,
                                injections=stm32_inj).start()
        imu = imu_port = None
        if cfg.imu.enabled:
            from .imu.sim import (
                REALISTIC_ATTITUDE_NOISE_RAD,
                REALISTIC_GYRO_NOISE_RAD_S,
                SimulatedImu,
            )

            imu = SimulatedImu(gait, epoch_ns=gait_t0, baud=cfg.imu.baud, seed=1,
                               attitude_noise_rad=REALISTIC_ATTITUDE_NOISE_RAD,
                               gyro_noise_rad_s=REALISTIC_GYRO_NOISE_RAD_S)
            imu_port = imu.start_pty()
        self.sim = SimHardware(runner, imu, imu_port)
        self._imu_injections = imu_inj
        return CanTransport(interface="virtual", channel=channel)

    def _open_link(self) -> Any:
        from firmware_protocol.transport.can import CanTransport
        from firmware_protocol.transport.uart import UartTransport

        link = self.cfg.link
        try:
            if link.kind == "uart":
                return UartTransport.open(link.uart.port, link.uart.baud)
            # slcan: no 2 s sleep after opening (CanTransport's default) and python-can's driver
            # with chunked reads: its stock byte-per-call reader cannot keep up with 500 Hz
            return CanTransport(interface=link.can.interface, channel=link.can.channel,
                                bitrate=link.can.bitrate,
                                slcan_chunked=link.can.interface == "slcan")
        except Exception as e:  # python-can and pyserial raise many kinds
            where = (f"UART {link.uart.port} at {link.uart.baud} baud" if link.kind == "uart"
                     else f"CAN {link.can.interface}:{link.can.channel}")
            raise StartupError(f"cannot open the link to the motor board ({where}): {e}") from e

    def _open_telemetry(self, specs: dict[str, ControllerSpec], client: Stm32Client,
                        cal: Any = None, imu: bool = True) -> Any:
        from .telemetry.writer import TelemetryWriter

        cfg = self.cfg
        ident = client.identity
        config_yaml = None
        if cfg.source is not None:  # the text itself: `movex-log replay` parses it again
            try:
                config_yaml = read_bounded(cfg.source, CONFIG_YAML.max_bytes).decode("utf-8")
            except (OSError, FileRefused, UnicodeDecodeError):
                config_yaml = None
        header = {"daemon_version": __version__,
                  "config": _plain(dataclasses.asdict(cfg)),
                  "config_yaml": config_yaml,
                  "controllers": {k: {"path": str(v.path), "provenance": _plain(v.provenance),
                                      "terms": dict(v.coefficients)}
                                  for k, v in specs.items()},
                  "calibration": None if cal is None else cal.to_json(),
                  "imu": imu,
                  "protocol_version": list(codec.PROTOCOL_VERSION),
                  "schema_crc32": codec.SCHEMA_CRC32,
                  "firmware": None if ident is None else {
                      "version": list(ident.fw_version), "protocol": list(ident.proto_version),
                      "reset_cause": ident.reset_cause.name},
                  "sim": bool(self.args.sim)}
        taps = []
        if cfg.lsl.enabled:  # on the writer's thread, never in the tick
            from .telemetry.lsl import LslOutlet, LslUnavailable

            try:
                taps.append(LslOutlet(cfg.lsl.stream_name, rate_hz=cfg.loop.rate_hz,
                                      markers=cfg.lsl.markers))
            except LslUnavailable as e:
                self.log.error("lsl_unavailable", error=str(e),
                               effect="no LSL stream; control and recording go on")
        cap = cfg.telemetry.max_total_mb
        try:
            w = TelemetryWriter(cfg.telemetry.dir, header,
                                max_file_bytes=int(cfg.telemetry.rotate_mb * 1024 * 1024),
                                max_total_bytes=None if cap is None else int(cap * 1024 * 1024),
                                buffer_records=cfg.telemetry.buffer_records, taps=taps).start()
            self.log.info("telemetry", dir=str(cfg.telemetry.dir), lsl=bool(taps))
        except OSError as e:
            self.log.error("telemetry_unavailable", dir=str(cfg.telemetry.dir), error=str(e),
                           effect="control runs; nothing is recorded")
            return None
        sp = cfg.sync_pulse
        if sp.enabled:
            from .sync_pulse import GpiodLine, SyncPulse, SyncPulseUnavailable

            try:
                self.sync_pulse = SyncPulse(GpiodLine(sp.chip, sp.line, active_low=sp.active_low),
                                            w.sync_edge, interval_s=sp.interval_s,
                                            line_name=f"{sp.chip}:{sp.line}").start()
            except SyncPulseUnavailable as e:
                self.log.error("sync_pulse_unavailable", error=str(e),
                               effect="no sync pulse; control and recording go on")
        return w

    # ------------------------------------------------------------------ serve
    async def serve(self) -> int:
        d, cfg = self.daemon, self.cfg
        assert d is not None
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        def on_stop(signum: int) -> None:
            self.log.warning("signal", signal=signal_name(signum),
                             effect="stopping: fade, disarm, close telemetry, remove the socket")
            stop.set()

        def on_disarm(signum: int) -> None:
            self.log.warning("signal", signal=signal_name(signum),
                             effect="disarm: fade to zero, mode off; the daemon keeps running")
            task = loop.create_task(d.set_mode("off"))
            self._signal_tasks.add(task)
            task.add_done_callback(self._signal_tasks.discard)

        install_loop_handlers(loop, on_stop, on_disarm)
        try:
            self.server = ControlServer(cfg.control.socket, self.handle, group=cfg.control.group)
            os.makedirs(os.path.dirname(os.path.abspath(cfg.control.socket)), exist_ok=True)
            await self.server.start()
        except (OSError, RuntimeError) as e:
            self.log.error("control_socket_unavailable", path=str(cfg.control.socket),
                           error=str(e))
            self._teardown()
            print(f"movexd: cannot serve the control socket {cfg.control.socket}: {e}",
                  file=sys.stderr)
            return 3
        if self.server.group_warning:
            self.log.warning("control_group", note=self.server.group_warning)
        # a short switch interval: the cycle thread waits at most this long for the GIL when
        # another thread holds it (CPython's default is 5 ms, two periods)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        d.start()
        grant = d.cycle.grant
        # Every other thread (asyncio, telemetry, simulators, and threads started since, such
        # as numpy's BLAS) runs FIFO just below the cycle: see movexd.loop.helper_fifo for
        # why. Without the privilege they stay as they are.
        cycle_ids = {t.native_id for t in threading.enumerate() if t.name == "movexd-cycle"}
        prio = cfg.loop.sched_fifo_priority
        helpers_rt = 0
        if prio is not None and grant is not None and grant.sched_fifo_priority is not None:
            helpers_rt = sum(helper_fifo(int(tid), max(1, prio - 10))
                             for tid in os.listdir("/proc/self/task")
                             if int(tid) not in cycle_ids)
        self.log.info("ready", socket=str(cfg.control.socket), rate_hz=cfg.loop.rate_hz,
                      clock=cfg.link.clock,
                      realtime=self.grant.as_dict() if self.grant else None,
                      cycle_thread=grant.as_dict() if grant else None,
                      imu=d.imu is not None, sim=bool(self.args.sim),
                      helper_threads_fifo=helpers_rt,
                      startup_ms=round((time.monotonic_ns() - self.started_ns) / 1e6, 1))
        self._maybe_ready()
        tasks = [asyncio.create_task(self._supervise(stop))]
        if self.args.duration is not None:
            loop.call_later(self.args.duration, stop.set)
        if self.sim is not None:
            for at, kind in getattr(self, "_imu_injections", []):
                loop.call_later(at, self.sim.inject, kind)
        if self.args.sim and self.args.sim_mode != "off":
            tasks.append(asyncio.create_task(self._sim_start_mode(self.args.sim_mode)))
        await stop.wait()
        await self._shutdown()
        for t in tasks:
            t.cancel()
        return self.exit_code

    async def _sim_start_mode(self, mode: str) -> None:
        d = self.daemon
        assert d is not None
        try:
            await d.set_mode(mode)
            self.log.info("sim_mode", mode=mode, loa_percent=d.safety.loa_target * 100)
        except SafetyRefused as e:
            self.log.error("sim_mode_refused", mode=mode, reason=str(e))

    async def _supervise(self, stop: asyncio.Event) -> None:
        """Watchdog pings while the loop is healthy, STATUS= and the status line."""
        d = self.daemon
        assert d is not None
        pinger = WatchdogPinger(self.notifier, watchdog_interval_s())
        interval = self.args.status_interval
        if interval is None:
            interval = 1.0 if self.args.sim else 0.0
        next_line = time.monotonic() + interval if interval else math.inf
        last_ticks, last_t = d.ticks, time.monotonic()
        last_status = ""
        stale_limit_ns = max(100_000_000, 20 * cfg_period(self.cfg))
        while not stop.is_set():
            await asyncio.sleep(0.05)
            now_ns = time.monotonic_ns()
            healthy = d.last_tick_ns > 0 and now_ns - d.last_tick_ns < stale_limit_ns
            pinger.poll(now_ns, healthy)
            self._maybe_ready()
            text = self._status_text()
            if text != last_status:
                self.notifier.status(text)
                last_status = text
            if time.monotonic() >= next_line:
                t = time.monotonic()
                rate = (d.ticks - last_ticks) / (t - last_t)
                last_ticks, last_t = d.ticks, t
                print(self._status_line(rate), flush=True)
                d.stepper.peak_tau = 0.0
                next_line += interval

    def _not_ready(self) -> str | None:
        """Why READY=1 is withheld: the board must have answered the handshake and a configured
        IMU must stream. A board that answered with a version or schema mismatch counts as up:
        the daemon then runs with the handshake fault latched, refuses to arm, and says why in
        `movexctl status` and STATUS= (a restart cannot cure a mismatch; docs/operating.md)."""
        c, d = self.client, self.daemon
        if c is None or d is None:
            return "starting"
        if not c.handshake_ok and not self._mcu_answered:
            return ("no MCU handshake (" + (c.handshake_error or "not connected")
                    + "); movexctl clear retries")
        if self.cfg.imu.enabled and d.imu is None:
            return f"IMU unavailable ({d.imu_error}); fix it or set imu.enabled: false"
        return None

    def _maybe_ready(self) -> None:
        if self._ready_sent:
            return
        why = self._not_ready()
        if why is None:
            self._ready_sent = True
            self.ready_ms = round((time.monotonic_ns() - self.started_ns) / 1e6, 1)
            self.notifier.ready(self._status_text())
        elif not self._not_ready_logged:
            self._not_ready_logged = True
            self.log.error("not_ready", reason=why, effect="READY=1 withheld from systemd")

    def _status_text(self) -> str:
        d = self.daemon
        if d is None:
            return "starting"
        f = d.safety.fault
        why = None if self._ready_sent else self._not_ready()
        return ((f"not ready: {why}; " if why else "")
                + f"mode {d.safety.target_mode.value}, LOA {d.safety.loa * 100:.0f} %, "
                + (f"FAULT {f.kind.value}: {f.detail}" if f else "no fault"))

    def _status_line(self, rate: float) -> str:
        d = self.daemon
        assert d is not None
        s = d.safety
        st = d.stepper
        f = s.fault
        el = (time.monotonic_ns() - self.started_ns) / 1e9
        tel = d.telemetry.dropped if d.telemetry is not None else "off"
        return (f"[{el:6.1f}s] mode={s.target_mode.value:<4} LOA={s.loa * 100:5.1f}% "
                f"rate={rate:6.1f}Hz overruns={d.cycle.overruns} "
                f"peak|tau|={st.peak_tau:5.2f}Nm theta_r={st.theta_r:+.3f} phi="
                + (f"{st.phi:+.3f}" if math.isfinite(st.phi) else "  n/a ")
                + f" dropped={tel} fault=" + (f"{f.kind.value} ({f.detail})" if f else "none"))

    async def _shutdown(self) -> None:
        d = self.daemon
        assert d is not None
        self.notifier.stopping("fading out")
        t0 = time.monotonic()
        try:
            await d.request("disarm", timeout_s=0.5)
        except SafetyRefused:
            pass
        # wait for the fade (≤ ramps.stop_fade_s) and the MCU disarm the cycle then sends
        while (d.safety.armed or d.mcu_armed) and time.monotonic() - t0 < 0.6:
            await asyncio.sleep(0.005)
        fade_s = time.monotonic() - t0
        # one more cycle, so that the record ends with the board disarmed too
        ticks = d.ticks
        while d.ticks == ticks and time.monotonic() - t0 < 0.7:
            await asyncio.sleep(0.002)
        if self.server is not None:
            await self.server.close()
        self._teardown()
        sched = d.cycle.stats()
        summary = {"ticks": d.ticks, **{k: sched.get(k) for k in ("overruns", "missed")},
                   "seconds": round((time.monotonic_ns() - self.started_ns) / 1e9, 2),
                   "fade_s": round(fade_s, 3),
                   "faults": [f["kind"] for f in d.fault_log],
                   "telemetry_dropped": None if d.telemetry is None else d.telemetry.dropped,
                   "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
        self.log.info("stopped", **summary)
        if self.args.sim or self.args.duration is not None:
            print("summary: " + " ".join(f"{k}={v}" for k, v in summary.items()), flush=True)
        if self.args.bench_json is not None and d.cycle.bench is not None:
            from .cli import write_bench

            ru = resource.getrusage(resource.RUSAGE_SELF)
            write_bench(self.args.bench_json, d.cycle.bench, self.cfg.loop.period_ns,
                        {"cpu_s": ru.ru_utime + ru.ru_stime, "rss_mb": ru.ru_maxrss / 1024,
                         "seconds": summary["seconds"], "clock": self.cfg.link.clock,
                         "ready_ms": self.ready_ms})

    def _teardown(self) -> None:
        if self.daemon is not None:
            self.daemon.stop()  # the cycle thread gives the link back
        c = self.client
        if c is not None:
            try:
                if c.handshake_ok:
                    c.request(codec.Op.DISARM, timeout_s=0.3)
            except (RequestError, OSError, TransportError):
                pass  # the board's command timeout has zeroed the torque anyway
            c.close()
            self.client = None
        if self.imu_session is not None:
            try:
                self.imu_session.close()
            except (ImuError, OSError):
                pass
            self.imu_session = None
        if self.sync_pulse is not None:
            self.sync_pulse.stop()
            self.sync_pulse = None
        if self.telemetry is not None:
            self.telemetry.close()
        if self.sim is not None:
            self.sim.stop()
            self.sim = None
        if self.locks is not None:  # last: the devices are left alone by now
            self.locks.close()
            self.locks = None

    # ------------------------------------------------------------------ control requests
    async def handle(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        """One control request; every one but the read-only ops becomes an operator event
        (telemetry and log): who asked, what, and what came of it."""
        if op in READ_ONLY_OPS:
            return await self._dispatch(op, args)
        peer = current_peer.get()
        try:
            result = await self._dispatch(op, args)
        except ControlRefused as e:
            self._event(op, args, peer, "refused", e.reason)
            raise
        except Exception as e:
            self._event(op, args, peer, "error", f"{type(e).__name__}: {e}")
            raise
        self._event(op, args, peer, "ok", str(result.get("message", "")))
        return result

    def _event(self, op: str, args: dict[str, Any], peer: Any, result: str,
               message: str) -> None:
        uid = None if peer is None else peer.uid
        pid = None if peer is None else peer.pid
        if self.telemetry is not None:
            self.telemetry.event(op, uid=uid, args=dict(args), result=result, message=message)
        log = self.log.info if result == "ok" else self.log.warning
        log("command", op=op, args=args, uid=uid, pid=pid, result=result, message=message)

    async def _dispatch(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        d = self.daemon
        assert d is not None
        s = d.safety
        try:
            if op == "status":
                return d.status()
            if op == "mode":
                want = Mode(args["mode"])
                await d.set_mode(want)
                # judged after the tick that applied it: a fault found in that same tick (the
                # IMU gone stale as PHI fades in, say) leaves the mode off, and that is a refusal
                await d.run_in_tick(lambda: None)
                if s.target_mode is not want and want is not Mode.OFF:
                    f = s.fault
                    raise ControlRefused(
                        f"mode {want.value} did not take effect: "
                        + (f"faulted ({f.kind.value}: {f.detail}); `movexctl clear` first"
                           if f is not None else f"the daemon is in mode {s.target_mode.value}"))
                return {"mode": s.target_mode.value,
                        "message": f"mode {s.target_mode.value}"
                        + (" (cross-fading)" if s.crossfading else "")}
            if op == "mark":
                text = str(args["text"])
                return {"mark": text, "message": f"marked: {text}"}
            if op == "subject":
                sid = str(args["id"])
                raw_kg = args.get("mass_kg")
                kg = None if raw_kg is None else float(raw_kg) + 0.0
                if kg is not None:
                    new_kg = kg
                    await d.set_mass(new_kg)
                d.subject_id = sid
                return {"subject": sid, "mass_kg": s.body_mass_kg,
                        "message": f"subject {sid}" + (f", body mass {shown(kg, 'kg')}"
                                                       if kg is not None else "")}
            if op == "arm":
                await d.arm()
                return {"mode": s.target_mode.value, "message": "armed (mode zero)"}
            if op == "disarm":
                await d.set_mode("off")
                return {"mode": "off", "message": "disarming: torque fades to zero"}
            if op == "loa":
                pct = float(args["percent"]) + 0.0  # -0 is 0
                lmax = s.limits.loa_max
                if pct > lmax * 100:  # judged in percent, as it was asked
                    raise ControlRefused(f"LOA {shown(pct, '%')} is above the configured "
                                         f"maximum of {shown(lmax * 100, '%')} "
                                         "(limits.loa_max_percent)")
                # pct/100 can land one rounding step above the maximum it equals
                await d.set_loa(min(pct / 100.0, lmax))
                return {"loa_target_percent": pct,
                        "message": f"LOA target {shown(pct, '%')} (ramping at "
                                   f"{shown(self.cfg.ramps.loa_rate_per_s * 100, '%/s')})"}
            if op == "mass":
                kg = float(args["kg"]) + 0.0
                await d.set_mass(kg)
                return {"mass_kg": kg, "message": f"body mass {shown(kg, 'kg')}"}
            if op == "clear":
                r = await d.clear()
                return {**r, "mode": "off", "message": "fault cleared; mode off (arm again)"
                        if r["cleared"] else "no fault to clear"}
            if op == "faults":
                return d.faults()
            if op == "reload":
                # the files the configuration names, read and judged as at start; nothing
                # changes unless both are valid
                loop = asyncio.get_running_loop()
                try:
                    specs = await loop.run_in_executor(None, _load_controllers, self.cfg)
                except StartupError as e:
                    raise ControlRefused(f"reload refused, the controllers in use stay: {e}"
                                         ) from None
                r = await d.reload(specs)
                if self.telemetry is not None:
                    self.telemetry.event("controllers", args={
                        k: {"path": str(v.path), "terms": dict(v.coefficients)}
                        for k, v in specs.items()}, message="controller files reloaded")
                return {**r, "message": f"reloaded {r['wop']} and {r['phi']}: cross-fading "
                                        f"over {shown(r['crossfade_s'], 's')}"}
            if op == "test_torque":
                r = await d.test_torque(str(args["joint"]), float(args["torque_nm"]),
                                        float(args["seconds"]))
                return {**r, "message": (
                    f"{r['joint']} hip: {shown(r['torque_nm'], 'N·m')} for "
                    f"{shown(r['seconds'], 's')}: command peaked at "
                    f"{shown(round(r['peak_command_nm'], 3), 'N·m')}, the board measured "
                    f"{shown(round(r['peak_measured_nm'], 3), 'N·m')}; the {r['joint']} hip "
                    f"moved {math.degrees(r['moved_rad']):+.1f}° (flexion positive); mode off")}
            if op == "calibrate":
                r = await d.calibrate()
                n = r["samples"]
                return {**r, "message": (
                    f"calibrated: encoder zeros L {math.degrees(r['theta_zero_l_rad']):+.2f}° "
                    f"R {math.degrees(r['theta_zero_r_rad']):+.2f}° from {n['joint']} joint "
                    "states; " + (f"IMU mounting refined from {n['imu']} samples"
                                  if r["imu"] else "no IMU") + f"; saved to {r['saved']}")}
            if op == "telemetry":
                # The heaviest request (rows built and encoded under the GIL the tick needs):
                # one at a time and at most 1/TELEMETRY_MIN_INTERVAL_S a second in all, so a
                # flood of them cannot starve the loop (found by the HIL socket-abuse case).
                async with self._telemetry_lock:
                    wait = self._telemetry_next - time.monotonic()
                    if wait > 0:
                        await asyncio.sleep(wait)
                    self._telemetry_next = time.monotonic() + TELEMETRY_MIN_INTERVAL_S
                    return d.recent_samples(int(args.get("max", 500)),
                                            int(args.get("since_ns", 0)))
            if op == "sim_inject":
                if self.sim is None:
                    raise ControlRefused("sim_inject works only when movexd runs with --sim")
                return {"injected": self.sim.inject(str(args["kind"]))}
        except SafetyRefused as e:
            raise ControlRefused(str(e)) from None
        raise ControlRefused(f"op {op!r} is not handled by this daemon")


def cfg_period(cfg: Config) -> int:
    return cfg.loop.period_ns


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)



