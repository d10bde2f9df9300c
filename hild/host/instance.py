"""One daemon per rig: held for the process's life, dropped by the kernel however it ends (SIGKILL included).

Two locks, taken before anything touches a bus:

* :class:`BusLock`, one daemon per bus: a Linux abstract-namespace Unix socket bound to a name made of the
  interface and channel (``hild/bus/socketcan:can0``; a device path resolved through its links). Whatever the
  config file and its ``fault_file``, a second daemon for the same bus finds the name taken, and the listening
  socket's credentials (``SO_PEERCRED``) name the holder's PID. The name is per network namespace, which is the
  scope of a CAN interface (``vcan0`` in one namespace is not ``vcan0`` in another); it needs no file, no
  directory and no permission.
* :class:`InstanceLock`, one daemon per latch: an exclusive ``flock`` on ``<rig>.lock`` beside the fault latch,
  so that two daemons never write one latch (two configs naming one ``fault_file`` for two buses). The file
  keeps the holder's PID for the message a second daemon gets; a stale lock file never blocks a restart.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import socket
import struct
from pathlib import Path

from hild.errors import ConfigError


class InstanceLock:
    """``acquire`` or :class:`ConfigError` naming the holder's PID; ``release`` (idempotent) lets go."""

    def __init__(self, path: Path, rig: str, key: str = "safety.fault_file") -> None:
        self.path = Path(path)
        self.rig = rig
        self.key = key
        self._fd: int | None = None

    def acquire(self) -> InstanceLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise ConfigError(
                f"{self.key}: cannot create the instance lock {str(self.path)!r} for rig {self.rig!r}: "
                f"{err.strerror}"
            ) from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = _read_pid(fd)
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise ConfigError(
                    f"rig {self.rig!r} is already controlled by another daemon (pid {holder}, lock "
                    f"{str(self.path)!r}): one daemon per rig"
                ) from err
            raise ConfigError(f"{self.key}: cannot lock {str(self.path)!r}: {err.strerror}") from err
        with contextlib.suppress(OSError):  # the PID is for a second daemon's message only (a full disk loses it)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> InstanceLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


#: Longest abstract socket name used as is (the kernel's limit is 107 bytes); longer ones are hashed.
_NAME_MAX = 100


def bus_lock_name(interface: str, channel: object) -> bytes:
    """The abstract socket name (without its leading NUL) of the lock on one bus. A channel that is a device path
    (a serial adapter: ``/dev/serial/by-id/...``, ``/dev/ttyACM0``) is named by the device node it resolves to:
    every link to one adapter is one bus."""
    if isinstance(channel, str) and channel.startswith("/"):
        with contextlib.suppress(OSError, ValueError):  # a NUL in it: named as given
            channel = os.path.realpath(channel)
    name = f"hild/bus/{interface}:{channel}".encode("utf-8", "backslashreplace")
    if len(name) > _NAME_MAX:
        name = b"hild/bus/sha256:" + hashlib.sha256(name).hexdigest().encode()
    return name


class BusLock:
    """One daemon per bus (see the module): ``acquire`` or :class:`ConfigError` naming the holder's PID."""

    def __init__(self, interface: str, channel: object, rig: str) -> None:
        self.interface = interface
        self.channel = channel
        self.rig = rig
        self.name = bus_lock_name(interface, channel)
        self._sock: socket.socket | None = None

    @property
    def bus(self) -> str:
        return f"{self.interface}:{self.channel}"

    def acquire(self) -> BusLock:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.bind(b"\0" + self.name)
            # Never accepted: a refused daemon's connect only reads the holder's credentials, and waits in the
            # backlog until the holder ends; past the backlog's 1024 refused starts the message says "unknown".
            sock.listen(1024)
        except OSError as err:
            sock.close()
            if err.errno == errno.EADDRINUSE:
                raise ConfigError(
                    f"rig {self.rig!r}: bus {self.bus} is already controlled by another daemon "
                    f"(pid {self.holder()}): one daemon per rig and bus"
                ) from err
            raise ConfigError(f"rig {self.rig!r}: cannot lock bus {self.bus}: {err.strerror}") from err
        self._sock = sock
        return self

    def holder(self) -> str:
        """The PID of the process holding the name, from its listening socket's credentials ("unknown")."""
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            probe.setblocking(False)
            probe.connect(b"\0" + self.name)
            pid, _, _ = struct.unpack("3i", probe.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))
        except OSError:  # not listening (yet), or its backlog full
            return "unknown"
        finally:
            probe.close()
        return str(pid) if pid > 0 else "unknown"

    def release(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> BusLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
