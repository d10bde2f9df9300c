"""``hild sim --compare``: the offline run uses the daemon run's controller (law, gains, model) and reference,
on the emulated plant's scenario; ``--scenario`` replaces only that plant."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import hild.model.simulate as simulate
from hild.cli import build_parser
from hild.cli import sim as sim_cli
from hild.model.scenario import load_scenario
from hild.paths import config_dir


def test_offline_run_uses_the_config_model_gains_and_reference_not_the_plant(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # an identified model: the paper scenario with a heavier load mass in its [nominal]
    paper = (config_dir() / "scenarios" / "paper.toml").read_text()
    (tmp_path / "identified.toml").write_text(paper + "\n[nominal]\nm = 350.0\n")
    f = tmp_path / "c.toml"
    f.write_text(
        f'[loop]\nduration = 0.2\n[control]\ncontroller = "pid"\ngains = "paper"\n'
        f'model = "{tmp_path / "identified.toml"}"\n'
        '[reference]\nscenario = "paper"\ntrajectory = "square"\n[sim]\nscenario = "realistic"\n'
    )
    cfg = sim_cli.config_from_args(build_parser(load="sim").parse_args(["sim", "--config", str(f), "--compare"]))
    plant = load_scenario(cfg.sim.scenario)
    assert cfg.model.nominal.m == 350.0 != plant.nominal.m  # the case the offline run got wrong
    seen: dict[str, Any] = {}
    real = simulate.closed_loop

    def spy(scenario: Any, trajectory: Any, controller: Any, **kw: Any) -> Any:
        seen.update(scenario=scenario, trajectory=trajectory, controller=controller)
        return real(scenario, trajectory, controller, **kw)

    monkeypatch.setattr(simulate, "closed_loop", spy)
    out = sim_cli._offline(cfg, plant, seed=3)
    ctrl = seen["controller"]
    assert ctrl.nominal == cfg.model.nominal
    assert ctrl.name == "pid"
    assert seen["scenario"] is plant  # the emulated plant is the offline plant too
    assert seen["trajectory"] is cfg.trajectories.trajectory_named("square")  # the paper scenario's square
    assert out["mu_mm"] >= 0.0
