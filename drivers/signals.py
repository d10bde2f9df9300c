"""The protocol map: which signals hild reads and sends, declared once, checked against the DBC.

:data:`INPUTS` declares every input: its name in the :class:`Measurement` (``m.position``), the DBC message
that carries it, and per signal the sample field it lands in (``m.position.y``), its plausibility (the rate
bound of :meth:`~drivers.base.IODriver.set_rates` that limits its change, or none) and its value before the
first sample. :data:`OUTPUTS` declares the messages hild sends, with their signals in ``pack`` order.
:class:`ProtocolMap` joins the declaration with a loaded DBC: every declared message must exist with exactly
the declared signals in start-bit order, its sender and receivers must say that :data:`NODE` receives the
inputs and sends the outputs. The driver, the emulator's transmitters and the candump reader all take their
messages from it; nothing else names a message or a signal.

The samples are preallocated, one class per input with a slot per field (:func:`sample_class`; the field names
come from this declaration, never from the file), in one :class:`Measurement` with a slot per input.

A new sensor signal: its DBC entry, a :class:`Signal` here (field, plausibility), its rate bound where the
limits are set, and its value in the emulator's sensor model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from functools import cache
from typing import TYPE_CHECKING

from drivers.codec import FrameStatus, MessageCodec, Protocol
from drivers.errors import ProtocolError
from drivers.layout import node_names
from drivers.states import DBC_TABLES, BusState, SensorStatus

#: The DBC node this daemon is.
NODE = "HILD"
#: Age reported for a sensor that has never delivered a valid sample: larger than any freshness limit.
NO_SAMPLE_AGE_NS = (1 << 63) - 1


@dataclass(frozen=True)
class Signal:
    """One signal of an input: the sample field it lands in, its DBC name, the rate bound that checks it
    (``None``: not rate-checked; a field named ``sensor`` is the sensor's self-check), its initial value."""

    field: str
    dbc: str
    rate: str | None = None
    initial: float | int = math.nan


@dataclass(frozen=True)
class Input:
    """One input: its name in the measurement, the DBC message that carries it, its signals in start-bit order."""

    name: str
    message: str
    signals: tuple[Signal, ...]


INPUTS: tuple[Input, ...] = (
    Input(
        "position",
        "SENSOR_POSITION",
        (Signal("y", "POS_Position", "max_velocity"), Signal("sensor", "POS_Status", initial=0)),
    ),
    Input(
        "pressure",
        "SENSOR_PRESSURE",
        (
            Signal("p1", "PRES_P1", "max_pressure_rate"),
            Signal("p2", "PRES_P2", "max_pressure_rate"),
            Signal("sensor", "PRES_Status", initial=0),
        ),
    ),
    # The load cell in series with the specimen: force [N], rate-checked like the position and the pressures
    # (its bound in :meth:`~drivers.base.IODriver.set_rates`; none until one is set: non-finite values only).
    Input(
        "force",
        "SENSOR_FORCE",
        (Signal("f", "FORCE_Force", "max_force_rate"), Signal("sensor", "FORCE_Status", initial=0)),
    ),
    Input(
        "amp",
        "VALVE_STATUS",
        (
            Signal("applied", "AMP_Applied"),
            Signal("rx_errors", "AMP_RxErrors", initial=0),
            Signal("state", "AMP_State", initial=-1),
        ),
    ),
    # The rig's I/O node: each contact reads 0 (open) until a frame says otherwise, so a rig that never sent
    # one reads as its safety chain open.
    Input(
        "rig_io",
        "RIG_IO",
        (
            Signal("estop_closed", "IO_EStop", initial=0),
            Signal("guard_closed", "IO_Guard", initial=0),
            Signal("hpu_ready", "IO_HpuReady", initial=0),
            Signal("spare", "IO_Spare", initial=0),
            Signal("sensor", "IO_Status", initial=0),
        ),
    ),
    # The hydraulic power unit: supply pressure [Pa], state (:class:`~drivers.states.HpuState`, -1 before the
    # first frame), ready bit, latched fault bits (:class:`~drivers.states.HpuFault`). The supply is bounded by
    # its DBC range only: a rate bound's rejections would count with the position and pressure ones that the
    # supervisor trips on.
    Input(
        "hpu",
        "HPU_STATUS",
        (
            Signal("supply", "HPU_Supply", initial=0.0),
            Signal("state", "HPU_State", initial=-1),
            Signal("ready", "HPU_Ready", initial=0),
            Signal("fault", "HPU_Fault", initial=0),
        ),
    ),
)
#: The messages hild sends: their signals in ``pack`` order.
OUTPUTS: dict[str, tuple[str, ...]] = {
    "VALVE_COMMAND": ("VALVE_Command", "VALVE_Enable", "VALVE_Rearm"),
    "HILD_HEARTBEAT": ("HB_Fault", "HB_BusLoad", "HB_State"),
    "HPU_REQUEST": ("HPUREQ_Level",),
}


def expected_signals(inputs: tuple[Input, ...] = INPUTS) -> dict[str, tuple[str, ...]]:
    """Message -> its declared signals, outputs and inputs (what :meth:`Protocol.require` checks)."""
    return {**OUTPUTS, **{i.message: tuple(s.dbc for s in i.signals) for i in inputs}}


def dbc_tables(inputs: tuple[Input, ...] = INPUTS) -> dict[type[IntEnum], tuple[str, ...]]:
    """Each enum with the DBC signals whose value table it is: :data:`drivers.states.DBC_TABLES` and, for
    :class:`SensorStatus`, every input's self-check (its ``sensor`` field)."""
    sensors = tuple(s.dbc for i in inputs for s in i.signals if s.field == "sensor")
    return {**DBC_TABLES, SensorStatus: sensors}


class Sample:
    """The newest sample of one input, and what the latest read saw of that input; updated in place.

    The driver subclass only decodes: it writes the values of an accepted frame into the sample's fields and
    reports every frame to :meth:`~drivers.base.IODriver._arrived`. The base class keeps the policy: ages,
    validity, bad and lost counts, overwritten samples, plausibility.

    Attributes
    ----------
    age_ns : int
        ``now_ns`` of this read minus :attr:`sample_ns` (:data:`NO_SAMPLE_AGE_NS` if none yet).
    status : FrameStatus
        Status of the last frame of that message seen (OK if none was bad).
    valid : bool
        A sample exists, the last frame seen was OK, and the sensor reports no fault.
    sensor : int
        The sensor's own status (:class:`~drivers.states.SensorStatus`; OK for inputs without a self-check).
    bad, lost, overwritten, implausible : int
        This read: frames that were not OK, frames inferred lost from the alive counter, accepted samples
        replaced by a newer one, and samples rejected as implausible (the sample keeps its previous values).
    has_sample : bool
        A frame has been accepted since the driver was made.
    sample_ns : int
        When the newest sample was received, on the loop's clock: ``now_ns`` of the read that took it, less the
        time it waited in the receive queue where the driver knows it.

    Each declared field is a slot (NaN or its initial value before the first sample); a rate-checked field
    ``f`` has ``f_rejected`` beside it: the value of the sample this read rejected (valid while ``implausible``).
    """

    __slots__ = (
        "age_ns",
        "bad",
        "fresh",
        "has_sample",
        "implausible",
        "lost",
        "overwritten",
        "sample_ns",
        "sensor",
        "spec",
        "status",
        "valid",
    )

    def __init__(self, inp: Input) -> None:
        self.spec = inp
        self.age_ns = NO_SAMPLE_AGE_NS
        self.status = FrameStatus.OK
        self.valid = False
        self.sensor = int(SensorStatus.OK)
        self.bad = self.lost = self.overwritten = self.implausible = 0
        self.fresh = False  # accepted a frame during this read
        self.has_sample = False
        self.sample_ns = 0
        for sig in self.spec.signals:
            setattr(self, sig.field, sig.initial)
            if sig.rate is not None:
                setattr(self, sig.field + "_rejected", math.nan)

    if TYPE_CHECKING:  # the fields are slots of the generated class: a signal's value, or its rejected one

        def __getattr__(self, name: str) -> float: ...

    def __repr__(self) -> str:
        values = " ".join(f"{s.field}={getattr(self, s.field)!r}" for s in self.spec.signals)
        return f"{self.spec.name.title()}Sample({values}, valid={self.valid}, age={self.age_ns} ns, {self.status.name})"


@cache
def sample_class(inputs: tuple[Input, ...]) -> type[Sample]:
    """The sample class of ``inputs``: a slot per field of any input (and per rejected value of a rate-checked
    field). One class for all inputs: the base class's read then touches one type at every attribute, which
    the interpreter's attribute caches hold (a class per input made the read 30 % slower)."""
    slots = dict.fromkeys(s.field for inp in inputs for s in inp.signals if s.field != "sensor")
    slots.update(dict.fromkeys(s.field + "_rejected" for inp in inputs for s in inp.signals if s.rate is not None))
    return type("Sample", (Sample,), {"__slots__": tuple(slots)})


class MeasurementBase:
    """The newest sample of every input, updated in place by :meth:`~drivers.base.IODriver.read` (nothing
    allocated per read); one slot per input of the declaration (``m.position``, ``m.pressure``, ``m.force``,
    ``m.amp``, ...).

    Attributes
    ----------
    bus_state : BusState
        From error frames; BUS_OFF and ERROR_PASSIVE stay until the controller reports it is active again.
    frames, overwritten, bad : int
        Frames taken off the receive queue by this read, valid samples replaced by a newer one of the same
        message within this read, and frames of the inputs that were not OK in this read.
    implausible : int
        Samples this read rejected as implausible (:meth:`~drivers.base.IODriver.set_rates`).
    truncated : bool
        This read stopped at the driver's frames-per-read bound; frames remain queued.
    read_ns : int
        ``now_ns`` of this read.
    samples : tuple[Sample, ...]
        Every input's sample, in declaration order.
    """

    __slots__ = ()  # all in the generated class (:func:`measurement_class`), which keeps them in one place
    SLOTS = ("bad", "bus_state", "frames", "implausible", "overwritten", "read_ns", "samples", "truncated")
    INPUTS: tuple[Input, ...]

    def __init__(self) -> None:
        cls = sample_class(self.INPUTS)
        self.samples = tuple(cls(inp) for inp in self.INPUTS)
        for inp, sample in zip(self.INPUTS, self.samples, strict=True):
            setattr(self, inp.name, sample)
        self.bus_state = BusState.ACTIVE
        self.frames = self.overwritten = self.bad = self.implausible = 0
        self.truncated = False
        self.read_ns = 0

    if TYPE_CHECKING:  # the inputs are slots of the generated class

        def __getattr__(self, name: str) -> Sample: ...

    @property
    def sensor_fault(self) -> bool:
        """A sensor reports its own fault in its newest sample."""
        return any(s.sensor != 0 for s in self.samples)

    def __repr__(self) -> str:
        return f"Measurement({', '.join(map(repr, self.samples))}, bus={self.bus_state.name})"


@cache
def measurement_class(inputs: tuple[Input, ...]) -> type[MeasurementBase]:
    """The measurement class of ``inputs``: a slot per input. The names must be identifiers that clash with
    nothing (a declaration is code, not data: a bad one is a ``ValueError`` at import)."""
    names = [i.name for i in inputs] + [s.field for i in inputs for s in i.signals if s.field != "sensor"]
    reserved = set(MeasurementBase.SLOTS) | set(Sample.__slots__) | {"spec", "sensor_fault"}
    bad = [n for n in names if not n.isidentifier() or n.startswith("_") or n in reserved or n.endswith("_rejected")]
    if bad or len({i.name for i in inputs}) != len(inputs):
        raise ValueError(f"input declaration: names {bad} clash or are not identifiers (or an input is twice)")
    return type(
        "Measurement",
        (MeasurementBase,),
        {"__slots__": (*MeasurementBase.SLOTS, *(i.name for i in inputs)), "INPUTS": inputs},
    )


#: The measurement of the shipped declaration.
Measurement = measurement_class(INPUTS)


class ProtocolMap:
    """The declaration joined with a loaded DBC: the codec of every input and output, checked.

    Attributes
    ----------
    protocol : Protocol
    inputs : tuple[tuple[Input, MessageCodec], ...]
        Every input with its message's codec, in declaration order.
    outputs : dict[str, MessageCodec]
        The messages :data:`NODE` sends, by name.
    """

    def __init__(self, protocol: Protocol, inputs: tuple[Input, ...] = INPUTS, user: str = "the CAN driver") -> None:
        self.protocol = protocol
        self.declared = inputs
        codecs = {name: protocol.require(name, signals, user) for name, signals in expected_signals(inputs).items()}
        for name in OUTPUTS:
            layout = codecs[name].layout
            if layout.senders != (NODE,):
                raise ProtocolError(f"message {name!r} is sent by {node_names(layout.senders)}, not {NODE} alone")
        for inp in inputs:
            layout = codecs[inp.message].layout
            if NODE not in layout.receivers or NODE in layout.senders:
                raise ProtocolError(
                    f"message {inp.message!r} is sent by {node_names(layout.senders)} to "
                    f"{node_names(layout.receivers)}; {NODE} receives it from another node"
                )
        self.inputs = tuple((inp, codecs[inp.message]) for inp in inputs)
        self.outputs = {name: codecs[name] for name in OUTPUTS}

    def field(self, name: str, field: str | None) -> tuple[MessageCodec, int]:
        """The codec of input ``name`` and the index of its ``field`` in the decoded values (-1 for None), or of
        output ``name`` and the index of its signal ``field``."""
        if name in self.outputs:
            codec = self.outputs[name]
            return codec, codec.signal_names.index(field) if field is not None else -1
        for inp, codec in self.inputs:
            if inp.name == name:
                return codec, next((i for i, s in enumerate(inp.signals) if s.field == field), -1)
        raise KeyError(f"no input {name!r}; the map has {', '.join(i.name for i in self.declared)}")
