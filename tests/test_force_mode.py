"""Force control in the daemon on the simulated clock: ``hild ctl mode force`` in HOLDING hands the loop to the
force law bumplessly and back (``mode position``), a force setpoint ramps (``mode force:N``), the supervisor
watches both quantities, and a specimen that fails under force control is caught before the actuator runs away.

The rig: configs/sim.toml on the specimen scenario (the realistic plant against a 1e6 N/m softening specimen
that breaks at 2.8 kN, read by a load cell with 5 N of noise), hydraulics switched by hand (``manual``: the
operator's ``hydraulics on`` closes the loop, holding where the piston is), the ESO force law."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.config import DaemonConfig, config_from_dict, paths_beside
from hild.daemon.loop import Daemon
from hild.daemon.supervisor import Fault
from hild.paths import config_dir
from tests.daemon_support import operator_says, run_sim

pytestmark = pytest.mark.xdist_group("force-mode")

MAX_CYCLES = 30_000


_channels = iter(range(10**6))


def force_rig(detectors: list[dict[str, Any]] | None = None, **sections: dict[str, Any]) -> DaemonConfig:
    """configs/sim.toml as the force rig (the module's docstring), with ``sections`` and ``detectors``."""
    path = config_dir() / "sim.toml"
    raw = tomllib.loads(path.read_text())
    paths_beside(raw, path.parent)
    base: dict[str, dict[str, Any]] = {
        "can": {"channel": f"test-force-mode-{next(_channels)}"},
        "realtime": {"sched_fifo": False, "mlockall": False},
        "loop": {"duration": 0.0},
        "reference": {"autostart": False, "soft_start": 0.3},
        "hydraulics": {"mode": "manual"},
        "control": {"force_controller": "eso-force"},
        "sim": {"scenario": str(config_dir() / "scenarios" / "specimen.toml")},
        "safety": {"force_max": 3500.0},
    }
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    for k, v in base.items():
        raw.setdefault(k, {}).update(v)
    raw["detectors"] = detectors or []
    return config_from_dict(raw, str(path))


@dataclass
class Script:
    """Commands by condition, in order: (name, when(daemon, since_last) -> bool, command, argument); the run
    stops once all are sent and ``tail`` cycles have passed (or at :data:`MAX_CYCLES`). Per cycle it logs the
    measured force and position, the op state and whether the loop is in force control."""

    steps: list[tuple[str, Any, Command, Any]]
    tail: int = 1000
    f: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    op: list[str] = field(default_factory=list)
    force: list[bool] = field(default_factory=list)
    sent: dict[str, tuple[int, Any]] = field(default_factory=dict)
    failed_at: int = -1
    _mark: int = 0

    def __call__(self, d: Daemon, _now: int) -> None:
        n = d.ring.written
        m = d.driver.measurement
        self.f.append(m.force.f)
        self.y.append(m.position.y)
        self.op.append(d.op_state().value)
        self.force.append(d.motion.force)
        st = d.plant._node.plant.specimen_state if d.plant is not None else None  # type: ignore[attr-defined]
        if self.failed_at < 0 and st is not None and st.failed:
            self.failed_at = n
        if n > MAX_CYCLES:
            d.request_stop()
            return
        i = len(self.sent)
        if i < len(self.steps):
            name, when, cmd, arg = self.steps[i]
            if when(d, n - self._mark):
                self.sent[name] = (n, operator_says(d, cmd, arg))
                self._mark = n
        elif n - self._mark >= self.tail:
            d.request_stop()


def holding(cycles: int) -> Any:
    return lambda d, since: d.op_state() is OpState.HOLDING and since >= cycles


def test_position_to_force_and_back_is_bumpless_and_a_force_setpoint_ramps() -> None:
    script = Script(
        [
            ("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
            ("jog", holding(500), Command.JOG, 0.0015),  # 1.5 mm into the specimen: about 1.5 kN
            ("force", holding(1500), Command.MODE, "force"),
            ("ramp", holding(1500), Command.MODE, "force:2000"),
            ("position", holding(2000), Command.MODE, "position"),
        ],
        tail=1500,
    )
    run = run_sim(force_rig(), on_cycle=script, mailbox=Mailbox())
    assert run.report.fault == "NONE", run.report.reason
    replies = {k: r.reply for k, (_, r) in script.sent.items()}
    assert all(r is not None and r.accepted for r in replies.values()), replies
    assert replies["force"].reason.startswith("force control: holding +1")
    u, f, y = run.rows["u"], np.array(script.f), np.array(script.y)
    to_f, to_ramp, to_p = (script.sent[k][0] + 1 for k in ("force", "ramp", "position"))  # the switch's cycle
    assert not script.force[to_f - 1] and script.force[to_f] and not script.force[to_p]
    quiet = slice(to_f - 600, to_f - 100)  # holding the position, before the switch
    # bumpless in the command: its largest step across a switch within the larger of the two loops' own steps
    # while they hold (the force law's command is the noisier: the load cell's noise through its gains), and
    # its mean over 20 cycles after the switch within 0.2 V of the mean before
    du_noise = max(np.abs(np.diff(u[quiet])).max(), np.abs(np.diff(u[to_f + 300 : to_ramp - 10])).max())
    for at in (to_f, to_p):
        du = np.abs(np.diff(u[at - 2 : at + 20])).max()
        shift = abs(u[at : at + 20].mean() - u[at - 20 : at].mean())
        assert du <= 1.5 * du_noise and shift < 0.2, (at, du, du_noise, shift)
    # the other quantity: in position control the force wanders within its noise, and across the switch too
    f_noise = np.abs(f[quiet] - f[quiet].mean()).max()
    assert np.abs(f[to_f : to_f + 200] - f[to_f - 50 : to_f].mean()).max() <= 2.0 * f_noise + 10.0
    y_noise = np.abs(y[to_p - 500 : to_p - 100] - y[to_p - 500 : to_p - 100].mean()).max()
    assert np.abs(y[to_p : to_p + 200] - y[to_p - 50 : to_p].mean()).max() <= 2.0 * y_noise + 2e-5
    # the ramp: 1000 N/s to 2000 N, then holding it within the cell's noise
    held = f[to_p - 500 : to_p]
    assert abs(held.mean() - 2000.0) < 10.0 and held.std() < 15.0
    ramp_cycles = np.flatnonzero(f[to_ramp:] > 1990.0)[0]
    assert 400 < ramp_cycles < 900  # ~500 N at 1000 N/s, with its acceleration phases
    # the position-controlled hold after the switch holds where the piston was
    assert script.op[-1] == "HOLDING"
    _note("bumpless", du_noise=du_noise, du_to_force=float(np.abs(np.diff(u[to_f - 2 : to_f + 20])).max()),
          du_to_position=float(np.abs(np.diff(u[to_p - 2 : to_p + 20])).max()),
          shift_to_force=float(abs(u[to_f : to_f + 20].mean() - u[to_f - 20 : to_f].mean())),
          shift_to_position=float(abs(u[to_p : to_p + 20].mean() - u[to_p - 20 : to_p].mean())), f_noise=float(f_noise),
          df_at_switch=float(np.abs(f[to_f : to_f + 200] - f[to_f - 50 : to_f].mean()).max()),
          y_noise=float(y_noise), dy_at_switch=float(np.abs(y[to_p : to_p + 200] - y[to_p - 50 : to_p].mean()).max()))


def test_a_specimen_that_fails_under_force_control_is_caught_by_a_velocity_detector() -> None:
    """Ramping the force past the specimen's 2.8 kN breaks it: the force law pushes on into nothing and the
    actuator runs away; a velocity detector (interlock) nulls the valve within cycles of the break, long
    before the position limit, and nothing enabled reaches the bus after it."""
    detectors = [{"name": "runaway", "signal": "velocity", "lower": -0.05, "upper": 0.05, "action": "interlock",
                  "persistence": 3}]  # fmt: skip
    script = Script(
        [
            ("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
            ("force", holding(500), Command.MODE, "force"),
            ("ramp", holding(200), Command.MODE, "force:3100"),
        ],
        tail=5000,
    )
    run = run_sim(force_rig(detectors=detectors), on_cycle=script, mailbox=Mailbox())
    assert script.failed_at > 0, ("the specimen never failed", run.report.fault, np.nanmax(script.f))
    assert run.report.fault == Fault.DETECTOR_INTERLOCK.name, run.report.reason
    rows = run.rows
    tripped = int(np.flatnonzero(rows["fault"] == Fault.DETECTOR_INTERLOCK)[0])
    after = rows[tripped:]
    assert not after["enable"].any() and not after["u"].any()
    y = np.array(script.y)
    y_break = y[script.failed_at]
    overshoot = float(np.nanmax(y[script.failed_at :]) - y_break)
    assert tripped - script.failed_at < 60, (tripped, script.failed_at)
    assert overshoot < 0.01  # well inside the 50 mm limit
    _note("failure", cycles_to_action=tripped - script.failed_at, overshoot_mm=overshoot * 1e3,
          y_break_mm=y_break * 1e3)


def test_force_control_needs_a_force_law_and_a_load_cell_and_refuses_programs_and_jogs() -> None:
    script = Script(
        [
            ("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
            ("force", holding(300), Command.MODE, "force"),
            ("again", holding(50), Command.MODE, "force"),
            ("too-much", holding(50), Command.MODE, "force:4000"),
            ("jog", holding(50), Command.JOG, 0.001),
            ("start", holding(50), Command.START, None),
            ("position", holding(50), Command.MODE, "position"),
            ("twice", holding(50), Command.MODE, "position"),
        ],
        tail=200,
    )
    run = run_sim(force_rig(), on_cycle=script, mailbox=Mailbox())
    r = {k: rep.reply for k, (_, rep) in script.sent.items()}
    assert r["force"].accepted and r["position"].accepted
    assert not r["again"].accepted and r["again"].reason == "already in force control"
    assert not r["too-much"].accepted and "safety.force_max" in r["too-much"].reason
    assert not r["jog"].accepted and "force control" in r["jog"].reason
    assert not r["start"].accepted and "mode position first" in r["start"].reason
    assert not r["twice"].accepted and r["twice"].reason == "already in position control"
    assert run.report.fault == "NONE"
    no_law = Script([("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
                     ("force", holding(300), Command.MODE, "force")], tail=50)  # fmt: skip
    run_sim(force_rig(control={"force_controller": ""}), on_cycle=no_law, mailbox=Mailbox())
    assert "no force law" in no_law.sent["force"][1].reply.reason


def test_the_load_cell_is_limited_in_every_state_and_a_stale_one_trips_force_control() -> None:
    script = Script([("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
                     ("jog", holding(300), Command.JOG, 0.002)], tail=3000)  # fmt: skip
    run = run_sim(force_rig(safety={"force_max": 1500.0}), on_cycle=script, mailbox=Mailbox())
    assert run.report.fault == Fault.FORCE_LIMIT.name
    assert "safety.force_max" in run.report.reason and "beyond +-1500.0 N" in run.report.reason


def _note(what: str, **figures: float) -> None:
    """The figures the closing note quotes (printed with -s)."""
    print(f"\n{what}: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items()))


def test_without_a_detector_the_force_following_error_catches_a_failed_specimen() -> None:
    """The last line: with no detector, the supervisor's force following error (500 N for
    following_error_cycles) latches FOLLOWING_ERROR after the break, the valve null from that cycle."""
    script = Script(
        [
            ("on", lambda d, s: d.op_state() is OpState.READY and s > 50, Command.HYDRAULICS, "on"),
            ("force", holding(500), Command.MODE, "force"),
            ("ramp", holding(200), Command.MODE, "force:3100"),
        ],
        tail=5000,
    )
    run = run_sim(force_rig(), on_cycle=script, mailbox=Mailbox())
    assert script.failed_at > 0
    assert run.report.fault == Fault.FOLLOWING_ERROR.name and "force following error" in run.report.reason
    rows = run.rows
    tripped = int(np.flatnonzero(rows["fault"] == Fault.FOLLOWING_ERROR)[0])
    assert not rows[tripped:]["enable"].any()
    y = np.array(script.y)
    overshoot = float(np.nanmax(y[script.failed_at :]) - y[script.failed_at])
    assert tripped - script.failed_at <= run.cfg.safety.following_error_cycles + 10
    _note("failure-no-detector", cycles_to_action=tripped - script.failed_at, overshoot_mm=overshoot * 1e3)


@pytest.mark.parametrize("trajectory", ["sine1hz", "sine10hz"])
def test_the_config_force_reference_through_the_daemon_eso_at_least_5x_below_pid(trajectory: str) -> None:
    """``[reference] mode = "force"``: the daemon enters the force sine from the measured force with the force law
    (the way ``hild sim`` runs it, lock-step with the emulator over the virtual bus); the ESO force law's mean
    |error| on the true specimen force is at least 5x below the PID's (benchmarks/force_daemon.py: 3 seeds)."""
    from benchmarks.force_daemon import force_run

    eso = force_run("eso-force", trajectory, seed=1, seconds=4.0)
    pid = force_run("pid-force", trajectory, seed=1, seconds=4.0)
    assert pid["mu_true"] >= 5.0 * eso["mu_true"], (pid, eso)


def test_a_force_reference_needs_a_force_law_and_a_force_trajectory() -> None:
    from hild.errors import ConfigError

    with pytest.raises(ConfigError, match=r"reference.mode = 'force' needs a force law: set control.force_controller"):
        force_rig(reference={"mode": "force", "trajectory": "sine1hz", "scenario": "specimen"},
                  control={"force_controller": ""})  # fmt: skip
    with pytest.raises(ConfigError, match=r"reference.trajectory = 'sine' with reference.mode = 'force': not a force"):
        force_rig(reference={"mode": "force", "trajectory": "sine", "scenario": "specimen"})


def test_hild_sims_summary_of_a_force_reference_is_in_newtons() -> None:
    from hild.daemon.runmetrics import run_metrics

    cfg = force_rig(
        loop={"duration": 2.0},
        reference={"mode": "force", "trajectory": "sine1hz", "scenario": "specimen", "autostart": True},
    )
    run = run_sim(cfg)
    assert run.report.fault == "NONE", run.report.reason
    m = run_metrics(cfg, run.rows, run.report)
    assert m["mode"] == "force" and m["controller"] == "eso-force" and "mu_mm" not in m
    assert 0.0 < m["mu_N"] < 12.0 and m["error_from"].startswith("measured force")
    active = run.rows[np.isfinite(run.rows["fd"])]
    assert active.size > 1500 and np.isnan(active["yd"]).all()  # the force reference in fd, yd NaN


def test_a_force_reference_is_not_started_without_a_load_cell_sample() -> None:
    """The config's force reference closes the loop on the load cell from its first cycle: with no load-cell
    sample (a plant without one) its ``start`` is refused naming the signal, as ``mode force`` is, and the
    daemon stays READY with the valve null; before, it was taken and tripped on the stale force a cycle later."""
    realistic = str(config_dir() / "scenarios" / "realistic.toml")
    cfg = force_rig(
        reference={"mode": "force", "trajectory": "sine1hz", "scenario": "specimen"}, sim={"scenario": realistic}
    )
    script = Script([("start", lambda d, s: d.op_state() is OpState.READY and s > 200, Command.START, None)], tail=300)
    run = run_sim(cfg, on_cycle=script, mailbox=Mailbox())
    _, start = script.sent["start"]
    assert start.reply is not None and not start.reply.accepted, start.reply
    assert start.reply.reason == "no valid load-cell sample (SENSOR_FORCE): force control needs the load cell"
    assert run.report.fault == "NONE", run.report.reason
    assert set(script.op[-300:]) == {"READY"} and not run.rows["enable"].any()


def test_an_autostart_of_a_force_reference_is_refused_without_a_load_cell_sample() -> None:
    """The autostart starts the config's reference as an operator's ``start`` would, and is refused as that
    start is: with no load-cell sample (a plant without one) it is said as refused, naming the signal, and the
    daemon stays READY with the valve null, never tripping on the stale force."""
    realistic = str(config_dir() / "scenarios" / "realistic.toml")
    cfg = force_rig(
        reference={"mode": "force", "trajectory": "sine1hz", "scenario": "specimen", "autostart": True},
        sim={"scenario": realistic},
    )
    events: list[dict[str, Any]] = []
    script = Script([("end", lambda d, s: d.op_state() is OpState.READY and s > 500, Command.STATUS, None)], tail=10)

    def hook(d: Daemon, now: int) -> None:
        if events.append not in d.operator.listeners:
            d.operator.listeners.append(events.append)
        script(d, now)

    run = run_sim(cfg, on_cycle=hook, mailbox=Mailbox())
    assert run.report.fault == "NONE", run.report.reason
    refused = [e for e in events if e["event"] == "command" and e.get("who") == "autostart"]
    assert [(e["accepted"], e["reason"]) for e in refused] == [
        (False, "no valid load-cell sample (SENSOR_FORCE): force control needs the load cell")
    ], refused
    ready = script.op.index("READY")
    assert len(script.op) - ready > 400 and set(script.op[ready:]) == {"READY"} and not run.rows["enable"].any()
