"""The emulator's way onto the bus: frame faults applied, frames held back until their time, sends counted.

A frame the emulator has produced goes through :meth:`Outbox.out` with the fault flags of its sample
(:mod:`sim_target.injection`): dropped, CRC inverted, shortened by a byte, delayed. A frame whose send time is
not yet reached (sensor latency, a delay fault) waits in a heap ordered by send time (then by production order)
and leaves with :meth:`Outbox.flush`. The heap is bounded by the longest hold times the rates; it does not grow
over a run. A send the bus refuses is counted on its transmitter, never raised.
"""

from __future__ import annotations

import heapq

import can

from sim_target.injection import CORRUPT_CRC, DELAY, DROP, SILENT, WRONG_DLC, MessageFaults
from sim_target.sensors import MessageTx

_SKIP = DROP | SILENT
#: ID of the junk frames of a backlog fault: outside the protocol, the lowest priority of the base format.
JUNK_ID = 0x7FF


class Outbox:
    """Sends data frames and error frames on ``bus``.

    Attributes
    ----------
    held : list
        The heap of held frames ``(send time ns, sequence, transmitter, data)``; ``held[0]`` is the next due.
    held_peak : int
        Most frames held at once.
    error_frames_sent, error_frames_failed : int
        Error frames sent, and refused by the bus.
    junk_sent, junk_failed : int
        Junk frames of a backlog fault sent, and refused by the bus.
    """

    __slots__ = (
        "_bus",
        "_err_msg",
        "_junk_msg",
        "_seq",
        "error_frames_failed",
        "error_frames_sent",
        "held",
        "held_peak",
        "junk_failed",
        "junk_sent",
    )

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.held: list[tuple[int, int, MessageTx, bytes]] = []
        self._seq = 0
        self._err_msg = can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False, data=bytes(8))
        self._junk_msg = can.Message(arbitration_id=JUNK_ID, is_extended_id=False, data=bytes(8))
        self.held_peak = self.error_frames_sent = self.error_frames_failed = 0
        self.junk_sent = self.junk_failed = 0

    def out(self, tx: MessageTx, data: bytes, flags: int, send_at: int, faults: MessageFaults | None, now: int) -> None:
        """Apply ``flags`` to one frame of ``tx`` and send it, now if ``send_at <= now``, else when it is due."""
        if flags:
            if flags & _SKIP:
                tx.dropped += 1
                return
            if flags & CORRUPT_CRC:
                data = data[:-1] + bytes((data[-1] ^ 0xFF,))
            if flags & WRONG_DLC:
                data = data[:-1]
            if flags & DELAY and faults is not None:
                send_at += faults.delay_ns
        if send_at <= now:
            self.send(tx, data)
            return
        self._seq += 1
        heapq.heappush(self.held, (send_at, self._seq, tx, data))
        if len(self.held) > self.held_peak:
            self.held_peak = len(self.held)

    def flush(self, t: int) -> None:
        """Send the held frames due at or before ``t``, in send-time order."""
        held = self.held
        while held and held[0][0] <= t:
            _, _, tx, data = heapq.heappop(held)
            self.send(tx, data)

    def send(self, tx: MessageTx, data: bytes) -> None:
        msg = tx.msg
        msg.data = data  # type: ignore[assignment]  # python-can copies or serialises it in send
        msg.dlc = len(data)
        try:
            self._bus.send(msg, 0.0)
        except (can.CanError, OSError):
            tx.failed += 1
            return
        tx.sent += 1

    def send_error(self, error_class: int, data: bytes) -> None:
        """Send an error frame with ``error_class`` in its ID (``linux/can/error.h``) and 8 data bytes."""
        msg = self._err_msg
        msg.arbitration_id = error_class
        msg.data = data  # type: ignore[assignment]
        try:
            self._bus.send(msg, 0.0)
        except (can.CanError, OSError):
            self.error_frames_failed += 1
            return
        self.error_frames_sent += 1

    def send_junk(self, n: int) -> None:
        """Flood: ``n`` frames of :data:`JUNK_ID` (a backlog fault); refusals (a full queue) are counted."""
        msg = self._junk_msg
        send = self._bus.send
        for _ in range(n):
            try:
                send(msg, 0.0)
            except (can.CanError, OSError):
                self.junk_failed += 1
                continue
            self.junk_sent += 1
