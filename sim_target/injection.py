"""Faults at run time: the decision for each frame of a message, and the error frames of the bus-wide kinds.

The emulator asks :meth:`MessageFaults.decide` once per frame it is about to produce (only for messages that
have faults) and :meth:`BusFaults.run` once per step. Times are integers in ns since the emulator's first step.
Nothing here allocates per call beyond what the emulator sends; every active fault counts what it did.

The error frames follow the kernel's CAN device layer (``can_change_state`` / ``can_restart`` in
``drivers/net/can/dev``, encoded per ``linux/can/error.h``): a state change to warning or passive is a
``CAN_ERR_CRTL`` frame with the controller status in ``data[1]`` and the error counters in ``data[6..7]``
(``CAN_ERR_CNT``); bus-off is ``CAN_ERR_BUSOFF`` in the ID (``can_change_state`` sets only that class bit); the
automatic restart is ``CAN_ERR_RESTARTED``; a return to error active is ``CAN_ERR_CRTL`` with
``CAN_ERR_CRTL_ACTIVE``; a bus error while passive is ``CAN_ERR_PROT | CAN_ERR_BUSERROR``.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterable, Sequence

from drivers.errorframes import (
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
)
from hild.model.scenario import FaultSpec
from sim_target.faults import BUS_KINDS, FRAME_TARGETS, INPUT_KINDS, check_fault, describe

#: A time later than any run (ns).
NEVER = 1 << 62

# Frame flags returned by MessageFaults.decide.
SILENT = 1
FREEZE = 2
DROP = 4
CORRUPT_CRC = 8
WRONG_DLC = 16
DELAY = 32
VALUE = 64  #: an offset or spike applies: read MessageFaults.offset
_FLAGS = {
    "silent": SILENT,
    "freeze": FREEZE,
    "drop": DROP,
    "corrupt_crc": CORRUPT_CRC,
    "wrong_dlc": WRONG_DLC,
    "delay": DELAY,
    "offset": VALUE,
    "spike": VALUE,
    "bus_off": SILENT,  # nothing leaves a node whose controller is bus-off
}

# Error frames: (class bits of the CAN ID, 8 data bytes).
CAN_ERR_PROT_STUFF = 0x04  #: data[2]: bit stuffing error
CAN_ERR_PROT_TX = 0x80  #: data[2]: the error occurred while transmitting
ErrorFrame = tuple[int, bytes]
WARNING_FRAME: ErrorFrame = (CAN_ERR_CRTL | CAN_ERR_CNT, bytes((0, CAN_ERR_CRTL_TX_WARNING, 0, 0, 0, 0, 96, 0)))
PASSIVE_FRAME: ErrorFrame = (CAN_ERR_CRTL | CAN_ERR_CNT, bytes((0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 128, 0)))
ACTIVE_FRAME: ErrorFrame = (CAN_ERR_CRTL | CAN_ERR_CNT, bytes((0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0)))
BUS_ERROR_FRAME: ErrorFrame = (
    CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT,
    bytes((0, 0, CAN_ERR_PROT_STUFF | CAN_ERR_PROT_TX, 0, 0, 0, 136, 0)),
)
BUS_OFF_FRAME: ErrorFrame = (CAN_ERR_BUSOFF, bytes(8))
RESTARTED_FRAME: ErrorFrame = (CAN_ERR_RESTARTED, bytes(8))
_START = {"error_frames": (WARNING_FRAME, PASSIVE_FRAME), "bus_off": (WARNING_FRAME, PASSIVE_FRAME, BUS_OFF_FRAME)}
_END = {"error_frames": (ACTIVE_FRAME,), "bus_off": (RESTARTED_FRAME,)}


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


class ActiveFault:
    """One fault with its window in ns and what it has done.

    Attributes
    ----------
    hits : int
        Frames it acted on (dropped, delayed, frozen, corrupted, shortened, suppressed, offset or spiked).
    events : int
        Error frames it sent (bus-wide kinds).
    """

    __slots__ = (
        "delay_ns",
        "end_ns",
        "events",
        "flag",
        "hits",
        "kind",
        "label",
        "next_ns",
        "period_ns",
        "phase",
        "probability",
        "spec",
        "start_ns",
        "value",
    )

    def __init__(self, spec: FaultSpec) -> None:
        self.spec = spec
        self.label = describe(spec)
        self.kind = spec.kind
        self.flag = _FLAGS.get(spec.kind, 0)
        self.start_ns = _ns(spec.at)
        self.end_ns = self.start_ns + _ns(spec.duration) if spec.duration > 0 else NEVER
        self.probability = spec.probability
        self.delay_ns = _ns(spec.delay)
        self.value = spec.value
        self.period_ns = _ns(spec.period)
        self.next_ns = self.start_ns  # spike: the next sample to spike; bus kinds: the next event
        self.phase = 0  # bus kinds: 0 before the start, 1 active, 2 ended
        self.hits = self.events = 0

    def active(self, t_ns: int) -> bool:
        return self.start_ns <= t_ns < self.end_ns


class MessageFaults:
    """The faults acting on one message (its own and those targeting ``all``).

    After :meth:`decide`, :attr:`offset` holds the sum of active offsets and spikes [m or Pa] and
    :attr:`delay_ns` the longest active delay.
    """

    __slots__ = ("_random", "delay_ns", "faults", "offset")

    def __init__(self, faults: Sequence[ActiveFault], rng: random.Random) -> None:
        self.faults = tuple(faults)
        self._random = rng.random
        self.offset = 0.0
        self.delay_ns = 0

    def decide(self, t_ns: int) -> int:
        """Flags (``SILENT | FREEZE | DROP | CORRUPT_CRC | WRONG_DLC | DELAY | VALUE``) for a frame sampled at
        ``t_ns``; per-frame kinds draw against their probability."""
        flags = 0
        offset = 0.0
        delay = 0
        for f in self.faults:
            if t_ns < f.start_ns or t_ns >= f.end_ns:
                continue
            flag = f.flag
            if f.kind == "spike":
                if t_ns < f.next_ns:
                    continue
                period = f.period_ns
                f.next_ns = f.next_ns + period * ((t_ns - f.next_ns) // period + 1) if period else NEVER
                offset += f.value
            elif flag == VALUE:
                offset += f.value
            elif f.probability < 1.0 and self._random() >= f.probability:
                continue
            elif flag == DELAY and f.delay_ns > delay:
                delay = f.delay_ns
            flags |= flag
            f.hits += 1
        self.offset = offset
        self.delay_ns = delay
        return flags


class InputFaults:
    """The faults of one input kind (``estop_open``, ``hpu_fault``, ...): whether one is active at a time."""

    __slots__ = ("faults",)

    def __init__(self, faults: Iterable[ActiveFault]) -> None:
        self.faults = tuple(faults)

    def active(self, t_ns: int) -> bool:
        """True while one of them is active at ``t_ns`` (counted on it as a hit: a frame or a step it set)."""
        hit = False
        for f in self.faults:
            if f.start_ns <= t_ns < f.end_ns:
                f.hits += 1
                hit = True
        return hit


class BusFaults:
    """The ``error_frames`` and ``bus_off`` faults: their error frames, and whether the bus is off."""

    __slots__ = ("_off", "faults", "next_ns")

    def __init__(self, faults: Sequence[ActiveFault]) -> None:
        self.faults = tuple(faults)
        self._off = tuple(f for f in self.faults if f.kind == "bus_off")
        self.next_ns = min((f.next_ns for f in self.faults), default=NEVER)

    def is_off(self, t_ns: int) -> bool:
        """True while a bus_off fault is active at ``t_ns``."""
        for f in self._off:  # noqa: SIM110  (a loop: any() would allocate a generator every step)
            if f.start_ns <= t_ns < f.end_ns:
                return True
        return False

    def run(self, t_ns: int, send: Callable[[int, bytes], None]) -> None:
        """Send the error frames due up to ``t_ns`` through ``send(error_class, data)``.

        A periodic bus error after a gap is sent once, not caught up.
        """
        if t_ns < self.next_ns:
            return
        nxt = NEVER
        for f in self.faults:
            while f.next_ns <= t_ns:
                if f.phase == 0:
                    self._emit(f, _START[f.kind], send)
                    f.phase = 1
                    f.next_ns = f.end_ns
                    if f.kind == "error_frames" and f.period_ns:
                        f.next_ns = min(f.start_ns + f.period_ns, f.end_ns)
                elif f.next_ns < f.end_ns:  # a periodic bus error
                    self._emit(f, (BUS_ERROR_FRAME,), send)
                    missed = (t_ns - f.next_ns) // f.period_ns + 1
                    f.next_ns = min(f.next_ns + missed * f.period_ns, f.end_ns)
                else:
                    self._emit(f, _END[f.kind], send)
                    f.phase = 2
                    f.next_ns = NEVER
            nxt = min(nxt, f.next_ns)
        self.next_ns = nxt

    @staticmethod
    def _emit(f: ActiveFault, frames: tuple[ErrorFrame, ...], send: Callable[[int, bytes], None]) -> None:
        for error_class, data in frames:
            send(error_class, data)
            f.events += 1


class FaultPlan:
    """All faults of a run, checked and sorted by what they act on.

    Parameters
    ----------
    specs : sequence of FaultSpec
        Checked with :func:`~sim_target.faults.check_fault` (``faults[i]`` in messages).
    rng : random.Random
        Draws of the per-frame kinds.

    Attributes
    ----------
    backlog : tuple of ActiveFault
        The ``backlog`` faults.
    messages : tuple of (MessageFaults or None)
        Per message, in :data:`~sim_target.faults.FRAME_TARGETS` order; None when nothing acts on it.
    bus : BusFaults or None
        The bus-wide kinds, or None.
    faults : tuple of ActiveFault
        Every fault, in the order given.
    """

    def __init__(self, specs: Sequence[FaultSpec], rng: random.Random) -> None:
        self.faults = tuple(ActiveFault(check_fault(s, f"faults[{i}]")) for i, s in enumerate(specs))
        per: list[list[ActiveFault]] = [[] for _ in FRAME_TARGETS]
        for f in self.faults:
            if f.kind == "error_frames" or f.kind in INPUT_KINDS:
                continue
            for i, target in enumerate(FRAME_TARGETS):
                if f.spec.target in (target, "all"):
                    per[i].append(f)
        self.messages = tuple(MessageFaults(fs, rng) if fs else None for fs in per)
        bus = [f for f in self.faults if f.kind in BUS_KINDS]
        self.bus = BusFaults(bus) if bus else None
        #: The backlog faults (junk frames each step while active).
        self.backlog = tuple(f for f in self.faults if f.kind == "backlog")
        #: Per input kind (:data:`~sim_target.faults.INPUT_KINDS`), its faults (empty if none).
        self.inputs = {kind: InputFaults(f for f in self.faults if f.kind == kind) for kind in INPUT_KINDS}

    def targets(self) -> set[str]:
        """The messages the faults act on by name (``all`` left out; an input kind names its message)."""
        named = {f.spec.target for f in self.faults if f.spec.target != "all"}
        return named | {INPUT_KINDS[f.kind] for f in self.faults if f.kind in INPUT_KINDS}

    def summary(self) -> list[dict[str, str | int]]:
        """Per fault: its ``--fault`` label, frames acted on, error frames sent."""
        return [{"fault": f.label, "frames": f.hits, "error_frames": f.events} for f in self.faults]
