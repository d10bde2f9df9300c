"""A fault latched across restarts: a small file written when the supervisor trips, removed on reset.

A daemon that finds the file at start-up comes up in FAULT with the old reason, so a restart (by systemd after a
crash, or by hand) never moves the rig until someone resets the fault. Whatever is at the path and cannot be
read as the file this module writes (not UTF-8, empty, cut short, too long, a symlink, a directory, no
permission) counts as latched too, with a reason starting "fault file unreadable: "; reading never raises.

Writing is crash-safe and does not follow links: the reason goes to ``<path>.tmp``, created with
``O_CREAT | O_EXCL | O_NOFOLLOW`` and mode 0600 (so a symlink planted there is never followed, and its target
never written), is fsynced, renamed over the path, and the directory is fsynced so that the rename survives a
power cut. A stale temporary file (a crash between create and rename, or a planted link) is unlinked (which
removes a link, not its target) and the create is tried once more.
"""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

#: Longest latch file read [bytes]; a reason is one line of a few hundred.
MAX_BYTES = 4096
UNREADABLE = "fault file unreadable: "
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


def _printable(text: str) -> str:
    """``text`` with control characters escaped, so that a reason is one clean log line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class FaultFile:
    """A one-line durable note at ``path`` (none when ``path`` is empty); ``what`` names it in messages."""

    def __init__(self, path: str | Path, what: str = "fault file") -> None:
        self.path = Path(path) if path else None
        self.what = what

    def read(self) -> str | None:
        """The latched reason, or None when there is none (or no file is configured).

        Anything at the path that is not a readable latch file is a latch whose reason says what is wrong."""
        if self.path is None:
            return None
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
        except FileNotFoundError:
            return None
        except OSError as err:
            problem = "it is a symlink" if err.errno == errno.ELOOP else err.strerror
            return f"{self.what} unreadable: {self.path}: {problem}"
        try:
            data = os.read(fd, MAX_BYTES + 1)
        except OSError as err:  # a directory (EISDIR), an I/O error
            return f"{self.what} unreadable: {self.path}: {err.strerror}"
        finally:
            os.close(fd)
        return self._reason(data)

    def _reason(self, data: bytes) -> str:
        bad = f"{self.what} unreadable: {self.path}"
        if len(data) > MAX_BYTES:
            return f"{bad}: longer than {MAX_BYTES} bytes"
        if not data:
            return f"{bad}: empty (cut short before its reason was written)"
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as err:
            return f"{bad}: not UTF-8 text (byte {err.start})"
        if not text.endswith("\n"):
            return f"{bad}: cut short (no final newline): {_printable(text)}"
        return _printable(text.strip()) or f"{bad}: no reason in it"

    def write(self, reason: str, durable: bool = True) -> bool:
        """Latch ``reason`` (atomically, without following links; ``durable``: fsynced, file and directory).
        Never raises; False (logged) when it could not be written."""
        if self.path is None:
            return True
        tmp = self.path.with_name(self.path.name + ".tmp")
        data = (_printable(reason) + "\n").encode("utf-8")
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            fd = self._create(tmp)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
                if durable:
                    os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            if durable:
                self._sync_dir()
        except OSError as err:
            log.error("cannot write the %s %s: %s", self.what, self.path, err)
            return False
        return True

    @staticmethod
    def _create(tmp: Path) -> int:
        try:
            return os.open(tmp, _CREATE, 0o600)
        except FileExistsError:
            kind = "symlink" if tmp.is_symlink() else "file"
            log.warning("removing the stale %s %s before latching the fault", kind, tmp)
            tmp.unlink()
            return os.open(tmp, _CREATE, 0o600)

    def _sync_dir(self) -> None:
        assert self.path is not None
        dfd = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def clear(self) -> None:
        if self.path is None:
            return
        try:
            self.path.unlink()
            self._sync_dir()
        except FileNotFoundError:
            pass
        except OSError as err:
            log.error("cannot clear the latched fault %s: %s", self.path, err)
