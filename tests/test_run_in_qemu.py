"""The qemu wrapper tests/vcan/run-in-qemu.sh: its command line, and (opt-in) real boots.

The boots are opt-in (HILD_TEST_QEMU=1) because the first one downloads a kernel package and each
takes several seconds; tests/vcan/run-in-qemu.sh itself runs the vcan tests in CI.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parent / "vcan" / "run-in-qemu.sh"

_NEEDS_OPT_IN = pytest.mark.skipif(
    os.environ.get("HILD_TEST_QEMU") != "1",
    reason="boots a VM and may download a kernel package: set HILD_TEST_QEMU=1",
)
_NOT_NESTED = pytest.mark.skipif(os.environ.get("HILD_VCAN_GUEST") == "1", reason="already inside the VM")


def boots_a_vm(test: Callable[..., None]) -> Callable[..., None]:
    """Mark a test that boots the VM: marker ``qemu``, opt-in, never inside the VM itself."""
    return pytest.mark.qemu(_NEEDS_OPT_IN(_NOT_NESTED(test)))


def _run(
    args: Sequence[str],
    env: Mapping[str, str] | None = None,
    cwd: Path | None = None,
    timeout_s: float = 60.0,
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(SCRIPT), *args],
        env=dict(os.environ if env is None else env),
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def test_an_unknown_option_is_refused_by_name() -> None:
    done = _run(["--bogus", "true"])
    assert done.returncode == 2
    assert "unknown option --bogus" in done.stderr


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--timeout", "soon", "--timeout must be whole seconds > 0, not 'soon'"),
        ("--timeout", "0", "--timeout must be whole seconds > 0, not '0'"),
        ("--cpus", "0", "--cpus must be a positive number, not '0'"),
    ],
)
def test_a_bad_value_is_refused_naming_it(option: str, value: str, message: str) -> None:
    done = _run([option, value, "true"])
    assert done.returncode == 2
    assert message in done.stderr


def test_no_command_prints_the_usage() -> None:
    done = _run([])
    assert done.returncode == 2
    assert done.stderr.startswith("Usage: run-in-qemu.sh")


def test_check_names_each_missing_package_and_the_line_installing_them(tmp_path: Path) -> None:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("bash", "dirname", "sort", "tr", "cat", "head", "awk"):
        found = shutil.which(tool)
        assert found is not None, f"{tool} is needed to run the script at all"
        (bin_dir / tool).symlink_to(found)

    done = _run(
        ["--cache", str(tmp_path / "cache"), "--check"], env={"PATH": str(bin_dir), "HOME": str(tmp_path)}
    )

    assert done.returncode == 1, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    missing = next(line for line in lines if line.startswith("missing: ")).split()[1:]
    # depmod and modprobe are also looked for in /sbin, so kmod may or may not be among them.
    assert {"qemu-system-x86", "busybox-static", "dpkg", "apt", "coreutils", "util-linux"} <= set(missing)
    assert f"install with: apt-get install -y --no-install-recommends {' '.join(missing)}" in lines
    assert any(line.startswith("kernel: not cached yet") for line in lines)


def _boot(
    *args: str, cwd: Path, env: Mapping[str, str], timeout_s: float = 600.0
) -> subprocess.CompletedProcess[str]:
    return _run(list(args), env=env, cwd=cwd, timeout_s=timeout_s)


@boots_a_vm
def test_the_vm_runs_the_command_here_with_vcan0_and_returns_its_exit_code(tmp_path: Path) -> None:
    probe = Path("/etc/hild-vcan-probe")
    (tmp_path / "job.sh").write_text(
        'echo "cwd:$PWD"\n'
        'echo "err:$HILD_SAMPLE" >&2\n'
        'echo "vcan:$HILD_TEST_VCAN:$(cat /sys/class/net/vcan0/tx_queue_len)'
        ':$(cat /sys/class/net/vcan0/operstate)"\n'
        'echo "not passed:${NOT_PASSED-unset}"\n'
        f"touch {probe} && echo 'root: writable'\n"
        "echo written > result.txt\n"
        "exit 7\n"
    )
    env = {**os.environ, "HILD_SAMPLE": "a b", "NOT_PASSED": "1"}

    done = _boot("bash", "job.sh", cwd=tmp_path, env=env)

    assert done.returncode == 7, done.stderr
    assert done.stdout.splitlines() == [
        f"cwd:{tmp_path.resolve()}",
        "vcan:1:1000:unknown",
        "not passed:unset",
        "root: writable",
    ]
    assert "err:a b" in done.stderr.splitlines()
    # The caller's folder is shared read-write; the rest of the host's root is only overlaid.
    assert (tmp_path / "result.txt").read_text() == "written\n"
    assert not probe.exists()


@boots_a_vm
def test_a_command_outliving_the_timeout_ends_the_vm_with_124(tmp_path: Path) -> None:
    done = _boot("--timeout", "8", "sleep", "600", cwd=tmp_path, env=os.environ, timeout_s=60.0)
    assert done.returncode == 124
    assert "did not finish within 8 s" in done.stderr
