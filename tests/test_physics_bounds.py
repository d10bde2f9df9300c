"""Bounds the plant and the loop put on a rig's ``[safety]``: a limit past them is a check switched off in all
but name (issue: following_error = 0.5 m, 6,000,000 confirmation cycles, a 10 s status timeout, 40 MPa on a 10 MPa
supply, 1e6 V/s). Each is refused naming the key, the value, the bound and why, unless ``safety.override`` lists
it; an override is shown by ``hild check-config`` and logged as a WARNING at start."""

from __future__ import annotations

import json
import logging
import tomllib
from pathlib import Path
from typing import Any

import pytest

from hild.cli import main
from hild.cli.common import warn_overrides
from hild.daemon.config import OVERRIDABLE, config_from_dict
from hild.errors import ConfigError
from hild.paths import config_dir

#: The issue's values, and the bound each breaks on rig.toml (1 kHz, +-40 mm, 10 V, the realistic 10 MPa supply).
ABSURD = {
    "pressure_max": (40e6, "above its bound 1e+07 Pa, the supply pressure P_s"),
    "following_error": (0.5, "above its bound 0.04 m, half the stroke"),
    "following_error_cycles": (6_000_000, "above its bound 1000 cycles, 1 s at loop.rate = 1000 Hz"),
    "saturation_cycles": (6_000_000, "above its bound 1000 cycles, 1 s at loop.rate = 1000 Hz"),
    "amp_status_timeout": (10.0, "above its bound 1 s"),
    "command_rate_limit": (1e6, "above its bound 20000 V/s, the full command range"),
}


def _rig(tmp_path: Path, **safety: Any) -> dict[str, Any]:
    raw = tomllib.loads((config_dir() / "rig.toml").read_text())
    raw["safety"].update(safety, fault_file=str(tmp_path / "rig.fault"))
    raw["rig"]["runs_dir"] = ""
    return raw


def test_every_key_has_its_bound() -> None:
    assert set(ABSURD) == set(OVERRIDABLE)


def test_the_shipped_configs_are_within_their_bounds(tmp_path: Path) -> None:
    config_from_dict(_rig(tmp_path))
    for name in ("sim", "vcan"):
        config_from_dict(tomllib.loads((config_dir() / f"{name}.toml").read_text()))


@pytest.mark.parametrize("key", list(ABSURD))
def test_a_limit_past_its_physical_bound_is_refused_on_a_rig(tmp_path: Path, key: str) -> None:
    value, why = ABSURD[key]
    with pytest.raises(ConfigError) as err:
        config_from_dict(_rig(tmp_path, **{key: value}), "rig.toml")
    shown = f"{value:g}" if isinstance(value, float) else str(value)
    assert f"safety.{key} = {shown} " in str(err.value) and why in str(err.value)
    assert "safety.override" in str(err.value)


@pytest.mark.parametrize("key", list(ABSURD))
def test_an_override_takes_responsibility_for_one_key_and_is_logged(
    tmp_path: Path, key: str, caplog: pytest.LogCaptureFixture
) -> None:
    value, _ = ABSURD[key]
    cfg = config_from_dict(_rig(tmp_path, **{key: value, "override": [key]}), "rig.toml")
    assert getattr(cfg.safety, key) == value
    [line] = cfg.overridden()
    assert f"safety.{key} = " in line and "past its bound" in line
    with caplog.at_level(logging.WARNING):
        warn_overrides(cfg)
    assert [r.levelno for r in caplog.records] == [logging.WARNING] and line in caplog.records[0].getMessage()
    others = {k: v for k, (v, _) in ABSURD.items() if k != key}
    with pytest.raises(ConfigError):  # one override lifts one key, not the others
        config_from_dict(_rig(tmp_path, **others, override=[key]), "rig.toml")


def test_check_config_shows_the_overrides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (config_dir() / "rig.toml").read_text().replace("following_error = 0.003", "following_error = 0.06")
    text = text.replace('fault_file = "/var/lib/hild/rig1.fault"', f"fault_file = {str(tmp_path / 'r.fault')!r}")
    text = text.replace("[safety]\n", '[safety]\noverride = ["following_error"]\n').replace(
        'runs_dir = "/var/lib/hild/runs"', 'runs_dir = ""'
    )
    path = tmp_path / "rig.toml"
    path.write_text(text)
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.split("\n", 1)[1])
    assert summary["overrides"] == [
        "safety.override: safety.following_error = 0.06 m (past its bound 0.04 m) on the rig engineer's responsibility"
    ]


def test_an_override_named_twice_or_unknown_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="safety.override .*names a key twice"):
        config_from_dict(_rig(tmp_path, override=["following_error", "following_error"]))
    with pytest.raises(ConfigError, match=r"safety.override\[0\] = 'position_max'"):
        config_from_dict(_rig(tmp_path, override=["position_max"]))


def test_a_pressure_limit_above_the_supply_is_wrong_on_a_virtual_bus_too() -> None:
    with pytest.raises(ConfigError, match="safety.pressure_max = 2e\\+07 Pa: above its bound 1e\\+07 Pa"):
        config_from_dict({"safety": {"pressure_max": 20e6}})
    config_from_dict({"safety": {"pressure_max": 20e6, "override": ["pressure_max"]}})


def test_a_virtual_config_keeps_its_other_limits() -> None:
    """Off a rig (the in-process bus) the other bounds are not applied: what a virtual config did, it does."""
    cfg = config_from_dict({"safety": {"following_error": 0.5, "amp_status_timeout": 10.0, "saturation_cycles": 6000}})
    assert cfg.safety.following_error == 0.5 and cfg.overridden() == []
