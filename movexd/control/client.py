"""A small blocking client for the control socket (used by movexctl and tests)."""

from __future__ import annotations

import errno
import os
import socket
from typing import Any

from movexd.control.protocol import HEADER, MAX_RESPONSE_BYTES, decode, encode

__all__ = ["ControlClient", "ControlError", "Unreachable", "DEFAULT_SOCKET", "default_socket"]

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


def _hint(exc: OSError) -> tuple[str, str]:
    if isinstance(exc, FileNotFoundError) or exc.errno == errno.ENOENT:
        return "no such socket", "is movexd running? (systemctl status movexd)"
    if isinstance(exc, ConnectionRefusedError) or exc.errno == errno.ECONNREFUSED:
        return "connection refused", "movexd is not running (stale socket); systemctl start movexd"
    if isinstance(exc, PermissionError) or exc.errno in (errno.EACCES, errno.EPERM):
        return ("permission denied",
                "you must be root or in the daemon's group (sudo usermod -aG movex $USER, "
                "then log in again)")
    if isinstance(exc, TimeoutError):
        return "timed out", "movexd is not answering; check journalctl -u movexd"
    return exc.strerror or type(exc).__name__, "check journalctl -u movexd"


class ControlClient:
    def __init__(self, path: str | None = None, timeout_s: float = 5.0) -> None:
        self.path = path or default_socket()
        self.timeout_s = timeout_s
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
                reason, hint = _hint(exc)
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
            reason, hint = _hint(exc)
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
