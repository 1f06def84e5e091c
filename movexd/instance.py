"""One daemon per device: advisory locks taken before any hardware is touched.

A second ``movexd`` started by mistake on the same motor-board link, IMU port or control socket
must not say HELLO to the board, set its command timeout, open the IMU, start a telemetry file or
DISARM the first daemon's board on its way out. Each resource gets an ``flock`` on a small file,
``movexd-<name>-<hash>.lock``, holding the owner's pid; the kernel drops the lock when the owner
dies, so a stale file never blocks a restart.

Where the lock files live: ``$MOVEXD_LOCK_DIR``, else systemd's ``$RUNTIME_DIRECTORY``, else
``/run/movexd`` when it exists (the service's runtime directory: a daemon started by hand on the
Pi meets the service's locks there), else the control socket's directory.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import re
from pathlib import Path

SERVICE_RUNTIME_DIR = Path("/run/movexd")


class InstanceLocked(Exception):
    """Another daemon holds one of our resources; the message names it and its pid."""

    def __init__(self, resource: str, pid: int | None, lock_path: Path) -> None:
        who = f"pid {pid}" if pid else "a process whose pid the lock file does not give"
        super().__init__(f"another movexd ({who}) is using {resource} (lock {lock_path}); "
                         "nothing was sent to the hardware. Stop that one first "
                         "(sudo systemctl stop movexd) or use other devices")
        self.resource, self.pid, self.lock_path = resource, pid, lock_path


def lock_dir(socket_path: str | os.PathLike[str]) -> Path:
    for env in ("MOVEXD_LOCK_DIR", "RUNTIME_DIRECTORY"):
        v = os.environ.get(env)
        if v:
            return Path(v.split(":")[0])
    if SERVICE_RUNTIME_DIR.is_dir():
        return SERVICE_RUNTIME_DIR
    return Path(os.path.abspath(socket_path)).parent


def device_key(path: str) -> str:
    """A device path as the kernel knows it (/dev/serial0 and /dev/ttyAMA0 are one port)."""
    return os.path.realpath(path)


def _lock_name(resource: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9]+", "_", resource).strip("_")[-40:] or "resource"
    return f"movexd-{stem}-{hashlib.sha256(resource.encode()).hexdigest()[:10]}.lock"


class DeviceLocks:
    """The locks of one daemon; ``acquire`` all or none, released on close (or by the kernel)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.held: dict[str, int] = {}
        self.notes: list[str] = []

    def acquire(self, resources: list[str]) -> DeviceLocks:
        try:
            for r in resources:
                self._one(r)
        except BaseException:
            self.close()
            raise
        return self

    def _one(self, resource: str) -> None:
        path = self.directory / _lock_name(resource)
        flags = os.O_CLOEXEC | os.O_NOFOLLOW
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, flags | os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:
            try:  # another user's daemon made it: a read-only descriptor can still be locked
                fd = os.open(path, flags | os.O_RDONLY)
            except FileNotFoundError:
                self.notes.append(f"cannot create {path} (permission denied): {resource} is "
                                  "unlocked, but no daemon holds a lock there either")
                return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                os.close(fd)
                raise
            pid = _read_pid(fd)
            os.close(fd)
            raise InstanceLocked(resource, pid, path) from None
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {resource}\n".encode())
        except OSError:
            pass  # read-only: locked all the same
        self.held[resource] = fd

    def close(self) -> None:
        for fd in self.held.values():
            try:
                os.close(fd)
            except OSError:
                pass
        self.held.clear()


def _read_pid(fd: int) -> int | None:
    try:
        head = os.pread(fd, 64, 0).split()
        return int(head[0]) if head else None
    except (OSError, ValueError):
        return None
