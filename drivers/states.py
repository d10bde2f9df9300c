"""The protocol's enumerations, defined once: what the DBC's value tables say, plus the CAN controller's state.

:class:`AmpState` is ``AMP_State`` of VALVE_STATUS, :class:`HildState` is ``HB_State`` of HILD_HEARTBEAT (the
daemon's lifecycle: the supervisor's ``State`` and the telemetry's ``LoopState`` are this class),
:class:`SensorStatus` is ``POS_Status`` / ``PRES_Status`` / ``IO_Status``, :class:`HpuLevel`, :class:`HpuState` and
:class:`ContactState` are the power unit's request and state and the rig I/O node's contacts (:class:`HpuFault`
is the power unit's fault bits, which have no value table). ``tests/test_protocol.py`` checks each against the
DBC's ``VAL_`` tables (cantools ``signal.choices``). :class:`BusState` is not on the bus: it is the state of
this node's own CAN controller, as error frames report it.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class AmpState(IntEnum):
    """Valve amplifier state (``AMP_State``)."""

    DISABLED = 0
    ENABLED = 1
    WATCHDOG_LATCHED = 2
    FAULT = 3


class HildState(IntEnum):
    """The controller's lifecycle state (``HB_State``; the ``state`` field of telemetry rows)."""

    INIT = 0
    READY = 1
    ACTIVE = 2
    FAULT = 3
    STOPPED = 4


class SensorStatus(IntEnum):
    """A sensor's own self-check (``POS_Status``, ``PRES_Status``)."""

    OK = 0
    SENSOR_FAULT = 1


class HpuLevel(IntEnum):
    """The supply pressure the controller requests of the power unit (``HPUREQ_Level`` of HPU_REQUEST)."""

    OFF = 0
    LOW = 1
    HIGH = 2


class HpuState(IntEnum):
    """The power unit's state (``HPU_State`` of HPU_STATUS)."""

    OFF = 0
    STARTING = 1  #: pressure rising to the requested level
    LOW = 2
    HIGH = 3
    STOPPING = 4  #: pressure falling (to a lower level or to off)
    FAULT = 5  #: latched; an OFF request clears it once its cause is gone


class HpuFault(IntFlag):
    """The power unit's latched fault bits (``HPU_Fault``; 0: none)."""

    NONE = 0
    WATCHDOG = 1  #: the controller's heartbeat or requests stopped
    EXTERNAL = 2  #: the unit's own fault input (motor, oil level, filter, temperature)


class ContactState(IntEnum):
    """A safety contact of the rig I/O node (``IO_EStop``, ``IO_Guard``)."""

    OPEN = 0
    CLOSED = 1


class BusState(IntEnum):
    """Controller state of the CAN interface, as the error frames report it."""

    ACTIVE = 0
    ERROR_PASSIVE = 1
    BUS_OFF = 2


#: Each enum with the DBC signals whose value table it is (the sensors' self-checks, whose table is
#: :class:`SensorStatus`, are the ``sensor`` fields of the protocol map: :func:`drivers.signals.dbc_tables`).
DBC_TABLES: dict[type[IntEnum], tuple[str, ...]] = {
    AmpState: ("AMP_State",),
    HildState: ("HB_State",),
    HpuLevel: ("HPUREQ_Level",),
    HpuState: ("HPU_State",),
    ContactState: ("IO_EStop", "IO_Guard"),
}
