"""Fault specifications of the emulator: what each kind means, which fields it takes, and the ``--fault`` syntax.

A fault is a :class:`hild.model.scenario.FaultSpec` (a ``[[faults]]`` table of a scenario file, or a ``--fault``
argument of ``hild-sim``). It is active from ``at`` [s after the emulator's first step] for ``duration`` [s]
(0: until the end). The kinds:

=============  =========================  ======================================================================
kind           target                     effect while active
=============  =========================  ======================================================================
drop           position, pressure,        each frame of the target is not sent (with ``probability``); the
               valve_status, rig_io,      sender's alive counter advances (frames lost on the way)
               hpu_status, all
delay          same                       each frame (with ``probability``) is held back ``delay`` s, then sent
freeze         same                       the target repeats its last frame from before the fault, payload and
                                          alive counter unchanged (the receiver sees a repeated counter)
corrupt_crc    same                       each frame (with ``probability``) goes out with its CRC byte inverted
wrong_dlc      same                       each frame (with ``probability``) goes out one byte short
silent         same                       the target sends nothing; its counter stops (it resumes in sequence)
error_frames   all                        error frames: error warning, then error passive (controller state in
                                          data[1]); a bus error every ``period`` s if > 0; back to error active
                                          at the end
bus_off        all                        error frames: warning, passive, then ``CAN_ERR_BUSOFF``; nothing is sent
                                          or received while it lasts; ``CAN_ERR_RESTARTED`` at the end
offset         position, pressure         adds ``value`` [m, or Pa to the cap-side chamber P1] to the readings
spike          position, pressure         adds ``value`` to one sample at ``at``, and again every ``period`` s if
                                          > 0
backlog        all                        floods the bus: ``value`` junk frames (ID 0x7FF, 8 bytes, no E2E) each
                                          step, sent before the step's sensor frames, so that a receiver whose
                                          drain is bounded falls behind and reads ever older samples
estop_open     rig_io (or all)            the rig I/O node reports the e-stop chain open (IO_EStop = 0)
guard_open     rig_io (or all)            it reports the guard open (IO_Guard = 0)
hpu_not_ready  rig_io (or all)            it reports the power unit's ready contact open (IO_HpuReady = 0)
io_fault       rig_io (or all)            it reports its own self-check failed (IO_Status = SENSOR_FAULT)
hpu_fault      hpu_status (or all)        the power unit's own fault input (motor, oil, filter): it latches
                                          EXTERNAL, goes to FAULT and takes its pressure down; an OFF request
                                          clears the latch once the fault has ended
=============  =========================  ======================================================================

The frame kinds (drop to silent) act on ``rig_io`` and ``hpu_status`` as on the sensor messages: stale or missing
I/O frames are ``silent`` or ``drop``, a frozen node ``freeze``, a bad CRC ``corrupt_crc``. A fault on a message
the scenario does not send (``rig_io`` without ``[emulator.rig_io]``, ``hpu_status`` or ``hpu_fault`` without
``[emulator.hpu]``) is refused when the emulator is made.

``--fault`` syntax: ``KIND[:TARGET][:KEY=VALUE]...`` with the keys of :class:`hild.model.scenario.FaultSpec`, e.g.
``drop:position:at=2:duration=0.1:probability=0.5`` or ``bus_off:at=1:duration=0.05``.
"""

from __future__ import annotations

import math

from pydantic import ValidationError

from hild.configcore import problems
from hild.model.scenario import FAULT_KINDS, FAULT_TARGETS, FaultSpec
from sim_target.errors import FaultSpecError

#: Kinds that act frame by frame and draw against ``probability``.
PER_FRAME_KINDS = ("drop", "delay", "corrupt_crc", "wrong_dlc")
#: Kinds that change a sensor value (target position or pressure).
VALUE_KINDS = ("offset", "spike")
#: Kinds that act on the whole bus (target all).
BUS_KINDS = ("error_frames", "bus_off")
#: Kinds whose target must be all.
ALL_KINDS = (*BUS_KINDS, "backlog")
#: Most junk frames per step of a backlog fault.
MAX_BACKLOG_FRAMES = 10_000
#: Kinds that repeat with ``period``.
PERIODIC_KINDS = ("spike", "error_frames")
#: The targets that are one message each, in the order the emulator indexes them.
FRAME_TARGETS = ("position", "pressure", "valve_status", "rig_io", "hpu_status")
#: Kinds that set an input of the rig I/O node or the power unit, each with the message it acts on.
INPUT_KINDS = {
    "estop_open": "rig_io",
    "guard_open": "rig_io",
    "hpu_not_ready": "rig_io",
    "io_fault": "rig_io",
    "hpu_fault": "hpu_status",
}

_DEFAULTS = {name: f.default for name, f in FaultSpec.model_fields.items() if name != "kind"}


def check_fault(spec: FaultSpec, where: str = "fault") -> FaultSpec:
    """Check the fields of ``spec`` against what its kind uses; return it, or raise :class:`FaultSpecError`.

    ``where`` names the fault in the message (``faults[2]`` of a scenario, ``--fault 'drop:...'``). Every
    problem is listed; a field a kind does not use must keep its default (a typo must not pass silently).
    """
    problems: list[str] = []
    kind, target = spec.kind, spec.target
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"{where}: kind = {kind!r}: expected one of {', '.join(FAULT_KINDS)}")
    if target not in FAULT_TARGETS:
        problems.append(f"target = {target!r}: expected one of {', '.join(FAULT_TARGETS)}")
    elif kind in ALL_KINDS and target != "all":
        problems.append(f"target = {target!r}: {kind} acts on the whole bus, expected 'all'")
    elif kind in VALUE_KINDS and target not in ("position", "pressure"):
        problems.append(f"target = {target!r}: {kind} changes a sensor value, expected 'position' or 'pressure'")
    elif kind in INPUT_KINDS and target not in (INPUT_KINDS[kind], "all"):
        problems.append(f"target = {target!r}: {kind} sets an input of {INPUT_KINDS[kind]}, expected that or 'all'")
    for name, lo, hi in (("at", 0.0, math.inf), ("duration", 0.0, math.inf), ("probability", 0.0, 1.0)):
        value = getattr(spec, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
            problems.append(f"{name} = {value!r}: expected a number in [{lo:g}, {hi:g}]")
    if spec.probability != 1.0 and kind not in PER_FRAME_KINDS:
        problems.append(
            f"probability = {spec.probability!r}: {kind} does not draw per frame "
            f"(probability applies to {', '.join(PER_FRAME_KINDS)})"
        )
    if kind == "delay":
        if not (math.isfinite(spec.delay) and 0.0 < spec.delay <= 1.0):
            problems.append(f"delay = {spec.delay!r}: a delay fault needs a delay in (0, 1] s")
    elif spec.delay != 0.0:
        problems.append(f"delay = {spec.delay!r}: only the kind 'delay' uses it")
    if kind in VALUE_KINDS:
        if not math.isfinite(spec.value) or spec.value == 0.0:
            problems.append(f"value = {spec.value!r}: {kind} needs a finite, non-zero value (m or Pa)")
    elif kind == "backlog":
        if not (spec.value == int(spec.value) and 1 <= spec.value <= MAX_BACKLOG_FRAMES):
            problems.append(
                f"value = {spec.value!r}: backlog needs a whole number of frames per step in [1, {MAX_BACKLOG_FRAMES}]"
            )
    elif spec.value != 0.0:
        problems.append(
            f"value = {spec.value!r}: only {' and '.join(VALUE_KINDS)} use it (and backlog, as frames per step)"
        )
    if kind in PERIODIC_KINDS:
        if not (math.isfinite(spec.period) and spec.period >= 0.0):
            problems.append(f"period = {spec.period!r}: expected a number >= 0 s")
    elif spec.period != 0.0:
        problems.append(f"period = {spec.period!r}: only {' and '.join(PERIODIC_KINDS)} use it")
    if problems:
        raise FaultSpecError(f"{where} ({kind}): " + "; ".join(problems))
    return spec


def parse_fault(text: str) -> FaultSpec:
    """Parse the compact ``--fault`` syntax (module docstring); :class:`FaultSpecError` names the bad part."""
    where = f"--fault {text!r}"
    parts = [p.strip() for p in text.split(":")]
    if not parts[0]:
        raise FaultSpecError(f"{where}: missing the kind (one of {', '.join(FAULT_KINDS)})")
    kind = parts[0]
    if kind not in FAULT_KINDS:
        raise FaultSpecError(f"{where}: kind {kind!r} is not one of {', '.join(FAULT_KINDS)}")
    table: dict[str, object] = {"kind": kind}
    rest = parts[1:]
    if rest and "=" not in rest[0]:
        table["target"] = rest.pop(0)
    for part in rest:
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or not key:
            raise FaultSpecError(f"{where}: {part!r} is not KEY=VALUE (keys: {', '.join(_DEFAULTS)})")
        if key == "kind" or key not in _DEFAULTS:
            raise FaultSpecError(f"{where}: unknown key {key!r} (keys: {', '.join(_DEFAULTS)})")
        if key in table:
            raise FaultSpecError(f"{where}: {key} is given twice")
        table[key] = value.strip() if key == "target" else _number(where, key, value)
    try:
        spec = FaultSpec.model_validate(table)
    except ValidationError as err:
        raise FaultSpecError(f"{where}: " + "; ".join(problems(err, FaultSpec))) from err
    return check_fault(spec, where)


def _number(where: str, key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise FaultSpecError(f"{where}: {key} = {text.strip()!r} is not a number") from err
    if not math.isfinite(value):
        raise FaultSpecError(f"{where}: {key} = {text.strip()!r} is not a finite number")
    return value


def describe(spec: FaultSpec) -> str:
    """The fault in ``--fault`` syntax, fields at their default left out (for logs and summaries)."""
    out = [spec.kind]
    if spec.target != "all":
        out.append(spec.target)
    for name, default in _DEFAULTS.items():
        value = getattr(spec, name)
        if name != "target" and value != default:
            out.append(f"{name}={value:g}")
    return ":".join(out)
