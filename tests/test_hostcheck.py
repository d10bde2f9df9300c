"""Host report from faked /proc and /sys trees."""

from __future__ import annotations

import dataclasses
import json
import os
import resource
from pathlib import Path

import pytest

from hild.host.hostcheck import format_host_report, parse_cpu_list, probe_host

UNLIMITED = -1


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    return root


def _uname(version: str, release: str = "6.6.0-rt15") -> os.uname_result:
    return os.uname_result(("Linux", "rig", release, version, "x86_64"))


def _caps(*bits: int) -> str:
    return f"Name:\tpython\nCapEff:\t{sum(1 << b for b in bits):016x}\n"


RIG = {
    "sys/kernel/realtime": "1",
    "sys/devices/system/cpu/online": "0-3",
    "sys/devices/system/cpu/isolated": "2-3",
    "proc/cmdline": "BOOT_IMAGE=/vmlinuz root=/dev/sda1 isolcpus=2,3 nohz_full=2-3 rcu_nocbs=2-3 quiet",
    "proc/sys/kernel/sched_rt_runtime_us": "-1",
    "proc/sys/kernel/sched_rt_period_us": "1000000",
    "proc/cpuinfo": "processor\t: 0\nflags\t\t: fpu vme de pse tsc msr",
    "proc/self/status": _caps(),
    "sys/class/dmi/id/product_name": "Precision 3660",
    "sys/class/dmi/id/sys_vendor": "Dell Inc.",
    "sys/devices/system/clocksource/clocksource0/current_clocksource": "tsc",
    **{f"sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor": "performance" for c in range(4)},
}


def test_a_prepared_rig_pc_has_nothing_to_warn_about(tmp_path: Path) -> None:
    root = _tree(tmp_path, RIG)
    r = probe_host(
        root,
        uname=lambda: _uname("#1 SMP PREEMPT_RT Mon Jan 1"),
        getrlimit=lambda res: (99, 99) if res == resource.RLIMIT_RTPRIO else (UNLIMITED, UNLIMITED),
    )
    assert r.preempt_rt and r.preempt_model == "PREEMPT_RT"
    assert r.cpus_online == (0, 1, 2, 3) and r.isolated_cpus == (2, 3)
    assert dict(r.cmdline_isolation) == {"isolcpus": "2,3", "nohz_full": "2-3", "rcu_nocbs": "2-3"}
    assert r.governors == tuple((c, "performance") for c in range(4))
    assert r.sched_rt_runtime_us == -1 and r.rlimit_rtprio == (99, 99)
    assert not r.virtualized and r.vm_evidence == ()
    assert r.warnings == ()
    assert [f.topic for f in r.findings] == []


def test_a_vm_with_no_privileges_gets_every_warning(tmp_path: Path) -> None:
    files = {
        **{
            k: v for k, v in RIG.items() if "cpufreq" not in k and "isolated" not in k and "realtime" not in k
        },
        "proc/cmdline": "console=ttyS0 quiet",
        "proc/sys/kernel/sched_rt_runtime_us": "950000",
        "proc/cpuinfo": "processor\t: 0\nflags\t\t: fpu tsc hypervisor lahf_lm",
        "sys/class/dmi/id/product_name": "KVM",
        "sys/class/dmi/id/sys_vendor": "QEMU",
        "sys/devices/system/clocksource/clocksource0/current_clocksource": "kvm-clock",
        "sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "powersave",
    }
    root = _tree(tmp_path, files)
    r = probe_host(root, uname=lambda: _uname("#1 SMP PREEMPT_DYNAMIC Thu"), getrlimit=lambda res: (0, 0))
    assert not r.preempt_rt and r.preempt_model == "PREEMPT_DYNAMIC"
    assert r.virtualized
    assert r.vm_evidence == (
        "cpu flag 'hypervisor'",
        "product_name 'KVM'",
        "sys_vendor 'QEMU'",
        "clocksource 'kvm-clock'",
    )
    topics = {f.topic: f.severity for f in r.findings}
    assert topics == {
        "kernel": "warning",
        "governor": "warning",
        "isolation": "info",
        "rt_throttling": "info",
        "rtprio": "warning",
        "memlock": "warning",
        "vm": "warning",
        "clocksource": "info",
    }
    text = format_host_report(r)
    assert "cpu0=powersave" in text and "950000 of every 1000000 µs" in text
    assert "RLIMIT_RTPRIO     0/0 (CAP_SYS_NICE False)" in text


def test_capabilities_lift_the_limit_warnings(tmp_path: Path) -> None:
    root = _tree(tmp_path, {**RIG, "proc/self/status": _caps(14, 23)})
    r = probe_host(root, uname=lambda: _uname("#1 SMP PREEMPT_RT"), getrlimit=lambda res: (0, 0))
    assert r.cap_sys_nice and r.cap_ipc_lock
    assert not {"rtprio", "memlock"} & {f.topic for f in r.findings}


def test_dynamic_preemption_model_from_debugfs(tmp_path: Path) -> None:
    root = _tree(tmp_path, {"sys/kernel/debug/sched/preempt": "none voluntary (full) lazy"})
    r = probe_host(root, uname=lambda: _uname("#1 SMP PREEMPT_DYNAMIC"), getrlimit=lambda res: (0, 0))
    assert r.preempt_model == "PREEMPT_DYNAMIC (full)" and not r.preempt_rt


def test_an_empty_tree_reports_unknowns_without_failing(tmp_path: Path) -> None:
    r = probe_host(tmp_path, uname=lambda: _uname("#1 SMP"), getrlimit=lambda res: (0, 0))
    assert r.preempt_model == "none/voluntary"
    assert r.cpus_online == () and r.sched_rt_runtime_us is None and r.cap_sys_nice is None
    assert "cpus online       ?" in format_host_report(r)


@pytest.mark.parametrize(
    ("text", "cpus"),
    [
        ("", ()),
        ("0", (0,)),
        ("0-3", (0, 1, 2, 3)),
        ("1,3-4\n", (1, 3, 4)),
        ("0-7:2/4", (0, 1, 4, 5)),
        ("x,2", (2,)),
    ],
)
def test_parse_cpu_list(text: str, cpus: tuple[int, ...]) -> None:
    assert parse_cpu_list(text) == cpus


def test_this_host_probes_and_serialises() -> None:
    r = probe_host()
    assert r.kernel_release == os.uname().release
    status = json.loads(json.dumps(dataclasses.asdict(r)))
    assert status["preempt_rt"] == r.preempt_rt and len(status["findings"]) == len(r.findings)
