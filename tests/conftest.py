"""Shared fixtures: the shipped DBC loaded once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.codec import Protocol

DBC_PATH = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return Protocol.load(DBC_PATH)
