"""The config models: each key declared once, every invalid value refused naming its key, safety not optional."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import annotated_types
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from drivers.can_config import CanConfig
from drivers.errors import DriverConfigError
from hild.cli import main
from hild.daemon.config import MAX_CYCLES, RIG_LIMITS, ConfigFile, load_config, read_file
from hild.errors import ConfigError, ScenarioError
from hild.model.controllers import REGISTRY
from hild.model.gains import gains_from_dict, gains_to_toml, load_gains
from hild.model.scenario import load_scenario, scenario_from_dict
from hild.tables import load_toml

SECTIONS: dict[str, type[BaseModel]] = {
    name: fld.annotation for name, fld in ConfigFile.model_fields.items() if isinstance(fld.annotation, type)
}


def _bounds(fld: FieldInfo) -> tuple[float | None, float | None]:
    lo = hi = None
    for m in fld.metadata:
        if isinstance(m, annotated_types.Ge | annotated_types.Gt):
            lo = getattr(m, "ge", getattr(m, "gt", None))
        if isinstance(m, annotated_types.Le | annotated_types.Lt):
            hi = getattr(m, "le", getattr(m, "lt", None))
    return lo, hi


NUMERIC = [
    (section, key, fld)
    for section, model in SECTIONS.items()
    for key, fld in model.model_fields.items()
    if fld.annotation in (int, float)
]


@st.composite
def invalid_value(draw: st.DrawFn) -> tuple[str, str, Any]:
    section, key, fld = draw(st.sampled_from(NUMERIC))
    lo, hi = _bounds(fld)
    options = [st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.text(max_size=5), st.booleans()]
    if fld.annotation is int:
        options.append(st.floats(allow_nan=False, allow_infinity=False))
    if hi is not None:
        options.append(st.integers(min_value=int(hi) + 1, max_value=int(hi) * 1000 + 10**12))
    if lo is not None:
        options.append(st.integers(max_value=math.ceil(lo) - 1, min_value=-(10**12)))
    return section, key, draw(st.one_of(options))


@settings(max_examples=300, deadline=None)
@given(invalid_value())
def test_every_generated_invalid_value_is_refused_naming_its_key(case: tuple[str, str, Any]) -> None:
    section, key, value = case
    with pytest.raises(ConfigError) as exc:
        read_file({section: {key: value}}, "c.toml")
    assert f"{section}.{key} = {value!r}" in str(exc.value)
    assert "pydantic" not in str(exc.value) and "errors.pydantic.dev" not in str(exc.value)


def test_every_count_and_window_has_an_upper_bound_and_every_float_is_finite() -> None:
    for section, key, fld in NUMERIC:
        lo, hi = _bounds(fld)
        assert hi is not None and hi <= max(MAX_CYCLES, 40e6), f"{section}.{key} has no sane upper bound"
        assert lo is not None, f"{section}.{key} has no lower bound"


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ({"safety": {"following_error_cycles": 10**9}}, "safety.following_error_cycles = 1000000000: out of range"),
        ({"safety": {"saturation_cycles": 10**9}}, "safety.saturation_cycles = 1000000000: out of range"),
        ({"safety": {"e2e_window": 2 * 10**9}}, "safety.e2e_window = 2000000000: out of range"),
        ({"safety": {"e2e_errors": 20, "e2e_window": 10}}, "safety.e2e_errors = 20 can never trip"),
        ({"can": {"max_frames_per_read": 10_001}}, r"can.max_frames_per_read = 10001: out of range"),
        ({"loop": {"duration": math.inf}}, "loop.duration = inf: out of range"),
        ({"reference": {"autostart": 1}}, "reference.autostart = 1: expected boolean"),
        ({"rig": {"name": 5}}, "rig.name = 5: expected string"),
    ],
)
def test_unsafe_values_are_refused(table: dict[str, Any], named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace("[", r"\[")):
        read_file(table)


def test_every_problem_is_listed_at_once() -> None:
    with pytest.raises(ConfigError) as exc:
        read_file({"loop": {"rate": 5.0, "wiat": "x"}, "safety": {"stale_cycles": 0}, "can": {"bitrate": 3}}, "c")
    text = str(exc.value)
    for part in ("loop.rate = 5.0", "unknown key 'loop.wiat'", "safety.stale_cycles = 0", "can.bitrate = 3"):
        assert part in text


def test_each_default_lives_in_the_model() -> None:
    # An empty section loads to the model's declared defaults, for every section, and an empty file to them all.
    empty = read_file({})
    for name, model in SECTIONS.items():
        declared = {k: f.get_default(call_default_factory=True) for k, f in model.model_fields.items()}
        assert getattr(empty, name).model_dump() == declared == read_file({name: {}}).model_dump()[name]
    # The daemon's [can] is the driver's own config: the same defaults whichever way it is made.
    assert empty.can == CanConfig()
    with pytest.raises(DriverConfigError, match="max_frames_per_read = 10001"):
        CanConfig(max_frames_per_read=10_001)


def test_an_empty_config_stays_off_real_buses_and_a_rig_config_names_its_limits(tmp_path: Path) -> None:
    f = tmp_path / "empty.toml"
    f.write_text("")
    assert load_config(f).can.interface == "virtual"
    rig = tmp_path / "rig.toml"
    rig.write_text("[can]\ninterface = 'socketcan'\nchannel = 'can0'\n[safety]\nposition_min = -0.04\n")
    with pytest.raises(ConfigError, match=r"needs the rig's own limits: missing safety\.position_max") as exc:
        load_config(rig)
    assert all(f"safety.{k}" in str(exc.value) for k in RIG_LIMITS if k != "position_min")


def test_non_utf8_toml_is_a_clear_error_in_every_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[rig]\ndescription = 'caf\xe9'\n")
    with pytest.raises(ConfigError, match=r"latin1.toml: not UTF-8 text \(byte 0xe9 on line 2\)"):
        load_toml(bad)
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(str(bad))
    assert main(["check-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not UTF-8" in err and "Traceback" not in err
    from hild.cli.emulator import main as sim_main

    assert sim_main(["--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not UTF-8" in err and "Traceback" not in err


def test_gains_are_written_by_a_toml_library_whatever_the_name() -> None:
    gs = load_gains("tuned")
    name = 'rig "A" \\ it\'s\nnew'
    text = gains_to_toml(gs, name)
    raw = tomllib.loads(text)
    assert raw["description"] == name
    back = gains_from_dict(raw, "back")
    assert back.gains == gs.gains


GAINS_FIELDS = [
    (e.section, key, fld) for e in REGISTRY.values() for key, fld in e.gains.model_fields.items()
]


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(GAINS_FIELDS), st.sampled_from([math.nan, math.inf, -1.0, "fast", True]))
def test_every_invalid_gain_is_refused_naming_its_section_and_key(case: tuple[str, str, FieldInfo], bad: Any) -> None:
    section, key, fld = case
    raw = tomllib.loads(gains_to_toml(load_gains("tuned")))
    lo, _ = _bounds(fld)
    if bad == -1.0 and lo is not None and lo < -1.0:
        return  # -1 is allowed for this key
    raw[section][key] = bad
    with pytest.raises(ConfigError, match=rf"{section}\.{key} = {re.escape(repr(bad))}: "):
        gains_from_dict(raw, "g")


SCENARIO_CASES = [
    ({"nominal": {"m": math.inf}}, "nominal.m = inf: out of range"),
    ({"truth": {"scale": {"B": math.nan}}}, "truth.scale.B = nan: out of range"),
    ({"trajectories": {"w": {"type": "waypoints", "points": [[0.0, 0.0], [1.0, math.nan]]}}},
     r"trajectories.w.points[1][1] = nan: out of range, expected [time s, position m]"),
    ({"trajectories": {"c": {"type": "chirp", "f1": math.inf}}}, "trajectories.c.f1 = inf: out of range"),
    ({"load": {"steps": [[0.5, math.nan]]}}, "load.steps[0][1] = nan: out of range"),
    ({"scenario": {"name": "x", "seeds": list(range(2000))}}, "scenario.seeds = [0, 1,"),
    ({"faults": [{"kind": "offset", "target": "position", "value": math.inf}]}, "faults[0].value = inf: out of range"),
    ({"emulator": {"watchdog": math.nan}}, "emulator.watchdog = nan: out of range"),
]  # fmt: skip


@pytest.mark.parametrize(("extra", "named"), SCENARIO_CASES)
def test_scenario_files_are_checked_whole_at_load(extra: dict[str, Any], named: str) -> None:
    raw: dict[str, Any] = {"scenario": {"name": "x"}, **extra}
    with pytest.raises(ScenarioError, match=re.escape(named)):
        scenario_from_dict(raw, "s.toml")


def test_a_huge_wrong_value_is_named_not_echoed(tmp_path: Path) -> None:
    """A 100,000-item list where a number belongs: the message names the key and the value's size, in one short
    line, instead of repeating half a megabyte of the file."""
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nrate = [" + ", ".join(["1000"] * 100_000) + "]\n")
    with pytest.raises(ConfigError, match=r"loop.rate = \[1000, 1000, .*\.\.\. \(\d+ characters\): expected") as err:
        load_config(f)
    assert len(str(err.value)) < 1000
