"""Shared fixtures: the shipped scenarios, gains and DBC, loaded once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.codec import Protocol
from hild.gains import GainSet, load_gains
from hild.scenario import Scenario, load_scenario

DBC_PATH = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return Protocol.load(DBC_PATH)


@pytest.fixture(scope="session")
def realistic() -> Scenario:
    return load_scenario("realistic")


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="session")
def tuned() -> GainSet:
    return load_gains("tuned")
