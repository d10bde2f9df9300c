"""One daemon per rig: a second one is refused naming the holder's PID; a killed holder does not block."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hild.app import runtime
from hild.app.startup import claim_rig, open_daemon
from hild.daemon.config import DaemonConfig, load_config
from hild.errors import ConfigError
from hild.host.instance import BusLock, InstanceLock, bus_lock_name
from tests.daemon_support import sim_config
from tests.test_netns_restart import _config

HOLD = (
    "import sys, time; from hild.host.instance import InstanceLock; "
    "InstanceLock(sys.argv[1], 'rig1').acquire(); print('held', flush=True); time.sleep(60)"
)


def _holder(path: Path) -> subprocess.Popen[str]:
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_daemon_is_refused_naming_the_holder(tmp_path: Path) -> None:
    lock = tmp_path / "rig1.lock"
    proc = _holder(lock)
    try:
        with pytest.raises(ConfigError, match=rf"already controlled by another daemon \(pid {proc.pid}"):
            InstanceLock(lock, "rig1").acquire()
    finally:
        proc.kill()
        proc.wait()
    with InstanceLock(lock, "rig1") as mine:  # the kernel dropped the killed holder's lock
        assert lock.read_text().strip() == str(os.getpid())
        with pytest.raises(ConfigError, match=f"pid {os.getpid()}"):
            InstanceLock(lock, "rig1").acquire()
    mine.release()  # idempotent
    InstanceLock(lock, "rig1").acquire().release()


def test_a_lock_that_cannot_be_created_names_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"safety\.fault_file: cannot create the instance lock"):
        InstanceLock(tmp_path / "missing" / "rig1.lock", "rig1").acquire()
    target = tmp_path / "elsewhere"
    target.write_text("x")
    (tmp_path / "planted.lock").symlink_to(target)
    with pytest.raises(ConfigError, match="cannot create the instance lock"):
        InstanceLock(tmp_path / "planted.lock", "rig1").acquire()  # a symlink is not followed
    assert target.read_text() == "x"


# -- one daemon per bus, whatever its fault file ----------------------------------------------------------------

BUS_HOLD = (
    "import sys, time; from hild.host.instance import BusLock; "
    "held = BusLock('socketcan', sys.argv[1], 'rig1').acquire(); print('held', flush=True); time.sleep(60)"
)


def test_a_bus_is_locked_by_interface_and_channel_and_a_killed_holder_does_not_block() -> None:
    channel = f"vcan-test-{os.getpid()}"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-c", BUS_HOLD, channel],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match=rf"bus socketcan:{channel} is already controlled .*\(pid {proc.pid}\)"):
            BusLock("socketcan", channel, "another-rig").acquire()
        BusLock("socketcan", channel + "x", "rig2").acquire().release()  # another channel: another bus
        BusLock("pcan", channel, "rig2").acquire().release()  # another interface: another bus
    finally:
        proc.kill()
        proc.wait()
    BusLock("socketcan", channel, "rig1").acquire().release()  # the kernel let go of the killed holder's name
    assert len(bus_lock_name("socketcan", "x" * 500)) <= 107  # a long channel is hashed into the name's limit
    for odd in ("a\0b", "ünï\udcff", "x" * 100_000, 7, "239.74.163.2"):  # whatever a config gives: a name
        with BusLock("socketcan", odd, "rig1") as lock, pytest.raises(ConfigError, match="already controlled"):
            BusLock("socketcan", odd, "rig2").acquire()
        assert lock._sock is None


def test_a_device_path_is_one_bus_whatever_link_names_it(tmp_path: Path) -> None:
    """A serial adapter (slcan) is named by its device node: ``/dev/serial/by-id/...`` (the stable name) and the
    ``/dev/ttyACM0`` it links to are one adapter, which two daemons must not both drive."""
    device = tmp_path / "ttyACM-test"
    device.write_text("")
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    (by_id / "usb-adapter-if00").symlink_to(device)
    with BusLock("slcan", str(by_id / "usb-adapter-if00"), "rig1"):
        for same in (str(device), f"{tmp_path}/by-id/../ttyACM-test"):
            with pytest.raises(ConfigError, match="already controlled by another daemon"):
                BusLock("slcan", same, "rig2").acquire()
        BusLock("slcan", str(tmp_path / "ttyACM-other"), "rig2").acquire().release()  # another device: another bus


def _copy_with_fault_file(tmp_path: Path, name: str) -> DaemonConfig:
    """The netns restart test's udp_multicast config, its latch in a directory of its own."""
    folder = tmp_path / name
    folder.mkdir()
    cfg = _config(folder, "rig1")
    return load_config(cfg)


def test_a_copy_of_the_config_with_another_fault_file_is_refused_before_the_bus(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The lock is the bus's, not the latch's: a second daemon for the same bus with another ``fault_file`` is
    refused (exit 2: a ConfigError) naming the holder's PID, and never opens its bus, so it sends no frame."""
    first, copy = _copy_with_fault_file(tmp_path, "a"), _copy_with_fault_file(tmp_path, "b")
    assert first.safety.fault_file != copy.safety.fault_file and first.can.channel == copy.can.channel
    opened: list[object] = []
    monkeypatch.setattr(runtime, "open_driver", lambda cfg: opened.append(cfg))  # never reached
    held = claim_rig(first)
    bus = first.can.interface  # the netns restart test's bus, never opened here
    try:
        with (
            pytest.raises(ConfigError, match=rf"bus {bus}:\S+ is already controlled .*\(pid {os.getpid()}\)"),
            open_daemon(copy, telemetry=False, install_signals=False),
        ):
            raise AssertionError("the second daemon was opened")
    finally:
        held.release()
    assert opened == []
    assert not list((tmp_path / "b" / "latch").iterdir())  # nor did it make any file beside its latch


def test_the_embedded_virtual_bus_takes_no_bus_lock(tmp_path: Path) -> None:
    """``hild sim``'s virtual bus lives inside its process: two of them never share one, and need no bus lock
    (each latch keeps its own lock)."""
    cfg = sim_config(safety={"fault_file": str(tmp_path / "a.fault")})
    other = sim_config(safety={"fault_file": str(tmp_path / "b.fault")}, can={"channel": cfg.can.channel})
    one, two = claim_rig(cfg), claim_rig(other)
    assert one.bus is None and two.bus is None
    one.release()
    two.release()
