"""What the host offers a real-time loop, and what it lacks (in the manner of LinuxCNC's latency checks).

:func:`probe_host` reads the kernel's own description of itself from ``/proc`` and ``/sys`` (under an
injectable ``root``, so tests fake the files) and returns a :class:`HostReport`: the preemption model, the CPU
frequency governors, isolated CPUs, RT throttling, the real-time limits and privileges, and whether this is a
virtual machine. Its ``findings`` say, in words, what will cost timing. :func:`format_host_report` renders it;
``dataclasses.asdict`` turns it into the daemon's status. Nothing here changes the host.
"""

from __future__ import annotations

import os
import resource
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
#: Substrings of DMI product/vendor names that mean a virtual machine.
VM_NAMES = (
    "kvm",
    "qemu",
    "vmware",
    "virtualbox",
    "virtual machine",
    "xen",
    "bochs",
    "hvm",
    "cloud hypervisor",
)
#: Kernel command-line options that isolate CPUs or move work off them.
ISOLATION_OPTIONS = ("isolcpus", "nohz_full", "rcu_nocbs", "irqaffinity")

Limit = tuple[int, int]  # (soft, hard); -1 = unlimited


@dataclass(frozen=True)
class Finding:
    """One thing the host lacks (``warning``) or a fact worth knowing (``info``)."""

    severity: str
    topic: str
    text: str


@dataclass(frozen=True)
class HostReport:
    """The host as the loop sees it; ``None`` or empty where the file does not exist here."""

    kernel_release: str
    kernel_version: str
    preempt_rt: bool
    preempt_model: str
    cpus_online: tuple[int, ...]
    governors: tuple[tuple[int, str], ...]
    isolated_cpus: tuple[int, ...]
    cmdline_isolation: tuple[tuple[str, str], ...]
    sched_rt_runtime_us: int | None
    sched_rt_period_us: int | None
    rlimit_rtprio: Limit
    rlimit_memlock: Limit
    cap_sys_nice: bool | None
    cap_ipc_lock: bool | None
    virtualized: bool
    vm_evidence: tuple[str, ...]
    clocksource: str
    findings: tuple[Finding, ...]

    @property
    def warnings(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity == "warning")


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """``"0-2,5"`` -> ``(0, 1, 2, 5)``: the kernel's CPU list format, groups (``"0-7:2/4"``) included.

    Empty text gives an empty tuple; malformed parts are ignored.
    """
    cpus: set[int] = set()
    for part in text.strip().split(","):
        span, _, group = part.strip().partition(":")
        lo, _, hi = span.partition("-")
        try:
            first = int(lo)
            last = int(hi) if hi else first
            used, size = (int(x) for x in group.split("/")) if group else (1, 1)
        except ValueError:
            continue
        cpus.update(c for c in range(first, last + 1) if (c - first) % size < used)
    return tuple(sorted(cpus))


def _read(root: Path, rel: str) -> str | None:
    try:
        return (root / rel).read_text(errors="replace").strip()
    except OSError:
        return None


def _int(text: str | None) -> int | None:
    try:
        return None if text is None else int(text.split()[0])
    except (ValueError, IndexError):
        return None


def _preempt_model(root: Path, version: str, realtime: str | None) -> str:
    """``PREEMPT_RT``, the active dynamic model (``full``, ``voluntary``, ...) or what ``uname -v`` says."""
    if realtime == "1" or "PREEMPT_RT" in version:
        return "PREEMPT_RT"
    dynamic = _read(root, "sys/kernel/debug/sched/preempt")
    if dynamic:
        for word in dynamic.split():
            if word.startswith("(") and word.endswith(")"):
                return f"PREEMPT_DYNAMIC ({word[1:-1]})"
    for model in ("PREEMPT_DYNAMIC", "PREEMPT_LAZY", "PREEMPT"):
        if model in version.split():
            return model
    return "none/voluntary"


def _capability(status: str | None, bit: int) -> bool | None:
    if status is None:
        return None
    for line in status.splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> bit & 1)
    return None


def _vm_evidence(root: Path, clocksource: str) -> tuple[str, ...]:
    evidence = []
    cpuinfo = _read(root, "proc/cpuinfo") or ""
    for line in cpuinfo.splitlines():
        if line.startswith("flags") and "hypervisor" in line.split():
            evidence.append("cpu flag 'hypervisor'")
            break
    for rel in ("sys/class/dmi/id/product_name", "sys/class/dmi/id/sys_vendor"):
        name = _read(root, rel)
        if name and any(v in name.lower() for v in VM_NAMES):
            evidence.append(f"{rel.rsplit('/', 1)[1]} '{name}'")
    hyper = _read(root, "sys/hypervisor/type")
    if hyper:
        evidence.append(f"hypervisor type '{hyper}'")
    if clocksource in ("kvm-clock", "hyperv_clocksource_tsc_page", "xen"):
        evidence.append(f"clocksource '{clocksource}'")
    return tuple(evidence)


def probe_host(
    root: Path | str = "/",
    *,
    uname: Callable[[], os.uname_result] = os.uname,
    getrlimit: Callable[[int], Limit] = resource.getrlimit,
) -> HostReport:
    """Read the host's real-time facts from ``root`` (``/`` by default) and judge them."""
    root = Path(root)
    un = uname()
    cpus = parse_cpu_list(_read(root, "sys/devices/system/cpu/online") or "")
    governors = []
    for cpu in cpus:
        gov = _read(root, f"sys/devices/system/cpu/cpu{cpu}/cpufreq/scaling_governor")
        if gov is not None:
            governors.append((cpu, gov))
    cmdline = (_read(root, "proc/cmdline") or "").split(" -- ")[0].split()
    isolation = tuple((key, value) for key, _, value in (w.partition("=") for w in cmdline) if key in ISOLATION_OPTIONS)
    status = _read(root, "proc/self/status")
    clocksource = _read(root, "sys/devices/system/clocksource/clocksource0/current_clocksource") or ""
    evidence = _vm_evidence(root, clocksource)
    model = _preempt_model(root, un.version, _read(root, "sys/kernel/realtime"))
    report = HostReport(
        kernel_release=un.release,
        kernel_version=un.version,
        preempt_rt=model == "PREEMPT_RT",
        preempt_model=model,
        cpus_online=cpus,
        governors=tuple(governors),
        isolated_cpus=parse_cpu_list(_read(root, "sys/devices/system/cpu/isolated") or ""),
        cmdline_isolation=isolation,
        sched_rt_runtime_us=_int(_read(root, "proc/sys/kernel/sched_rt_runtime_us")),
        sched_rt_period_us=_int(_read(root, "proc/sys/kernel/sched_rt_period_us")),
        rlimit_rtprio=tuple(getrlimit(resource.RLIMIT_RTPRIO)),  # type: ignore[arg-type]
        rlimit_memlock=tuple(getrlimit(resource.RLIMIT_MEMLOCK)),  # type: ignore[arg-type]
        cap_sys_nice=_capability(status, CAP_SYS_NICE),
        cap_ipc_lock=_capability(status, CAP_IPC_LOCK),
        virtualized=bool(evidence),
        vm_evidence=evidence,
        clocksource=clocksource,
        findings=(),
    )
    return _with_findings(report)


def _with_findings(r: HostReport) -> HostReport:
    out: list[Finding] = []

    def add(severity: str, topic: str, text: str) -> None:
        out.append(Finding(severity, topic, text))

    if not r.preempt_rt:
        add(
            "warning",
            "kernel",
            f"not PREEMPT_RT ({r.preempt_model}): wake-up tails of hundreds of µs or more",
        )
    slow = [f"cpu{c}={g}" for c, g in r.governors if g != "performance"]
    if slow:
        add("warning", "governor", "CPU frequency governor is not 'performance': " + ", ".join(slow))
    elif not r.governors:
        add("info", "governor", "no cpufreq governor exposed (fixed frequency or a VM)")
    if not r.isolated_cpus:
        add("info", "isolation", "no isolated CPUs (isolcpus=/nohz_full=): the loop shares its CPU")
    runtime, period = r.sched_rt_runtime_us, r.sched_rt_period_us
    if runtime is not None and runtime >= 0 and period:
        add(
            "info",
            "rt_throttling",
            f"RT throttling on: SCHED_FIFO threads get at most {runtime} of every {period} µs; "
            "a loop that never sleeps (pure spin) loses the rest",
        )
    if r.rlimit_rtprio[0] == 0 and not r.cap_sys_nice:
        add("warning", "rtprio", "RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE: SCHED_FIFO will be refused")
    if r.rlimit_memlock[0] != resource.RLIM_INFINITY and not r.cap_ipc_lock:
        add(
            "warning",
            "memlock",
            f"RLIMIT_MEMLOCK is {r.rlimit_memlock[0]} B and no CAP_IPC_LOCK: mlockall will be refused",
        )
    if r.virtualized:
        add("warning", "vm", "virtual machine (" + "; ".join(r.vm_evidence) + "): the hypervisor steals time")
    if r.clocksource and r.clocksource != "tsc":
        add("info", "clocksource", f"clocksource is '{r.clocksource}', not 'tsc': clock reads cost more")
    return replace(r, findings=tuple(out))


def _limit(limit: Limit) -> str:
    return "/".join("unlimited" if v == resource.RLIM_INFINITY else str(v) for v in limit)


def format_host_report(r: HostReport) -> str:
    """The report as aligned lines, findings last."""
    gov = ", ".join(f"cpu{c} {g}" for c, g in r.governors) or "none exposed"
    iso = ",".join(map(str, r.isolated_cpus)) or "none"
    cmd = " ".join(f"{k}={v}" for k, v in r.cmdline_isolation) or "none"
    rt = "unlimited" if r.sched_rt_runtime_us == -1 else f"{r.sched_rt_runtime_us}/{r.sched_rt_period_us} µs"
    lines = [
        f"kernel            {r.kernel_release} {r.kernel_version}",
        f"preemption        {r.preempt_model}",
        f"cpus online       {','.join(map(str, r.cpus_online)) or '?'}",
        f"governors         {gov}",
        f"isolated cpus     {iso} (cmdline: {cmd})",
        f"rt runtime        {rt}",
        f"RLIMIT_RTPRIO     {_limit(r.rlimit_rtprio)} (CAP_SYS_NICE {r.cap_sys_nice})",
        f"RLIMIT_MEMLOCK    {_limit(r.rlimit_memlock)} (CAP_IPC_LOCK {r.cap_ipc_lock})",
        f"virtual machine   {'yes: ' + '; '.join(r.vm_evidence) if r.virtualized else 'no evidence'}",
        f"clocksource       {r.clocksource or '?'}",
    ]
    lines += [f"{f.severity.upper():<8} {f.topic}: {f.text}" for f in r.findings]
    return "\n".join(lines)
