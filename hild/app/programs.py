"""Test programs for a daemon: loaded, compiled at the loop's rate and checked against its config, off the loop.

``checked_program`` is what ``hild ctl start PROGRAM`` / ``load PROGRAM`` and ``hild sim --program`` call: the
program file (a shipped name or a path), compiled from the rig's measured position, checked against the
daemon's ``[safety]`` envelope and the nominal plant's capability (what ``hild excite`` checks), and handed to
the loop as a :class:`~hild.daemon.operation.ProgramRun`. A program that does not fit is refused with the
segment and the limit named (``ConfigError``), and nothing is armed.
"""

from __future__ import annotations

import math
from pathlib import Path

from hild.daemon.config import DaemonConfig
from hild.daemon.operation import ProgramRun
from hild.model.program import check_program, load_program, program_limits


def checked_program(cfg: DaemonConfig, name: str, start: float = math.nan) -> ProgramRun:
    """The program ``name`` compiled from ``start`` [m] (its home when unknown) and checked for ``cfg``."""
    program = load_program(name)
    ref = program.compile(start=start if math.isfinite(start) else None, rate=cfg.loop.rate)
    limits = program_limits(cfg.safety, cfg.model.nominal, source=str(cfg.source))
    check_program(ref, limits, cfg.model.nominal, cfg.loop.rate)
    try:  # what the run record keeps beside the rows; the digest is of these bytes
        text = Path(program.source).read_bytes() if not program.source.startswith("<") else b""
    except OSError:
        text = b""
    return ProgramRun(program.name, ref, source=program.source, file=text)
