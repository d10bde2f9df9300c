"""Resuming a test at its count (``hild ctl resume-test RUN``): the rest of its program from its last run record.

A test a fault or an operator stopped is resumed after the reset (READY, or HOLDING with the hydraulics on) from
its last run's record in the runs directory: the record says which test (its id), the program (its file and the
sha256 of its bytes), where the program was compiled from, and where the test stopped (the test's count and the
piece of the compiled program it was in). The program file is loaded, compiled from the same start and checked
against the daemon's envelope again (the daemon's program checker, off the loop); a file whose bytes changed since
is refused. The run then follows :meth:`~hild.model.reference.ProgramReference.resumed`: a ramp at the program's
stop velocity from where the actuator is to where that piece begins, the piece (a cyclic one with the cycles it
had left, faded in again) and every piece after it, counting on from the test's count.

Everything here runs on the control plane's thread; the run name is already checked to be a plain name (no path)
by the command table (:data:`hild.daemon.commands.RUN`), and the record is read as :func:`~hild.app.runreport.load_run`
reads one (bounded, no symbolic link, every key checked).
"""

from __future__ import annotations

import glob
import hashlib
import math
import re
from pathlib import Path
from typing import Any

from hild.app.runreport import load_run
from hild.daemon.operation import ProgramRun, TestLink
from hild.daemon.operator import ProgramChecker
from hild.errors import RunRecordError

_TEST_ID = re.compile(r"[0-9a-f]{32}")
#: A run's name as the recorder makes it: ``<rig>-<program>-<UTC start>`` (``-k`` for a second in one second).
_STAMPED = re.compile(r"(.+)-\d{8}T\d{6}Z(?:-\d{1,2})?")
#: Outcomes of a run a test can be resumed from (``done``: the test is over).
RESUMABLE = ("fault", "aborted", "stopped", "interrupted", "unfinished")


def _int(doc: dict[str, Any], key: str, where: str, hi: int = 2**63 - 1) -> int:
    v = doc.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
        raise RunRecordError(f"{where}: key {key!r} = {str(v)[:40]}: expected an integer in [0, {hi}]")
    return v


class Resumer:
    """The daemon's :class:`~hild.daemon.operator.Resumer`: runs recorded in ``runs_dir``, programs
    checked by ``checker`` (:class:`~hild.app.programs.RigPrograms`: the config's program folders); ``rig``: the
    daemon's rig, the only one whose tests it resumes (rigs may share a runs directory)."""

    def __init__(self, runs_dir: Path, checker: ProgramChecker, rig: str = "") -> None:
        self.runs_dir = Path(runs_dir)
        self.checker = checker
        self.rig = rig

    def __call__(self, run: str, position: float) -> ProgramRun:
        if not isinstance(run, str) or "/" in run or run in ("", ".", ".."):
            raise RunRecordError("run: the name of a run record in the runs directory")
        r = load_run(str(self.runs_dir / f"{run}.json"))
        where, doc = str(r.json_path), r.doc
        test, counters = doc.get("test"), doc.get("counters")
        if not test or not counters or not isinstance(test, dict) or not isinstance(counters, dict):
            raise RunRecordError(
                f"{where}: no 'test' and 'counters' (recorded before tests were counted): no test to resume"
            )
        if self.rig and doc["rig"] != self.rig:
            raise RunRecordError(
                f"{where}: a run of rig {doc['rig'][:80]!r}, not of this daemon's rig {self.rig!r}: its test is "
                "another specimen's"
            )
        test_id = test.get("id")
        if not isinstance(test_id, str) or not _TEST_ID.fullmatch(test_id):
            raise RunRecordError(f"{where}: key 'test.id': expected 32 hexadecimal digits")
        number = _int(test, "run", where, 10_000)
        if doc["outcome"] not in RESUMABLE:
            raise RunRecordError(
                f"{where}: outcome {doc['outcome'][:40]!r}: the test is over (only a run that ended "
                f"{', '.join(RESUMABLE)} is resumed)"
            )
        later = self._later_run(r.stem, test_id, number)
        if later is not None:
            raise RunRecordError(
                f"{where}: the test went on in its run {later[0]}, {later[1]}: resume-test its last run record (an "
                "earlier one would run again the cycles the later runs did)"
            )
        count = _int(counters, "total_cycles", where)
        programmed = _int(counters, "programmed_cycles", where)
        piece = _int(counters, "piece", where, 10**6)
        if count > programmed:
            raise RunRecordError(f"{where}: counters: total_cycles {count} above programmed_cycles {programmed}")
        start = test.get("start_m")
        if isinstance(start, bool) or not isinstance(start, int | float) or not math.isfinite(start):
            raise RunRecordError(f"{where}: key 'test.start_m': a finite position [m]")
        if not doc["program_sha256"]:
            raise RunRecordError(
                f"{where}: a run of the config's own reference, not of a program file: no count to resume"
            )
        if not (isinstance(position, int | float) and math.isfinite(position)):
            raise RunRecordError("resume-test: the actuator's position is not known yet (no status): try again")
        whole = self.checker(doc["program_source"], float(start), resume=(piece, count, float(position)))
        if hashlib.sha256(whole.file).hexdigest() != doc["program_sha256"]:
            raise RunRecordError(
                f"{where}: the program {doc['program_source'][:200]} changed since the test ran (its sha256 is not "
                "the record's): a test is resumed only with the program it ran"
            )
        if whole.reference.counts.total != programmed:
            raise RunRecordError(
                f"{where}: the program compiles to {whole.reference.counts.total} cycles, the record says "
                f"{programmed}: not the program this test ran"
            )
        try:
            rest = whole.reference.resumed(piece, count, float(position))
        except ValueError as err:
            raise RunRecordError(f"{where}: counters: {err}") from err
        link = TestLink(test_id, number + 1, r.stem, float(start))
        return ProgramRun(
            whole.name, rest, source=whole.source, file=whole.file, drives=whole.drives, test=link,
            acquisition=whole.acquisition,
        )

    def _later_run(self, stem: str, test_id: str, number: int) -> tuple[int, str] | None:
        """The test's latest run after run ``number`` in the runs directory, as (its run, its name), or None. The
        runs of a test share the rig and program of its name; a record that cannot be read is not counted."""
        m = _STAMPED.fullmatch(stem)
        later: tuple[int, str] | None = None
        for path in self.runs_dir.glob(f"{glob.escape(m.group(1))}-*.json" if m else "*.json"):
            if path.name == f"{stem}.json":
                continue
            try:
                test = load_run(str(path)).doc["test"]
            except RunRecordError:
                continue
            run = test.get("run", 0)
            if test.get("id") == test_id and run > number and (later is None or run > later[0]):
                later = (run, path.name[: -len(".json")])
        return later
