"""A position-limit trip recovered without a restart, through ``hild ctl`` on the control socket: reset comes up
HOLDING where the actuator is (the hydraulics still on), only a jog back toward the limits is taken, and once
inside a program starts again."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest

from hild.app.programs import RigPrograms
from hild.app.startup import control_plane
from hild.cli import main
from hild.daemon.commands import OpState
from hild.daemon.hydraulics import Hyd
from hild.paths import config_dir
from tests.ctl_support import served_daemon
from tests.daemon_support import sim_config

pytestmark = pytest.mark.xdist_group("station")

#: the station's plant with the position reading offset by +60 mm from 2 s on (the limit is 50 mm)
OFFSET = '\n[[faults]]\nkind = "offset"\ntarget = "position"\nat = 2.0\nvalue = 0.06\n'


#: a program that holds where the jog left the reading (checked from the measured position, home there)
STAY = '[program]\nname = "stay"\nhome = 0.045\nstop_velocity = 0.01\nacceleration = 0.5\n\n' \
    '[[segments]]\ntype = "hold"\nseconds = 1.0\n'


def ctl(capsys: pytest.CaptureFixture[str], rig: Any, *words: str) -> tuple[int, dict[str, Any]]:
    """``hild ctl --json WORDS`` in this process, the loop granted cycles until the reply came (the loop takes
    a request on its rare path): what the operator's command line gives, on the simulated clock."""
    capsys.readouterr()
    out: list[int] = []
    th = threading.Thread(target=lambda: out.append(main(["ctl", "--socket", str(rig.path), "--json", *words])))
    th.start()
    while th.is_alive():
        rig.gate.cycles(2)
        th.join(0.005)
    text = capsys.readouterr().out
    return out[0], json.loads(text) if text.strip() else {}


def test_a_position_limit_trip_is_recovered_by_reset_jog_back_and_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = tmp_path / "offset.toml"
    scenario.write_text((config_dir() / "scenarios" / "station.toml").read_text() + OFFSET)
    cfg = sim_config(
        loop={"duration": 0.0},
        reference={"autostart": False, "soft_start": 3.0},
        hydraulics={"mode": "managed", "low_dwell": 0.2, "transition_timeout": 3.0},
        sim={"scenario": str(scenario)},
        rig={"programs_dir": str(tmp_path / "programs")},
    )
    (tmp_path / "programs").mkdir()
    (tmp_path / "programs" / "stay.toml").write_text(STAY)
    sock = tmp_path / "rig.sock"
    def plane(daemon: Any) -> Any:
        daemon.operator.checker = RigPrograms(daemon.cfg)  # the checker the start-up gives a rig's daemon
        return control_plane(daemon)

    with served_daemon(cfg, sock, plane) as rig:
        d, until = rig.daemon, rig.gate.until
        until(lambda d: d.op_state() is OpState.READY)
        code, reply = ctl(capsys, rig, "hydraulics", "on")
        assert code == 0 and reply["accepted"], reply
        until(lambda d: d.op_state() is OpState.FAULT)  # the reading jumps to +60 mm at 2 s
        assert d.supervisor.fault.name == "POSITION_LIMIT" and d.hydraulics.closed_loop  # the pressure kept
        until(lambda d: d.hydraulics.state is Hyd.HIGH)
        code, reply = ctl(capsys, rig, "start")
        assert code != 0 and not reply["accepted"]  # latched
        code, reply = ctl(capsys, rig, "reset")
        assert code == 0 and reply["accepted"], reply
        until(lambda d: d.op_state() is OpState.HOLDING)  # outside the limits, held where it is
        assert d.driver.measurement.position.y > 0.05 and d.supervisor.recovering
        code, reply = ctl(capsys, rig, "start")
        assert not reply["accepted"] and reply["reason"].startswith("limit recovery: the actuator is outside")
        code, reply = ctl(capsys, rig, "jog", "5")  # away from the limits: refused
        assert not reply["accepted"] and "only a jog back toward the position limits" in reply["reason"]
        code, reply = ctl(capsys, rig, "jog", "-15")  # back inside
        assert code == 0 and reply["accepted"], reply
        until(lambda d: not d.supervisor.recovering)  # 1 mm inside: the limits are the limits again
        until(lambda d: abs(d.driver.measurement.position.y - 0.045) < 2e-4)  # the jog is done
        rig.gate.cycles(400)  # a program is checked from the status's position, refreshed at 5 Hz
        code, reply = ctl(capsys, rig, "start", str(tmp_path / "programs" / "stay.toml"))
        assert code == 0 and reply["accepted"], reply
        until(lambda d: d.op_state() is OpState.HOLDING and d.motion.completed == 1)  # its end: HOLDING again
        rig.gate.cycles(400)  # status is answered from the last one the loop published (5 Hz)
        code, reply = ctl(capsys, rig, "status")
        assert reply["status"]["fault"] == "NONE" and reply["status"]["op_state"] == "HOLDING"
    run = rig.result[0]
    faults = [e for e in run.report.events if e["to"] == "FAULT"]
    assert [e["fault"] for e in faults] == ["POSITION_LIMIT"]  # one trip, recovered without a restart
