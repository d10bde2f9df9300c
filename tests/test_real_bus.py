"""A real bus is any python-can interface but ``virtual``: on each, the rig's own ``[safety]`` limits and a
``safety.fault_file`` are mandatory and ``reference.autostart = true`` is refused; ``autostart`` is off by
default everywhere in the model, and only ``hild sim``'s own virtual bus starts by itself.

Nothing here opens a bus: ``hild check-config`` builds the driver without opening it."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from hild.cli import build_parser, main
from hild.cli.sim import config_from_args
from hild.daemon.config import RIG_LIMITS, ReferenceConfig, is_real_bus, load_config
from hild.paths import config_dir
from tests.daemon_support import run_sim

# every real bus python-can has; configs only, checked and never opened (udp_multicast: only ever in a netns)
INTERFACES = (
    "socketcan", "pcan", "kvaser", "slcan", "gs_usb", "vector", "serial", "socketcand", "udp_multicast",  # netns
)  # fmt: skip

LIMITS = """position_min = -0.04
position_max = 0.04
pressure_max = 9.5e6
command_limit = 10.0
command_rate_limit = 2000.0
following_error = 0.003
"""


def _rig(
    tmp_path: Path, interface: str, *, safety: bool = True, latch: bool = True, autostart: str | None = None
) -> Path:
    text = f'[can]\ninterface = "{interface}"\nchannel = "ch0"\n'
    if autostart is not None:
        text += f"[reference]\nautostart = {autostart}\n"
    if safety or latch:
        text += "[safety]\n" + (LIMITS if safety else "")
        text += f"fault_file = {str(tmp_path / 'rig.fault')!r}\n" if latch else ""
    path = tmp_path / f"{interface}.toml"
    path.write_text(text)
    return path


def _check(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(["check-config", str(path)])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("interface", INTERFACES)
def test_a_real_bus_without_the_rig_limits_is_refused(
    tmp_path: Path, interface: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = _check(_rig(tmp_path, interface, safety=False), capsys)
    assert code == 2
    assert f"can.interface = '{interface}' (a real bus) needs the rig's own limits" in err
    assert all(f"safety.{k}" in err for k in RIG_LIMITS), err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("interface", INTERFACES)
def test_a_real_bus_without_a_latch_is_refused(
    tmp_path: Path, interface: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = _check(_rig(tmp_path, interface, latch=False), capsys)
    assert code == 2
    assert f"safety.fault_file is empty: a rig (can.interface = {interface})" in err


@pytest.mark.parametrize("interface", INTERFACES)
def test_autostart_on_a_real_bus_is_refused(
    tmp_path: Path, interface: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = _check(_rig(tmp_path, interface, autostart="true"), capsys)
    assert code == 2
    assert f"reference.autostart = true is refused with can.interface = '{interface}' (a real bus)" in err


@pytest.mark.parametrize("autostart", [None, "false"])
@pytest.mark.parametrize("interface", INTERFACES)
def test_a_real_bus_with_limits_and_a_latch_is_accepted_in_standby(
    tmp_path: Path, interface: str, autostart: str | None, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _rig(tmp_path, interface, autostart=autostart)
    code, err = _check(path, capsys)
    assert code == 0, err
    assert is_real_bus(interface) and load_config(path).reference.autostart is False


def test_autostart_is_off_by_default_everywhere_in_the_model(tmp_path: Path) -> None:
    assert ReferenceConfig().autostart is False
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert load_config(empty).can.interface == "virtual" and load_config(empty).reference.autostart is False
    assert not is_real_bus("virtual")


def test_a_virtual_config_that_omits_autostart_stays_in_standby(tmp_path: Path) -> None:
    text = (config_dir() / "sim.toml").read_text()
    assert text.count("autostart = true") == 1
    path = tmp_path / "standby.toml"
    path.write_text(text.replace("autostart = true", "").replace('channel = "hild-sim"', 'channel = "standby-x"'))
    cfg = load_config(path, {"loop": {"duration": 0.5}, "realtime": {"sched_fifo": False, "mlockall": False}})
    run = run_sim(cfg, spy=True)
    assert [e["to"] for e in run.report.events] == ["READY", "STOPPED"]
    assert not any(enable for _, enable, _ in run.commands)


def _sim_args(*argv: str) -> argparse.Namespace:
    return build_parser("sim").parse_args(["sim", *argv])


def test_hild_sim_starts_by_itself_on_its_own_virtual_bus(tmp_path: Path) -> None:
    """`hild sim` (the README's first command) tracks at once; a config that says autostart = false, or a rig
    config rehearsed on the virtual bus, keeps its own standby."""
    assert config_from_args(_sim_args()).reference.autostart is True
    no_key = tmp_path / "no-key.toml"
    no_key.write_text("[loop]\nduration = 1.0\n")
    assert config_from_args(_sim_args("--config", str(no_key))).reference.autostart is True
    cfg = config_from_args(_sim_args("--config", "rig", "--duration", "1"))
    assert cfg.can.interface == "virtual" and cfg.reference.autostart is False
    off = tmp_path / "off.toml"
    off.write_text("[loop]\nduration = 1.0\n[reference]\nautostart = false\n")
    assert config_from_args(_sim_args("--config", str(off))).reference.autostart is False
    for interface in ("socketcan", "udp_multicast", "pcan"):  # loaded, never opened (no netns needed)
        (tmp_path / interface).mkdir()
        rig = _rig(tmp_path / interface, interface)
        assert "autostart" not in rig.read_text()
        cfg = config_from_args(_sim_args("--config", str(rig), "--duration", "1"))
        assert cfg.can.interface == "virtual" and cfg.reference.autostart is False


@pytest.mark.parametrize("name", ["rig1.lock", "rig1.run", "sub/x.lock"])
def test_a_latch_named_like_the_instance_lock_or_the_run_file_is_refused(
    tmp_path: Path, name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``rig1.lock`` as the latch is the instance lock itself: held for good (always latched), and a reset
    would unlink the lock."""
    path = _rig(tmp_path, "socketcan", latch=False)
    latch = tmp_path / name
    path.write_text(path.read_text() + f"fault_file = {str(latch)!r}\n")
    code, err = _check(path, capsys)
    assert code == 2
    assert f"safety.fault_file = {str(latch)!r}: is the name of the daemon's" in err
    assert len(err.strip().splitlines()) == 1


def test_a_latch_named_fault_is_accepted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _check(_rig(tmp_path, "socketcan"), capsys)[0] == 0
