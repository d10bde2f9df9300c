"""Shared test fixtures."""

from __future__ import annotations

import pytest

from hild.gains import GainSet, load_gains
from hild.scenario import Scenario, load_scenario


@pytest.fixture(scope="session")
def realistic() -> Scenario:
    return load_scenario("realistic")


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="session")
def tuned() -> GainSet:
    return load_gains("tuned")
