"""A loaded (armed) program is started only from where it was checked: after the actuator drifted it is refused
with the distance named, loaded again from the measured position it starts; a fault forgets it."""

from __future__ import annotations

from hild.app.programs import checked_program
from hild.daemon.commands import Command, Mailbox
from hild.daemon.loop import Daemon
from hild.daemon.operation import START_TOLERANCE
from hild.model.scenario import load_scenario
from tests.daemon_support import operator_says, run_sim, sim_config


def test_a_program_loaded_19_6_mm_away_is_refused_at_start_and_runs_once_loaded_again() -> None:
    cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": False})
    drifted = checked_program(cfg, "demo", start=0.0196)  # loaded when the piston was at +19.6 mm
    sent: dict[str, object] = {}

    def script(daemon: Daemon, now_ns: int) -> None:
        n, st = daemon.ticker.cycles, daemon.op_state().value
        if n > 20000:  # the script is stuck: fail on the assertions below, not on a hang
            daemon.request_stop()
        elif st == "READY" and "load" not in sent:
            sent["load"] = operator_says(daemon, Command.LOAD, drifted)
        elif "load" in sent and "start" not in sent:
            sent["start"] = operator_says(daemon, Command.START)
        elif "start" in sent and "reload" not in sent:
            y = daemon.driver.measurement.position.y
            sent["reload"] = operator_says(daemon, Command.LOAD, checked_program(cfg, "demo", start=y))
        elif "reload" in sent and "start2" not in sent:
            sent["start2"] = operator_says(daemon, Command.START)
        elif "start2" in sent and st == "RUNNING" and "abort" not in sent and n > 2000:
            sent["abort"] = operator_says(daemon, Command.ABORT)
        elif "abort" in sent and st == "FAULT" and "armed" not in sent:
            sent["fault_at"] = sent.get("fault_at", n)
            if n > sent["fault_at"] + 2:  # the FAULT event handled
                sent["armed"] = daemon.motion.armed
                daemon.request_stop()

    run = run_sim(cfg, on_cycle=script, mailbox=Mailbox())
    load, start = sent["load"].reply, sent["start"].reply  # type: ignore[attr-defined]
    assert load.accepted and not start.accepted and start.state == "READY"
    assert start.reason.startswith("the actuator moved 19.6 mm since demo was loaded and checked (from +19.6 mm")
    assert start.reason.endswith(f"at most {START_TOLERANCE * 1e3:g} mm): load it again")
    assert sent["reload"].reply.accepted and sent["start2"].reply.accepted  # type: ignore[attr-defined]
    assert sent["armed"] is None  # the fault forgot the loaded program
    enabled_before_start2 = [e for e in run.report.events if e["to"] == "ACTIVE"]
    assert len(enabled_before_start2) == 1  # one start only: the refused one never enabled the valve
    assert run.report.fault == "OPERATOR_ABORT"


def test_the_config_reference_without_a_soft_start_is_refused_away_from_its_start_and_entered_with_one() -> None:
    """``[reference] soft_start = 0`` (sim.toml) enters the config's reference as it is: a start with the
    actuator 8 mm from where that reference begins (it crept on the nulled valve while the loop was open, as
    after a restart) would demand an 8 mm jump in one cycle, so it is refused naming both positions; with a soft
    start the same start enters from where the actuator is and runs without a trip."""
    outcomes = {}
    for soft in (0.0, 0.5):
        cfg = sim_config(loop={"duration": 0.0}, reference={"autostart": False, "soft_start": soft})
        sent: dict[str, object] = {}

        def script(daemon: Daemon, now_ns: int, sent=sent) -> None:
            n, st = daemon.ticker.cycles, daemon.op_state().value
            if n > 4000:
                daemon.request_stop()
            elif st == "READY" and "start" not in sent:
                sent["start"] = operator_says(daemon, Command.START)

        crept = load_scenario(cfg.sim.scenario).with_overrides(initial_position=-0.008)  # 8 mm from the start
        run = run_sim(cfg, scenario=crept, on_cycle=script, mailbox=Mailbox(), spy=True)
        outcomes[soft] = (sent["start"].reply, run)  # type: ignore[attr-defined]
    refused, run0 = outcomes[0.0]
    assert not refused.accepted and refused.state == "READY"
    assert refused.reason.startswith(
        "the reference begins 8.0 mm from the actuator (from +0.0 mm, now -8.0 mm; at most 0.5 mm with "
        "reference.soft_start = 0)"
    )
    assert "reference.soft_start" in refused.reason
    assert not any(e["to"] == "ACTIVE" for e in run0.report.events)
    assert not any(en for _, en, _ in run0.commands)  # nothing was enabled
    accepted, run1 = outcomes[0.5]
    assert accepted.accepted
    assert run1.report.fault == "NONE", run1.report.reason
    assert [e["to"] for e in run1.report.events][:2] == ["READY", "ACTIVE"]
