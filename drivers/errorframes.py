"""Decoding of SocketCAN error frames into the controller's bus state (``linux/can/error.h``).

python-can on SocketCAN always reports ``bus.state`` as ACTIVE; the truth arrives as error frames
(``Message.is_error_frame``). Their error class is in the CAN ID (python-can gives it as ``arbitration_id``:
``can_id & CAN_ERR_MASK``, all class bits fit in 11 bits), and for controller problems (``CAN_ERR_CRTL``)
``data[1]`` says which. The states that matter to the daemon:

- ``CAN_ERR_BUSOFF`` in the ID → BUS_OFF (the controller stopped sending; the kernel's ``restart-ms`` may
  recover it, announced with ``CAN_ERR_RESTARTED``);
- ``CAN_ERR_CRTL`` with RX/TX passive in ``data[1]`` → ERROR_PASSIVE;
- ``CAN_ERR_RESTARTED``, or ``CAN_ERR_CRTL`` with ``CAN_ERR_CRTL_ACTIVE`` → ACTIVE again;
- ``CAN_ERR_CRTL`` with RX/TX warning and neither passive → ACTIVE: error-warning (counters above 96) is
  error-active, and the kernel's ``can_change_state`` reports the way down from passive with the new state only.

Protocol errors leave the state as it is.
"""

from __future__ import annotations

from drivers.base import BusState, DriverStats

# Error classes, in the CAN ID of an error frame.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

# Controller status, data[1] of a CAN_ERR_CRTL error frame.
CAN_ERR_CRTL_UNSPEC = 0x00
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_PASSIVE = CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE
_ACTIVE = CAN_ERR_CRTL_ACTIVE | CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING
_OVERFLOW = CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW


def next_bus_state(state: BusState, error_class: int, data: bytes | bytearray) -> BusState:
    """The bus state after an error frame with ``error_class`` (its CAN ID) and ``data``."""
    if error_class & CAN_ERR_BUSOFF:
        return BusState.BUS_OFF
    if error_class & CAN_ERR_RESTARTED:
        return BusState.ACTIVE
    if error_class & CAN_ERR_CRTL and len(data) > 1:
        status = data[1]
        if status & _PASSIVE:
            return BusState.ERROR_PASSIVE
        if status & _ACTIVE:
            return BusState.ACTIVE
    return state


def controller_overflow(error_class: int, data: bytes | bytearray) -> bool:
    """True if the error frame reports a controller RX or TX buffer overflow (frames were dropped)."""
    return bool(error_class & CAN_ERR_CRTL) and len(data) > 1 and bool(data[1] & _OVERFLOW)


def record_error_frame(stats: DriverStats, error_class: int, data: bytes | bytearray) -> None:
    """Count an error frame in ``stats`` and move ``stats.bus_state`` (counting entries into bad states)."""
    stats.error_frames += 1
    before = stats.bus_state
    after = next_bus_state(before, error_class, data)
    if after is not before:
        if after is BusState.BUS_OFF:
            stats.bus_off_events += 1
        elif after is BusState.ERROR_PASSIVE:
            stats.error_passive_events += 1
        stats.bus_state = after
    if controller_overflow(error_class, data):
        stats.controller_overflows += 1
