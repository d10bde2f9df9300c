"""The restart interlock: whether the previous run of this rig ended cleanly.

Beside its fault latch the daemon keeps a run file of :data:`~hild.host.faultfile.RESERVE_BYTES` (a line padded
with spaces), always overwritten in place, so that no write of it needs a new block once it exists. At start-up,
before the bus is opened, :meth:`RigRecords.open` reads the previous run's records and reserves the space (the run
file at its size, the latch's reserve; :mod:`hild.host.faultfile`), all fsynced; then the daemon writes
``running pid N since T`` (fsynced), on every state change it notes the state (not fsynced: a note of the last
state, the ``running`` line is already durable), and on every clean way out (a stop, SIGTERM or SIGINT, the
configured duration) it writes ``clean stop`` (fsynced). A crash, a SIGKILL or the watchdog's SIGABRT leaves
``running``: the next start comes up in FAULT ``UNCLEAN_EXIT`` with the previous run's last state, until a person
resets it. A run file that cannot be read counts as unclean.

A run file that is missing counts as unclean too, once this rig has run from this directory before (its latch
``<rig>.fault`` or the latch's reserve ``<rig>.fault.reserve`` is there: both are made after the run file): a file
deleted while the daemon ran, then a SIGKILL, must not make the next start a clean one. Only a directory with
neither is a first start (a fresh install). A run file found missing while the daemon runs is made again at its
next write.

Every write is checked: :class:`OSError` out of :meth:`RunState.start`, :meth:`RunState.state` and
:meth:`RunState.clean_stop`, for the daemon to refuse the start or to latch a fault.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path

from hild.host.faultfile import RESERVE_BYTES, FaultFile, open_regular, padded, sync_dir, write_all

log = logging.getLogger(__name__)

CLEAN = "clean stop"
#: What a run file missing at start says, when the rig ran from this directory before.
MISSING = (
    "run file {path} missing at start, though the rig ran from this directory before (deleted while a daemon ran?): "
    "treated as an unclean exit"
)


def run_file_of(fault_file: str) -> Path | None:
    """The run file beside a fault latch (``rig1.fault`` -> ``rig1.run``), None when there is no latch."""
    return Path(fault_file).with_suffix(".run") if fault_file else None


def lock_file_of(fault_file: str) -> Path | None:
    """The instance lock beside a fault latch (``rig1.fault`` -> ``rig1.lock``)."""
    return Path(fault_file).with_suffix(".lock") if fault_file else None


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class RunState:
    def __init__(self, path: Path | None) -> None:
        self._file = FaultFile(path or "", what="run file")
        self.path = self._file.path
        self._since = ""

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def previous(self, ran_before: bool = False) -> str | None:
        """None if the previous run stopped cleanly (or there was none), else what its run file says; a missing
        run file is a clean start only when the rig never ran from this directory (``ran_before`` False)."""
        if self.path is None:
            return None
        if ran_before and not os.path.lexists(self.path):
            return MISSING.format(path=self.path)
        text = self._file.read()
        if text is None or text.startswith(CLEAN):
            return None
        return text

    def read(self) -> str | None:
        """What the run file says (None when there is none)."""
        return self._file.read()

    def reserve(self, record: str) -> None:
        """Make the run file at its full size holding ``record`` (fsynced, and its directory when it is new), so
        that later writes need no new blocks. ``OSError`` naming the file when it cannot."""
        self._put(record, durable=True, create=True)

    def start(self, state: str = "INIT") -> None:
        """Mark this run as running (durably)."""
        self._since = _now()
        self._put(self._running(state), durable=True)

    def running(self, state: str = "INIT") -> bool:
        """:meth:`start`, False (logged) instead of an error."""
        try:
            self.start(state)
        except OSError as err:
            log.error("cannot write the run file %s: %s", self.path, err)
            return False
        return True

    def state(self, state: str, durable: bool = False) -> None:
        """Note the current state (not fsynced unless ``durable``)."""
        self._put(self._running(state), durable=durable)

    def clean_stop(self, state: str) -> None:
        self._put(f"{CLEAN} pid {os.getpid()} at {_now()}, last state {state}", durable=True)

    def _running(self, state: str) -> str:
        return f"running pid {os.getpid()} since {self._since or _now()}, last state {state}"

    def _put(self, text: str, durable: bool, create: bool = False) -> None:
        """``text`` over the run file in place, at its full size; a missing file is made again (logged)."""
        if self.path is None:
            return
        try:
            fd, created = open_regular(self.path, os.O_WRONLY | (os.O_CREAT if create else 0))
        except FileNotFoundError:
            log.warning("the run file %s was missing: made again", self.path)
            fd, created = open_regular(self.path, os.O_WRONLY | os.O_CREAT)
        try:
            write_all(fd, padded(text))
            if os.fstat(fd).st_size > RESERVE_BYTES:
                os.ftruncate(fd, RESERVE_BYTES)
            if durable or created:
                os.fsync(fd)
        except OSError as err:
            err.filename = err.filename or str(self.path)
            if created:  # no empty or cut-short file left behind: it would read as an unclean run
                with contextlib.suppress(OSError):
                    os.unlink(self.path)
            raise
        finally:
            os.close(fd)
        if created:
            sync_dir(self.path)


class RigRecords:
    """The records of one rig beside its ``fault_file``: the latch (with its reserve) and the run file.

    :meth:`open` (at start-up, before the bus) reads what the previous run left in :attr:`latched` and
    :attr:`unclean` and reserves the space; this run's own record is written by the daemon when it runs."""

    def __init__(self, fault_file: str) -> None:
        self.latch = FaultFile(fault_file)
        self.run = RunState(run_file_of(fault_file))
        self.latched: str | None = None
        self.unclean: str | None = None
        self.opened = False

    @property
    def enabled(self) -> bool:
        return self.latch.path is not None

    def ran_before(self) -> bool:
        """Whether this rig ran from this directory before: its latch or the latch's reserve is there (made at
        every start after the run file, so never there without one but by a hand that removed it; the lock file
        does not count: a start refused before its records were made leaves it)."""
        paths = (self.latch.path, self.latch.reserve_path)
        return any(p is not None and os.path.lexists(p) for p in paths)

    def open(self, ran_before: bool | None = None) -> None:
        """Read the previous run's records, then reserve the run file (holding the previous run's record until
        this run writes its own) and the latch. ``OSError`` naming the file and the errno when it cannot.
        ``ran_before``: :meth:`ran_before` (asked now when not given)."""
        if self.enabled:
            if ran_before is None:
                ran_before = self.ran_before()
            self.latched = self.latch.read()
            self.unclean = self.run.previous(ran_before)
            record = self.unclean or self.run.read() or f"{CLEAN}: no run yet (file made by pid {os.getpid()})"
            self.run.reserve(record)
            self.latch.reserve()
        self.opened = True
