"""Daemon configs: the shipped ones pass; wrong ones are refused naming the key, before anything runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from hild.cli import main
from hild.daemon.config import load_config
from hild.errors import ConfigError
from hild.paths import config_dir


@pytest.mark.parametrize("name", ["sim", "vcan", "rig"])
def test_shipped_configs_pass(name: str) -> None:
    cfg = load_config(config_dir() / f"{name}.toml")
    assert cfg.loop.period_ns == 1_000_000
    assert cfg.control.controller == "eso-bsmc"
    assert cfg.trajectories.trajectory_named(cfg.reference.trajectory)
    assert cfg.summary()["rig"] == cfg.rig.name


def _cfg(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "c.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[loop]\nrat = 1000\n", r"unknown key 'loop.rat'"),
        ("[loop]\nrate = 50.0\n", r"loop.rate = 50.0: out of range, expected number in \[100, 10000\] \[Hz\]"),
        ("[loop]\nwait = 'busy'\n", r"loop.wait = 'busy': expected string one of 'auto', 'sleep', 'sleep\+spin'"),
        ("[control]\ncontroller = 'lqr'\n", r"control.controller = 'lqr'"),
        ("[control]\ngains = 'fast'\n", r"control.gains = 'fast': no gain named 'fast'"),
        ("[safety]\nposition_min = 0.02\nposition_max = 0.01\n", r"safety.position_min = 0.02 must be below"),
        (
            "[reference]\ntrajectory = 'sine'\n[safety]\nposition_max = 0.005\n",
            r"spans -0.0100..\+0.0100 m, outside safety.position_min/max",
        ),
        ("[realtime]\ncpus = [999]\n", r"realtime.cpus: CPU 999 does not exist"),
        ("[can]\nbitrate = 'fast'\n", r"can.bitrate = 'fast': expected integer"),
    ],
)
def test_bad_configs_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(_cfg(tmp_path, text))


def test_check_config_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(config_dir() / "sim.toml")]) == 0
    assert "ok" in capsys.readouterr().out
    assert main(["check-config", str(_cfg(tmp_path, "[safety]\nfollowing_error = -1\n"))]) == 2
    assert "safety.following_error = -1" in capsys.readouterr().err


def test_can_section_is_checked_by_the_driver_config(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"can.bitrate = 123456: must be one of"):
        load_config(_cfg(tmp_path, "[can]\nbitrate = 123456\n"))
    cfg = load_config(_cfg(tmp_path, "[can]\ninterface = 'virtual'\nchannel = 'x'\nmax_lost_frames = 1\n"))
    assert cfg.can.interface == "virtual" and cfg.can.max_lost_frames == 1
    assert cfg.can.dbc is not None and cfg.can.dbc.name == "hild.dbc"


def test_a_gains_file_without_the_configured_laws_section_is_refused_by_the_config_check(tmp_path: Path) -> None:
    """check-config says what the daemon's start would: eso-bsmc declares no default gains, so a gains file with
    only a [pid] section cannot run it."""
    (tmp_path / "pid-only.toml").write_text("[pid]\nkp = 1000.0\nki = 1e4\nkd = 5.0\n")
    text = f"[control]\ncontroller = 'eso-bsmc'\ngains = '{tmp_path / 'pid-only.toml'}'\n"
    with pytest.raises(ConfigError, match=r"control.gains = .*no \[eso_bsmc\] section for controller 'eso-bsmc'"):
        load_config(_cfg(tmp_path, text))
    load_config(_cfg(tmp_path, text.replace("eso-bsmc", "pid")))  # the law it tunes runs
