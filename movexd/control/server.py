"""The control socket server: asyncio, Unix socket, msgpack frames, peer credentials checked.

It runs in the daemon's asyncio loop, beside the control tick, so every request is cheap and
bounded: frames are size-checked from their header before being read, decoding is bounded,
each connection is rate-limited (token bucket: a flooding client is slowed by back-pressure,
not answered faster), the whole server shares a global rate, and concurrent connections
are capped.

A stop always gets through: ``disarm`` and ``mode off`` are never throttled, and when every
connection slot is taken a further connection may still send one of them or a ``status`` (up to
``max_overflow`` such connections at a time, one request each; anything else there is answered
``busy``). ``status`` keeps its rate limit: a flood of it would cost the control tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import grp
import inspect
import os
import pwd
import socket
import stat
import struct
import time
from collections.abc import Awaitable, Callable, Mapping
from typing import Any, Protocol

from movexd.control.protocol import (
    HEADER,
    MAX_REQUEST_BYTES,
    MAX_RESPONSE_BYTES,
    Refused,
    decode,
    encode,
    error_response,
    ok_response,
)
from movexd.control.schema import SchemaError, validate_request
from movexd.logging import get_logger

__all__ = ["ControlServer", "Handler", "PeerCredentials", "current_peer", "resolve_group",
           "peer_groups", "socket_in_use"]

_UCRED = struct.Struct("3i")  # struct ucred {pid_t pid; uid_t uid; gid_t gid;}


# The peer of the request being handled (set per connection; a handler reads it to record
# who asked: ``current_peer.get()``).
current_peer: contextvars.ContextVar[PeerCredentials | None] = contextvars.ContextVar(
    "movexd_control_peer", default=None)


def is_stop(op: str, args: Mapping[str, Any]) -> bool:
    """A request that ends assistance: never throttled, served even with every slot taken."""
    return op == "disarm" or (op == "mode" and args.get("mode") == "off")


def _overflow_admits(op: str, args: Mapping[str, Any]) -> bool:
    return op == "status" or is_stop(op, args)


class Handler(Protocol):
    def handle(self, op: str, args: dict[str, Any]
               ) -> Mapping[str, Any] | Awaitable[Mapping[str, Any]]:
        ...


HandlerLike = Handler | Callable[[str, dict[str, Any]], Any]


class PeerCredentials:
    __slots__ = ("pid", "uid", "gid")

    def __init__(self, pid: int, uid: int, gid: int) -> None:
        self.pid, self.uid, self.gid = pid, uid, gid

    @classmethod
    def of(cls, sock: socket.socket) -> PeerCredentials:
        raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size)
        return cls(*_UCRED.unpack(raw))

    def __repr__(self) -> str:
        return f"PeerCredentials(pid={self.pid}, uid={self.uid}, gid={self.gid})"


def resolve_group(name: str | None) -> tuple[int, str, str | None]:
    """Return (gid, group name, warning). Falls back to our own group if ``name`` is unknown."""
    own = os.getegid()
    try:
        own_name = grp.getgrgid(own).gr_name
    except KeyError:
        own_name = str(own)
    if name is None:
        return own, own_name, None
    try:
        return grp.getgrnam(name).gr_gid, name, None
    except KeyError:
        return own, own_name, (f"group {name!r} does not exist; the control socket uses this "
                               f"process's group {own_name!r} (gid {own}) instead")


def peer_groups(cred: PeerCredentials) -> set[int]:
    """The peer process's actual groups: /proc/<pid>/status, else its user's group list."""
    groups = {cred.gid}
    try:
        with open(f"/proc/{cred.pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Groups:"):
                    groups.update(int(g) for g in line.split()[1:])
                    return groups
    except (OSError, ValueError):
        pass
    try:
        pw = pwd.getpwuid(cred.uid)
        groups.update(os.getgrouplist(pw.pw_name, pw.pw_gid))
    except (KeyError, OSError):
        pass
    return groups


def socket_in_use(path: str | os.PathLike[str]) -> bool:
    """True if a process is serving the Unix socket at ``path``; False if nothing is there or
    it is the stale socket of a dead daemon. Raises FileExistsError for a non-socket file."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISSOCK(st.st_mode):
        raise FileExistsError(f"{os.fspath(path)} exists and is not a socket; refusing to "
                              "replace it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(os.fspath(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


class _Bucket:
    """Token bucket; ``wait()`` sleeps until a token is available (back-pressure)."""

    __slots__ = ("rate", "burst", "tokens", "stamp")

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst, self.tokens = rate, burst, burst
        self.stamp = time.monotonic()

    def delay(self) -> float:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return 0.0
        wait = (1.0 - self.tokens) / self.rate
        self.tokens -= 1.0  # reserve; refills during the sleep
        return wait


class ControlServer:
    """Serve ``handler`` on a Unix socket at ``path``.

    ``handler`` is an object with ``handle(op, args) -> dict`` or such a callable; it may
    return an awaitable (for slow ops such as calibrate, bounded by ``handler_timeout_s``).
    It raises :class:`Refused` to decline; any other exception becomes an ``internal`` error
    (logged) and the server carries on.
    """

    def __init__(self, path: str | os.PathLike[str], handler: HandlerLike, *,
                 group: str | None = "movex", mode: int = 0o660,
                 max_request_bytes: int = MAX_REQUEST_BYTES,
                 max_response_bytes: int = MAX_RESPONSE_BYTES,
                 max_connections: int = 8, max_overflow: int = 8,
                 rate_per_s: float = 100.0, burst: int = 20,
                 global_rate_per_s: float = 500.0,
                 handler_timeout_s: float = 10.0,
                 frame_timeout_s: float = 5.0,
                 idle_timeout_s: float = 60.0) -> None:
        self.path = os.fspath(path)
        fn = getattr(handler, "handle", handler)
        if not callable(fn):
            raise TypeError("handler must be callable or have a handle(op, args) method")
        self._handle: Callable[[str, dict[str, Any]], Any] = fn
        self.mode = mode
        self.gid, self.group_name, self.group_warning = resolve_group(group)
        self.max_request_bytes = max_request_bytes
        self.max_response_bytes = max_response_bytes
        self.max_connections = max_connections
        self.max_overflow = max_overflow
        self._overflow = 0
        self.rate_per_s, self.burst = rate_per_s, burst
        self._global = _Bucket(global_rate_per_s, max(burst, 1) * 2)
        self.handler_timeout_s = handler_timeout_s
        self.frame_timeout_s = frame_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self._server: asyncio.base_events.Server | None = None
        self._conns: set[asyncio.Task[Any]] = set()
        self._log = get_logger("control")
        self.stats = {"connections": 0, "active": 0, "requests": 0, "errors": 0,
                      "refused_peers": 0, "throttled": 0, "overflow_served": 0, "busy": 0}

    # -- lifecycle ---------------------------------------------------------------------
    async def start(self) -> None:
        sock = self._bind()
        self._server = await asyncio.start_unix_server(self._serve, sock=sock,
                                                       limit=self.max_request_bytes + 64)
        if self.group_warning:
            self._log.warning("control_socket_group_fallback", detail=self.group_warning)
        self._log.info("control_socket_listening", path=self.path, mode=oct(self.mode),
                       group=self.group_name)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            for _ in range(3):  # connections accepted just now register on their first step
                tasks = list(self._conns)
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                await asyncio.sleep(0)
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            st = os.lstat(self.path)
            if stat.S_ISSOCK(st.st_mode):
                os.unlink(self.path)

    async def __aenter__(self) -> ControlServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _bind(self) -> socket.socket:
        parent = os.path.dirname(self.path) or "."
        os.makedirs(parent, mode=0o755, exist_ok=True)
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)  # no window where the socket is wider than 0600
        try:
            sock.bind(self.path)
        finally:
            os.umask(old)
        try:
            os.chown(self.path, -1, self.gid)
        except PermissionError:
            self.group_warning = ((self.group_warning + "; ") if self.group_warning else "") + (
                f"cannot give the socket to group {self.group_name!r} (not a member); "
                "it keeps this process's group")
            self.gid = os.getegid()
        os.chmod(self.path, self.mode)
        sock.listen(16)
        sock.setblocking(False)
        return sock

    def _remove_stale(self) -> None:
        if socket_in_use(self.path):
            raise RuntimeError(f"another daemon is already serving {self.path}")
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)  # stale socket of a dead daemon

    # -- per connection ----------------------------------------------------------------
    def _allowed(self, cred: PeerCredentials) -> bool:
        if cred.uid == 0 or cred.uid == os.geteuid():
            return True
        return self.gid in peer_groups(cred)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._conns.add(task)
        self.stats["connections"] += 1
        self.stats["active"] += 1
        try:
            await self._session(reader, writer)
        except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            pass
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # never let one connection take the server down
            self._log.error("control_connection_error", error=repr(exc))
        finally:
            self.stats["active"] -= 1
            writer.close()
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await writer.wait_closed()
            if task is not None:  # last, so close() also waits for connections closing now
                self._conns.discard(task)

    async def _send(self, writer: asyncio.StreamWriter, resp: Mapping[str, Any] | bytes) -> None:
        if isinstance(resp, bytes):
            frame = resp
        else:
            self.stats["errors"] += 1  # dict responses are only used for errors
            frame = encode(resp)
        writer.write(frame)
        if writer.transport.get_write_buffer_size() > 0:  # only a slow reader costs a timer
            async with asyncio.timeout(self.frame_timeout_s):
                await writer.drain()

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        cred = PeerCredentials.of(sock)
        current_peer.set(cred)
        if not self._allowed(cred):
            self.stats["refused_peers"] += 1
            self._log.warning("control_peer_refused", pid=cred.pid, uid=cred.uid, gid=cred.gid,
                              group=self.group_name)
            await self._send(writer, error_response(
                "permission_denied",
                f"uid {cred.uid} is neither root nor a member of group {self.group_name!r}"))
            return
        if self.stats["active"] - self._overflow > self.max_connections:
            await self._overflow_session(reader, writer)
            return
        bucket = _Bucket(self.rate_per_s, self.burst)
        while True:
            body = await self._read_frame(reader, writer, self.idle_timeout_s)
            if body is None:
                return
            parsed = self._parse(body)
            if not (isinstance(parsed, tuple) and is_stop(parsed[1], parsed[2])):
                delay = max(bucket.delay(), self._global.delay())
                if delay > 0:
                    self.stats["throttled"] += 1
                    await asyncio.sleep(delay)
            self.stats["requests"] += 1
            await self._send(writer, await self._respond(parsed))

    async def _overflow_session(self, reader: asyncio.StreamReader,
                                writer: asyncio.StreamWriter) -> None:
        """Every slot is taken: one request, served only if it is a stop or a status."""
        busy = (f"too many control connections (limit {self.max_connections}); only disarm, "
                "mode off and status are served now")
        if self._overflow >= self.max_overflow:
            self.stats["busy"] += 1
            await self._send(writer, error_response("busy", busy))
            return
        self._overflow += 1
        try:
            body = await self._read_frame(reader, writer, self.frame_timeout_s)
            if body is None:
                return
            parsed = self._parse(body)
            if isinstance(parsed, tuple) and _overflow_admits(parsed[1], parsed[2]):
                if not is_stop(parsed[1], parsed[2]):
                    # a status here shares the global rate: reconnecting per request must
                    # not be a way round the limits
                    delay = self._global.delay()
                    if delay > 0:
                        self.stats["throttled"] += 1
                        await asyncio.sleep(delay)
                self.stats["requests"] += 1
                self.stats["overflow_served"] += 1
                await self._send(writer, await self._respond(parsed))
            else:
                self.stats["busy"] += 1
                req_id = parsed[0] if isinstance(parsed, tuple) else None
                await self._send(writer, error_response("busy", busy, req_id))
        finally:
            self._overflow -= 1

    async def _read_frame(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                          wait_s: float) -> bytes | None:
        """The next request body; None (after telling the client) if it is too large."""
        async with asyncio.timeout(wait_s):
            header = await reader.readexactly(HEADER.size)
        (length,) = HEADER.unpack(header)
        if length > self.max_request_bytes:
            # The stream cannot be resynchronised without reading the body: answer, close.
            await self._send(writer, error_response(
                "too_large", f"request of {length} bytes exceeds the limit of "
                             f"{self.max_request_bytes} bytes"))
            return None
        async with asyncio.timeout(self.frame_timeout_s):
            return await reader.readexactly(length)

    @staticmethod
    def _parse(body: bytes) -> tuple[Any, str, dict[str, Any]] | dict[str, Any]:
        """(request id, op, args) of a valid request, or the error response for it."""
        try:
            request = decode(body)
        except Exception as exc:
            return error_response("bad_request", f"not a msgpack message: {type(exc).__name__}")
        req_id = request.get("id") if isinstance(request, dict) else None
        if req_id is not None and not isinstance(req_id, (int, str)):
            req_id = None
        try:
            op, args = validate_request(request)
        except SchemaError as exc:
            return error_response(exc.code, exc.message, req_id)
        return req_id, op, args

    async def _respond(self, parsed: tuple[Any, str, dict[str, Any]] | dict[str, Any]
                       ) -> dict[str, Any] | bytes:
        """The encoded response frame (bytes) on success, an error map otherwise."""
        if not isinstance(parsed, tuple):
            return parsed
        req_id, op, args = parsed
        try:
            result = self._handle(op, args)
            if inspect.isawaitable(result):
                result = await asyncio.wait_for(result, self.handler_timeout_s)
        except Refused as exc:
            return error_response(exc.code, exc.reason, req_id)
        except TimeoutError:
            return error_response("timeout", f"{op} did not complete within "
                                             f"{self.handler_timeout_s:g} s", req_id)
        except Exception as exc:
            self._log.error("control_handler_error", op=op, error=repr(exc))
            return error_response("internal", f"{op} failed inside the daemon: {exc!r}"[:300],
                                  req_id)
        if result is None:
            result = {}
        try:
            frame = encode(ok_response(result, req_id))
        except Exception as exc:
            self._log.error("control_response_unencodable", op=op, error=repr(exc))
            return error_response("internal", f"{op}: response not encodable", req_id)
        if len(frame) > self.max_response_bytes:
            return error_response("internal", f"{op}: response of {len(frame)} bytes too large",
                                  req_id)
        return frame
