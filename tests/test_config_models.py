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
from hild.daemon.config import MAX_CYCLES, RIG_LIMITS, ConfigFile, DetectorConfig, SafetyConfig, load_config, read_file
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
    ({"trajectories": {"w": {"type": "waypoints", "points": [[0.0, 0.0], [0.5, 1e300]]}}},
     "trajectories.w: points[1] = [0.5, 1e+300]: expected [time s, position m in [-0.5, 0.5]]"),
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


def test_an_integer_too_large_to_print_is_named_by_its_size(tmp_path: Path) -> None:
    """0x followed by 5000 digits is a 20,000-bit integer that tomllib reads, whose decimal repr Python refuses
    (more than 4300 digits): the message names the key, the value's size and the bound instead of ending in a
    ValueError while it is written."""
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nrate = 0x" + "f" * 5000 + "\n[safety]\ne2e_window = [0x" + "f" * 5000 + "]\n")
    with pytest.raises(ConfigError) as err:
        load_config(f)
    text = str(err.value)
    assert "loop.rate = an integer of 20000 bits: expected number in [100, 10000] [Hz]" in text, text
    assert "safety.e2e_window = [an integer of 20000 bits]: expected integer in [1, 1000000] [cycles]" in text, text
    assert len(text) < 1000


# --- [[detectors]]: the hostile corpus -------------------------------------------------------------------------

GOOD_DETECTOR: dict[str, Any] = {"name": "runaway", "signal": "velocity", "lower": -0.2, "upper": 0.2,
                                 "action": "interlock", "latched": True, "persistence": 3}  # fmt: skip


def _det(**changes: Any) -> dict[str, Any]:
    d = {**GOOD_DETECTOR, **changes}
    return {k: v for k, v in d.items() if v is not DROP}


DROP = object()


@pytest.mark.parametrize(
    ("detectors", "named"),
    [
        # unknown signal, action, key; the force channel that does not exist yet
        ([_det(signal="speed")], "detectors[0] 'runaway'.signal = 'speed': expected string one of 'position'"),
        ([_det(action="explode")], "detectors[0] 'runaway'.action = 'explode': expected string one of 'indicate'"),
        ([_det(upperr=1.0)], "unknown key 'detectors[0] 'runaway'.upperr'"),
        ([_det(signal="force", lower=-1e3, upper=1e3)], "detectors[0] 'runaway': signal = 'force' is not measured yet"),
        # bounds: none, crossed, equal, non-finite, wrong types, out of every range
        ([_det(lower=DROP, upper=DROP)], "detectors[0] 'runaway': names neither lower nor upper"),
        ([_det(lower=0.1, upper=0.05)], "detectors[0] 'runaway': lower = 0.1 must be below upper = 0.05"),
        ([_det(lower=0.1, upper=0.1)], "detectors[0] 'runaway': lower = 0.1 must be below upper = 0.1"),
        ([_det(upper=math.nan)], "detectors[0] 'runaway'.upper = nan: out of range, expected number in [-1e+09, 1e+"),
        ([_det(lower=-math.inf)], "detectors[0] 'runaway'.lower = -inf: out of range"),
        ([_det(upper=1e300)], "detectors[0] 'runaway'.upper = 1e+300: out of range"),
        ([_det(upper="0.2")], "detectors[0] 'runaway'.upper = '0.2': expected number"),
        ([_det(upper=True)], "detectors[0] 'runaway'.upper = True: expected number"),
        ([_det(upper=[0.2])], "detectors[0] 'runaway'.upper = [0.2]: expected number"),
        ([_det(upper={"v": 0.2})], "detectors[0] 'runaway'.upper = {'v': 0.2}: expected number"),
        ([_det(latched="yes")], "detectors[0] 'runaway'.latched = 'yes': expected boolean"),
        ([_det(latched=1)], "detectors[0] 'runaway'.latched = 1: expected boolean"),
        # persistence: 1..MAX_CYCLES, an integer
        ([_det(persistence=0)], "detectors[0] 'runaway'.persistence = 0: out of range, expected integer in [1, 600000"),
        ([_det(persistence=10**12)], "detectors[0] 'runaway'.persistence = 1000000000000: out of range"),
        ([_det(persistence=2.5)], "detectors[0] 'runaway'.persistence = 2.5: expected integer"),
        # hysteresis: only unlatched, leaving a band, never negative
        ([_det(hysteresis=0.01)], "detectors[0] 'runaway': hysteresis = 0.01 with latched = true"),
        ([_det(latched=False, hysteresis=0.2)], "detectors[0] 'runaway': hysteresis = 0.2 m/s leaves no band"),
        ([_det(latched=False, hysteresis=-0.01)], "detectors[0] 'runaway'.hysteresis = -0.01: out of range"),
        # names: missing, garbage, too long, twice
        ([_det(name=DROP)], "missing key 'detectors[0].name'"),
        ([_det(name="a b")], "detectors[0].name = 'a b': a detector's name is 1..64 of A-Z a-z 0-9 _ -"),
        ([_det(name="")], "detectors[0].name = '': a detector's name is 1..64"),
        ([_det(name="x" * 65)], "detectors[0].name = 'xxxxx"),
        ([_det(name=7)], "detectors[0].name = 7: expected string"),
        ([_det(name="__import__('os').system('true')")], "detectors[0].name = \"__import__('os').system('true')\""),
        (
            [_det(), _det(signal="position", lower=-0.04, upper=0.04)],
            "detectors[1] 'runaway': name = 'runaway' is taken by detectors[0] 'runaway': names are unique",
        ),
        # the list itself: not a list, nested, not tables, too long
        ("runaway", "detectors = 'runaway': expected array of table (at most 64 items)"),
        ({"name": "runaway"}, "detectors = {'name': 'runaway'}: expected array of table (at most 64 items)"),
        ([[_det()]], "detectors[0] = [{'name': 'runaway'"),
        ([5], "detectors[0] = 5: expected a [[detectors]] table"),
        ([_det(name=f"d{i}") for i in range(65)], "expected array of table (at most 64 items)"),
        ([{**_det(), "nested": {"deeper": [[[{}]]]}}], "unknown key 'detectors[0] 'runaway'.nested'"),
    ],
)
def test_detectors_refused_name_the_detector_key_value_and_limit(detectors: Any, named: str) -> None:
    with pytest.raises(ConfigError) as exc:
        read_file({"detectors": detectors}, "c.toml")
    text = str(exc.value)
    assert named in text, text
    assert "pydantic" not in text and "Traceback" not in text and len(text) < 2000


@pytest.mark.parametrize(
    ("detector", "named"),
    [
        ({"signal": "position", "upper": 0.06}, "upper = 0.06 m: outside -0.05..0.05 m of signal 'position' "
         "(safety.position_min..position_max: the fixed POSITION_LIMIT trip (interlock) acts there first)"),
        ({"signal": "position", "lower": -0.051}, "lower = -0.051 m: outside -0.05..0.05 m"),
        ({"signal": "load_pressure", "upper": 9.9e6}, "upper = 9.9e+06 Pa: outside -9.8e+06..9.8e+06 Pa"),
        ({"signal": "p1", "lower": -1.0}, "lower = -1 Pa: outside 0..9.8e+06 Pa of signal 'p1'"),
        ({"signal": "p2", "upper": 1e7}, "upper = 1e+07 Pa: outside 0..9.8e+06 Pa of signal 'p2'"),
        ({"signal": "following_error", "upper": 0.2}, "upper = 0.2 m: outside -0.1..0.1 m of signal 'following_error'"),
        ({"signal": "command", "lower": -10.5}, "lower = -10.5 V: outside -10..10 V of signal 'command'"),
        ({"signal": "position", "upper": 0.04, "latched": False, "hysteresis": 0.1},
         "hysteresis = 0.1 m: upper = 0.04 m would clear only at -0.06 m, outside -0.05..0.05 m"),
    ],
)
def test_a_detector_beyond_its_range_is_refused_and_the_fixed_trips_stay(detector: dict[str, Any], named: str) -> None:
    """A bound past [safety] (or what the signal can reach) is a detector that never acts: refused, naming the
    range and why. The fixed trips of [safety] are not keys of a detector: they stay as the last line."""
    d = {"name": "edge", "action": "indicate", **detector}
    with pytest.raises(ConfigError, match="detectors\\[0\\] 'edge': " + re.escape(named)):
        read_file({"detectors": [d]}, "c.toml")
    bound = {"upper": 0.0} if "upper" in d else {"lower": 0.0}
    inside = read_file({"detectors": [{**d, "hysteresis": 0.0, **bound}]})
    assert inside.safety == read_file({}).safety  # a detector changes nothing of [safety]
    assert not set(DetectorConfig.model_fields) & set(SafetyConfig.model_fields)


def test_a_velocity_detector_is_checked_against_the_models_capability(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[[detectors]]\nname = 'fast'\nsignal = 'velocity'\nupper = 50.0\naction = 'stop'\n")
    with pytest.raises(ConfigError, match=r"detectors\[0\] 'fast': upper = 50 m/s: outside -\S+\.\.\S+ m/s of signal "
                       r"'velocity' \(\+-the fastest plausible velocity"):  # fmt: skip
        load_config(cfg)
    cfg.write_text(
        "[[detectors]]\nname = 'runaway'\nsignal = 'velocity'\nlower = -0.2\nupper = 0.2\naction = 'interlock'\n"
        "persistence = 3\n\n[[detectors]]\nname = 'soft-limit'\nsignal = 'position'\nupper = 0.04\naction = 'hold'\n"
        "latched = false\nhysteresis = 0.002\n"
    )
    loaded = load_config(cfg)
    assert [d.name for d in loaded.detectors] == ["runaway", "soft-limit"]
    assert loaded.detectors[0].persistence == 3 and loaded.detectors[1].lower is None
    assert load_config(tmp_path / "c.toml").detectors == loaded.detectors


def test_a_refused_detector_exits_2_in_one_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[[detectors]]\nname = 'x'\nsignal = 'position'\nupper = nan\naction = 'stop'\n")
    assert main(["check-config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "detectors[0] 'x'.upper = nan: out of range" in err and "Traceback" not in err


@settings(max_examples=200, deadline=None)
@given(
    key=st.sampled_from(["lower", "upper", "persistence", "hysteresis", "latched", "signal", "action", "name"]),
    value=st.one_of(
        st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.floats(min_value=1e10, max_value=1e308),
        st.integers(min_value=10**10, max_value=10**30), st.text(max_size=8), st.booleans(), st.none(),
        st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    ),
)
def test_garbage_in_any_detector_key_is_refused_naming_it(key: str, value: Any) -> None:
    d = {**GOOD_DETECTOR, "latched": False, key: value}
    try:
        f = read_file({"detectors": [d]}, "c.toml")
    except ConfigError as err:
        text = str(err)
        assert "detectors[0]" in text and "pydantic" not in text
        assert key in text or "runaway" in text or "detector's name" in text
        return
    # what passed is a detector a bank can run: a known signal and action, finite bounds in range
    (got,) = f.detectors
    assert got.signal != "force" and math.isfinite(got.hysteresis)
    assert all(b is None or math.isfinite(b) for b in (got.lower, got.upper))


def test_the_commented_detectors_of_the_shipped_rig_config_pass_its_checks_and_change_nothing(tmp_path: Path) -> None:
    shipped = Path(__file__).resolve().parents[1] / "configs" / "rig.toml"
    text = shipped.read_text()
    assert load_config(shipped).detectors == ()  # commented: today's behaviour
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("# [[detectors]]"))
    example = "\n".join(line.removeprefix("# ").removeprefix("#") for line in lines[start:])
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text.replace(text[text.index("# [[detectors]]") :], example))
    loaded = load_config(cfg)
    assert [(d.name, d.action) for d in loaded.detectors] == [("soft-stroke", "stop"), ("runaway", "interlock")]
    assert loaded.safety == load_config(shipped).safety
