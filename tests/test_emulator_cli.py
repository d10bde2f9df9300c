"""hild-sim: a short run in-process on a virtual channel, its summary, SIGTERM in a child, bad arguments."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import FrameStatus
from hild.cli.emulator import main
from tests.emu_support import PROTOCOL, new_channel

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = str(ROOT / "configs" / "sim.toml")


def test_short_run_feeds_a_driver_and_prints_the_summary(capsys: pytest.CaptureFixture[str]) -> None:
    channel = new_channel("cli")
    driver = CanDriver(CanConfig(channel=channel, rx_queue_size=100_000, max_frames_per_read=10_000), PROTOCOL)
    driver.open()
    try:
        code = main(
            [
                "--config", SIM_CONFIG, "--interface", "virtual", "--channel", channel, "--duration", "0.3",
                "--seed", "4", "--rate", "1000", "--fault", "corrupt_crc:pressure:at=0.1:duration=0.05",
            ]
        )  # fmt: skip
        m = driver.read(1)
        while driver.read(2).frames:
            pass
    finally:
        driver.close()
    out = capsys.readouterr().out
    assert code == 0
    assert m.position.valid and m.amp.state == 2  # the amplifier powered up latched; nobody re-armed it
    received = driver.stats.rx_frames
    assert received[0x110] > 50 and received[0x120] > 5  # ~300 and ~30 over 0.3 s; the VM may stall the run
    assert driver.stats.rx_bad[FrameStatus.BAD_CRC] > 0  # the fault reached the driver
    assert driver.stats.rx_bad[FrameStatus.WRONG_DLC] == 0
    assert f"on virtual:{channel}, seed 4" in out
    assert f"SENSOR_POSITION  0x110  {received[0x110]:>8}" in out  # what it says it sent is what arrived
    assert "amplifier: WATCHDOG_LATCHED, watchdog 250 ms" in out  # sim.toml's [sim] amp_watchdog, not the scenario's
    assert "corrupt_crc:pressure:at=0.1:duration=0.05" in out
    assert "steps at 1000 Hz (sleep+spin)" in out and "wake late p50" in out and "step p50" in out
    assert "CPU:" in out and "% of" in out


def test_sigterm_stops_cleanly_with_a_summary(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hild.cli.emulator", "--config", SIM_CONFIG, "--wait", "sleep", "--log-level", "info"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # logged once the emulator is built, just before the loop
        assert "emulating realistic on virtual:hild-sim" in line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "(stopped by SIGTERM)" in out and "frames sent:" in out and "steps at 2000 Hz (sleep)" in out


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--duration", "-1"], "argument --duration: '-1' is outside (0, "),
        (["--duration", "soon"], "argument --duration: 'soon' is not a number"),
        (["--seed", "x"], "argument --seed: 'x' is not an integer"),
        (["--rate", "0"], "argument --rate: '0' is outside [10, 100000] Hz"),
        (["--rate", "5"], "argument --rate: '5' is outside [10, 100000] Hz"),
        (["--fault", "drop:positon"], "argument --fault: --fault 'drop:positon': target = 'positon'"),
        (["--fault", "spike:position"], "argument --fault: --fault 'spike:position' (spike): value = 0.0"),
        (["--log-level", "loud"], "argument --log-level: invalid choice: 'loud'"),
        (["--wait", "spin"], "argument --wait: invalid choice: 'spin'"),
        (["--bogus"], "unrecognized arguments: --bogus"),
        (["--config", "no-such-config"], "no config named 'no-such-config'"),
        (["--scenario", "no-such-scenario"], "no scenario named 'no-such-scenario'"),
    ],
)
def test_bad_arguments_exit_2_naming_the_argument(
    capsys: pytest.CaptureFixture[str], argv: list[str], named: str
) -> None:
    assert main(["--config", SIM_CONFIG, *argv] if argv[0] != "--config" else argv) == 2
    assert named in capsys.readouterr().err


def test_bad_config_keys_exit_2_naming_the_key(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[can]\ninterface = "virtual"\nbitrat = 500000\n[sim]\nscenario = 3\n[loop]\nanything = 1\n')
    assert main(["--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'can.bitrat'" in err and "sim.scenario = 3: expected string" in err
    assert "loop" not in err  # the daemon's sections are not this program's business


def test_a_bad_fault_in_the_scenario_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text('[scenario]\nname = "s"\n[[faults]]\nkind = "offset"\ntarget = "all"\nvalue = 1.0\n')
    assert main(["--config", SIM_CONFIG, "--scenario", str(scenario), "--channel", new_channel("cli")]) == 2
    assert "faults[0] (offset): target = 'all'" in capsys.readouterr().err


def test_an_interface_that_cannot_open_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--config", SIM_CONFIG, "--interface", "no-such-interface", "--duration", "0.1"]) == 1
    assert "cannot open python-can interface 'no-such-interface'" in capsys.readouterr().err
