"""A small blocking client for the control socket (used by movexctl and tests)."""

from __future__ import annotations

import errno
import math
import os
import socket
import stat
from typing import Any

from movexd.control.protocol import HEADER, MAX_RESPONSE_BYTES, decode, encode

__all__ = ["ControlClient", "ControlError", "Unreachable", "DEFAULT_SOCKET", "default_socket",
           "check_socket_path", "check_timeout"]

DEFAULT_SOCKET = "/run/movexd/control.sock"


def default_socket() -> str:
    return os.environ.get("MOVEXD_SOCKET") or DEFAULT_SOCKET


class Unreachable(Exception):
    """The daemon cannot be reached; ``hint`` says the likely cause."""

    def __init__(self, path: str, reason: str, hint: str) -> None:
        super().__init__(f"cannot reach movexd at {path}: {reason}")
        self.path, self.reason, self.hint = path, reason, hint


class ControlError(Exception):
    """The daemon answered with ``{"ok": false, "error": {...}}``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


# sockaddr_un.sun_path holds 108 bytes with the terminating NUL.
MAX_SOCKET_PATH_BYTES = 107
MAX_TIMEOUT_S = 3600.0
_RUN_HINT = "is movexd running? (systemctl status movexd)"
_PATH_HINT = ("give the daemon's control socket: control.socket in its configuration, "
              f"default {DEFAULT_SOCKET} (--socket PATH or MOVEXD_SOCKET)")
_GROUP_HINT = ("you must be root or in the daemon's group (sudo usermod -aG movex $USER, "
               "then log in again)")


def check_socket_path(path: str) -> str:
    """``path`` if it can name a Unix socket at all; ValueError saying why not."""
    if not path:
        raise ValueError("the socket path is empty")
    if "\0" in path:
        raise ValueError("the socket path contains a NUL byte")
    n = len(os.fsencode(path))
    if n > MAX_SOCKET_PATH_BYTES:
        raise ValueError(f"the socket path is {n} bytes long: a Unix socket path holds at most "
                         f"{MAX_SOCKET_PATH_BYTES}")
    return path


def check_timeout(seconds: float) -> float:
    """``seconds`` if it is a usable socket timeout; ValueError saying what is allowed."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or \
            not math.isfinite(seconds) or not 0 < seconds <= MAX_TIMEOUT_S:
        raise ValueError(f"timeout {seconds!s} s is out of range: allowed more than 0 and up "
                         f"to {MAX_TIMEOUT_S:g} s")
    return float(seconds)


def _what_is(path: str) -> tuple[str, str] | None:
    """(kind, words) for what is at ``path`` if it is not a socket; None for a socket.

    kind is "missing", "denied", "unreachable" or "other" (a file that is not a socket).
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        parent = os.path.dirname(path) or "."
        return ("missing", "nothing is there" if os.path.isdir(parent)
                else f"there is no directory {parent}")
    except NotADirectoryError:
        return "unreachable", "a part of the path is not a directory"
    except PermissionError:
        return "denied", "permission denied on a directory on the way"
    except OSError as exc:
        return "unreachable", f"it cannot be examined ({exc.strerror})"
    mode = st.st_mode
    if stat.S_ISSOCK(mode):
        return None
    for test, what in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISFIFO, "a named pipe"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return "other", f"it is {what}, not a socket"
    return "other", "it is not a socket"


def _hint(path: str, exc: OSError) -> tuple[str, str]:
    """(reason, hint) for a failed connect or exchange: what the path really is, and why."""
    if isinstance(exc, TimeoutError):
        return "timed out", "movexd is not answering; check journalctl -u movexd"
    code = exc.errno
    if code in (errno.ENOENT, errno.ENOTDIR, errno.ECONNREFUSED, errno.EACCES, errno.EPERM):
        what = _what_is(path)
        if what is not None:
            kind, words = what
            if kind == "missing":
                return f"no such socket ({words})", _RUN_HINT
            return words, (_GROUP_HINT if kind == "denied" else _PATH_HINT)
        if code == errno.ECONNREFUSED:
            return ("a socket with no daemon listening (connection refused)",
                    "movexd is not running and left its socket behind (stale socket): "
                    "systemctl start movexd")
        if code in (errno.EACCES, errno.EPERM):
            return "permission denied", _GROUP_HINT
    if code == errno.EAGAIN:
        return "the daemon's connection queue is full", "try again in a moment"
    if code in (errno.ECONNRESET, errno.EPIPE):
        return "the daemon closed the connection", "check journalctl -u movexd"
    return exc.strerror or type(exc).__name__, "check journalctl -u movexd"


class ControlClient:
    def __init__(self, path: str | None = None, timeout_s: float = 5.0) -> None:
        self.path = check_socket_path(path or default_socket())
        self.timeout_s = check_timeout(timeout_s)
        self._sock: socket.socket | None = None
        self._next_id = 1

    def connect(self) -> ControlClient:
        if self._sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(self.path)
            except OSError as exc:
                sock.close()
                reason, hint = _hint(self.path, exc)
                raise Unreachable(self.path, reason, hint) from exc
            self._sock = sock
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> ControlClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, message: Any) -> dict[str, Any]:
        """Send one raw message, return the decoded response map."""
        self.connect()
        assert self._sock is not None
        try:
            try:
                self._sock.sendall(encode(message))
            except (BrokenPipeError, ConnectionResetError):
                # The daemon may have answered and closed before reading (e.g. a refused
                # peer): its answer is still in our receive buffer, so read it.
                pass
            (length,) = HEADER.unpack(self._recv(HEADER.size))
            if length > MAX_RESPONSE_BYTES:
                raise ControlError("bad_response", f"response of {length} bytes is too large")
            resp = decode(self._recv(length))
        except OSError as exc:
            self.close()
            reason, hint = _hint(self.path, exc)
            raise Unreachable(self.path, reason, hint) from exc
        if not isinstance(resp, dict) or "ok" not in resp:
            raise ControlError("bad_response", "the daemon's answer is not a response map")
        return resp

    def call(self, op: str, **args: Any) -> dict[str, Any]:
        """Run ``op``; return its result or raise :class:`ControlError`."""
        req_id = self._next_id
        self._next_id += 1
        resp = self.request({"op": op, "args": args, "id": req_id})
        if not resp["ok"]:
            err = resp.get("error") or {}
            code = str(err.get("code", "unknown"))
            if code == "permission_denied":
                self.close()
            raise ControlError(code, str(err.get("message", "")))
        result = resp.get("result")
        return result if isinstance(result, dict) else {"value": result}

    def _recv(self, n: int) -> bytes:
        assert self._sock is not None
        buf = bytearray()
        while len(buf) < n:
            chunk = self._sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionResetError(errno.ECONNRESET, "the daemon closed the connection")
            buf += chunk
        return bytes(buf)
