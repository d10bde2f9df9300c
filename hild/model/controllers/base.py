"""The interface every control law of hild implements.

A controller is pure: state and measurement in, command out, with no clock, IO or logging. Time enters only
through the sample period ``ts`` given at construction. The same object runs on plain floats in the real-time
loop and, built with ``ops=ARRAY``, on numpy arrays (one entry per plant) in the Monte Carlo.

Each law declares its own internal signals (like python-control's named outputs) in :attr:`Controller.SIGNALS`:
name, unit and meaning of every attribute it sets on each step (and on reset). The base class carries none. The
telemetry row maps a law's declared signals into its controller columns by name (``hild.telemetry.schema``); the
shipped laws use ``y_hat`` (position estimate, m), ``v_hat`` (velocity estimate, m/s), ``d2_hat`` (m/s^2),
``d3_hat`` (m/s^3), ``s1`` (m), ``s2`` (m/s), ``s3`` (m/s^2), ``p_term``, ``i_term``, ``d_term`` (V).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams

NAN = math.nan


@dataclass(frozen=True)
class Signal:
    """One internal signal of a control law: the attribute ``name`` it sets, its ``unit`` and what it is."""

    name: str
    unit: str
    doc: str


#: The signals the shipped laws share, by name (a law lists those it has in its ``SIGNALS``).
Y_HAT = Signal("y_hat", "m", "estimated position")
V_HAT = Signal("v_hat", "m/s", "estimated velocity")
S1 = Signal("s1", "m", "sliding surface 1")
S2 = Signal("s2", "m/s", "sliding surface 2")
S3 = Signal("s3", "m/s^2", "sliding surface 3")
D2_HAT = Signal("d2_hat", "m/s^2", "ESO disturbance estimate d2")
D3_HAT = Signal("d3_hat", "m/s^3", "ESO disturbance estimate d3")
P_TERM = Signal("p_term", "V", "PID proportional term")
I_TERM = Signal("i_term", "V", "PID integral term")
D_TERM = Signal("d_term", "V", "PID derivative term")


class Search(NamedTuple):
    """One dimension of the tuner's search space: ``name`` within [``low``, ``high``], searched in log(value) if
    ``log``. It sets the gains ``sets`` (default: the gain ``name``): ``Search("k", 5, 1000, sets=("k1", "k2",
    "k3"))`` moves three gains as one."""

    name: str
    low: float
    high: float
    log: bool = True
    sets: tuple[str, ...] = ()

    @property
    def gains(self) -> tuple[str, ...]:
        return self.sets or (self.name,)


class Controller:
    """Base class: holds the nominal model, the sample period and the output limit.

    A law declares everything the rest of hild needs to know of it here, on its class (the registry reads it):
    :attr:`name`, :attr:`Gains`, :attr:`SEARCH`, :attr:`SCALE` and :attr:`SIGNALS`.
    """

    name: ClassVar[str] = ""
    #: The gains model the law is built from (a ``hild.tables.Section``). Its field defaults are the law's
    #: default gains, used when a gains file has no section for the law; a law with a required gain has none,
    #: and a gains file must then hold its section.
    Gains: ClassVar[type]
    #: The tuner's search space (``hild tune``); a law without one is not tuned.
    SEARCH: ClassVar[tuple[Search, ...]] = ()
    #: The gains a commissioning experiment multiplies by its ``gain_scale`` (the loop gains, not the observers).
    SCALE: ClassVar[tuple[str, ...]] = ()
    #: The internal signals the law exposes as attributes (set by ``reset`` and every ``step``).
    SIGNALS: ClassVar[tuple[Signal, ...]] = ()

    def __init__(self, nominal: PlantParams, ts: float, u_max: float, ops: Ops = FLOAT) -> None:
        if not ts > 0:
            raise ValueError(f"sample period ts = {ts!r} s must be positive")
        if not u_max > 0:
            raise ValueError(f"output limit u_max = {u_max!r} V must be positive")
        self.nominal = nominal
        self.ts = float(ts)
        self.u_max = float(u_max)
        self.ops = ops

    def reset(self, y0: Any = 0.0, p_l0: Any = 0.0) -> None:
        """Forget all state; start at rest at position ``y0`` [m] with load pressure ``p_l0`` [Pa]."""
        raise NotImplementedError

    def step(self, y: Any, p_l: Any, yd: Any, yd1: Any, yd2: Any, yd3: Any) -> Any:
        """One sample: measured position ``y`` [m] and load pressure ``p_l`` [Pa], the reference and its first
        three derivatives; returns the command [V], finite and within +-``u_max``."""
        raise NotImplementedError

    def applied(self, u: Any) -> None:
        """Tell the controller the command actually sent differs from the one it returned (supervisor limits).

        Observers and anti-windup then use what the valve really got. The default does nothing.
        """

    def skip(self, n: int) -> None:
        """``n`` sample periods passed without a step (the loop overran and skipped them) while the last
        command was held. Laws with a model advance it over that time, so that the next step's correction sees
        a time-consistent state rather than a jump of ``n`` periods in one. The default does nothing."""

    def signals(self) -> dict[str, Any]:
        """The declared internal signals by name (not for the hot path)."""
        return {s.name: getattr(self, s.name) for s in self.SIGNALS}

    def signal(self, name: str) -> Any:
        """The value of signal ``name``; NaN if this law does not declare it (not for the hot path)."""
        return getattr(self, name) if any(s.name == name for s in self.SIGNALS) else NAN
