"""Recordings for the commissioning tests: the default excitation played on a scenario's true plant."""

from __future__ import annotations

from hild.ident.config import config_from_dict
from hild.ident.experiment import safe_controller, simulate_excitation
from hild.ident.recording import Recording
from hild.scenario import Noise, Scenario, load_scenario


def record(name: str, seed: int = 1, noise: Noise | None = None) -> tuple[Scenario, Recording]:
    """The default excitation (multisine, 5 mm, 0.2-20 Hz, 20 s) on a scenario's true plant, recorded."""
    sc = load_scenario(name)
    if noise is not None:
        sc = sc.with_overrides(noise=noise)
    profile = config_from_dict({}).profile()
    return sc, simulate_excitation(sc, profile, safe_controller("pid", "tuned", 0.5, sc, sc.rate), seed=seed)
