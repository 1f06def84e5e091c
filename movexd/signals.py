"""What each signal does to the daemon: one purpose, or the SIGTERM path. Nothing kills it mid-step.

* SIGUSR1 **disarms** (fade to zero, mode off) and the daemon keeps running: a stop for an
  operator who cannot reach the control socket (``sudo systemctl kill -s SIGUSR1 movexd``).
* Every other signal whose default action would end or stop the process takes the **SIGTERM
  path**: fade within ``ramps.stop_fade_s``, DISARM to the board, telemetry closed with its end
  record, control socket removed, exit 0. That includes SIGHUP (a closed terminal; there is no
  reload by signal), SIGQUIT, SIGUSR2, the timer signals, SIGIO, SIGPWR, SIGXCPU, the terminal
  stop signals (a stopped daemon would leave the wearer to the firmware's timeout) and the
  real-time signals.
* Left alone: signals that are ignored by default (SIGCHLD, SIGWINCH, SIGURG, SIGCONT), SIGPIPE
  and SIGXFSZ (Python ignores them; the write fails with EPIPE/EFBIG and is handled there), the
  uncatchable SIGKILL and SIGSTOP, and the signals of a fault in the process itself (SIGSEGV,
  SIGBUS, SIGFPE, SIGILL, SIGABRT, SIGTRAP, SIGSYS): a process in that state cannot run the
  fade, so the firmware's command timeout zeroes the torque and systemd restarts it into off.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from types import FrameType

DISARM_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGUSR1,)

# POSIX default action "terminate", "core" or "stop" (signal(7)), catchable, asynchronous.
_NAMED_STOPS = ("SIGHUP", "SIGINT", "SIGQUIT", "SIGTERM", "SIGUSR2", "SIGALRM", "SIGVTALRM",
                "SIGPROF", "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGXCPU", "SIGTSTP", "SIGTTIN",
                "SIGTTOU")


def stop_signals() -> tuple[int, ...]:
    """The signals that take the SIGTERM path on this platform (named ones, then SIGRTMIN..MAX)."""
    out = [int(getattr(signal, n)) for n in _NAMED_STOPS if hasattr(signal, n)]
    out += list(range(int(signal.SIGRTMIN), int(signal.SIGRTMAX) + 1))
    return tuple(dict.fromkeys(out))  # SIGIO == SIGPOLL on Linux: once


def name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        rt = signum - int(signal.SIGRTMIN)
        return f"SIGRTMIN+{rt}" if rt else "SIGRTMIN"


class StopRequested(BaseException):
    """Raised in the main thread when a stop signal arrives before the event loop runs, so that
    start-up unwinds through its teardown (BaseException: no ``except Exception`` swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {name(signum)} during start-up")
        self.signum = signum


def install_startup_handlers() -> None:
    """Until the loop takes over: a stop signal unwinds start-up; SIGUSR1 is noted and ignored
    (nothing is armed before the loop runs)."""

    def stop(signum: int, _frame: FrameType | None) -> None:
        raise StopRequested(signum)

    for s in stop_signals():
        signal.signal(s, stop)
    for s in DISARM_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)


def install_loop_handlers(loop: object, on_stop: Callable[[int], None],
                          on_disarm: Callable[[int], None]) -> None:
    """Route every signal of the policy into the asyncio loop (``loop.add_signal_handler``)."""
    add = loop.add_signal_handler  # type: ignore[attr-defined]
    for s in stop_signals():
        add(s, on_stop, s)
    for s in DISARM_SIGNALS:
        add(s, on_disarm, s)
