"""One received message of the CAN driver: its E2E receiver, and how an accepted frame lands in its sample.

Decoding only: the policy (ages, validity, counts) is :class:`~drivers.base.IODriver`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers.base import AmpSample, PositionSample, PressureSample, Sample
from drivers.codec import MessageCodec
from drivers.e2e import E2EReceiver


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
    """Receive side of one message: its E2E checks, the sample its accepted values go to, and how they go there.

    The driver's receive loop runs ``rx.receive(data)`` and, for an OK frame, ``put(sample, values)``
    (inlined there: this runs for every frame).

    Attributes
    ----------
    frame_id : int
    rx : E2EReceiver
        DLC, CRC, range and alive-counter checks; ``rx.lost`` counts the frames inferred lost.
    values : list
        ``rx.values``: the decoded values of the last frame that passed.
    sample : Sample
        Where accepted values go (a sample of the driver's :class:`~drivers.base.Measurement`).
    put : callable
        ``put(sample, values)`` writes the values into the sample's fields (:func:`put_position`, ...).
    """

    __slots__ = ("frame_id", "put", "rx", "sample", "values")

    def __init__(self, codec: MessageCodec, max_lost: int | None, sample: Sample, put: Callable[..., None]) -> None:
        self.frame_id = codec.frame_id
        self.rx = E2EReceiver(codec, max_lost)
        self.values = self.rx.values
        self.sample = sample
        self.put = put
