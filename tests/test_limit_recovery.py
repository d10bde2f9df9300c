"""A position-limit trip recovered without a restart, through ``hild ctl`` on the control socket: reset comes up
HOLDING where the actuator is (the hydraulics still on), only a jog back toward the limits is taken, and once
inside a program starts again."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from hild.app.programs import RigPrograms
from hild.app.startup import control_plane
from hild.cli import main
from hild.paths import config_dir
from tests.ctl_support import served_daemon
from tests.daemon_support import sim_config

pytestmark = pytest.mark.xdist_group("station")

#: the station's plant with the position reading offset by +60 mm from 2 s on (the limit is 50 mm)
OFFSET = '\n[[faults]]\nkind = "offset"\ntarget = "position"\nat = 2.0\nvalue = 0.06\n'


#: a program that holds where the jog left the reading (checked from the measured position, home there)
STAY = '[program]\nname = "stay"\nhome = 0.045\nstop_velocity = 0.01\nacceleration = 0.5\n\n' \
    '[[segments]]\ntype = "hold"\nseconds = 1.0\n'


def ctl(capsys: pytest.CaptureFixture[str], sock: Path, *words: str) -> tuple[int, dict[str, Any]]:
    capsys.readouterr()
    code = main(["ctl", "--socket", str(sock), "--timeout", "20", "--json", *words])
    out = capsys.readouterr().out
    return code, json.loads(out) if out.strip() else {}


def status_until(capsys: pytest.CaptureFixture[str], sock: Path, pred: Any, wall_s: float = 120.0) -> dict[str, Any]:
    """Poll ``hild ctl status`` until ``pred`` (a bound on a busy machine's wall time, not a timing figure)."""
    last: dict[str, Any] = {}
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        code, reply = ctl(capsys, sock, "status")
        last = reply.get("status", last)
        if code == 0 and pred(last):
            return last
    raise AssertionError(f"not reached; last status {last}")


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
        rig.gate.run_free()
        status_until(capsys, sock, lambda s: s.get("op_state") == "READY")
        code, reply = ctl(capsys, sock, "hydraulics", "on")
        assert code == 0 and reply["accepted"], reply
        st = status_until(capsys, sock, lambda s: s.get("op_state") == "FAULT")  # the reading jumps to +60 mm
        assert st["fault"] == "POSITION_LIMIT" and st["hydraulics"]["state"] in ("TO_HIGH", "HIGH")  # pressure kept
        code, reply = ctl(capsys, sock, "start")
        assert code != 0 and not reply["accepted"]  # latched
        code, reply = ctl(capsys, sock, "reset")
        assert code == 0 and reply["accepted"], reply
        st = status_until(capsys, sock, lambda s: s.get("op_state") == "HOLDING")  # outside, held where it is
        assert st["position"] > 0.05 and rig.daemon.supervisor.recovering
        code, reply = ctl(capsys, sock, "start")
        assert not reply["accepted"] and reply["reason"].startswith("limit recovery: the actuator is outside")
        code, reply = ctl(capsys, sock, "jog", "5")  # away from the limits: refused
        assert not reply["accepted"] and "only a jog back toward the position limits" in reply["reason"]
        code, reply = ctl(capsys, sock, "jog", "-15")  # back inside
        assert code == 0 and reply["accepted"], (reply, ctl(capsys, sock, "status")[1]["status"])
        status_until(capsys, sock, lambda s: s.get("position", 1.0) < 0.0485)
        assert not rig.daemon.supervisor.recovering  # 1 mm inside: the limits are the limits again
        status_until(capsys, sock, lambda s: abs(s.get("position", 1.0) - 0.045) < 2e-4)  # the jog is done
        code, reply = ctl(capsys, sock, "start", str(tmp_path / "programs" / "stay.toml"))
        assert code == 0 and reply["accepted"], (reply, ctl(capsys, sock, "status")[1]["status"]["reason"])
        st = status_until(capsys, sock, lambda s: s.get("op_state") == "HOLDING" and s["program"]["phase"] == "holding")
        assert st["fault"] == "NONE"
    run = rig.result[0]
    faults = [e for e in run.report.events if e["to"] == "FAULT"]
    assert [e["fault"] for e in faults] == ["POSITION_LIMIT"]  # one trip, recovered without a restart
