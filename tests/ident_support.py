"""Recordings for the commissioning tests: the default excitation played on a scenario's true plant."""

from __future__ import annotations

from pathlib import Path

from hild.commission.config import config_from_dict
from hild.commission.experiment import safe_controller, simulate_excitation
from hild.commission.recording import Recording
from hild.model.scenario import Noise, Scenario, load_scenario

#: Plants the hand-tuned gains were not made for (flow gain x2, bulk modulus x0.6), next to the benchmarks.
BENCH_SCENARIOS = Path(__file__).resolve().parent.parent / "benchmarks" / "scenarios"


def scenario(name: str) -> Scenario:
    """A shipped scenario, or one of the benchmark's by name (flow2, beta06)."""
    path = BENCH_SCENARIOS / f"{name}.toml"
    return load_scenario(str(path) if path.is_file() else name)


def record(name: str, seed: int = 1, noise: Noise | None = None) -> tuple[Scenario, Recording]:
    """The default excitation (multisine, 5 mm, 0.2-20 Hz, 20 s) on a scenario's true plant, recorded."""
    sc = scenario(name)
    if noise is not None:
        sc = sc.with_overrides(noise=noise)
    profile = config_from_dict({}).profile()
    controller = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
    return sc, simulate_excitation(sc, profile, controller, seed=seed)


#: A specimen's excitation: 1 mm on the 1e6 N/m specimen is 1 kN, a third of what the supply pushes and clear of
#: its 2.8 kN failure (the default 5 mm would break it).
SPECIMEN_AMPLITUDE = 0.001


def record_specimen(seed: int = 1, name: str = "specimen") -> tuple[Scenario, Recording]:
    """The default excitation at :data:`SPECIMEN_AMPLITUDE` on a scenario with a specimen, the load cell recorded."""
    sc = scenario(name)
    profile = config_from_dict({"excite": {"amplitude": SPECIMEN_AMPLITUDE}}).profile()
    controller = safe_controller("pid", "tuned", 0.5, sc.nominal, sc.rate)
    return sc, simulate_excitation(sc, profile, controller, seed=seed)
