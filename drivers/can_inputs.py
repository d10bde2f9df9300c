"""One received message of the CAN driver: its E2E receiver, and how an accepted frame lands in its sample.

Decoding only: the policy (ages, validity, counts) is :class:`~drivers.base.IODriver`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers.base import AmpSample, PositionSample, PressureSample, Sample
from drivers.codec import FrameStatus, MessageCodec
from drivers.e2e import E2EReceiver

_OK = FrameStatus.OK


def put_position(s: PositionSample, v: list[Any]) -> None:
    """SENSOR_POSITION: POS_Position, POS_Status."""
    s.y = v[0]
    s.sensor = v[1]


def put_pressure(s: PressureSample, v: list[Any]) -> None:
    """SENSOR_PRESSURE: PRES_P1, PRES_P2, PRES_Status."""
    s.p1 = v[0]
    s.p2 = v[1]
    s.sensor = v[2]


def put_amp(s: AmpSample, v: list[Any]) -> None:
    """VALVE_STATUS: AMP_Applied, AMP_RxErrors, AMP_State."""
    s.applied = v[0]
    s.rx_errors = v[1]
    s.state = v[2]


class Input:
    """Receive side of one message: :meth:`decode` checks a frame and, if OK, writes its values into ``sample``.

    Attributes
    ----------
    frame_id : int
    rx : E2EReceiver
        DLC, CRC, range and alive-counter checks.
    sample : Sample
        Where accepted values go (a sample of the driver's :class:`~drivers.base.Measurement`).
    lost : int
        Frames inferred lost from the counter just before the last decoded frame.
    """

    __slots__ = ("_put", "_values", "frame_id", "lost", "rx", "sample")

    def __init__(self, codec: MessageCodec, max_lost: int | None, sample: Sample, put: Callable[..., None]) -> None:
        self.frame_id = codec.frame_id
        self.rx = E2EReceiver(codec, max_lost)
        self._values = self.rx.values
        self.sample = sample
        self._put = put
        self.lost = 0

    def decode(self, data: bytes | bytearray) -> FrameStatus:
        """Check one frame; if OK its values become the sample's. Sets :attr:`lost`."""
        rx = self.rx
        before = rx.lost
        status = rx.receive(data)
        self.lost = rx.lost - before
        if status is _OK:
            self._put(self.sample, self._values)
        return status
