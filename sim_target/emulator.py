"""The plant emulator: a CAN node that plays the servo-hydraulic rig (sensor node and valve amplifier, and with
``[emulator.hpu]`` / ``[emulator.rig_io]`` the power unit and the rig I/O node).

:meth:`Emulator.step` does one round on the caller's time, on any python-can bus:

1. drain the bus without blocking (at most ``max_frames_per_step`` frames): VALVE_COMMAND frames go to the
   :class:`~sim_target.amplifier.ValveAmplifier` and take effect from the plant's current grid instant (the
   last one at or before the previous call's ``now_ns``: in lock-step, the cycle in which the loop sent them;
   stepped on a real clock, up to one step period before they arrived); with a power unit, HPU_REQUEST and
   HILD_HEARTBEAT frames go to it (:mod:`sim_target.power_unit`) the same way; every other frame (the heartbeat
   without a power unit, error frames, foreign IDs, extended, remote or FD frames) is ignored and counted;
2. send the error frames of bus-wide faults that are due, and a backlog fault's junk frames;
3. integrate the plant on its grid (:mod:`sim_target.plant_node`) up to the last instant at or before
   ``now_ns``, running the amplifier's watchdog (and the power unit's, its fault input and its pressure, which
   the plant's supply follows) at every instant and, at every instant, sampling and sending the messages that are
   due (:mod:`sim_target.sensors`) with noise, faults and the encoding's quantisation;
4. send the frames held back by latency or a delay fault whose time has come;
5. update :attr:`Emulator.truth`.

Time is only ever what the caller passes: the first ``now_ns`` is the emulator's start, faults' ``at`` count
from it. A gap longer than ``max_gap`` s is not integrated in full: the plant is held over its older part and
integrated over the last ``max_gap`` s (bounded work per call, counted in ``stats.skipped_ns``); message
instants older than ``max_backlog`` s are skipped, not sent in a burst (counted as ``missed``, the alive
counter does not advance, as for a node that stalled). A ``now_ns`` earlier than the previous one is ignored.
``step`` never raises for bus trouble or bad frames: they are counted.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any

import can

from drivers.codec import Protocol
from hild.model.scenario import FaultSpec, Scenario
from hild.paths import shipped_dbc
from sim_target.amplifier import AmpState, ValveAmplifier
from sim_target.errors import SimConfigError
from sim_target.injection import FREEZE, NEVER, SILENT, VALUE, FaultPlan, MessageFaults
from sim_target.outbox import Outbox
from sim_target.plant_node import PlantNode, Truth
from sim_target.power_unit import PowerUnit
from sim_target.sensors import MessageTx, Schedule, protocol_map
from sim_target.stats import EmulatorStats, summarize

_ENABLED = int(AmpState.ENABLED)


class Emulator:
    """The rig on a CAN bus, stepped on the caller's clock.

    Parameters
    ----------
    scenario : Scenario
        The plant (``truth``, ``initial_position``, ``load``, ``noise``) and ``emulator`` (rates, watchdog,
        integration rate, sensor latency); its ``faults`` unless ``faults`` is given.
    bus : can.BusABC
        Any python-can bus; the emulator does not own it (the caller shuts it down).
    protocol : Protocol, optional
        The loaded DBC; default the shipped one.
    seed : int, optional
        Seed of the noise and fault draws; default the scenario's first seed.
    faults : sequence of FaultSpec, optional
        Replaces the scenario's faults.
    start_latched : bool
        The amplifier powers up WATCHDOG_LATCHED (default) or DISABLED.
    sensor_phase : float
        Offset of the position and pressure schedules from the start [s], in [0, 1).
    max_frames_per_step, max_gap, max_backlog, max_lost
        Drain bound [frames]; integrated part of a long gap [s]; oldest message instant still sent after a
        gap [s]; E2E counter tolerance of the command frames (default the DBC's). ``max_gap`` defaults to the
        scenario's ``[emulator] max_gap``.
    """

    def __init__(
        self,
        scenario: Scenario,
        bus: can.BusABC,
        protocol: Protocol | None = None,
        *,
        seed: int | None = None,
        faults: Sequence[FaultSpec] | None = None,
        start_latched: bool = True,
        sensor_phase: float = 0.0,
        max_frames_per_step: int = 64,
        max_gap: float | None = None,
        max_backlog: float = 0.01,
        max_lost: int | None = None,
    ) -> None:
        spec = scenario.emulator
        _check_range("max_frames_per_step", max_frames_per_step, 1, 100_000)
        max_gap = spec.max_gap if max_gap is None else max_gap
        _check_range("max_gap", max_gap, 0.001, 60.0)
        _check_range("max_backlog", max_backlog, 0.001, 1.0)
        _check_range("sensor_phase", sensor_phase, 0.0, 1.0, hi_open=True)
        self.scenario = scenario
        self.spec = spec
        self.protocol = protocol if protocol is not None else Protocol.load(shipped_dbc())
        pmap = protocol_map(self.protocol)
        cmd = pmap.outputs["VALVE_COMMAND"]
        self.seed = scenario.seeds[0] if seed is None else int(seed)
        self._bus = bus
        self._node = PlantNode(scenario, spec.integration_rate, random.Random(f"{self.seed}/input"))
        u_max = min(float(scenario.truth.u_max), cmd.layout.signals[0].maximum)
        self.amplifier = ValveAmplifier(cmd, spec.watchdog, u_max, start_latched, max_lost)
        self._cmd_id = cmd.frame_id
        phase = round(sensor_phase * 1e9)
        self._pos = MessageTx(pmap.field("position", None)[0], spec.position_rate, phase)
        self._pres = MessageTx(pmap.field("pressure", None)[0], spec.pressure_rate, phase)
        self._status = MessageTx(pmap.field("amp", None)[0], spec.status_rate)
        #: The load cell in series with the specimen: SENSOR_FORCE at the position's rate and phase, only with a
        #: ``[specimen]`` (a rig without one has no load cell on the bus).
        self._force_tx: MessageTx | None = None
        if scenario.specimen is not None:
            self._force_tx = MessageTx(pmap.field("force", None)[0], spec.position_rate, phase)
            force_sig = self._force_tx.codec.layout.signals[0]
            self._force_lo, self._force_hi = force_sig.minimum, force_sig.maximum
        self._sigma_force = scenario.noise.force
        self._force_offset = scenario.noise.force_offset
        self._gauss_force = random.Random(f"{self.seed}/force").gauss
        hpu_spec, io_spec = spec.hpu, spec.rig_io
        #: The power unit (None without ``[emulator.hpu]``: the plant's supply is its P_s always).
        self.power_unit: PowerUnit | None = None
        self._hpu_tx: MessageTx | None = None
        self._io_tx: MessageTx | None = None
        self._hpu_hi = 0.0
        if hpu_spec is not None:
            self.power_unit = PowerUnit(
                pmap.outputs["HPU_REQUEST"], pmap.outputs["HILD_HEARTBEAT"], scenario.truth.P_s, hpu_spec, max_lost
            )
            self._hpu_tx = MessageTx(pmap.field("hpu", None)[0], hpu_spec.status_rate)
            self._hpu_hi = self._hpu_tx.codec.layout.signals[0].maximum
        if io_spec is not None:
            self._io_tx = MessageTx(pmap.field("rig_io", None)[0], io_spec.rate)
        self._io_spec = io_spec
        self._hpu_ids = self.power_unit.frame_ids if self.power_unit is not None else ()
        self._extra = tuple(tx for tx in (self._io_tx, self._hpu_tx) if tx is not None)
        pos_sig = self._pos.codec.layout.signals[0]
        self._pos_lo, self._pos_hi = pos_sig.minimum, pos_sig.maximum
        self._pres_hi = self._pres.codec.layout.signals[0].maximum
        self._amp_hi = self._status.codec.layout.signals[0].maximum
        self._p_s = float(scenario.truth.P_s)
        self._sigma_pos, self._sigma_pres = scenario.noise.position, scenario.noise.pressure
        self._gauss_pos = random.Random(f"{self.seed}/position").gauss
        self._gauss_pres = random.Random(f"{self.seed}/pressure").gauss
        self.faults = FaultPlan(scenario.faults if faults is None else faults, random.Random(f"{self.seed}/faults"))
        self._pos_faults, self._pres_faults, self._status_faults = self.faults.messages[:3]
        self._io_faults, self._hpu_faults = self.faults.messages[3:]
        missing = sorted(
            name
            for name, sent in (("rig_io", io_spec is not None), ("hpu_status", hpu_spec is not None))
            if not sent and name in self.faults.targets()
        )
        if missing:
            table = {"rig_io": "[emulator.rig_io]", "hpu_status": "[emulator.hpu]"}
            raise SimConfigError(
                f"faults act on {', '.join(missing)}, which the scenario does not send: "
                f"configure {' and '.join(table[m] for m in missing)}"
            )
        inputs = self.faults.inputs
        self._estop_f, self._guard_f = inputs["estop_open"], inputs["guard_open"]
        self._ready_f, self._iofault_f = inputs["hpu_not_ready"], inputs["io_fault"]
        self._hpufault_f = inputs["hpu_fault"]
        #: The power unit's fault input, None when no fault drives it (the step then skips the call).
        self._hpu_external = self._hpufault_f.active if self._hpufault_f.faults else None
        self._backlog = self.faults.backlog
        # The schedules the step loop reads every grid instant; a message the scenario does not send has one that
        # is never due, so the loop needs no test for it.
        never = Schedule(1.0, NEVER)
        self._force_s = never if self._force_tx is None else self._force_tx.schedule
        self._io_s = never if self._io_tx is None else self._io_tx.schedule
        self._hpu_s = never if self._hpu_tx is None else self._hpu_tx.schedule
        self._bus_faults = self.faults.bus
        self._latency_ns = round(spec.sensor_latency * 1e9)
        self.outbox = Outbox(bus)
        self._max_frames = max_frames_per_step
        self._max_gap_ns = round(max_gap * 1e9)
        self._backlog_ns = round(max_backlog * 1e9)
        self._origin: int | None = None
        self._now = 0
        self.stats = EmulatorStats()
        self.truth = Truth()
        self._node.fill(self.truth, 0)
        self.truth.amp_state = self.amplifier.state

    # -- properties ----------------------------------------------------------------------------------------
    @property
    def origin_ns(self) -> int | None:
        """The caller's clock at the first step (None before it)."""
        return self._origin

    @property
    def transmitters(self) -> tuple[MessageTx, ...]:
        """Position, pressure and valve-status transmitters (their counts), then the load cell, rig I/O and
        power-unit status where the scenario sends them."""
        force = () if self._force_tx is None else (self._force_tx,)
        return (self._pos, self._pres, self._status, *force, *self._extra)

    # -- the step ------------------------------------------------------------------------------------------
    def step(self, now_ns: int) -> None:
        """Advance the emulated rig to ``now_ns`` (the caller's monotonic clock) and send what is due.

        In lock-step, pass each cycle's *deadline* (not the time the loop woke): the message schedules start at
        the first ``now_ns``, so a cycle woken earlier (relative to its deadline) than the first one was would
        find its frames not yet due.
        """
        origin = self._origin
        if origin is None:
            origin = self._origin = now_ns
        now = now_ns - origin
        stats = self.stats
        stats.steps += 1
        if now < self._now:
            stats.clock_backwards += 1
            return
        self._now = now
        outbox = self.outbox
        node = self._node
        self._drain(node.t_ns)
        bus_faults = self._bus_faults
        if bus_faults is not None and now >= bus_faults.next_ns:
            bus_faults.run(now, outbox.send_error)
        for f in self._backlog:  # empty unless a backlog fault is planned
            if f.active(now):
                outbox.send_junk(int(f.value))
                f.hits += int(f.value)
        if now - node.t_ns > self._backlog_ns:
            self._after_gap(now)
        amp = self.amplifier
        pos_s, pres_s, st_s = self._pos.schedule, self._pres.schedule, self._status.schedule
        force_s, io_s, hpu_s = self._force_s, self._io_s, self._hpu_s
        held = outbox.held
        tick, advance = amp.tick, node.advance
        hpu, hpu_external = self.power_unit, self._hpu_external
        while True:
            t = node.t_ns
            u = tick(t)
            if hpu is not None:
                p_s = hpu.tick(t, hpu_external is not None and hpu_external(t))
                if p_s != self._p_s:  # the node's supply follows from it: unchanged, nothing to set
                    self._p_s = p_s
                    node.set_supply(p_s, hpu.pressurised)
            while io_s.due <= t:
                self._rig_io(self._io_tx, t)  # type: ignore[arg-type]  # due: it exists
                io_s.advance()
            while hpu_s.due <= t:
                self._hpu_status(self._hpu_tx, t)  # type: ignore[arg-type]  # due: it exists
                hpu_s.advance()
            if held and held[0][0] <= t:
                outbox.flush(t)
            while pos_s.due <= t:
                self._position(t)
                pos_s.advance()
            while pres_s.due <= t:
                self._pressure(t)
                pres_s.advance()
            while force_s.due <= t:
                self._force(self._force_tx, t)  # type: ignore[arg-type]  # due: it exists
                force_s.advance()
            while st_s.due <= t:
                self._amp_status(t)
                st_s.advance()
            if node.t_next_ns > now:
                break
            advance(u, amp.state == _ENABLED)
        if held and held[0][0] <= now:
            outbox.flush(now)
        truth = self.truth
        node.fill(truth, origin)
        truth.u_amp = amp.output
        truth.amp_state = amp.state

    def _drain(self, t: int) -> None:
        recv = self._bus.recv
        stats = self.stats
        cmd_id = self._cmd_id
        receive = self.amplifier.receive
        hpu_ids = self._hpu_ids
        bus_faults = self._bus_faults
        off = bus_faults is not None and bus_faults.is_off(t)
        n = 0
        try:
            while True:
                if n >= self._max_frames:
                    stats.rx_truncated += 1
                    break
                msg = recv(0.0)
                if msg is None:
                    break
                n += 1
                arb = msg.arbitration_id
                if (
                    (arb != cmd_id and arb not in hpu_ids)
                    or msg.is_error_frame
                    or msg.is_extended_id
                    or msg.is_remote_frame
                    or msg.is_fd
                ):
                    stats.ignored += 1
                elif off:
                    stats.commands_in_bus_off += 1
                elif arb == cmd_id:
                    receive(msg.data, t)
                else:
                    self.power_unit.receive(arb, msg.data, t)  # type: ignore[union-attr]  # hpu_ids: it exists
        except (can.CanError, OSError):
            stats.rx_errors += 1
        stats.rx_frames += n

    def _after_gap(self, now: int) -> None:
        if now - self._node.t_ns > self._max_gap_ns:
            self.stats.skipped_ns += self._node.jump(now - self._max_gap_ns)
            self.stats.gaps += 1
        oldest = now - self._backlog_ns
        for tx in self.transmitters:
            tx.missed += tx.schedule.skip_before(oldest)

    # -- producing frames ----------------------------------------------------------------------------------
    def _position(self, t: int) -> None:
        tx = self._pos
        faults = self._pos_faults
        flags = faults.decide(t) if faults is not None else 0
        if flags & (SILENT | FREEZE):
            self._repeat(tx, flags, t + self._latency_ns, faults)
            return
        y = self._node.plant.y
        if self._sigma_pos:
            y += self._gauss_pos(0.0, self._sigma_pos)
        if flags & VALUE:
            y += faults.offset  # type: ignore[union-attr]
        status = 0
        lo, hi = self._pos_lo, self._pos_hi
        if not lo <= y <= hi:  # out of the measuring range, or NaN: clamped and flagged
            status = 1
            y = hi if y > hi else (lo if y < lo else 0.0)
        data = tx.last = tx.pack(tx.alive.next(), y, status)
        self.outbox.out(tx, data, flags, t + self._latency_ns, faults, self._node.t_ns)

    def _pressure(self, t: int) -> None:
        tx = self._pres
        faults = self._pres_faults
        flags = faults.decide(t) if faults is not None else 0
        if flags & (SILENT | FREEZE):
            self._repeat(tx, flags, t + self._latency_ns, faults)
            return
        p_l, p_s = self._node.plant.p_l, self._p_s
        p1 = 0.5 * (p_s + p_l)
        p2 = 0.5 * (p_s - p_l)
        sigma = self._sigma_pres
        if sigma:
            p1 += self._gauss_pres(0.0, sigma)
            p2 += self._gauss_pres(0.0, sigma)
        if flags & VALUE:
            p1 += faults.offset  # type: ignore[union-attr]
        hi = self._pres_hi
        status = 0
        if not (p1 <= hi and p2 <= hi):  # above the transducer range, or NaN
            status = 1
        p1 = 0.0 if not p1 > 0.0 else (hi if p1 > hi else p1)
        p2 = 0.0 if not p2 > 0.0 else (hi if p2 > hi else p2)
        data = tx.last = tx.pack(tx.alive.next(), p1, p2, status)
        self.outbox.out(tx, data, flags, t + self._latency_ns, faults, self._node.t_ns)

    def _force(self, tx: MessageTx, t: int) -> None:
        f = self._node.plant.specimen_force() + self._force_offset
        if self._sigma_force:
            f += self._gauss_force(0.0, self._sigma_force)
        status = 0
        lo, hi = self._force_lo, self._force_hi
        if not lo <= f <= hi:  # beyond the cell's range (overload), or NaN: clamped and flagged
            status = 1
            f = hi if f > hi else (lo if f < lo else 0.0)
        data = tx.last = tx.pack(tx.alive.next(), f, status)
        self.outbox.out(tx, data, 0, t + self._latency_ns, None, self._node.t_ns)

    def _amp_status(self, t: int) -> None:
        tx = self._status
        faults = self._status_faults
        flags = faults.decide(t) if faults is not None else 0
        if flags & (SILENT | FREEZE):
            self._repeat(tx, flags, t, faults)
            return
        amp = self.amplifier
        u, hi = amp.output, self._amp_hi
        u = hi if u > hi else (-hi if u < -hi else u)
        data = tx.last = tx.pack(tx.alive.next(), u, amp.rx_errors, amp.state)
        self.outbox.out(tx, data, flags, t, faults, self._node.t_ns)

    def _rig_io(self, tx: MessageTx, t: int) -> None:
        faults = self._io_faults
        flags = faults.decide(t) if faults is not None else 0
        if flags & (SILENT | FREEZE):
            self._repeat(tx, flags, t, faults)
            return
        spec = self._io_spec
        assert spec is not None  # a transmitter exists only with its table
        estop = spec.estop_closed and not self._estop_f.active(t)
        guard = spec.guard_closed and not self._guard_f.active(t)
        ready = spec.hpu_ready
        if ready is None:
            ready = self.power_unit is None or self.power_unit.ready == 1
        ready = ready and not self._ready_f.active(t)
        status = 1 if self._iofault_f.active(t) else 0
        data = tx.last = tx.pack(tx.alive.next(), int(estop), int(guard), int(ready), spec.spare, status)
        self.outbox.out(tx, data, flags, t, faults, self._node.t_ns)

    def _hpu_status(self, tx: MessageTx, t: int) -> None:
        faults = self._hpu_faults
        flags = faults.decide(t) if faults is not None else 0
        if flags & (SILENT | FREEZE):
            self._repeat(tx, flags, t, faults)
            return
        unit = self.power_unit
        assert unit is not None  # a transmitter exists only with its unit
        p, hi = unit.supply, self._hpu_hi
        p = 0.0 if not p > 0.0 else (hi if p > hi else p)
        data = tx.last = tx.pack(tx.alive.next(), p, unit.state, unit.ready, unit.fault)
        self.outbox.out(tx, data, flags, t, faults, self._node.t_ns)

    def _repeat(self, tx: MessageTx, flags: int, send_at: int, faults: MessageFaults | None) -> None:
        if flags & SILENT or tx.last is None:
            tx.suppressed += 1
            return
        tx.frozen += 1
        self.outbox.out(tx, tx.last, flags & ~FREEZE, send_at, faults, self._node.t_ns)

    # -- reporting -----------------------------------------------------------------------------------------
    @property
    def time_ns(self) -> int:
        """The last ``now_ns`` stepped to, from the start [ns]."""
        return self._now

    @property
    def integration_steps(self) -> int:
        return self._node.steps

    def summary(self) -> dict[str, object]:
        """Counts of the run so far (allocates; for the end of a run, not the loop)."""
        return summarize(self)


def emulator_receive_ids(protocol: Protocol, scenario: Scenario) -> tuple[int, ...]:
    """The IDs an emulator of ``scenario`` receives (a SocketCAN filter): VALVE_COMMAND, and with
    ``[emulator.hpu]`` HILD_HEARTBEAT and HPU_REQUEST (those the DBC has; the emulator refuses a DBC without)."""
    names: tuple[str, ...] = ("VALVE_COMMAND",)
    if scenario.emulator.hpu is not None:
        names += ("HILD_HEARTBEAT", "HPU_REQUEST")
    return tuple(protocol[name].frame_id for name in names if name in protocol)


def _check_range(name: str, value: float, lo: float, hi: float, hi_open: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and lo <= value <= hi
    if not ok or (hi_open and value >= hi):
        close = ")" if hi_open else "]"
        raise SimConfigError(f"emulator {name} = {value!r}: expected a number in [{lo:g}, {hi:g}{close}")
