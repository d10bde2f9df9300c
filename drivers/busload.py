"""Bits on the wire of classical CAN frames, and the cyclic bus load of the protocol.

A classical data frame with ``n`` data bytes is, interframe space (3 bits) included, ``47 + 8n`` bits in base
format (11-bit ID) and ``67 + 8n`` in extended format, before stuffing. Of those, the ``34 + 8n``
(``54 + 8n``) bits from SOF to the end of the CRC are subject to bit stuffing; the worst case adds
``floor((g + 8n - 1) / 4)`` stuff bits, with ``g`` = 34 (54) (Davis, Burns, Bril, Lukkien: "Controller Area
Network (CAN) schedulability analysis: refuted, revisited and revised", Real-Time Systems 35, 2007).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from drivers.codec import Protocol

_OVERHEAD_BASE = 47
_OVERHEAD_EXT = 67
_STUFFABLE_BASE = 34
_STUFFABLE_EXT = 54


def frame_bits(dlc: int, worst_case: bool = False, extended: bool = False) -> int:
    """Bits of one classical data frame with ``dlc`` data bytes, interframe space included.

    Parameters
    ----------
    dlc : int
        Data bytes, 0..8.
    worst_case : bool
        Include the largest possible number of stuff bits (else none: the nominal length).
    extended : bool
        29-bit identifier (extended format) instead of 11-bit.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} is not a classical CAN data length (0..8)")
    bits = (_OVERHEAD_EXT if extended else _OVERHEAD_BASE) + 8 * dlc
    if worst_case:
        stuffable = (_STUFFABLE_EXT if extended else _STUFFABLE_BASE) + 8 * dlc
        bits += (stuffable - 1) // 4
    return bits


@dataclass(frozen=True)
class BusLoad:
    """Bits per second on a bus, nominal and with worst-case stuffing, against its bitrate."""

    bits_per_s: float
    bits_per_s_worst: float
    bitrate: float

    @property
    def nominal(self) -> float:
        """Fraction of the bitrate used, no stuff bits."""
        return self.bits_per_s / self.bitrate

    @property
    def worst(self) -> float:
        """Fraction of the bitrate used, worst-case stuffing."""
        return self.bits_per_s_worst / self.bitrate


def load_of(frames: Iterable[tuple[int, float]], bitrate: float) -> BusLoad:
    """Load of a set of cyclic base-format frames given as ``(dlc, rate_hz)`` pairs on a ``bitrate`` bus."""
    if not bitrate > 0:
        raise ValueError(f"bitrate {bitrate!r} bit/s is not positive")
    nominal = worst = 0.0
    for dlc, rate in frames:
        if not rate >= 0:
            raise ValueError(f"frame rate {rate!r} Hz is negative")
        nominal += frame_bits(dlc) * rate
        worst += frame_bits(dlc, worst_case=True) * rate
    return BusLoad(nominal, worst, float(bitrate))


def cyclic_rates(protocol: Protocol, loop_hz: float | None = None) -> dict[str, float]:
    """Send rate of each message [Hz] from its ``GenMsgCycleTime``.

    With ``loop_hz``, the messages with the DBC's shortest cycle time (those that follow the control loop)
    are taken at ``loop_hz`` instead; the slower ones keep their own cycle.
    """
    fastest = min(codec.cycle_time_ms for codec in protocol.values())
    rates = {}
    for name, codec in protocol.items():
        if loop_hz is not None and codec.cycle_time_ms == fastest:
            rates[name] = float(loop_hz)
        else:
            rates[name] = 1000.0 / codec.cycle_time_ms
    return rates


def cyclic_load(
    protocol: Protocol, bitrate: float, loop_hz: float | None = None, rates: Mapping[str, float] | None = None
) -> BusLoad:
    """Cyclic load of all messages of ``protocol`` at ``bitrate``.

    Rates come from :func:`cyclic_rates` (``loop_hz`` as there), or from ``rates`` by message name.
    """
    chosen = dict(rates) if rates is not None else cyclic_rates(protocol, loop_hz)
    unknown = sorted(set(chosen) - set(protocol))
    if unknown:
        raise KeyError(f"no message named {', '.join(unknown)} in the DBC")
    return load_of(((protocol[name].dlc, rate) for name, rate in chosen.items()), bitrate)
