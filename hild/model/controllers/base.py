"""The interface every control law of hild implements.

A controller is pure: state and measurement in, command out, with no clock, IO or logging. Time enters only
through the sample period ``ts`` given at construction. The same object runs on plain floats in the real-time
loop and, built with ``ops=ARRAY``, on numpy arrays (one entry per plant) in the Monte Carlo.

Each law declares its own internal signals (like python-control's named outputs) in :attr:`Controller.SIGNALS`:
name, unit and meaning of every attribute it sets on each step (and on reset). The base class carries none. The
telemetry row maps a law's declared signals into its controller columns by name (``hild.telemetry.schema``); the
shipped laws use ``y_hat`` (position estimate, m), ``v_hat`` (velocity estimate, m/s), ``d2_hat`` (m/s^2),
``d3_hat`` (m/s^3), ``s1`` (m), ``s2`` (m/s), ``s3`` (m/s^2), ``p_term``, ``i_term``, ``d_term`` (V); the force
laws also ``f_hat`` (force estimate, N) and ``fdot_hat`` (its rate, N/s).

A law controls a position or a force: its class says which in :attr:`Controller.mode`. A force law
(:class:`ForceController`) takes the same arguments as a position law with the measured force inserted after
them: ``step(y, p_l, f, fd, fd1, fd2, fd3)`` and ``reset(y0, p_l0, f0, u0)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

from hild.model.ops import FLOAT, Ops, Scalar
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
F_HAT = Signal("f_hat", "N", "estimated force (load cell)")
FDOT_HAT = Signal("fdot_hat", "N/s", "filtered rate of the measured force")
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
    #: What the law controls: ``"position"`` (``step(y, p_l, yd, yd1, yd2, yd3)``, the reference in m) or
    #: ``"force"`` (:class:`ForceController`: ``step(y, p_l, f, fd, fd1, fd2, fd3)``, the reference in N).
    mode: ClassVar[str] = "position"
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

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0) -> None:
        """Forget all state; start at rest at position ``y0`` [m] with load pressure ``p_l0`` [Pa]."""
        raise NotImplementedError

    def take_over(self, y0: Scalar, p_l0: Scalar, u0: Scalar) -> None:
        """Start controlling from another loop's last command ``u0`` [V] at the measured ``y0``, ``p_l0`` (a
        switch of control mode): :meth:`reset` there, and a law that can balance its state so that holding
        ``y0`` gives ``u0`` does so (bumpless in the command). The default only resets."""
        self.reset(y0, p_l0)

    def step(self, y: Scalar, p_l: Scalar, yd: Scalar, yd1: Scalar, yd2: Scalar, yd3: Scalar) -> Scalar:
        """One sample: measured position ``y`` [m] and load pressure ``p_l`` [Pa], the reference and its first
        three derivatives; returns the command [V], finite and within +-``u_max``."""
        raise NotImplementedError

    def applied(self, u: Scalar) -> None:
        """Tell the controller the command actually sent differs from the one it returned (supervisor limits).

        Observers and anti-windup then use what the valve really got. The default does nothing.
        """

    def skip(self, n: int) -> None:
        """``n`` sample periods passed without a step (the loop overran and skipped them) while the last
        command was held. Laws with a model advance it over that time, so that the next step's correction sees
        a time-consistent state rather than a jump of ``n`` periods in one. The default does nothing."""

    def signals(self) -> dict[str, Scalar]:
        """The declared internal signals by name (not for the hot path)."""
        return {s.name: getattr(self, s.name) for s in self.SIGNALS}

    def signal(self, name: str) -> Scalar:
        """The value of signal ``name``; NaN if this law does not declare it (not for the hot path)."""
        return getattr(self, name) if any(s.name == name for s in self.SIGNALS) else NAN


#: What a force law accepts of a sample (:meth:`ForceController.step`): bounds on |value|, beyond which (or
#: non-finite) the sample is refused. Far beyond any rig (a 100 kN load cell, a 10 MPa supply): they are there to
#: keep garbage out of the law's state, not to check a plausible reading (the supervisor does that).
FORCE_BOUND = 1e7  # N, measured force and reference
POSITION_BOUND = 10.0  # m
PRESSURE_BOUND = 1e9  # Pa
RATE_BOUNDS = (1e10, 1e13, 1e16)  # N/s, N/s^2, N/s^3: the reference's derivatives


class ForceController(Controller):
    """Base class of the force laws: the measured force ``f`` [N] is the controlled quantity, the reference
    ``fd`` [N] comes with its first three derivatives.

    Hostile samples: a sample with any argument of :meth:`step` not finite or beyond its bound (the module's
    ``*_BOUND`` constants) is *refused*: the law returns 0 V (valve null) and keeps its state as if the period
    had been skipped (:meth:`skip`) with that null command applied (:meth:`applied`), so the next good sample
    continues from a time-consistent state. :attr:`refused` counts such samples (since the last reset). A law
    built on arrays (``ops=ARRAY``, offline only) checks nothing and returns 0 V wherever its output is not
    finite.
    """

    mode = "force"

    def __init__(self, nominal: PlantParams, ts: float, u_max: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, u_max, ops)
        self.refused = 0

    def reset(self, y0: Scalar = 0.0, p_l0: Scalar = 0.0, f0: Scalar = 0.0, u0: Scalar = 0.0) -> None:
        """Forget all state; start at rest at position ``y0`` [m], load pressure ``p_l0`` [Pa] and measured force
        ``f0`` [N], the valve last commanded ``u0`` [V] (bumpless: a step with ``fd = f0`` and the same
        measurements returns ``u0``, up to the model's rounding)."""
        raise NotImplementedError

    def step(  # type: ignore[override]
        self, y: Scalar, p_l: Scalar, f: Scalar, fd: Scalar, fd1: Scalar, fd2: Scalar, fd3: Scalar
    ) -> Scalar:
        """One sample: measured position ``y`` [m], load pressure ``p_l`` [Pa] and force ``f`` [N], the force
        reference ``fd`` [N] and its first three derivatives; returns the command [V], finite, within
        +-``u_max``."""
        raise NotImplementedError

    @staticmethod
    def sane(y: float, p_l: float, f: float, fd: float, fd1: float, fd2: float, fd3: float) -> bool:
        """True if every argument of a step is finite and within its bound (NaN fails every comparison)."""
        b1, b2, b3 = RATE_BOUNDS
        return (
            -FORCE_BOUND <= f <= FORCE_BOUND
            and -FORCE_BOUND <= fd <= FORCE_BOUND
            and -POSITION_BOUND <= y <= POSITION_BOUND
            and -PRESSURE_BOUND <= p_l <= PRESSURE_BOUND
            and -b1 <= fd1 <= b1
            and -b2 <= fd2 <= b2
            and -b3 <= fd3 <= b3
        )
