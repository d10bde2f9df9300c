"""Identification runs through the daemon on a fake clock: the excitation planned against a daemon config and
played against the embedded emulator in lock-step, every frame over the virtual bus."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

from hild.app.excite import DaemonExcitation, ExciteResult, excite_in_loop, plan_for_daemon
from hild.commission.config import config_from_dict
from hild.daemon.config import DaemonConfig, load_config
from hild.model.scenario import Scenario, load_scenario
from tests.fakeclock import FakeClock

_channels = itertools.count()


def daemon_config(name: str = "sim", **sections: dict[str, Any]) -> DaemonConfig:
    """A shipped daemon config with overrides, a virtual channel of its own, no real-time set-up."""
    overrides: dict[str, dict[str, Any]] = {
        "can": {"interface": "virtual", "channel": f"test-excite-{next(_channels)}"},
        "realtime": {"sched_fifo": False, "mlockall": False},
    }
    for k, v in sections.items():
        overrides.setdefault(k, {}).update(v)
    return load_config(name, overrides)


def plan(
    excite: dict[str, Any] | None = None, cfg: DaemonConfig | None = None, **options: Any
) -> DaemonExcitation:
    """The excitation of ``excite`` (an [excite] table; default the shipped one) planned for ``cfg``."""
    return plan_for_daemon(
        config_from_dict({"excite": excite or {}}), cfg or daemon_config(), start_position=0.0, **options
    )


def excite(
    run: DaemonExcitation,
    scenario: Scenario | None = None,
    *,
    seed: int = 1,
    with_load: bool = False,
    can_log: Path | None = None,
) -> ExciteResult:
    """``run`` through the daemon against the emulator of ``scenario`` (default realistic), fake clock."""
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    sc = scenario if scenario is not None else load_scenario("realistic")
    return excite_in_loop(run, sc, seed=seed, with_load=with_load, can_log=can_log, clock=clock, sleep=clock.sleep)
