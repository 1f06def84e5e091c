"""The systemd notify protocol (sd_notify(3)), implemented from scratch.

A notification is one datagram of newline-separated ``KEY=VALUE`` lines sent to the
``AF_UNIX`` socket named by ``$NOTIFY_SOCKET``; a leading ``@`` names a socket in the
abstract namespace (the ``@`` becomes a NUL byte). When the variable is unset (not started
by systemd, or ``NotifyAccess=none``) every call is a cheap no-op, so the daemon calls these
unconditionally.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier", "WatchdogPinger", "watchdog_interval_s"]


def _address(raw: str) -> str | bytes:
    if raw.startswith("@"):
        return b"\0" + raw[1:].encode()
    return raw


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog period systemd expects pings within, in seconds, or None if disabled.

    Per sd_watchdog_enabled(3): ``$WATCHDOG_USEC`` gives the period; ``$WATCHDOG_PID``, when
    set, must be our pid (a child that inherited the variables must not ping for its parent).
    Ping at half this period or faster.
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    return value / 1e6


class Notifier:
    """Sends notifications to the service manager; a no-op without ``$NOTIFY_SOCKET``.

    ``Notifier()`` reads the environment; ``Notifier(socket_path)`` targets a socket explicitly
    (tests). Send errors are swallowed and counted in ``errors``: a lost notification must
    never take the control loop down (systemd's watchdog then acts, which is the point).
    """

    def __init__(self, notify_socket: str | None = None, *,
                 environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        raw = notify_socket if notify_socket is not None else env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = _address(raw) if raw else None
        self._sock: socket.socket | None = None
        self.errors = 0
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines; returns True if it was sent."""
        if self._address is None:
            return False
        payload = "\n".join(f"{k}={_clean(v)}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(payload, self._address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(STOPPING=1)
        return self.notify(STOPPING=1, STATUS=status)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _clean(value: str | int) -> str:
    # A newline would start a new assignment: keep STATUS text on one line.
    return str(value).replace("\n", " ")


class WatchdogPinger:
    """Pings ``WATCHDOG=1`` at half the systemd period, but only while the caller says healthy.

    The daemon calls ``poll(now_ns, healthy)`` from its loop (cheap: one comparison most
    ticks). A stalled loop stops calling, an unhealthy one passes ``healthy=False``; either way
    the pings stop and systemd kills and restarts the service.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None) -> None:
        self._notifier = notifier
        self._period_ns = int(interval_s * 1e9 / 2) if interval_s else None
        self._last_ns: int | None = None
        self.pings = 0

    @property
    def enabled(self) -> bool:
        return self._period_ns is not None and self._notifier.enabled

    def poll(self, now_ns: int, healthy: bool) -> bool:
        if self._period_ns is None or not healthy:
            return False
        if self._last_ns is not None and now_ns - self._last_ns < self._period_ns:
            return False
        self._last_ns = now_ns
        if self._notifier.watchdog():
            self.pings += 1
            return True
        return False
