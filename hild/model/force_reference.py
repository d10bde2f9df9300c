"""Force references for the force laws, with their first three derivatives, as pure functions of time.

A scenario's ``[force_trajectories.NAME]`` table (``type = "sine"``: ``mean`` [N], ``amplitude`` [N],
``frequency`` [Hz], ``rise`` [s]) is a force sine about a mean, started from rest: the whole reference
``mean + amplitude sin(2 pi f t)`` is multiplied by a C3 smooth step b(t) that rises from 0 to 1 over ``rise``
seconds (b = 35 s^4 - 84 s^5 + 70 s^6 - 20 s^7, s = t / rise), so the specimen is loaded from its unloaded
mount without a jump in the force or in any derivative the laws use. ``eval(t)`` gives
``(F_d, F_d', F_d'', F_d''')`` in N, N/s, N/s^2, N/s^3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pydantic import Field, model_validator

from hild.configcore import unit
from hild.model.trajectories import Ref, Sine, Trajectory
from hild.tables import Section

#: The largest |mean| + |amplitude| a force reference may name [N] (ten times a 100 kN load cell).
MAX_FORCE = 1e6
#: The highest force-sine frequency [Hz].
MAX_FREQUENCY = 200.0


def smooth_step(t: float, rise: float) -> Ref:
    """b(t) and its first three derivatives: 0 at t <= 0, 1 at t >= rise, C3 in between."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if t >= rise:
        return 1.0, 0.0, 0.0, 0.0
    s = t / rise
    s2 = s * s
    s3 = s2 * s
    b = s2 * s2 * (35.0 - 84.0 * s + 70.0 * s2 - 20.0 * s3)
    b1 = s3 * (140.0 - 420.0 * s + 420.0 * s2 - 140.0 * s3) / rise
    b2 = s2 * (420.0 - 1680.0 * s + 2100.0 * s2 - 840.0 * s3) / (rise * rise)
    b3 = s * (840.0 - 5040.0 * s + 8400.0 * s2 - 4200.0 * s3) / (rise * rise * rise)
    return b, b1, b2, b3


@dataclass(frozen=True)
class ForceSine(Trajectory):
    """``b(t) (mean + amplitude sin(2 pi frequency t))`` [N] (the module docstring)."""

    mean: float = 1000.0  # N
    amplitude: float = 500.0  # N
    frequency: float = 1.0  # Hz
    rise: float = 0.5  # s
    name: str = "force sine"  # type: ignore[misc]
    #: the sine about the mean before the rise (a position sine's formula, in N)
    _sine: Sine = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_sine", Sine(self.amplitude, self.frequency, self.mean))

    @property
    def peak(self) -> float:  # type: ignore[override]
        """The largest |F_d| [N]."""
        return self._sine.peak

    @property
    def top_frequency(self) -> float:  # type: ignore[override]
        return self.frequency

    def eval(self, t: float) -> Ref:
        g0, g1, g2, g3 = self._sine.eval(t)
        b0, b1, b2, b3 = smooth_step(t, self.rise)
        if b0 == 1.0 and b1 == 0.0:
            return g0, g1, g2, g3
        return (
            b0 * g0,
            b1 * g0 + b0 * g1,
            b2 * g0 + 2.0 * b1 * g1 + b0 * g2,
            b3 * g0 + 3.0 * b2 * g1 + 3.0 * b1 * g2 + b0 * g3,
        )


class ForceSineSection(Section):
    """A ``[force_trajectories.NAME]`` table of type ``sine``."""

    type: Literal["sine"] = Field(description="the reference's shape (sine)")
    mean: float = Field(0.0, ge=-MAX_FORCE, le=MAX_FORCE, description="mean force", json_schema_extra=unit("N"))
    amplitude: float = Field(ge=0.0, le=MAX_FORCE, description="force amplitude", json_schema_extra=unit("N"))
    frequency: float = Field(gt=0.0, le=MAX_FREQUENCY, description="frequency", json_schema_extra=unit("Hz"))
    rise: float = Field(0.5, ge=0.01, le=60.0, description="rise from rest to the sine", json_schema_extra=unit("s"))

    @model_validator(mode="after")
    def _bounded(self) -> ForceSineSection:
        if abs(self.mean) + self.amplitude > MAX_FORCE:
            raise ValueError(f"|mean| + amplitude = {abs(self.mean) + self.amplitude!r} N: above {MAX_FORCE:g} N")
        return self

    def trajectory(self, name: str) -> ForceSine:
        return ForceSine(self.mean, self.amplitude, self.frequency, self.rise, name)
