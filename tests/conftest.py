"""Shared fixtures: the shipped scenarios, gains and DBC, loaded once per session.

Imports of the project happen inside the fixtures: the kernel-CAN tests run in a VM where every import costs
15-25x, and they need none of this.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

DBC_PATH = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


def pytest_configure(config: pytest.Config) -> None:
    """Hypothesis without its per-example deadline (200 ms of wall time, which a host that stalls a process for
    100 ms breaks on a property that holds); ``HYPOTHESIS_PROFILE=ci`` draws fewer examples where a test does
    not set its own number. Nothing is imported when the plugin is off (the VM runs use ``-p no:hypothesispytest``).
    """
    if not config.pluginmanager.has_plugin("hypothesispytest"):
        return
    from hypothesis import settings

    settings.register_profile("hild", deadline=None)
    settings.register_profile("ci", deadline=None, max_examples=30)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "hild"))


@pytest.fixture(scope="session")
def protocol() -> Any:
    from drivers.codec import Protocol

    return Protocol.load(DBC_PATH)


@pytest.fixture(scope="session")
def realistic() -> Any:
    from hild.model.scenario import load_scenario

    return load_scenario("realistic")


@pytest.fixture(scope="session")
def paper() -> Any:
    from hild.model.scenario import load_scenario

    return load_scenario("paper")


@pytest.fixture(scope="session")
def tuned() -> Any:
    from hild.model.gains import load_gains

    return load_gains("tuned")


# -- commissioning: recordings of 20 s excitations with known true plants, and their identification ----------


@pytest.fixture(scope="session")
def realistic_recording() -> Any:
    from tests.ident_support import record

    return record("realistic")


@pytest.fixture(scope="session")
def realistic_identified(realistic_recording: Any) -> Any:
    from hild.commission.identify import identify

    sc, rec = realistic_recording
    return identify(rec, sc.nominal)


@pytest.fixture(scope="session")
def flow2_identified() -> Any:
    from hild.commission.identify import identify
    from tests.ident_support import record

    sc, rec = record("flow2")
    return sc, identify(rec, sc.nominal)
