"""The emulated hydraulic power unit and service manifold: the controller's request in, supply pressure out.

The supply follows the target level with a first order lag, ``p' = (target - p) / tau``, integrated exactly
between the instants it is ticked at (``p += (target - p) (1 - exp(-dt / tau))``); within 1 Pa of the target it
is the target. The target is 0 for OFF or a latched fault, ``low_fraction * high`` for LOW, ``high`` (the plant's
``P_s``) for HIGH. ``HPU_State`` follows from the target and the supply (``band`` is ``ready_band * high``):

=============================================  ============================================================
condition                                      state (ready)
=============================================  ============================================================
a fault latched                                FAULT (0), target 0
target 0, supply <= band                       OFF (0)
target 0, supply above band                    STOPPING (0)
supply within band of a LOW / HIGH target      LOW / HIGH (1)
supply below / above a LOW / HIGH target       STARTING / STOPPING (0)
=============================================  ============================================================

Its own watchdog, like the valve amplifier's: while the request is LOW or HIGH, no valid HILD_HEARTBEAT or no
valid HPU_REQUEST for ``watchdog`` s latches WATCHDOG (a controller that dies or stalls takes the pressure down;
a unit never heartbeaten trips on the first request for pressure). The fault input (the ``hpu_fault`` fault)
latches EXTERNAL. A latched fault clears on a valid OFF request once its cause is gone (the fault input off, the
heartbeat and the requests fresh): the controller resets the unit as it re-arms the amplifier. A unit switched
by hand (``manual``) holds its level whatever is requested and has no watchdog. Frames are checked by an
:class:`~drivers.e2e.E2EReceiver` each (DLC, CRC, counter, range); bad ones are counted and otherwise ignored.
"""

from __future__ import annotations

import math

from drivers.codec import FrameStatus, MessageCodec
from drivers.e2e import E2EReceiver
from drivers.states import HpuFault, HpuLevel, HpuState
from hild.model.scenario import HPU_LEVELS, PowerUnitSpec

_OK = FrameStatus.OK
_OFF, _LOW, _HIGH = int(HpuLevel.OFF), int(HpuLevel.LOW), int(HpuLevel.HIGH)
_S_OFF, _S_STARTING, _S_LOW, _S_HIGH, _S_STOPPING, _S_FAULT = (int(s) for s in HpuState)
_WATCHDOG, _EXTERNAL = int(HpuFault.WATCHDOG), int(HpuFault.EXTERNAL)
#: Within this of its target [Pa] the supply is the target (the exponential settles exactly).
SNAP_PA = 1.0
#: Time of the last valid frame before any was received [ns]: far enough back to be stale at any time.
_NEVER = -(1 << 62)


class PowerUnit:
    """Power unit logic on the emulator's time (ns since its start).

    Parameters
    ----------
    request, heartbeat : MessageCodec
        HPU_REQUEST (signal HPUREQ_Level) and HILD_HEARTBEAT.
    high : float
        High (working) pressure [Pa], the plant's supply pressure.
    spec : PowerUnitSpec
        ``[emulator.hpu]``.
    max_lost : int, optional
        E2E counter tolerance of both messages; default the DBC's.

    Attributes
    ----------
    supply : float
        Supply pressure [Pa] at the last tick.
    state, ready, fault : int
        ``HPU_State``, ``HPU_Ready``, ``HPU_Fault`` (bits of :class:`~drivers.states.HpuFault`).
    requested : int
        The level of the last valid request (OFF before one); ``manual`` replaces it for a unit switched by hand.
    requests, heartbeats, bad, trips, clears : int
        Valid request and heartbeat frames, bad frames of either, watchdog trips, latched faults cleared.
    trip_ns : int
        When the watchdog last tripped (-1 before).
    """

    __slots__ = (
        "_alpha",
        "_band",
        "_dt",
        "_external",
        "_hb_id",
        "_hb_rx",
        "_last_hb_ns",
        "_last_req_ns",
        "_levels",
        "_req_id",
        "_req_rx",
        "_t_ns",
        "_tau_ns",
        "_wd_ns",
        "bad",
        "clears",
        "fault",
        "heartbeats",
        "high",
        "low",
        "manual",
        "ready",
        "requested",
        "requests",
        "state",
        "supply",
        "trip_ns",
        "trips",
    )

    def __init__(
        self,
        request: MessageCodec,
        heartbeat: MessageCodec,
        high: float,
        spec: PowerUnitSpec,
        max_lost: int | None = None,
    ) -> None:
        if not (math.isfinite(high) and high > 0.0):
            raise ValueError(f"power unit: high pressure {high!r} Pa is not a positive number")
        self._req_rx = E2EReceiver(request, max_lost)
        self._hb_rx = E2EReceiver(heartbeat, max_lost)
        self._req_id, self._hb_id = request.frame_id, heartbeat.frame_id
        self.high = float(high)
        self.low = self.high * spec.low_fraction
        self._levels = (0.0, self.low, self.high)
        self._tau_ns = spec.tau * 1e9
        self._wd_ns = round(spec.watchdog * 1e9)
        self._band = spec.ready_band * self.high
        self.manual = None if spec.manual is None else HPU_LEVELS.index(spec.manual)
        self.requested = _OFF
        self.supply = 0.0
        self.state = _S_OFF
        self.ready = self.fault = 0
        self.requests = self.heartbeats = self.bad = self.trips = self.clears = 0
        self.trip_ns = -1
        self._last_hb_ns = self._last_req_ns = _NEVER
        self._t_ns: int | None = None
        self._dt = -1
        self._alpha = 0.0
        self._external = False  # the fault input at the last tick

    @property
    def frame_ids(self) -> tuple[int, int]:
        """The IDs it receives: HPU_REQUEST, HILD_HEARTBEAT."""
        return self._req_id, self._hb_id

    @property
    def level(self) -> int:
        """The level the unit is asked for: ``manual`` if switched by hand, else the last valid request."""
        return self.requested if self.manual is None else self.manual

    def receive(self, frame_id: int, data: bytes | bytearray, t_ns: int) -> FrameStatus:
        """Check one HPU_REQUEST or HILD_HEARTBEAT payload that took effect at ``t_ns``; take it if valid."""
        if frame_id == self._req_id:
            rx = self._req_rx
            status = rx.receive(data)
            if status is _OK:
                self.requests += 1
                self._last_req_ns = t_ns
                self.requested = int(rx.values[0])
                if self.fault and self.requested == _OFF:
                    self._clear(t_ns)
                return status
        else:
            status = self._hb_rx.receive(data)
            if status is _OK:
                self.heartbeats += 1
                self._last_hb_ns = t_ns
                return status
        self.bad += 1
        return status

    def _fresh(self, t_ns: int) -> bool:
        wd = self._wd_ns
        return t_ns - self._last_hb_ns < wd and t_ns - self._last_req_ns < wd

    def _clear(self, t_ns: int) -> None:
        """A valid OFF request: the latch clears if its cause is gone (no fault input, controller alive)."""
        if self.fault & _EXTERNAL and self._external:
            return
        if self.manual is None and not self._fresh(t_ns):
            return
        self.fault = 0
        self.clears += 1

    def tick(self, t_ns: int, external: bool = False) -> float:
        """Run the watchdog and the fault input at ``t_ns``, advance the supply to ``t_ns`` and return it [Pa]."""
        if external:
            self.fault |= _EXTERNAL
        self._external = external
        level = self.level
        if self.manual is None and level != _OFF and not self.fault & _WATCHDOG and not self._fresh(t_ns):
            self.fault |= _WATCHDOG
            self.trips += 1
            self.trip_ns = t_ns
        target = 0.0 if self.fault else self._levels[level]
        last = self._t_ns
        self._t_ns = t_ns
        p = self.supply
        if last is not None and t_ns > last and p != target:
            dt = t_ns - last
            if dt != self._dt:
                self._dt = dt
                self._alpha = -math.expm1(-dt / self._tau_ns)
            p += (target - p) * self._alpha
            if abs(target - p) < SNAP_PA:
                p = target
            self.supply = p
        band = self._band
        if self.fault:
            state = _S_FAULT
        elif target == 0.0:
            state = _S_OFF if p <= band else _S_STOPPING
        elif abs(p - target) <= band:
            state = _S_LOW if level == _LOW else _S_HIGH
        else:
            state = _S_STARTING if p < target else _S_STOPPING
        self.state = state
        self.ready = 1 if state == _S_LOW or state == _S_HIGH else 0
        return p

    @property
    def pressurised(self) -> bool:
        """The supply is above the off band: the plant's pressures act (below it the cylinder holds)."""
        return self.supply > self._band

    def counts(self) -> dict[str, int | float]:
        """Counts and state as a dict (allocates; for summaries)."""
        return {
            "state": HpuState(self.state).name,
            "supply_Pa": self.supply,
            "fault": self.fault,
            "requests": self.requests,
            "heartbeats": self.heartbeats,
            "bad": self.bad,
            "trips": self.trips,
            "clears": self.clears,
        }
