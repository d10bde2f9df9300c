"""One daemon per rig: an exclusive ``flock`` on a file in the state directory, held for the process's life.

The kernel drops the lock when the process ends, however it ends (SIGKILL included), so a stale lock file never
blocks a restart; the file keeps the holder's PID for the message a second daemon gets.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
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
