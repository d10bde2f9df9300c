"""The emulator's transmitters: each message on its own periodic schedule, with its alive counter and counts.

A message is due at ``phase + round(k * 1e9 / rate)`` ns after the emulator's start (k = 0, 1, ...): its own
clock, not the controller's. It is sampled at the first integration-grid instant at or after that (at most one
grid step late) and sent in the same step, or later if a latency or a delay fault holds it back.
"""

from __future__ import annotations

import math

import can

from drivers.codec import MessageCodec, Protocol
from drivers.e2e import E2ESender
from drivers.errors import ProtocolError
from drivers.signals import ProtocolMap, expected_signals
from sim_target.errors import SimConfigError

#: The signals of each message the emulator sends or receives, in start-bit order (the protocol map's).
EXPECTED_SIGNALS = expected_signals()


class Schedule:
    """Due instants of one periodic message [ns since the emulator's start].

    Attributes
    ----------
    due : int
        The next due instant.
    k : int
        Its index.
    """

    __slots__ = ("_period_ns", "_phase_ns", "due", "k")

    def __init__(self, rate_hz: float, phase_ns: int = 0) -> None:
        self._period_ns = 1e9 / rate_hz
        self._phase_ns = phase_ns
        self.k = 0
        self.due = phase_ns

    @property
    def period_ns(self) -> float:
        return self._period_ns

    def advance(self) -> None:
        """Move to the next instant."""
        k = self.k + 1
        self.k = k
        self.due = self._phase_ns + round(k * self._period_ns)

    def skip_before(self, t_ns: int) -> int:
        """Skip the instants before ``t_ns``; return how many were skipped."""
        if self.due >= t_ns:
            return 0
        k = max(self.k, math.ceil((t_ns - self._phase_ns) / self._period_ns))
        while self._phase_ns + round(k * self._period_ns) < t_ns:
            k += 1
        skipped = k - self.k
        self.k = k
        self.due = self._phase_ns + round(k * self._period_ns)
        return skipped


class MessageTx:
    """One message the emulator sends.

    Attributes
    ----------
    codec : MessageCodec
    pack : callable
        ``codec.pack``.
    msg : can.Message
        Reused for every send (python-can copies or serialises it inside ``send``).
    schedule : Schedule
    alive : E2ESender
        The message's alive counter: ``alive.next()`` for each frame packed (the first carries 0).
    last : bytes or None
        The last clean frame packed (what a freeze repeats).
    sent, failed : int
        Frames handed to the bus, and sends the bus refused.
    dropped, suppressed, frozen, missed : int
        Frames not sent by a drop fault; not produced because the node was silent or bus-off; repeated by a
        freeze; instants skipped after a stall longer than the backlog bound.
    """

    __slots__ = (
        "alive",
        "codec",
        "dropped",
        "failed",
        "frame_id",
        "frozen",
        "last",
        "missed",
        "msg",
        "name",
        "pack",
        "schedule",
        "sent",
        "suppressed",
    )

    def __init__(self, codec: MessageCodec, rate_hz: float, phase_ns: int = 0) -> None:
        self.codec = codec
        self.name = codec.name
        self.frame_id = codec.frame_id
        self.pack = codec.pack
        self.msg = can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=bytes(codec.dlc))
        self.schedule = Schedule(rate_hz, phase_ns)
        self.alive = E2ESender()
        self.last: bytes | None = None
        self.sent = self.failed = self.dropped = self.suppressed = self.frozen = self.missed = 0

    def counts(self) -> dict[str, str | int]:
        """The counts as a dict (allocates; for summaries)."""
        return {
            "id": f"{self.frame_id:#05x}",
            "sent": self.sent,
            "failed": self.failed,
            "dropped": self.dropped,
            "suppressed": self.suppressed,
            "frozen": self.frozen,
            "missed": self.missed,
        }


def message_codec(protocol: Protocol, name: str) -> MessageCodec:
    """The codec of message ``name``, checked to carry the signals the emulator maps (in that order)."""
    try:
        return protocol.require(name, EXPECTED_SIGNALS.get(name, ()), "the emulator")
    except ProtocolError as err:
        raise SimConfigError(str(err)) from err


def protocol_map(protocol: Protocol) -> ProtocolMap:
    """The protocol map of the emulator's side of the bus: the inputs of hild are what it sends."""
    try:
        return ProtocolMap(protocol, user="the emulator")
    except ProtocolError as err:
        raise SimConfigError(str(err)) from err
