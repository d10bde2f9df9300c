"""Shared test fixtures."""

from __future__ import annotations

import pytest

from hild.gains import GainSet, load_gains
from hild.ident.identify import Identification, identify
from hild.ident.recording import Recording
from hild.scenario import Scenario, load_scenario
from tests.ident_support import record


@pytest.fixture(scope="session")
def realistic() -> Scenario:
    return load_scenario("realistic")


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="session")
def tuned() -> GainSet:
    return load_gains("tuned")



# -- commissioning: recordings of 20 s excitations with known true plants, and their identification ----------


@pytest.fixture(scope="session")
def realistic_recording() -> tuple[Scenario, Recording]:
    return record("realistic")


@pytest.fixture(scope="session")
def realistic_identified(realistic_recording: tuple[Scenario, Recording]) -> Identification:
    sc, rec = realistic_recording
    return identify(rec, sc.nominal)


@pytest.fixture(scope="session")
def flow2_identified() -> tuple[Scenario, Identification]:
    sc, rec = record("flow2")
    return sc, identify(rec, sc.nominal)
