"""Transducer calibration and the load cell's auto-zero (hild.daemon.transducers), on the simulated clock:
the driver applies ``scale * decoded + offset + zero``; ``zero force`` removes a 2 % of range offset the
emulated cell carries; it is refused, with nothing applied, where it cannot be trusted; a start is refused (or
warned) when a calibration is past due, on an injected calendar; run archives name the calibrations."""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.can_driver import CanDriver
from drivers.errors import DriverConfigError, DriverOperationError
from hild.app.runrecord import RunRecorder
from hild.daemon.commands import Command, Mailbox, OpState
from hild.daemon.loop import Daemon
from hild.model.scenario import Scenario, load_scenario
from tests.daemon_support import operator_says, run_sim, sim_config
from tests.test_driver import MS, FakeRig, channel, driver, new_channel, rig  # noqa: F401
from tests.test_operating import PROGRAM

FS = 100e3  # N: a 100 kN load cell
OFFSET = 0.02 * FS  # the emulated cell's zero offset: 2 % of its range
TODAY = datetime.date(2026, 12, 1)
FORCE = {"serial": "LC-100k-0042", "calibrated": datetime.date(2026, 6, 1), "due": datetime.date(2027, 6, 1),
         "full_scale": FS}  # fmt: skip


def _scenario(offset: float = OFFSET) -> Scenario:
    sc = load_scenario("specimen")
    return sc.with_overrides(noise=sc.noise.replace(force_offset=offset))


def _cfg(calibration: dict[str, Any] | None = None, **sections: dict[str, Any]) -> Any:
    cal = {"force": FORCE} if calibration is None else calibration
    base = {"loop": {"duration": 0.0}, "reference": {"autostart": False, "soft_start": 0.3}, "calibration": cal,
            "sim": {"scenario": "specimen"}, "control": {"model": "specimen"}}  # fmt: skip
    return sim_config(**(base | sections))


class Script:
    """Sends ``(cycle, command, argument)`` on those cycles, records the load cell's reading and state every
    cycle, stops at ``end``."""

    def __init__(self, sends: list[tuple[int, Command, Any]], end: int) -> None:
        self.sends, self.end = sends, end
        self.f: list[float] = []
        self.states: list[OpState] = []
        self.sent: list[Any] = []

    def __call__(self, d: Daemon, _now: int) -> None:
        n = len(self.f)
        s = d.driver.measurement.force
        self.f.append(s.f if s.valid else math.nan)
        self.states.append(d.op_state())
        for at, cmd, arg in self.sends:
            if at == n:
                self.sent.append(operator_says(d, cmd, arg))
        if n == self.end:
            d.request_stop()


def _run(script: Script, cfg: Any = None, scenario: Scenario | None = None, today: datetime.date = TODAY) -> Any:
    return run_sim(
        cfg if cfg is not None else _cfg(), scenario=scenario or _scenario(), on_cycle=script, mailbox=Mailbox(),
        today=lambda: today,
    )  # fmt: skip


def test_zero_removes_a_2_percent_of_range_offset_of_the_unloaded_load_cell() -> None:
    script = Script([(300, Command.ZERO, "force")], end=700)
    run = _run(script)
    f = np.array(script.f)
    (req,) = script.sent
    assert script.states[300] is OpState.READY
    assert abs(f[200:300].mean() - OFFSET) < 5.0  # the cell reads its offset, the specimen unloaded
    assert req.reply is not None and req.reply.accepted, req.reply
    assert "force zeroed" in req.reply.reason and "LC-100k-0042" in req.reply.reason
    after = f[500:700]
    assert abs(after.mean()) < 2.0 and after.std() < 10.0  # zero within the cell's 5 N rms noise
    zero = run.daemon.transducers.zero["force"]
    assert abs(zero + OFFSET) < 3.0
    assert run.daemon.driver.calibration("force", "f") == (1.0, zero)  # applied in the driver, nowhere else
    assert run.daemon.driver.stats.implausible == 0  # the new zero is not a step the rate check rejects
    (rec,) = run.daemon.transducers.record
    assert rec["serial"] == "LC-100k-0042" and rec["zero"] == zero and rec["zeroed_utc"].endswith("Z")


def test_zero_is_taken_while_holding_in_position_and_nothing_moves() -> None:
    script = Script([(300, Command.HYDRAULICS, "on"), (700, Command.ZERO, "force")], end=1100)
    run = _run(script, _cfg(hydraulics={"mode": "manual"}))
    assert script.states[700] is OpState.HOLDING
    zero = script.sent[1]
    assert zero.reply is not None and zero.reply.accepted, zero.reply
    rows = run.rows
    cycle = rows["cycle"]
    before, after = rows[(cycle >= 600) & (cycle < 700)], rows[(cycle >= 700) & (cycle < 1090)]
    assert np.ptp(np.concatenate([before["yd"], after["yd"]])) == 0.0  # the setpoint held
    assert abs(after["y"].mean() - before["y"].mean()) < 3e-5  # and the zero moved nothing (40 um rms noise)


def test_calibration_scale_and_offset_are_applied_to_the_decoded_value(driver: CanDriver, rig: FakeRig) -> None:
    driver.set_rates({"max_velocity": 1.0, "max_pressure_rate": 1e12, "max_force_rate": 1e6}, 1e-3)
    rig.send("SENSOR_FORCE", 1000.0, 0)
    assert driver.read(MS).force.f == 1000.0
    driver.calibrate("force", "f", 1.01, -20.0)
    assert driver.measurement.force.f == pytest.approx(990.0)  # the held value follows the calibration
    rig.send("SENSOR_FORCE", 1000.0, 0)
    m = driver.read(2 * MS)
    assert m.force.f == pytest.approx(990.0) and m.implausible == 0
    driver.calibrate("force", "f", 1.01, -2020.0)  # a zero of 2 kN: not a step the rate check rejects
    rig.send("SENSOR_FORCE", 1000.0, 0)
    m = driver.read(3 * MS)
    assert m.force.f == pytest.approx(-1010.0) and m.implausible == 0 and m.force.valid
    driver.calibrate("pressure", "p1", 2.0, 0.0)
    rig.send("SENSOR_PRESSURE", 1e6, 2e6, 0)
    m = driver.read(4 * MS)
    assert (m.pressure.p1, m.pressure.p2) == (pytest.approx(2e6), pytest.approx(2e6))


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("force", "f", math.nan, 0.0), "scale = nan"),
        (("force", "f", 0.0, 0.0), "scale = 0.0"),
        (("force", "f", math.inf, 0.0), "scale = inf"),
        (("force", "f", True, 0.0), "scale = True"),
        (("force", "f", "1", 0.0), "scale = '1'"),
        (("force", "f", 1.0, -math.inf), "offset = -inf"),
        (("force", "f", 1.0, [0.0]), r"offset = \[0.0\]"),
        (("force", "sensor", 1.0, 0.0), "force.sensor: no such measured value"),
        (("hpu", "supply", 1.0, 0.0), "hpu.supply: no such measured value"),
        (("nope", "f", 1.0, 0.0), "nope.f: no such"),
    ],
)
def test_a_bad_calibration_is_refused_naming_it(driver: CanDriver, args: tuple, match: str) -> None:
    with pytest.raises(DriverConfigError, match=match):
        driver.calibrate(*args)
    assert driver.calibration("force", "f") == (1.0, 0.0)


def test_a_driver_that_decodes_nothing_refuses_a_calibration() -> None:
    from tests.test_driver import ListDriver

    with pytest.raises(DriverOperationError, match="applies no calibration"):
        ListDriver().calibrate("force", "f", 1.0, 0.0)


def _refused(reply: Any, pattern: str) -> None:
    assert reply is not None and not reply.accepted and pattern in reply.reason, reply


def test_zero_refuses_a_loaded_reading_beyond_the_limit_and_applies_nothing() -> None:
    script = Script([(300, Command.ZERO, "force")], end=400)
    run = _run(script, scenario=_scenario(0.08 * FS))  # 8 kN: beyond zero_limit 0.05 of 100 kN
    _refused(script.sent[0].reply, "beyond calibration.zero_limit = 0.05 of full_scale 100000 N")
    assert run.daemon.transducers.zero["force"] == 0.0 and run.daemon.driver.calibration("force", "f") == (1.0, 0.0)
    assert abs(np.nanmean(script.f[350:400]) - 0.08 * FS) < 5.0


def test_zero_without_a_calibration_table_or_a_load_cell_is_refused() -> None:
    script = Script([(300, Command.ZERO, "force")], end=350)
    _run(script, _cfg(calibration={}))
    _refused(script.sent[0].reply, "no [calibration.force] table")
    script = Script([(300, Command.ZERO, "force")], end=350)
    cfg = _cfg(sim={"scenario": "realistic"}, control={"model": "realistic"})  # no specimen: no load cell
    _run(script, cfg, scenario=load_scenario("realistic"))
    _refused(script.sent[0].reply, "gives no valid reading")


def test_a_state_change_during_the_window_abandons_the_zero_and_motion_waits_for_it() -> None:
    sends = [(300, Command.ZERO, "force"), (301, Command.START, PROGRAM), (302, Command.ZERO, "force"),
             (303, Command.ABORT, None)]  # fmt: skip
    script = Script(sends, end=500)
    run = _run(script)
    zero, start, again, abort = script.sent
    _refused(start.reply, "a zero is averaging the load cell")
    _refused(again.reply, "a zero is averaging the load cell")
    assert abort.reply is not None and abort.reply.accepted
    _refused(zero.reply, "abandoned: the state changed to FAULT; nothing applied")
    assert run.daemon.transducers.zero["force"] == 0.0 and not run.daemon.transducers.zeroing


def test_hydraulics_off_is_never_held_up_by_a_zero_which_it_abandons() -> None:
    sends = [(300, Command.HYDRAULICS, "on"), (700, Command.ZERO, "force"), (701, Command.JOG, 0.001),
             (702, Command.HYDRAULICS, "off")]  # fmt: skip
    script = Script(sends, end=900)
    run = _run(script, _cfg(hydraulics={"mode": "manual"}))
    _, zero, jog, off = script.sent
    _refused(jog.reply, "a zero is averaging the load cell")
    assert off.reply is not None and off.reply.accepted, off.reply
    _refused(zero.reply, "abandoned: the state changed to READY; nothing applied")
    assert run.daemon.transducers.zero["force"] == 0.0


def test_a_past_due_calibration_refuses_a_start_and_names_it() -> None:
    late = datetime.date(2027, 6, 2)
    script = Script([(300, Command.START, PROGRAM), (310, Command.STATUS, None)], end=400)
    run = _run(script, today=late)
    _refused(script.sent[0].reply, "calibration.force: serial 'LC-100k-0042' was due 2027-06-01")
    assert "today is 2027-06-02" in script.sent[0].reply.reason
    assert set(script.states[300:]) == {OpState.READY} and not (run.rows["enable"] > 0).any()
    # on its due day it is not past due
    script = Script([(300, Command.START, PROGRAM)], end=400)
    _run(script, today=datetime.date(2027, 6, 1))
    assert script.sent[0].reply.accepted


def test_a_past_due_calibration_only_warns_when_configured_so() -> None:
    script = Script([(300, Command.START, PROGRAM)], end=500)
    cfg = _cfg({"force": FORCE, "past_due": "warn"})
    _run(script, cfg, today=datetime.date(2028, 1, 1))
    reply = script.sent[0].reply
    assert reply.accepted and "warning: calibration.force: serial 'LC-100k-0042' was due 2027-06-01" in reply.reason
    assert OpState.RUNNING in script.states[300:]


def test_a_past_due_calibration_refuses_the_autostart_too() -> None:
    script = Script([], end=600)
    cfg = sim_config(calibration={"force": FORCE}, loop={"duration": 0.0}, reference={"autostart": True})
    run = run_sim(cfg, on_cycle=script, today=lambda: datetime.date(2030, 1, 1))
    assert OpState.RUNNING not in script.states and not (run.rows["enable"] > 0).any()


def test_status_names_the_calibrations() -> None:
    script = Script([(300, Command.STATUS, None)], end=350)
    _run(script, _cfg({"force": FORCE, "position": {**FORCE, "serial": "LVDT 7", "full_scale": 0.1}}))
    cal = script.sent[0].reply.detail["status"]["calibration"]
    assert [(c["channel"], c["serial"], c["due"]) for c in cal] == [
        ("position", "LVDT 7", "2027-06-01"), ("force", "LC-100k-0042", "2027-06-01")
    ]


def test_a_run_archive_names_the_calibrations_it_started_with(tmp_path: Path) -> None:
    """The recorder takes the calibrations in force when a run opens (the zero included); a zero after that
    start is not what that run ran with."""
    pytest.importorskip("pyarrow")
    script = Script([(300, Command.ZERO, "force"), (450, Command.START, PROGRAM)], end=1500)
    cfg = _cfg()
    holder: dict[str, Any] = {}

    def hook(d: Daemon, now: int) -> None:
        if "rec" not in holder:
            holder["rec"] = d.runs = RunRecorder(cfg, d.ring, tmp_path, lambda: d.transducers.record)
        script(d, now)

    run = _run(hook, cfg)  # type: ignore[arg-type]
    holder["rec"].close()
    (meta,) = tmp_path.glob("*.json")
    doc = json.loads(meta.read_text())
    (cal,) = doc["calibrations"]
    assert cal["serial"] == "LC-100k-0042" and cal["due"] == "2027-06-01" and cal["calibrated"] == "2026-06-01"
    assert cal["zero"] == run.daemon.transducers.zero["force"] and abs(cal["zero"] + OFFSET) < 3.0
    assert (cal["scale"], cal["offset"], cal["full_scale"], cal["unit"]) == (1.0, 0.0, FS, "N")


# -- the hostile corpus of [calibration] ----------------------------------------------------------------------
GOOD = 'serial = "LC-1"\ncalibrated = 2026-06-01\ndue = 2027-06-01\nfull_scale = 100000.0\n'
HOSTILE_TOML: list[tuple[str, str, str]] = [
    ("a string date", GOOD.replace("due = 2027-06-01", 'due = "2027-06-01"'),
     "calibration.force.due = '2027-06-01': a TOML date is written unquoted"),
    ("a date-time", GOOD.replace("due = 2027-06-01", "due = 2027-06-01T10:00:00"),
     "calibration.force.due = datetime.datetime(2027, 6, 1, 10, 0): a date, not a date and time"),
    ("a local time", GOOD.replace("due = 2027-06-01", "due = 10:00:00"), "calibration.force.due = datetime.time"),
    ("an integer date", GOOD.replace("due = 2027-06-01", "due = 20270601"), "calibration.force.due = 20270601"),
    ("due before calibrated", GOOD.replace("due = 2027-06-01", "due = 2025-06-01"),
     "calibration.force.due = 2025-06-01: must be after calibration.force.calibrated = 2026-06-01"),
    ("due on the calibration day", GOOD.replace("due = 2027-06-01", "due = 2026-06-01"), "must be after"),
    ("scale nan", GOOD + "scale = nan\n", "calibration.force.scale = nan: out of range, expected number in [0.5, 2]"),
    ("scale inf", GOOD + "scale = inf\n", "calibration.force.scale = inf"),
    ("scale 0", GOOD + "scale = 0.0\n", "calibration.force.scale = 0.0: out of range"),
    ("scale negative", GOOD + "scale = -1.0\n", "calibration.force.scale = -1.0: out of range"),
    ("scale huge", GOOD + "scale = 1e308\n", "calibration.force.scale = 1e+308: out of range"),
    ("scale a string", GOOD + 'scale = "1.0"\n', "calibration.force.scale = '1.0': expected number"),
    ("scale a bool", GOOD + "scale = true\n", "calibration.force.scale = True: expected number"),
    ("scale a list", GOOD + "scale = [1.0, 1.0]\n", "calibration.force.scale = [1.0, 1.0]: expected number"),
    ("scale a table", GOOD + "scale = {a = 1}\n", "calibration.force.scale = {'a': 1}: expected number"),
    ("offset -inf", GOOD + "offset = -inf\n", "calibration.force.offset = -inf: out of range"),
    ("offset past full scale", GOOD + "offset = 100001.0\n",
     "calibration.force.offset = 100001.0 N: beyond +-calibration.force.full_scale = 100000.0 N"),
    ("full scale nan", GOOD.replace("100000.0", "nan"), "calibration.force.full_scale = nan: out of range"),
    ("full scale 0", GOOD.replace("100000.0", "0.0"), "calibration.force.full_scale = 0.0: out of range"),
    ("full scale of a 100 MN cell", GOOD.replace("100000.0", "1e8"),
     "calibration.force.full_scale = 100000000.0 N: above 1e+07 N"),
    ("serial empty", GOOD.replace('"LC-1"', '""'), "calibration.force.serial = '': a serial is 1..64 of"),
    ("serial huge", GOOD.replace('"LC-1"', '"' + "S" * 100000 + '"'), "calibration.force.serial = 'SSSS"),
    ("serial with a newline", GOOD.replace('"LC-1"', '"LC\\n1"'), "calibration.force.serial = 'LC\\n1': a serial"),
    ("serial a number", GOOD.replace('"LC-1"', "42"), "calibration.force.serial = 42: expected string"),
    ("serial nested", GOOD.replace('"LC-1"', '[["a"]]'), "calibration.force.serial = [['a']]: expected string"),
    ("a missing key", GOOD.replace("full_scale = 100000.0\n", ""), "missing key 'calibration.force.full_scale'"),
    ("an unknown key", GOOD + "shunt = 1.0\n", "unknown key 'calibration.force.shunt'"),
]
HOSTILE_SECTION: list[tuple[str, str, str]] = [
    ("an unknown channel", "[calibration.strain]\n" + GOOD, "unknown key 'calibration.strain'"),
    ("the channel not a table", "[calibration]\nforce = 1\n", "calibration.force = 1: expected table"),
    ("the section not a table", "calibration = [1, 2]\n", "calibration = [1, 2]: expected table"),
    ("past_due maybe", "[calibration]\npast_due = \"maybe\"\n",
     "calibration.past_due = 'maybe': expected string one of 'refuse', 'warn'"),
    ("past_due a bool", "[calibration]\npast_due = false\n", "calibration.past_due = False"),
    ("zero_window nan", "[calibration]\nzero_window = nan\n", "calibration.zero_window = nan: out of range"),
    ("zero_window huge", "[calibration]\nzero_window = 1e300\n", "calibration.zero_window = 1e+300: out of range"),
    ("zero_window 0", "[calibration]\nzero_window = 0\n", "calibration.zero_window = 0: out of range"),
    ("zero_limit 1", "[calibration]\nzero_limit = 1.0\n", "calibration.zero_limit = 1.0: out of range"),
    ("zero_limit a string", "[calibration]\nzero_limit = \"5 %\"\n", "calibration.zero_limit = '5 %': expected number"),
    ("nested 40 deep", "[calibration]\nzero_limit = " + "[" * 40 + "]" * 40 + "\n", "calibration"),
]
CORPUS = [(w, "[calibration.force]\n" + t, m) for w, t, m in HOSTILE_TOML] + HOSTILE_SECTION


@pytest.mark.parametrize(("what", "text", "message"), CORPUS, ids=[c[0] for c in CORPUS])
def test_a_hostile_calibration_section_is_refused_naming_key_value_and_limit(
    tmp_path: Path, what: str, text: str, message: str
) -> None:
    from hild.daemon.config import load_config
    from hild.errors import ConfigError

    path = tmp_path / "cal.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value), (what, str(err.value)[:600])
    assert str(path) in str(err.value)


def test_check_config_refuses_a_hostile_calibration_with_exit_2_and_no_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hild.cli import main

    path = tmp_path / "cal.toml"
    path.write_text("[calibration.force]\n" + GOOD + "scale = nan\n")
    try:
        code = main(["check-config", str(path)])
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out and "calibration.force.scale = nan" in out.err


def test_a_past_due_calibration_refuses_a_start_on_the_shipped_rig_config(tmp_path: Path) -> None:
    """configs/rig.toml (a real bus: its limits, standby, soft start) with a load cell past due, put on the
    in-process bus for the test: the start is refused, naming the cell; nothing moves."""
    import dataclasses

    from hild.daemon.config import load_config

    cfg = load_config("rig", {
        "calibration": {"force": FORCE}, "safety": {"fault_file": str(tmp_path / "rig1.fault")},
        "rig": {"runs_dir": ""}, "telemetry": {"enabled": False},
        "realtime": {"sched_fifo": False, "mlockall": False, "cpus": []},
    })  # fmt: skip
    assert cfg.can.interface == "socketcan" and cfg.calibration.past_due == "refuse"  # the default on a rig
    cfg = dataclasses.replace(cfg, can=cfg.can.model_copy(update={"interface": "virtual", "channel": "rig-cal"}))
    script = Script([(300, Command.START, PROGRAM)], end=400)
    run = run_sim(cfg, on_cycle=script, mailbox=Mailbox(), today=lambda: datetime.date(2027, 6, 2))
    assert script.states[300] is OpState.READY
    _refused(script.sent[0].reply, "calibration.force: serial 'LC-100k-0042' was due 2027-06-01")
    assert not (run.rows["enable"] > 0).any()


def test_zero_force_through_the_control_socket_answers_when_its_window_ends(tmp_path: Path) -> None:
    """``hild ctl zero force``'s request over the real socket: its reply comes after the window, accepted, and a
    ``watch`` client sees the zero event with the calibration it left."""
    from hild.app.startup import control_plane
    from hild.daemon.ctlsocket import request
    from hild import paths
    from tests.ctl_support import served_daemon

    text = (paths.config_dir() / "scenarios" / "specimen.toml").read_text()
    scenario = tmp_path / "offset.toml"
    scenario.write_text(text.replace("force = 5.0 ", f"force_offset = {OFFSET}\nforce = 5.0 ", 1))
    cfg = _cfg(sim={"scenario": str(scenario)})
    with served_daemon(cfg, tmp_path / "rig.sock", control_plane) as rig:
        rig.gate.run_free(hold_when=lambda d: d.op_state() is OpState.READY and d.ticker.cycles > 200)
        rig.gate.wait_held()
        rig.gate.run_free()
        reply = request(rig.path, {"command": "zero", "channel": "force"}, timeout_s=10.0)
        assert reply["accepted"] and "force zeroed: it read" in reply["reason"], reply
        ev = rig.watcher.events.get(timeout=30.0)
        while ev.get("event") != "zero":
            ev = rig.watcher.events.get(timeout=30.0)
        assert ev["accepted"] and ev["calibration"][0]["serial"] == "LC-100k-0042"
        assert abs(ev["calibration"][0]["zero"] + OFFSET) < 3.0


def test_zero_is_refused_while_the_loop_controls_the_force() -> None:
    """In force control the loop closes on the load cell: a new zero would move the actuator by it."""
    sends = [(300, Command.HYDRAULICS, "on"), (700, Command.MODE, "force"), (900, Command.ZERO, "force"),
             (1000, Command.MODE, "position"), (1100, Command.ZERO, "force")]  # fmt: skip
    script = Script(sends, end=1400)
    cfg = _cfg(hydraulics={"mode": "manual"}, control={"model": "specimen", "force_controller": "eso-force"},
               safety={"force_max": 3500.0})  # fmt: skip
    run = _run(script, cfg)
    on, force, zero, position, again = script.sent
    assert force.reply.accepted and position.reply.accepted, (force.reply, position.reply)
    _refused(zero.reply, "the loop controls the force: a zero would move the actuator")
    assert again.reply.accepted, again.reply  # back in position control it is taken
    assert abs(run.daemon.transducers.zero["force"] + OFFSET) < 50.0
