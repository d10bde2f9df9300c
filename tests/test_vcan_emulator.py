"""hild-sim as a process of its own on a real kernel vcan0, against the daemon-side CanDriver on socketcan.

Needs a kernel with vcan0 up and HILD_TEST_VCAN=1 (tests/vcan/run-in-qemu.sh gives both inside a VM; on a rig
PC see docs/testing.md). Inside the VM Python runs ~15 times slower: the emulator misses deadlines there, so the
test asserts what arrives and what it means, never timing.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

from drivers.base import BusState
from drivers.can_config import CanConfig
from drivers.can_driver import CanDriver
from drivers.codec import FrameStatus
from hild.paths import shipped_dbc
from tests.vcan_support import ROOT, VCAN_MARKS, start_hild_sim

pytestmark = VCAN_MARKS

PHASE_TIMEOUT_S = 60.0
MS = 1_000_000
AMP_ENABLED, AMP_LATCHED = 1, 2


def wait_for(driver: CanDriver, done: object, timeout_s: float, command: tuple[float, bool, bool]) -> bool:
    """Read and write every ~2 ms until ``done(measurement)`` is true; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        now = time.monotonic_ns()
        m = driver.read(now)
        if done(m):  # type: ignore[operator]
            return True
        driver.write(command[0], command[1], command[2], now_ns=now)
        time.sleep(0.002)
    return False


def test_hild_sim_on_vcan0_serves_the_driver_and_its_bus_off_reaches_it(tmp_path: Path) -> None:
    # the test's loop cannot send every millisecond in the VM: a watchdog of 1 s instead of 5 ms
    scenario = tmp_path / "slow.toml"
    scenario.write_text('[scenario]\nname = "slow"\n[emulator]\nwatchdog = 1.0\n')
    args = ["--config", str(ROOT / "configs" / "vcan.toml"), "--scenario", str(scenario), "--rate", "1000"]
    args += ["--fault", "bus_off:at=20:duration=2"]
    driver = CanDriver(CanConfig(interface="socketcan", channel="vcan0", dbc=shipped_dbc()))  # the daemon's DBC
    driver.open()
    try:
        proc = start_hild_sim(args, "slow")
    except BaseException:
        driver.close()
        raise
    try:
        # the amplifier powered up latched: it says so, and the sensors are valid
        assert wait_for(driver, lambda m: m.amp.state == AMP_LATCHED and m.position.valid, PHASE_TIMEOUT_S,
                        (0.0, False, False))  # fmt: skip
        assert wait_for(driver, lambda m: m.amp.state != AMP_LATCHED, PHASE_TIMEOUT_S, (0.0, False, True))
        assert wait_for(driver, lambda m: m.amp.state == AMP_ENABLED and m.amp.applied == 0.5, PHASE_TIMEOUT_S,
                        (0.5, True, False))  # fmt: skip
        # 20 s after its start the emulator reports bus-off through error frames, then the restart
        assert wait_for(driver, lambda m: m.bus_state is BusState.BUS_OFF, PHASE_TIMEOUT_S, (0.5, True, False))
        assert wait_for(driver, lambda m: m.bus_state is BusState.ACTIVE, PHASE_TIMEOUT_S, (0.5, True, False))
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=PHASE_TIMEOUT_S)
    finally:
        driver.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    assert "(stopped by SIGTERM)" in out
    assert "error frames                   4   failed 0" in out  # warning, passive, bus-off, restarted
    stats = driver.stats
    assert stats.bus_off_events == 1 and stats.error_passive_events == 1
    assert stats.rx_frames[0x110] > 0 and stats.rx_frames[0x111] > 0 and stats.rx_frames[0x120] > 0
    assert stats.rx_bad[FrameStatus.BAD_CRC] == stats.rx_bad[FrameStatus.WRONG_DLC] == 0
