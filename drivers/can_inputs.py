"""One received message of the CAN driver: its E2E receiver and its newest accepted sample."""

from __future__ import annotations

from typing import Any

from drivers.codec import FrameStatus, MessageCodec
from drivers.e2e import E2EReceiver

_OK = FrameStatus.OK


class Input:
    """Receive side of one message, reset per read (:meth:`begin_read`) and fed frame by frame.

    Attributes
    ----------
    values : list
        The newest accepted sample (decoded values, then its alive counter); NaN before the first.
    has_sample : bool
        A frame has been accepted since construction.
    sample_ns : int
        ``now_ns`` of the read that accepted the newest sample.
    status : FrameStatus
        Status of the last frame of this message seen.
    bad, overwritten : int
        This read: frames not OK, and accepted samples replaced by a newer one.
    """

    __slots__ = (
        "_lost_mark",
        "bad",
        "frame_id",
        "fresh",
        "has_sample",
        "overwritten",
        "rx",
        "sample_ns",
        "status",
        "values",
    )

    def __init__(self, codec: MessageCodec, max_lost: int | None) -> None:
        self.frame_id = codec.frame_id
        self.rx = E2EReceiver(codec, max_lost)
        self.values: list[Any] = codec.new_buffer()
        self.has_sample = False
        self.sample_ns = 0
        self.status = _OK
        self.bad = self.overwritten = self._lost_mark = 0
        self.fresh = False

    def begin_read(self) -> None:
        self.bad = self.overwritten = 0
        self.fresh = False

    def accept(self, data: bytes | bytearray, now_ns: int) -> FrameStatus:
        """Check one frame; if OK it becomes the newest sample."""
        rx = self.rx
        status = rx.receive(data)
        self.status = status
        if status is _OK:
            if self.fresh:
                self.overwritten += 1
            self.fresh = True
            self.values[:] = rx.values
            self.has_sample = True
            self.sample_ns = now_ns
        else:
            self.bad += 1
        return status

    def lost_since_last_read(self) -> int:
        """Frames inferred lost from the counter since the previous call."""
        lost = self.rx.lost
        delta = lost - self._lost_mark
        self._lost_mark = lost
        return delta
