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

A nearly full disk must not lose a latch: :meth:`FaultFile.reserve` (at start-up, before the bus is opened) writes
``<path>.reserve``, a file of :data:`RESERVE_BYTES` holding a placeholder reason, and fsyncs it. Latching then
overwrites that file in place (its blocks are already allocated: no new ones are needed) with the reason padded to
the same size, fsyncs it and renames it over the path; a reset renames the latch back to ``<path>.reserve``, so the
space stays reserved for the next trip. Should even the overwrite fail, the reserve is renamed over the path with
its placeholder: the fault is latched all the same, its reason in the log. This holds on file systems that
overwrite in place (ext4, xfs, tmpfs), not on copy-on-write ones (btrfs, ZFS), which need new blocks for any write.
Without a reserve (never reserved, or removed by hand) a latch is written through ``<path>.tmp`` as above.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import stat
from pathlib import Path

log = logging.getLogger(__name__)

#: Longest latch file read [bytes]; a reason is one line of a few hundred.
MAX_BYTES = 4096
UNREADABLE = "fault file unreadable: "
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
#: Size of the reserved latch (and of the run file) [bytes]: one block, written whole, a reason padded to it.
RESERVE_BYTES = MAX_BYTES
#: What a reserved latch holds until a reason is written into it (a latch in its own right, if renamed as is).
PLACEHOLDER = "fault latched, its reason could not be written (see the daemon's log)"


def errno_name(err: OSError) -> str:
    """``ENOSPC: No space left on device``: the errno's name and text, for messages."""
    name = errno.errorcode.get(err.errno or 0, f"errno {err.errno}")
    return f"{name}: {err.strerror or err}"


def padded(text: str, size: int = RESERVE_BYTES) -> bytes:
    """``text`` as one printable line padded with spaces to ``size`` bytes (cut to fit, at a character), newline
    last: what a reader strips back to the line."""
    raw = _printable(text).encode("utf-8")[: size - 1].decode("utf-8", "ignore").encode("utf-8")
    return raw.ljust(size - 1, b" ") + b"\n"


def write_all(fd: int, data: bytes, offset: int = 0) -> None:
    """``data`` at ``offset`` of ``fd``, every byte (a short write is continued)."""
    view = memoryview(data)
    while view:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def replace_synced(tmp: str | os.PathLike[str], path: Path) -> None:
    """``tmp``, written whole, fsynced and renamed onto ``path``, and the directory fsynced: a power cut leaves the
    whole new file or the old one, never an empty or half one."""
    fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    sync_dir(path)


def sync_dir(path: Path) -> None:
    """fsync the directory holding ``path`` (a create, rename or unlink in it survives a power cut)."""
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def open_regular(path: Path, flags: int) -> tuple[int, bool]:
    """``path`` opened for an in-place write without following links and without blocking (a FIFO without a
    reader is ENXIO), created 0600 with ``O_CREAT`` in ``flags``, and whether it is new. ``OSError`` naming the
    path if it is not a regular file (EINVAL) or has other hard links (EMLINK: writing in place would write them)."""
    existed = flags & os.O_CREAT == 0 or os.path.lexists(path)
    fd = os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK, 0o600)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if st.st_nlink > 1:
            raise OSError(errno.EMLINK, "a file with other hard links", str(path))
    except BaseException:
        os.close(fd)
        raise
    return fd, not existed


def _printable(text: str) -> str:
    """``text`` with control characters escaped, so that a reason is one clean log line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class FaultFile:
    """A one-line durable note at ``path`` (none when ``path`` is empty); ``what`` names it in messages."""

    def __init__(self, path: str | Path, what: str = "fault file") -> None:
        self.path = Path(path) if path else None
        self.what = what
        #: why the last write or clear failed ("" when it did not)
        self.error = ""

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

    @property
    def reserve_path(self) -> Path | None:
        """The reserved latch ``<path>.reserve`` (see the module)."""
        return self.path.with_name(self.path.name + ".reserve") if self.path is not None else None

    def reserve(self) -> None:
        """Make (or re-make) ``<path>.reserve`` at :data:`RESERVE_BYTES`, fsynced, so that latching later needs
        no new blocks. ``OSError`` (its ``filename`` the reserve) when it cannot: the start must be refused."""
        if self.path is None:
            return
        reserve = self.reserve_path
        assert reserve is not None
        fd, created = open_regular(reserve, os.O_WRONLY | os.O_CREAT)
        try:
            write_all(fd, padded(PLACEHOLDER))
            os.ftruncate(fd, RESERVE_BYTES)
            os.fsync(fd)
        except OSError as err:
            err.filename = err.filename or str(reserve)
            if created:  # a reserve cut short would need new blocks when a fault latches: none at all instead
                with contextlib.suppress(OSError):
                    os.unlink(reserve)
            raise
        finally:
            os.close(fd)
        if created:
            sync_dir(reserve)

    def write(self, reason: str, durable: bool = True) -> bool:
        """Latch ``reason`` (into the reserve if there is one, else, or if that fails, through ``<path>.tmp``;
        atomically, without following links; ``durable``: fsynced, file and directory). Never raises; False
        (logged, the error in :attr:`error`) when it could not be latched on disk."""
        self.error = ""
        if self.path is None:
            return True
        reserve = self.reserve_path
        assert reserve is not None
        if os.path.lexists(reserve) and self._write_reserved(reserve, reason, durable):
            return True
        tmp = self.path.with_name(self.path.name + ".tmp")
        data = (_printable(reason) + "\n").encode("utf-8")
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            fd = self._create(tmp)
            try:
                write_all(fd, data)
                if durable:
                    os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            if durable:
                self._sync_dir()
        except OSError as err:
            return self._failed("write", err)
        return True

    def _write_reserved(self, reserve: Path, reason: str, durable: bool) -> bool:
        assert self.path is not None
        placeholder = False
        try:
            fd, _ = open_regular(reserve, os.O_WRONLY)
            try:
                write_all(fd, padded(reason))
                if durable:
                    os.fsync(fd)
            except OSError as err:  # the placeholder (or a torn reason: unreadable, so latched) goes in all the same
                self._failed("write the reason into", err)
                placeholder = True
            finally:
                os.close(fd)
            os.replace(reserve, self.path)
            if durable:
                self._sync_dir()
        except OSError as err:
            return self._failed("write", err)
        if placeholder:
            log.error("the %s %s is latched with its placeholder reason; the reason: %s", self.what, self.path, reason)
        return True

    def _failed(self, action: str, err: OSError) -> bool:
        self.error = f"cannot {action} the {self.what} {err.filename or self.path}: {errno_name(err)}"
        log.error("%s", self.error)
        return False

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
        sync_dir(self.path)

    def clear(self) -> bool:
        """Unlatch: the latch goes back to being the reserve (the space stays reserved for the next trip), or is
        removed when there was no reserve. Never raises; False (logged, the error in :attr:`error`) when the latch
        is still on disk or the reserve could not be made again."""
        self.error = ""
        if self.path is None:
            return True
        reserve = self.reserve_path
        assert reserve is not None
        try:
            size = os.lstat(reserve).st_size
        except FileNotFoundError:
            size = -1
        reuse = 0 <= size < RESERVE_BYTES  # a short reserve: the latch's blocks become the reserve's
        try:
            if size < 0:  # the latch was written into the reserve: back it goes
                os.replace(self.path, reserve)
                reuse = True
            elif reuse:
                os.replace(self.path, reserve)
            else:  # a full reserve is there already (made at start beside an old latch)
                self.path.unlink()
            self._sync_dir()
        except FileNotFoundError:
            return True
        except OSError as err:
            return self._failed("clear", err)
        if reuse:
            try:
                self.reserve()
            except OSError as err:
                return self._failed("reserve again", err)
        return True
