"""Test programs: the reference a program compiles to, its file, its drive files, hold/resume/stop, progress,
the envelope check before it is armed, and the demo program in closed loop."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hild.errors import ConfigError, ProgramError, ProgramLimitError
from hild.model.envelope import Limits
from hild.model.program import check_drive, load_program, program_from_dict, read_drive
from hild.model.program_check import check_program, program_limits
from hild.model.reference import DriveTable, ProgramReference, follow, stop_reference
from hild.model.segments import MAX_NESTING
from hild.model.trajectories import Chirp, Sine, Square, filtered_waypoints, square_prefilter_floor

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEMO = CONFIGS / "programs" / "demo.toml"
RATE = 1000.0

# -- strategies -------------------------------------------------------------------------------------------------

pos = st.floats(-0.02, 0.02)
amp = st.floats(0.0005, 0.008)
freq = st.floats(0.2, 3.0)


def _cyclic_len(kind: str) -> st.SearchStrategy[dict[str, Any]]:
    if kind == "chirp":
        return st.fixed_dictionaries({}, optional={"seconds": st.floats(0.5, 1.0)})  # at most the sweep (>= 1 s)
    return st.one_of(
        st.fixed_dictionaries({"cycles": st.integers(1, 3)}), st.fixed_dictionaries({"seconds": st.floats(1.0, 3.0)})
    )


def _with(base: st.SearchStrategy[dict[str, Any]], extra: st.SearchStrategy[dict[str, Any]]) -> Any:
    return st.tuples(base, extra).map(lambda ab: {**ab[0], **ab[1]})


leaf = st.one_of(
    st.fixed_dictionaries({"type": st.just("hold"), "seconds": st.floats(0.01, 1.0)}),
    st.fixed_dictionaries(
        {"type": st.just("ramp"), "to": pos, "velocity": st.floats(0.002, 0.05)},
        optional={"acceleration": st.floats(0.1, 2.0)},
    ),
    st.fixed_dictionaries({"type": st.just("home")}, optional={"velocity": st.floats(0.002, 0.05)}),
    _with(
        st.fixed_dictionaries({"type": st.just("sine"), "amplitude": amp, "frequency": freq}, optional={"offset": pos}),
        _cyclic_len("sine"),
    ),
    _with(
        freq.flatmap(  # a prefilter that keeps the square's transient within MAX_TRANSIENT_STEPS edges
            lambda f: st.fixed_dictionaries(
                {
                    "type": st.just("square"),
                    "amplitude": amp,
                    "frequency": st.just(f),
                    "prefilter": st.floats(max(5.0, square_prefilter_floor(f)), 40.0),
                }
            )
        ),
        _cyclic_len("square"),
    ),
    _with(
        st.fixed_dictionaries(
            {
                "type": st.just("multisine"),
                "components": st.lists(st.tuples(amp, freq).map(list), min_size=1, max_size=3),
            }
        ),
        _cyclic_len("multisine"),
    ),
    _with(
        st.fixed_dictionaries(
            {"type": st.just("chirp"), "amplitude": amp, "f0": freq, "f1": freq, "sweep": st.floats(1.0, 3.0)}
        ),
        _cyclic_len("chirp"),
    ),
    st.fixed_dictionaries({"type": st.just("drive"), "file": st.just("wave.csv")}, optional={"offset": pos}),
)
segment = st.one_of(
    leaf,
    st.fixed_dictionaries(
        {"type": st.just("repeat"), "count": st.integers(1, 3), "segments": st.lists(leaf, min_size=1, max_size=3)}
    ),
)
programs = st.fixed_dictionaries(
    {
        "program": st.fixed_dictionaries(
            {"name": st.just("p"), "home": pos, "stop_velocity": st.floats(0.002, 0.05)},
            optional={"acceleration": st.floats(0.1, 2.0)},
        ),
        "segments": st.lists(segment, min_size=1, max_size=5),
    }
)


def _wave() -> Any:
    t = np.arange(0, 3.0001, 0.005)
    return check_drive(t, 0.002 * np.sin(2 * np.pi * 0.7 * t) + 0.001 * np.sin(2 * np.pi * 1.9 * t), "wave.csv")


WAVE = {"wave.csv": _wave()}


def _compile(raw: dict[str, Any], start: float = 0.0) -> ProgramReference:
    try:
        return program_from_dict(raw, "<test>", drives=WAVE).compile(start, RATE)
    except ProgramError as err:  # a repeat of the wave (which ends off its start) walks: refused, rightly
        assume("would walk the reference" not in str(err))
        raise


# -- the reference ------------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=programs, start=pos, data=st.data())
def test_random_programs_are_finite_continuous_bounded_and_their_derivatives_match(
    raw: dict[str, Any], start: float, data: st.DataObject
) -> None:
    ref = _compile(raw, start)
    assert ref.eval(0.0)[0] == pytest.approx(start, abs=1e-12)
    steps = ref.boundary_steps()
    assert len(steps) == len(ref.pieces) - 1
    for t_b, before, after, (dy, dy1, dy2, dy3) in steps:
        assert dy < 1e-12 and dy1 < 1e-12, f"step at {t_b} s from {before} to {after}: {dy}, {dy1}"
        assert dy2 < 1e-9 and dy3 < 1e-6
        # as the loop sees it: either side of the boundary
        lo, hi = ref.eval(t_b - 1e-7), ref.eval(t_b + 1e-7)
        assert abs(hi[0] - lo[0]) < 1e-7 and abs(hi[1] - lo[1]) < 1e-5
    lo_env = min(p.low for p in ref.pieces) - 1e-9
    hi_env = max(p.high for p in ref.pieces) + 1e-9
    times = data.draw(st.lists(st.floats(0.0, ref.duration), min_size=20, max_size=60))
    h = 1e-6
    # central differences need the piece to be long against the step: a ramp of a nanometre lasts 0.1 ms and
    # its derivatives change within a 1 us step by more than the tolerance (the step's error, not the
    # reference's); so the check skips pieces under 1 ms. Near a piece's end its derivatives fall to 0 as a power
    # of the distance d to it (the jerk as d^4): the step errs by about (h / d)^2 of the value, so the check
    # also keeps 50 steps from either end (a 1 um ramp's jerk 5 us before its end: 1.1 % off with h = 1 us,
    # exact to 1e-4 with h = 0.1 us)
    spans = [(s0, s0 + p.duration) for s0, p in zip(ref.starts, ref.pieces, strict=True) if p.duration >= 1e-3]
    for t in sorted(times):
        r = ref.eval(t)
        assert all(math.isfinite(x) for x in r)
        assert lo_env <= r[0] <= hi_env
        if any(a + 50 * h < t < b - 50 * h for a, b in spans):
            m, p = ref.eval(t - h), ref.eval(t + h)
            for k in range(3):
                fd = (p[k] - m[k]) / (2 * h)
                # central differences err by h^2/6 times the next derivative, or by h/2 times its jump where
                # it jumps (the 4th derivative does, at a fade's or a ramp's phase ends)
                atol = (1e-7, 1e-5, 5e-3)[k]
                assert abs(fd - r[k + 1]) <= atol + 2e-3 * max(abs(fd), abs(r[k + 1])), (t, k, fd, r[k + 1])
    assert ref.done(ref.duration) and ref.eval(ref.duration + 1.0)[1:] == (0.0, 0.0, 0.0)


def test_the_cursor_gives_the_same_reference_for_any_order_of_calls() -> None:
    ref = program_from_dict(_demo_raw(), str(DEMO)).compile(0.0, RATE)
    fresh = program_from_dict(_demo_raw(), str(DEMO)).compile(0.0, RATE)
    ts = np.linspace(0.0, ref.duration, 997)
    forward = [ref.eval(t) for t in ts]
    backward = [fresh.eval(t) for t in ts[::-1]][::-1]
    assert forward == backward


def test_a_cyclic_segment_centres_on_its_start_unless_given_an_offset_then_ramps_there_first() -> None:
    raw = {
        "program": {"name": "p"},
        "segments": [
            {"type": "ramp", "to": 0.01, "velocity": 0.02},
            {"type": "sine", "amplitude": 0.002, "frequency": 1.0, "cycles": 4},
            {"type": "sine", "amplitude": 0.002, "frequency": 1.0, "cycles": 4, "offset": -0.01},
        ],
    }
    ref = _compile(raw)
    (_, _, a1, b1), (_, _, _, b2) = ref.segment_spans()[1:]
    inside1 = [ref.eval(t)[0] for t in np.linspace(a1 + 1.0, b1 - 1.0, 400)]
    assert np.mean(inside1) == pytest.approx(0.01, abs=1e-4)
    assert max(inside1) == pytest.approx(0.012, abs=1e-5)
    assert ref.eval(b2)[0] == pytest.approx(-0.01, abs=1e-12)  # ramped to the offset, then the sine around it
    approach = [p for p in ref.pieces if p.label == "segments[2] (sine)" and p.cycles == 0]
    assert len(approach) == 1 and approach[0].velocity_bound == 0.01  # the program's stop_velocity


# -- the file -------------------------------------------------------------------------------------------------------

VALID: dict[str, dict[str, Any]] = {
    "hold": {"type": "hold", "seconds": 1.0},
    "ramp": {"type": "ramp", "to": 0.01, "velocity": 0.02},
    "sine": {"type": "sine", "amplitude": 0.005, "frequency": 1.0, "cycles": 2},
    "square": {"type": "square", "amplitude": 0.005, "frequency": 0.5, "seconds": 4.0},
    "chirp": {"type": "chirp", "amplitude": 0.002, "f0": 0.5, "f1": 2.0, "sweep": 4.0},
    "drive": {"type": "drive", "file": "wave.csv", "cutoff": 5.0},
}
#: (key, bad value, words the message must carry)
BAD: dict[str, list[tuple[str, Any, str]]] = {
    "hold": [("seconds", -1.0, "greater than 0"), ("seconds", 1e9, "less than or equal to 3600"),
             ("seconds", "1", "number")],
    "ramp": [("to", 0.7, "less than or equal to 0.5"), ("velocity", 0.0, "greater than 0"), ("to", math.nan, "finite")],
    "sine": [("frequency", -2.0, "greater than 0"), ("amplitude", math.inf, "finite"),
             ("cycles", 0, "greater than or equal to 1")],
    "square": [("prefilter", -1.0, "greater than 0"), ("frequency", True, "number")],
    "chirp": [("f1", 0.0, "greater than 0"), ("sweep", -3.0, "greater than 0")],
    "drive": [("cutoff", 500.0, "less than or equal to 200"), ("file", "", "at least 1")],
}  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(sorted(BAD)),
    pick=st.integers(0, 10),
    index=st.integers(0, 3),
    unknown=st.booleans(),
    nested=st.booleans(),
)
def test_every_invalid_key_or_value_is_refused_naming_segment_key_value_and_bound(
    kind: str, pick: int, index: int, unknown: bool, nested: bool
) -> None:
    key, value, words = BAD[kind][pick % len(BAD[kind])]
    bad = {**VALID[kind], **({"colour": 1} if unknown else {key: value})}
    good = [VALID["hold"], VALID["ramp"], VALID["sine"]]
    segs: list[Any] = [*good[:index], bad, *good[index:]]
    where = f"segments[{index}] ({kind})"
    if nested:
        segs = [VALID["hold"], {"type": "repeat", "count": 2, "segments": segs}]
        where = f"segments[1] (repeat).{where}"
    raw = {"program": {"name": "p", "stop_velocity": -1.0}, "segments": segs}
    with pytest.raises(ProgramError) as err:
        program_from_dict(raw, "<test>", drives=WAVE)
    text = str(err.value)
    assert isinstance(err.value, ConfigError) and err.value.__cause__ is not None
    assert "program: stop_velocity = -1.0: must be greater than 0 [m/s]" in text  # every problem at once
    if unknown:
        assert f"{where}: unknown key 'colour'" in text
    else:
        assert f"{where}: {key} = {value!r}: " in text and words in text, text


def test_structure_problems_are_named() -> None:
    def refused(segments: Any, program: Any = None) -> str:
        with pytest.raises(ProgramError) as err:
            program_from_dict({"program": program or {"name": "p"}, "segments": segments}, "<test>", drives=WAVE)
        return str(err.value)

    assert "segments[0]: type = 'jump': expected one of hold, ramp" in refused([{"type": "jump"}])
    assert "segments[0]: missing key 'type'" in refused([{"seconds": 1.0}])
    assert "segments[0] (sine): give cycles or seconds (exactly one)" in refused(
        [{"type": "sine", "amplitude": 0.001, "frequency": 1.0}]
    )
    assert "segments[0] (chirp): unknown key 'cycles'" in refused([{**VALID["chirp"], "cycles": 2}])
    assert "longer than the sweep" in refused([{**VALID["chirp"], "seconds": 5.0}])  # acceleration jumps past it
    assert "segments[0] (multisine): components[1] = [0.001, -1.0]" in refused(
        [{"type": "multisine", "components": [[0.001, 1.0], [0.001, -1.0]], "cycles": 1}]
    )
    assert "segments = []: List should have at least 1 item" in refused([])
    assert "program: missing key 'name'" in refused([VALID["hold"]], {"home": 0.0})
    deep: dict[str, Any] = VALID["hold"]
    for _ in range(MAX_NESTING + 1):
        deep = {"type": "repeat", "count": 2, "segments": [deep]}
    assert f"repeat blocks nested deeper than {MAX_NESTING}" in refused([deep])
    huge = {
        "type": "repeat",
        "count": 10_000,
        "segments": [{"type": "repeat", "count": 100, "segments": [VALID["hold"]]}],
    }
    with pytest.raises(ProgramError, match=r"segments\[0\] \(repeat\).*grows beyond"):
        program_from_dict({"program": {"name": "p"}, "segments": [huge]}, "<test>").compile(0.0)
    with pytest.raises(ProgramError, match=r"segments\[0\] \(sine\): blend = 0.6: fading in and out takes more"):
        program_from_dict(
            {"program": {"name": "p"}, "segments": [{**VALID["sine"], "cycles": 1, "blend": 0.6}]}, "<test>"
        ).compile(0.0)
    drive = {**VALID["drive"], "cutoff": 20.0}
    with pytest.raises(ProgramError, match=r"segments\[0\] \(drive\): cutoff = 20.0: must stay below a quarter"):
        program_from_dict({"program": {"name": "p"}, "segments": [drive]}, "<test>", WAVE).compile(0.0, 60.0)


def test_the_demo_program_loads_with_its_drive_file() -> None:
    prog = load_program(str(DEMO))
    assert prog.name == "demo" and len(prog.segments) >= 5
    kinds = [s.type for s in prog.segments]
    assert {"hold", "ramp", "sine", "drive", "repeat", "home"} <= set(kinds)
    assert kinds[-1] == "home"
    with pytest.raises(ProgramError, match="no program named 'nonesuch'"):
        load_program("nonesuch")


def test_a_program_file_that_is_not_toml_or_not_utf8_is_refused_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[program\nname = 1\n")
    with pytest.raises(ProgramError, match=r"bad\.toml: not valid TOML"):
        load_program(str(bad))
    bad.write_bytes(b"[program]\nname = '\xff'\n")
    with pytest.raises(ProgramError, match=r"bad\.toml: not UTF-8 text"):
        load_program(str(bad))


# -- drive files ----------------------------------------------------------------------------------------------


def test_drive_resampling_reproduces_a_smooth_signal_and_its_derivatives() -> None:
    f = 0.6
    w = 2 * np.pi * f
    t = np.arange(0.0, 10.0 + 1e-9, 0.01)  # 100 Hz file
    table = DriveTable(check_drive(t, 0.004 * np.sin(w * t)), RATE, cutoff=10.0)
    tau = np.linspace(1.5, 8.5, 701) + 0.00037  # off the grid, away from the filter's ends
    got = np.array([table.eval(x) for x in tau])
    exact = np.stack([0.004 * np.sin(w * tau), 0.004 * w * np.cos(w * tau), -0.004 * w**2 * np.sin(w * tau),
                      -0.004 * w**3 * np.cos(w * tau)], axis=1)  # fmt: skip
    scale = 0.004 * w ** np.arange(4)
    err = np.max(np.abs(got - exact), axis=0) / scale
    assert np.all(err < 1e-3), err  # 1.2e-4 each: the linear resample of a 100 Hz file
    # continuous across the loop-rate pieces: either side of a knot
    k = np.arange(100, 9000, 37) / RATE
    left = np.array([table.eval(x - 1e-9) for x in k])
    right = np.array([table.eval(x) for x in k])
    assert np.max(np.abs(left - right), axis=0)[:3].max() < 1e-9


def test_drive_files_csv_and_parquet_and_what_is_refused(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = np.arange(0, 2.0, 0.01)
    y = 0.001 * np.sin(t)
    csv = tmp_path / "a.csv"
    csv.write_text("t,position\n" + "".join(f"{a!r},{b!r}\n" for a, b in zip(t.tolist(), y.tolist(), strict=True)))
    pq.write_table(pa.table({"t": t, "position": y}), tmp_path / "a.parquet")
    for path in (csv, tmp_path / "a.parquet"):
        series = read_drive(path)
        assert np.array_equal(series.t, t) and np.array_equal(series.position, y)

    def refused(text: str) -> str:
        p = tmp_path / "bad.csv"
        p.write_text(text)
        with pytest.raises(ProgramError) as err:
            read_drive(p)
        return str(err.value)

    rows = "".join(f"{k * 0.01},{0.001}\n" for k in range(10))
    assert "line 1 is not the header 't,position'" in refused("time,y\n" + rows)  # its text is not echoed
    assert "t: not strictly increasing at row 5" in refused("t,position\n" + rows.replace("0.05,", "0.04,"))
    assert "position: 1 value(s) not finite, the first at row 3" in refused(
        "t,position\n" + rows.replace("0.03,0.001", "0.03,nan")
    )
    bad = rows.replace("0.02,0.001", "0.02,abc")
    assert "line 4: position (field 2) is not a number" in refused("t,position\n" + bad)
    assert "(is it in mm?)" in refused("t,position\n" + rows.replace("0.03,0.001", "0.03,3.0"))
    assert "a drive needs at least 8" in refused("t,position\n0,0\n0.1,0\n")
    with pytest.raises(ProgramError, match="no such drive file"):
        read_drive(tmp_path / "none.csv")
    raw = {"program": {"name": "p"}, "segments": [{"type": "drive", "file": "none.csv"}]}
    with pytest.raises(ProgramError, match=r"drive file 'none\.csv': .*no such drive file"):
        program_from_dict(raw, str(tmp_path / "p.toml"))


# -- hold, resume, stop -------------------------------------------------------------------------------------------


def _sine_program() -> ProgramReference:
    raw = {
        "program": {"name": "p", "home": -0.004, "stop_velocity": 0.01, "acceleration": 0.5},
        "segments": [
            {"type": "ramp", "to": 0.005, "velocity": 0.02},
            {"type": "sine", "amplitude": 0.006, "frequency": 1.2, "cycles": 8},
            {"type": "hold", "seconds": 1.0},
        ],
    }
    return _compile(raw)


def _close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-9) -> bool:
    return all(abs(x - y) <= tol * (1.0 + abs(y)) for x, y in zip(a, b, strict=True))


@settings(max_examples=30, deadline=None)
@given(t_hold=st.floats(0.0, 9.0), pause=st.floats(0.0, 2.0))
def test_hold_and_resume_are_bumpless_and_resume_where_the_program_was(t_hold: float, pause: float) -> None:
    ref = _sine_program()
    held = ref.hold_at(t_hold)
    assert held.hold_at(t_hold + 0.5) is held  # holding twice changes nothing
    assert _close(held.eval(t_hold), ref.eval(t_hold)) and _close(held.eval(t_hold - 1e-3), ref.eval(t_hold - 1e-3))
    brake = held.warps[-1].length
    frozen = held.eval(t_hold + brake * (1 + 1e-12) + 1e-9)
    assert frozen[1:] == (0.0, 0.0, 0.0) and held.eval(t_hold + brake + pause + 5.0) == frozen
    assert held.progress(t_hold + brake).held and not held.done(t_hold + 100.0)
    # the brake keeps to the program's path: within the positions the program reaches over it (sampled: a sample
    # may miss the path's extreme by at most its largest acceleration times a spacing squared over 8)
    xs = np.linspace(t_hold, t_hold + brake, 200)
    samples = [ref.eval(x) for x in xs]
    path = [r[0] for r in samples]
    tol = 1e-9 + max(abs(r[2]) for r in samples) * (xs[1] - xs[0]) ** 2 / 8.0
    assert min(path) - tol <= frozen[0] <= max(path) + tol
    t_res = t_hold + brake + pause
    going = held.resume(t_res)
    assert going.resume(t_res + 0.1) is going
    assert _close(going.eval(t_res), frozen)
    lag = t_res + brake - (t_hold + brake)  # program time lost: the pause, plus half a brake each way
    for x in np.linspace(t_res + brake, t_res + brake + 2.0, 13):
        assert _close(going.eval(x), ref.eval(x - lag), 1e-9)
    for edge in (t_hold + brake, t_res, t_res + brake):  # continuous where the warp changes
        a, b = going.eval(edge - 1e-7), going.eval(edge + 1e-7)
        assert abs(a[0] - b[0]) < 1e-8 and abs(a[1] - b[1]) < 1e-6
    assert going.progress(t_res + 3 * brake).seconds_left == pytest.approx(
        ref.progress(t_res + 3 * brake - lag).seconds_left, abs=1e-9
    )


@settings(max_examples=30, deadline=None)
@given(t_stop=st.floats(0.0, 11.0), held_first=st.booleans())
def test_stop_brakes_bumplessly_and_ramps_home_within_its_bounds(t_stop: float, held_first: bool) -> None:
    ref = _sine_program()
    if held_first:
        ref = ref.hold_at(max(0.0, t_stop - 0.3))
    stop = ref.stop_to_home(t_stop)
    assert _close(stop.eval(t_stop), ref.eval(t_stop), 1e-12)
    for dt in (1e-6, 1e-4):
        a, b = ref.eval(t_stop - dt), stop.eval(t_stop + dt)
        assert abs(a[0] - b[0]) < 3e-6 * dt / 1e-6 and abs(a[1] - b[1]) < 1e-3
    ts = np.linspace(t_stop, t_stop + stop.duration - t_stop + 0.5, 3000)
    rows = np.array([stop.eval(x) for x in ts])
    assert np.isfinite(rows).all()
    brake_end = stop.starts[1] if len(stop.starts) > 1 else ts[-1]
    after = ts >= brake_end
    assert np.max(np.abs(rows[after, 1])) <= ref.stop_velocity * (1 + 1e-9)
    # the brake is the program's own, along its path: its acceleration plus the program's
    program_peak = max(abs(ref.eval(x)[2]) for x in np.linspace(0.0, ref.duration, 4000))
    assert np.max(np.abs(rows[:, 2])) <= ref.acceleration * (1 + 1e-6) + program_peak
    end = stop.eval(stop.duration + 1.0)
    assert end == (ref.home, 0.0, 0.0, 0.0) and stop.done(stop.duration)
    p = stop.progress(t_stop + 1e-3)
    assert p.index == p.count == 3 and p.name == "stop to home"


@pytest.mark.parametrize(
    "traj",
    [
        Square(0.01, 0.5, 20.0),
        Chirp(0.005, 0.5, 3.0, 4.0),
        filtered_waypoints([(0.0, 0.0), (0.5, 0.01), (1.5, -0.005), (2.5, 0.0)], 20.0),
    ],
    ids=["square", "chirp", "waypoints"],
)
def test_a_hold_of_a_followed_trajectory_brakes_within_the_acceleration_bound(traj: Any) -> None:
    # A config's or a scenario's trajectory followed as a program (reference.follow): its hold brakes program time
    # over a length timed by the trajectory's velocity. It was timed by the velocity at t = 0, which is 0 for a
    # square or waypoints that start from rest (and a chirp's lowest): the shortest brake, 0.05 s, whatever the
    # speed, and a hold during an edge decelerated at several times the bound.
    ref = follow(traj, name="t", home=0.0, stop_velocity=0.01, acceleration=0.5)
    own = max(abs(traj.eval(x)[2]) for x in np.arange(0.0, 6.0, 1e-3))
    for t_hold in np.arange(0.0, 4.0, 0.05):
        held = ref.hold_at(float(t_hold))
        brake = held.warps[-1].length
        acc = max(abs(held.eval(x)[2]) for x in np.linspace(t_hold, t_hold + brake, 400))
        assert acc <= ref.acceleration * (1 + 1e-6) + own, (t_hold, brake, acc, own)


@settings(max_examples=40, deadline=None)
@given(
    y=st.floats(-0.02, 0.02),
    v=st.floats(-0.05, 0.05),
    a=st.floats(-0.4, 0.4),
    j=st.floats(-20.0, 20.0),
    home=st.floats(-0.02, 0.02),
)
def test_a_stop_from_any_reference_state_is_continuous_to_the_jerk_and_ends_home(
    y: float, v: float, a: float, j: float, home: float
) -> None:
    state = (y, v, a, j)
    stop = stop_reference(2.0, state, home=home, stop_velocity=0.01, acceleration=0.5)
    assert _close(stop.eval(2.0), state, 1e-12)
    brake = stop.pieces[0]
    for x in np.linspace(0.0, brake.duration, 50):  # derivatives consistent with finite differences
        h = 1e-6
        m, r, p = brake.eval(max(0.0, x - h)), brake.eval(x), brake.eval(min(brake.duration, x + h))
        span = min(brake.duration, x + h) - max(0.0, x - h)
        for k in range(3):
            assert abs((p[k] - m[k]) / span - r[k + 1]) < 1e-4 * (1 + abs(r[k + 1])) + 5e-3 * (k == 2)
    assert brake.eval(brake.duration)[1:] == (0.0, 0.0, 0.0)
    peak = max(abs(brake.eval(x)[2]) for x in np.linspace(0.0, brake.duration, 400))
    assert peak <= max(abs(a), 0.5) + 0.067 * abs(j) * brake.duration + 0.5
    assert stop.eval(stop.duration + 1.0) == (home, 0.0, 0.0, 0.0)
    for x in np.linspace(stop.starts[-2] if len(stop.pieces) > 2 else 2.0, stop.duration, 50):
        assert abs(stop.eval(x)[1]) <= 0.01 * (1 + 1e-9) or len(stop.pieces) == 2
    with pytest.raises(ValueError, match="not finite"):
        stop_reference(0.0, (0.0, math.nan, 0.0, 0.0), home=0.0, stop_velocity=0.01, acceleration=0.5)


def test_start_after_stop_is_bumpless() -> None:
    ref = _sine_program()
    stop = ref.stop_to_home(4.0)
    rest = stop.eval(stop.duration)
    again = _sine_program_from(rest[0])
    assert again.eval(0.0) == rest


def _sine_program_from(y0: float) -> ProgramReference:
    raw = {"program": {"name": "p"}, "segments": [{"type": "sine", "amplitude": 0.003, "frequency": 1.0, "cycles": 2}]}
    return _compile(raw, y0)


# -- progress -------------------------------------------------------------------------------------------------------


def _demo_raw() -> dict[str, Any]:
    import tomllib

    return tomllib.loads(DEMO.read_text())


def test_progress_counts_segments_cycles_and_time_left() -> None:
    ref = load_program(str(DEMO)).compile(0.0, RATE)
    spans = ref.segment_spans()
    assert [s[0] for s in spans] == list(range(len(spans))) and len(spans) == ref.count
    sine = next(s for s in spans if "sine" in s[1])
    a, b = sine[2], sine[3]
    seen = [ref.progress(a + k + 0.5) for k in range(5)]
    assert [p.cycles_done for p in seen] == [0, 1, 2, 3, 4] and all(p.cycles == 5 for p in seen)
    assert all(p.index == sine[0] and p.count == len(spans) and p.name == "segments[2] (sine)" for p in seen)
    assert ref.progress(b - 1e-6).cycles_done == 4 and ref.progress(b + 1e-6).index == sine[0] + 1
    left = [ref.progress(t).seconds_left for t in np.linspace(0, ref.duration, 50)]
    assert left[0] == pytest.approx(ref.duration) and all(x > y for x, y in itertools.pairwise(left[:-1]))
    end = ref.progress(ref.duration + 1.0)
    assert end.done and end.seconds_left == 0.0 and end.index == len(spans) - 1
    rep = next(s for s in spans if "repeat" in s[1])
    assert ref.progress(0.5 * (rep[2] + rep[3])).name.startswith("segments[4] (repeat).segments[")
    assert ref.progress(1.0).as_dict()["segment"] == 2


# -- the envelope check -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig_limits(realistic: Any) -> Limits:
    from hild.daemon.config import load_config

    cfg = load_config(str(CONFIGS / "sim.toml"))
    return program_limits(cfg.safety, realistic.nominal, cfg.source)


def test_the_demo_program_fits_the_sim_configs_safety_envelope(realistic: Any, rig_limits: Limits) -> None:
    ref = load_program(str(DEMO)).compile(0.0, RATE)
    checks = check_program(ref, rig_limits, realistic.nominal, RATE)
    assert len(checks) == len(ref.pieces)
    assert max(c.velocity for c in checks) > 0.02 and max(c.command for c in checks) < rig_limits.command_max


def test_a_program_outside_the_envelope_is_refused_naming_segment_and_limit(realistic: Any, rig_limits: Limits) -> None:
    raw = {
        "program": {"name": "big", "home": 0.049, "stop_velocity": 1.0},
        "segments": [
            {"type": "hold", "seconds": 0.5},
            {"type": "sine", "amplitude": 0.049, "frequency": 0.5, "cycles": 1},
            {"type": "ramp", "to": 0.04, "velocity": 1.9, "acceleration": 50.0},
        ],
    }
    ref = _compile(raw)
    with pytest.raises(ProgramLimitError) as err:
        check_program(ref, rig_limits, realistic.nominal, RATE)
    text = str(err.value)
    assert "program 'big' leaves the limits" in text
    assert "segments[1] (sine)" in text and "is above safety.position_max of" in text
    assert "(safety.command_limit of" in text and "safety.command_rate_limit of" in text
    assert "segments[2] (ramp)" in text and "exceeds what the plant can do" in text and "m/s^2" in text
    plant = r"exceeds what the plant can do, 0\.614 m/s \(the no-load flow at P_s = 10 MPa"
    assert re.search(r"segments\[2\] \(ramp\).*: velocity 0\.9\d+ m/s x margin 1.5 " + plant, text)
    assert "program.stop_velocity = 1 m/s" in text and "program.home = +49.00 mm is outside" in text
    assert "segments[0] (hold)" not in text


# -- the demo program in closed loop ------------------------------------------------------------------------------


def test_the_demo_program_in_closed_loop_with_eso_bsmc_ends_home(realistic: Any, tuned: Any) -> None:
    from hild.model.simulate import build_controller, closed_loop

    ref = load_program(str(DEMO)).compile(realistic.initial_position, RATE)
    assert all(max(s[3][:2]) == 0.0 for s in ref.boundary_steps())
    ctrl = build_controller("eso-bsmc", tuned, realistic, RATE)
    res = closed_loop(realistic, ref, ctrl, seed=1, duration=ref.duration + 1.0, record=True)
    assert res.trajectory == "program" and res.traces is not None
    tr = res.traces
    err = np.abs(tr.y - tr.yd) * 1e3
    for idx, label, a, b in ref.segment_spans():
        m = (tr.t >= a) & (tr.t < b)
        assert np.mean(err[m]) < 0.05 and np.max(err[m]) < 0.5, (idx, label, np.mean(err[m]), np.max(err[m]))
    home = load_program(str(DEMO)).header.home
    assert abs(tr.y[-1] - home) < 1e-4 and abs(np.mean(tr.y[-200:]) - home) < 1e-4


def test_sine_segment_is_the_trajectory_class_inside_its_fade() -> None:
    raw = {"program": {"name": "p"}, "segments": [{"type": "sine", "amplitude": 0.004, "frequency": 2.0, "cycles": 6}]}
    ref = _compile(raw, 0.01)
    sine = Sine(0.004, 2.0, 0.01)
    for t in np.linspace(0.6, 2.4, 19):
        assert _close(ref.eval(t), sine.eval(t), 1e-12)
