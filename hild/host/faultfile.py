"""A fault latched across restarts: a small file written when the supervisor trips, removed on reset.

A daemon that finds the file at start-up comes up in FAULT with the old reason, so a restart (by systemd after a
crash, or by hand) never moves the rig until someone resets the fault.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)


class FaultFile:
    def __init__(self, path: str) -> None:
        self.path = Path(path) if path else None

    def read(self) -> str | None:
        """The latched reason, or None when there is none (or no file is configured)."""
        if self.path is None:
            return None
        try:
            return self.path.read_text(encoding="utf-8").strip() or "unknown fault"
        except FileNotFoundError:
            return None
        except OSError as err:
            return f"fault file {self.path} unreadable ({err.strerror}): treated as latched"

    def write(self, reason: str) -> None:
        """Latch ``reason`` (atomically: write a temporary file, then rename). Never raises."""
        if self.path is None:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(reason + "\n", encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError as err:
            log.error("cannot latch the fault in %s: %s", self.path, err)

    def clear(self) -> None:
        if self.path is None:
            return
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as err:
            log.error("cannot clear the latched fault %s: %s", self.path, err)
