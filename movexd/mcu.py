"""The motor board's life as the daemon sees it: handshake, clocking, armed state, reboots, its
faults and the health of the link. One module for the MCU lifecycle, as Klipper's host has.

Two sides, one object:

* start-up and the asyncio thread (:meth:`McuSession.handshake`, :meth:`arm`, :meth:`clear`):
  request/reply with the board; they block (or are awaited) and never run in the cycle;
* the cycle thread (:meth:`McuSession.cycle`): once per cycle, judge what the client decoded
  (STATUS, TIME_SYNC, VERSION, corrupted frames) and return the findings that latch a fault.
  It only reads the client's state and keeps small counters; it sends nothing but a DISARM.

The board's clock: with ``link.clock: board`` the handshake sets STREAM_PERIOD_US to the loop
period, so the board samples on its timer and the cycle follows its pairs; after a reboot the
board streams host-clocked again until the next handshake (the client follows its REPLY).
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Any

from firmware_protocol import codec
from firmware_protocol.client import (
    FirmwareIdentity,
    HandshakeError,
    RequestError,
    Status,
    Stm32Client,
)
from firmware_protocol.codec import Op, Param, Result, State

from .config import Config
from .safety import FaultKind, Refused

# How long after an ARM reply a STATUS may still show the board as IDLE (it is sent at 50 Hz).
STATUS_GRACE_NS = 60_000_000
# Corrupted frames from the board: the firmware's own rule for the other direction (RX_ERRORS:
# 8 bad frames within 100 ms). Judged every LINK_EVERY cycles (the client's health view is not
# free).
LINK_ERRORS = 8
LINK_WINDOW_NS = 100_000_000
LINK_EVERY = 10

Finding = tuple[FaultKind, str]


class McuSession:
    def __init__(self, client: Stm32Client, cfg: Config) -> None:
        self.client = client
        self.cfg = cfg
        self.board_clocked = cfg.link.clock == "board"
        self.stream_period_us = round(1e6 / cfg.loop.rate_hz) if self.board_clocked else 0
        self.armed = False  # the board is ARMED as far as we know (we armed it, it did not say
        self.armed_ns = 0   # otherwise since)
        self.handshake_seen = client.handshake_ok
        self.cleared_ns = 0  # receive time of the board's last CLEAR reply
        self.error: str | None = None  # why the last handshake failed
        self.answered = False  # the board answered the last handshake (even with a mismatch)
        self._reset_wait = 0
        self._reset_suspect_ns = 0
        self._last_status = client.status
        self._link_errs: deque[tuple[int, int]] = deque()
        self._cycles = 0

    # ------------------------------------------------------------------ handshake (blocking)
    def handshake(self, timeout_s: float = 1.0) -> FirmwareIdentity:
        """HELLO (version and schema checked), the command timeout, then the clocking. Raises
        HandshakeError (the board answered, with another version or schema) or RequestError
        (no answer)."""
        c = self.client
        self.answered = False
        try:
            ident = c.handshake(timeout_s)
        except HandshakeError as e:
            self.answered = True
            self.error = str(e)
            raise
        except RequestError as e:
            self.error = str(e)
            raise
        self.answered = True
        c.set_config(Param.CMD_TIMEOUT_MS, self.cfg.link.command_timeout_ms)
        c.set_config(Param.STREAM_PERIOD_US, self.stream_period_us)
        self.error = None
        self.handshake_seen = True
        return ident

    async def rehandshake(self) -> None:
        """After a reboot or a refused start: the handshake again, off the event loop."""
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(None, self.handshake, 1.0)
        except (HandshakeError, RequestError) as e:
            raise Refused(f"MCU handshake failed: {e}") from None

    # ------------------------------------------------------------------ requests (asyncio)
    async def request(self, op: Op, value: int = 0, what: str = "") -> Any:
        fut = self.client.submit(op, value=value)
        try:
            reply = await asyncio.wait_for(asyncio.wrap_future(fut), 1.0)
        except TimeoutError:
            raise Refused(f"the MCU did not answer {op.name} within 1 s") from None
        except RequestError as e:
            raise Refused(f"the MCU did not answer {op.name} ({e}){what}") from None
        return reply

    async def arm(self) -> Any:
        """ARM on the board (its schema CRC as the key); the reply, OK or refused."""
        if not self.client.handshake_ok:
            raise Refused("the MCU handshake has not succeeded: "
                          f"{self.client.handshake_error or 'not connected'}")
        reply = await self.request(Op.ARM, codec.u32_to_i32(self.client.schema_crc32),
                                   "; check the link to the motor board")
        if reply.result != Result.OK:
            raise Refused(f"the MCU refused ARM: {Result(reply.result).name}")
        return reply

    async def clear(self) -> int:
        """CLEAR a fault latched on the board, if it has one; the reply's receive time (0: the
        board had nothing to clear)."""
        st = self.client.status
        if st is None or st.state != State.FAULT:
            return 0
        reply = await self.request(Op.CLEAR, what="; the fault stays latched: check the link "
                                   "to the motor board")
        if reply.result != Result.OK:
            raise Refused(f"the MCU refused CLEAR: {Result(reply.result).name} (the cause is "
                          "still present)")
        return int(reply.rx_ns)

    def mark_armed(self, now_ns: int) -> None:
        """In the cycle thread, once ARM was answered OK."""
        self.armed = True
        self.armed_ns = now_ns

    # ------------------------------------------------------------------ the cycle
    def cycle(self, now_ns: int) -> list[Finding]:
        """What the board's messages since the last cycle mean; findings latch a fault."""
        c = self.client
        found: list[Finding] = []
        # a reboot first: its STATUS then shows IDLE, and the cause is the reset
        if (self.handshake_seen and not c.handshake_ok) or self._reset_suspect_ns:
            # heartbeats only from now; latch once the VERSION the rebooted board sends right
            # after the TIME_SYNC that revealed the reboot names the cause
            self.armed = False
            ident, sync = c.identity, c.mcu_time
            since = max(sync[1] if sync is not None else 0, self._reset_suspect_ns)
            fresh = ident is not None and ident.rx_ns >= since and since > 0
            if fresh or self._reset_wait >= 2:
                self.handshake_seen = False
                self._reset_wait = 0
                self._reset_suspect_ns = 0
                cause = ident.reset_cause.name if fresh and ident else "not reported yet"
                found.append((FaultKind.MCU_RESET, f"MCU reset detected (reset cause {cause});"
                                                   " handshake lost"))
            else:
                self._reset_wait += 1
        st = c.status
        if st is not self._last_status and st is not None:
            found += self._status(st, self._last_status)
            self._last_status = st
        self._cycles += 1
        if self._cycles % LINK_EVERY == 0:
            bad = self._check_link(now_ns)
            if bad is not None:
                found.append(bad)
        return found

    def _status(self, st: Status, prev: Status | None) -> list[Finding]:
        if st.state == State.FAULT:
            self.armed = False
            # a STATUS received before the board's CLEAR reply predates the CLEAR
            if st.rx_ns > self.cleared_ns:
                return [(FaultKind.MCU_FAULT, f"MCU latched {st.first_fault.name} (active "
                                              f"{[f.name for f in st.active_faults]})")]
            return []
        if self.armed and st.state != State.ARMED and \
                st.rx_ns > self.armed_ns + STATUS_GRACE_NS:
            self.armed = False
            # STATUS comes first after a boot, before the TIME_SYNC that tells the client; a
            # counter restarted at 0 means a reset: cycle() names its cause
            if st.counter == 0 and prev is not None and prev.counter != 255:
                self._reset_suspect_ns = st.rx_ns
                return []
            return [(FaultKind.MCU_FAULT, "MCU left ARMED unexpectedly (state "
                                          f"{State(st.state).name})")]
        return []

    def _check_link(self, now_ns: int) -> Finding | None:
        h = self.client.health
        errs = h.decode_errors + h.transport_bad_frames
        w = self._link_errs
        w.append((now_ns, errs))
        while len(w) > 1 and now_ns - w[1][0] >= LINK_WINDOW_NS:
            w.popleft()
        n = errs - w[0][1]
        if n >= LINK_ERRORS:
            span = (now_ns - w[0][0]) / 1e6
            w.clear()
            return (FaultKind.LINK, f"{n} corrupted frames from the MCU within {span:.0f} ms "
                                    f"(tolerance {LINK_ERRORS - 1} per "
                                    f"{LINK_WINDOW_NS // 1_000_000} ms)")
        return None

    def send(self, armed_output: bool, tau_l: float, tau_r: float) -> None:
        """This cycle's command: torque while the board is armed and the step wants it,
        heartbeats otherwise; a DISARM once the step no longer wants it."""
        c = self.client
        if self.armed and not armed_output:
            # faded out (or faulted): zero went out last cycle; leave ARMED on the board too
            self.armed = False
            c.submit(Op.DISARM)
        if self.armed:
            c.send_torque(tau_l, tau_r, 1)
        else:
            c.send_heartbeat()
