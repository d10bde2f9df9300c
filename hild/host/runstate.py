"""The restart interlock: whether the previous run of this rig ended cleanly.

At start the daemon writes ``running pid N since T`` (fsynced) beside its fault latch; on every state change it
notes the state (not fsynced: a note of the last state, the ``running`` line is already durable); on every clean
way out (a stop, SIGTERM or SIGINT, the configured duration) it writes ``clean stop`` (fsynced). A crash, a
SIGKILL or the watchdog's SIGABRT leaves ``running``: the next start comes up in FAULT ``UNCLEAN_EXIT`` with
the previous run's last state, until a person resets it. A run file that cannot be read counts as unclean.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from hild.host.faultfile import FaultFile

CLEAN = "clean stop"


def run_file_of(fault_file: str) -> Path | None:
    """The run file beside a fault latch (``rig1.fault`` -> ``rig1.run``), None when there is no latch."""
    return Path(fault_file).with_suffix(".run") if fault_file else None


def lock_file_of(fault_file: str) -> Path | None:
    """The instance lock beside a fault latch (``rig1.fault`` -> ``rig1.lock``)."""
    return Path(fault_file).with_suffix(".lock") if fault_file else None


class RunState:
    def __init__(self, path: Path | None) -> None:
        self._file = FaultFile(path or "", what="run file")
        self._since = ""

    @property
    def enabled(self) -> bool:
        return self._file.path is not None

    def previous(self) -> str | None:
        """None if the previous run stopped cleanly (or there was none), else what its run file says."""
        text = self._file.read()
        if text is None or text.startswith(CLEAN):
            return None
        return text

    def running(self, state: str = "INIT") -> bool:
        """Mark this run as running (durably); False if the file could not be written."""
        self._since = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        return self._file.write(f"running pid {os.getpid()} since {self._since}, last state {state}")

    def state(self, state: str) -> None:
        """Note the current state (not fsynced)."""
        self._file.write(f"running pid {os.getpid()} since {self._since}, last state {state}", durable=False)

    def clean_stop(self, state: str) -> None:
        self._file.write(f"{CLEAN} pid {os.getpid()} at {time.strftime('%Y-%m-%dT%H:%M:%S%z')}, last state {state}")
