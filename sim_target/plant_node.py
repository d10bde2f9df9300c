"""The true plant of the emulator on its fixed integration grid, and the truth it exposes.

The plant (:class:`hild.model.plant.Plant` with the scenario's true parameters, valve lag included) advances in
steps of ``h = 1 / integration_rate``: grid instant ``n`` is ``round(n * 1e9 / integration_rate)`` ns after the
emulator's start. Over each step the spool drive, plus input noise while the amplifier drives, and the load
``F_L`` at the step's start are held (a zero-order hold, as in the offline simulation), and RK4 integrates one
step. The input noise is drawn once per control period of the scenario (``1 / scenario.rate`` on the grid's
clock) and held over the grid steps inside it, as the offline simulation holds it over its control period: the
same ``noise.input`` is the same disturbance in both, whatever the integration rate. A plant driven here with
the command sequence of an offline run at the same step gives the same trajectory to the last bit.
"""

from __future__ import annotations

import random

from hild.model.plant import Plant
from hild.model.scenario import Scenario


class Truth:
    """The emulated plant's state at the emulator's current grid instant, updated in place by each step.

    Attributes
    ----------
    t_ns : int
        The instant on the caller's clock [ns] (the emulator's start plus the grid time; <= the last ``now_ns``).
    t : float
        Seconds since the emulator's start.
    y, v, p_l : float
        Position [m], velocity [m/s], load pressure P_1 - P_2 [Pa].
    p1, p2 : float
        Chamber pressures [Pa].
    u_amp : float
        The amplifier's output, what AMP_Applied reports [V].
    u_applied : float
        The plant input over the last step: ``u_amp`` plus input noise [V].
    u_valve : float
        The valve's effective input after its lag [V] (``u_applied`` without lag).
    f_load : float
        External load force at ``t`` [N].
    f_specimen : float
        The specimen's force at ``t`` [N], what the load cell feels (0 without a ``[specimen]``).
    amp_state : int
        The amplifier's state (:class:`~sim_target.amplifier.AmpState`).
    """

    __slots__ = (
        "amp_state",
        "f_load",
        "f_specimen",
        "p1",
        "p2",
        "p_l",
        "t",
        "t_ns",
        "u_amp",
        "u_applied",
        "u_valve",
        "v",
        "y",
    )

    def __init__(self) -> None:
        self.t_ns = 0
        self.t = self.y = self.v = self.p_l = self.p1 = self.p2 = 0.0
        self.u_amp = self.u_applied = self.u_valve = self.f_load = self.f_specimen = 0.0
        self.amp_state = 0

    def as_dict(self) -> dict[str, float]:
        """A plain copy (allocates; for logs and tests)."""
        return {name: getattr(self, name) for name in self.__slots__}


class PlantNode:
    """The plant on the integration grid.

    Parameters
    ----------
    scenario : Scenario
        Its ``truth`` parameters, ``specimen``, ``initial_position``, ``load`` and ``noise.input`` are used.
    integration_rate : float
        Grid rate [Hz].
    rng : random.Random
        Input noise source.

    Attributes
    ----------
    plant : Plant
        The integrated model (``y``, ``v``, ``p_l``, ``u_v``).
    n : int
        Grid index of the plant's state.
    t_ns, t_next_ns : int
        Grid time of the state and of the next instant [ns since the start].
    u_applied : float
        Plant input over the last step [V].
    pressurised : bool
        Whether the hydraulics are on. With the scenario's ``[emulator] hydraulics_on_enable`` they come on with
        the amplifier's first enable (a rig whose pump comes on then), so until then the cylinder holds where it
        stands (no drift under the load with the valve at null); from then on the plant is integrated whatever
        the amplifier does. Off by default: the plant is integrated from the start.
    supplied : bool
        Whether the power unit delivers pressure (:meth:`set_supply`; always True without a power unit). While it
        does not, the cylinder holds where it stands (the oil trapped behind a valve at null), as before the
        hydraulics come on.
    """

    __slots__ = (
        "_gauss",
        "_h",
        "_h_ns",
        "_load",
        "_noise",
        "_noise_k",
        "_noise_per_step",
        "_sigma",
        "n",
        "plant",
        "pressurised",
        "steps",
        "supplied",
        "t_next_ns",
        "t_ns",
        "u_applied",
    )

    def __init__(self, scenario: Scenario, integration_rate: float, rng: random.Random) -> None:
        self.plant = Plant(scenario.truth, specimen=scenario.specimen)
        self.plant.reset(scenario.initial_position)
        self._h = 1.0 / integration_rate
        self._h_ns = 1e9 / integration_rate
        self._load = None if scenario.load.is_zero else scenario.load.force
        self._sigma = scenario.noise.input
        self._gauss = rng.gauss
        self._noise_per_step = scenario.rate / integration_rate  # noise periods per grid step
        self._noise_k = -1  # the noise period of the held draw
        self._noise = 0.0
        self.n = 0
        self.t_ns = 0
        self.t_next_ns = round(self._h_ns)
        self.u_applied = 0.0
        self.steps = 0
        self.pressurised = not scenario.emulator.hydraulics_on_enable
        self.supplied = True

    @property
    def step_ns(self) -> float:
        """Grid step [ns] (a float: the grid instants are rounded from it, so they do not drift)."""
        return self._h_ns

    def load(self, t: float) -> float:
        """F_L at ``t`` [s since the start] [N]."""
        return 0.0 if self._load is None else self._load(t)

    def advance(self, u_amp: float, driving: bool) -> None:
        """Integrate one grid step with ``u_amp`` [V] held, plus input noise if the amplifier is ``driving``."""
        n = self.n
        u = u_amp
        if driving:
            self.pressurised = True
            if self._sigma:
                k = int(n * self._noise_per_step + 1e-9)  # the noise period this step starts in
                if k != self._noise_k:
                    self._noise_k = k
                    self._noise = self._gauss(0.0, self._sigma)
                u = u_amp + self._noise
        if self.pressurised and self.supplied:
            h = self._h
            load = self._load
            self.plant.step(u, 0.0 if load is None else load(n * h), h, 1)
        self.u_applied = u
        n += 1
        self.n = n
        self.t_ns = self.t_next_ns
        self.t_next_ns = round((n + 1) * self._h_ns)
        self.steps += 1

    def set_supply(self, p_s: float, supplied: bool) -> None:
        """The power unit's supply pressure [Pa] from the current grid instant on, and whether it is on at all
        (off: the plant holds, not integrated). A supply equal to the plant's present one changes nothing."""
        self.supplied = supplied
        if p_s != self.plant.supply:
            self.plant.set_supply(p_s)

    def jump(self, t_ns: int) -> int:
        """Move the grid to the last instant at or before ``t_ns`` without integrating (the state is held);
        return the ns skipped."""
        n = max(self.n, int(t_ns // self._h_ns))
        while round(n * self._h_ns) > t_ns:
            n -= 1
        if n <= self.n:
            return 0
        before = self.t_ns
        self.n = n
        self.t_ns = round(n * self._h_ns)
        self.t_next_ns = round((n + 1) * self._h_ns)
        return self.t_ns - before

    def fill(self, truth: Truth, origin_ns: int) -> None:
        """Copy the state into ``truth``."""
        p = self.plant
        truth.t_ns = origin_ns + self.t_ns
        truth.t = t = self.n * self._h
        truth.y, truth.v, truth.p_l = p.y, p.v, p.p_l
        truth.p1, truth.p2 = p.chamber_pressures()
        truth.u_applied = self.u_applied
        truth.u_valve = p.u_v if p.has_lag else self.u_applied
        load = self._load
        truth.f_load = 0.0 if load is None else load(t)
        truth.f_specimen = p.specimen_force()
