"""E2E state of one message: the sender's alive counter and the receiver's counter check and tallies.

The one implementation of both: the CAN driver, the emulator and the tests send with :class:`E2ESender`
and check with :class:`E2EReceiver`; the CRC is :mod:`drivers.crc`'s, applied by the codec.

The receiver follows AUTOSAR E2E profile 1's counter rule: with ``delta = (counter - previous) mod 16``,
a delta of 1 is OK, 2 .. ``1 + max_lost`` is OK with ``delta - 1`` frames counted as lost, 0 means the
sender is frozen (REPEATED_COUNTER) and anything larger is a COUNTER_JUMP (the receiver resynchronises on
it). The first frame after construction or :meth:`E2EReceiver.reset` is taken as it comes.

Checks run in the order DLC, CRC, counter, range: a frame with a bad CRC does not touch the counter state; an
authentic frame whose values are out of range still advances it.
"""

from __future__ import annotations

from typing import Any

from drivers.codec import FrameStatus, MessageCodec
from drivers.errors import DriverConfigError
from drivers.layout import COUNTER_BITS

_MOD_MASK = (1 << COUNTER_BITS) - 1
_OK = FrameStatus.OK
_WRONG_DLC = FrameStatus.WRONG_DLC
_BAD_CRC = FrameStatus.BAD_CRC
_OUT_OF_RANGE = FrameStatus.OUT_OF_RANGE
_REPEATED = FrameStatus.REPEATED_COUNTER
_JUMP = FrameStatus.COUNTER_JUMP


class E2ESender:
    """The alive counter of one sent message: :meth:`next` gives 0, 1, ..., 15, 0, ...

    Attributes
    ----------
    counter : int
        The counter of the last frame (15 before the first, so that the first carries 0).
    """

    __slots__ = ("counter",)

    def __init__(self) -> None:
        self.counter = _MOD_MASK  # so that the first frame carries 0

    def next(self) -> int:
        """Advance and return the counter for the frame about to be sent."""
        c = self.counter = (self.counter + 1) & _MOD_MASK
        return c


class E2EReceiver:
    """Receive-side state of one message.

    Parameters
    ----------
    codec : MessageCodec
        The message's codec.
    max_lost : int, optional
        Lost frames in a row that are still OK (0..14); default the DBC's ``E2EMaxLostFrames``.

    Attributes
    ----------
    values : list
        Updated in place: the values of the last frame that passed the DLC, CRC and range checks, in
        ``codec.signal_names`` order, then the alive counter of the last frame with a good CRC. They are a
        usable sample only when :meth:`receive` has just returned OK (a repeated or jumping counter has
        decoded them too); copy them out then.
    received, ok, lost, repeated, jumps, bad_crc, wrong_dlc, out_of_range : int
        Tallies since construction or :meth:`reset`: frames given to :meth:`receive`, frames OK, frames
        inferred lost from counter steps, and frames of each bad kind.
    """

    __slots__ = (
        "_decode",
        "_last",
        "_max_delta",
        "_n",
        "bad_crc",
        "codec",
        "jumps",
        "lost",
        "ok",
        "out_of_range",
        "received",
        "repeated",
        "values",
        "wrong_dlc",
    )

    def __init__(self, codec: MessageCodec, max_lost: int | None = None) -> None:
        limit = codec.max_lost_frames if max_lost is None else max_lost
        if isinstance(limit, bool) or not isinstance(limit, int) or not 0 <= limit <= _MOD_MASK - 1:
            raise DriverConfigError(
                f"message {codec.name!r}: max_lost = {limit!r} is not an integer in [0, {_MOD_MASK - 1}]"
            )
        self.codec = codec
        self._decode = codec.decode_into
        self._n = len(codec.signal_names)
        self._max_delta = limit + 1
        self.values: list[Any] = codec.new_buffer()
        self.reset()

    def reset(self) -> None:
        """Forget the previous counter and zero the tallies (the next frame resynchronises)."""
        self._last = -1
        self.received = self.ok = self.lost = self.repeated = self.jumps = 0
        self.bad_crc = self.wrong_dlc = self.out_of_range = 0

    def receive(self, data: bytes | bytearray) -> FrameStatus:
        """Check and decode one frame of this message; never raises for a bad frame."""
        values = self.values
        status = self._decode(data, values)
        self.received += 1
        if status is _WRONG_DLC:
            self.wrong_dlc += 1
            return status
        if status is _BAD_CRC:
            self.bad_crc += 1
            return status
        counter = values[self._n]
        last = self._last
        self._last = counter
        if last >= 0:
            delta = (counter - last) & _MOD_MASK
            if delta == 0:
                self.repeated += 1
                return _REPEATED
            if delta > self._max_delta:
                self.jumps += 1
                return _JUMP
            self.lost += delta - 1
        if status is _OUT_OF_RANGE:
            self.out_of_range += 1
            return status
        self.ok += 1
        return _OK

    @property
    def bad(self) -> int:
        """All frames that were not OK."""
        return self.received - self.ok
