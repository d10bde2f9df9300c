"""A control law added by another installed package, through the ``hild.controllers`` entry point.

The law lives in a module of its own, registered by a ``*.dist-info/entry_points.txt`` on the path, as pip
would install it; nothing of hild is edited. It declares its gains model with defaults, its search space (one
log-scaled gain, one linear) and the gains a commissioning experiment scales. A fresh interpreter then finds it
in the registry, runs it in ``hild simulate`` on its default gains (the shipped gains files have no section
for it and still load), tunes it from its declared search space, and writes its section beside the others.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any, ClassVar

import pytest
from pydantic import Field

from hild.errors import ConfigError, GainsError
from hild.model import controllers
from hild.model.controllers import Controller, Registry, Search
from hild.model.gains import gains_from_dict
from hild.model.ops import FLOAT, Ops
from hild.tables import Section

LAW = '''
"""A P controller with velocity feed-forward: another lab's law."""

from pydantic import Field

from hild.model.controllers import Controller, Search, Signal
from hild.model.ops import FLOAT
from hild.tables import Section


class PGains(Section):
    kp: float = Field(500.0, gt=0.0, description="V/m")
    kv: float = Field(0.0, ge=0.0, description="V/(m/s), velocity feed-forward")
    u_max: float = Field(10.0, gt=0.0, description="V")


class P(Controller):
    name = "p-law"
    Gains = PGains
    SEARCH = (Search("kp", 50.0, 5000.0), Search("kv", 0.0, 50.0, log=False))
    SCALE = ("kp",)
    SIGNALS = (Signal("p_term", "V", "proportional term"),)

    def __init__(self, gains, nominal, ts, ops=FLOAT):
        super().__init__(nominal, ts, gains.u_max, ops)
        self.kp, self.kv = gains.kp, gains.kv
        self.reset()

    def reset(self, y0=0.0, p_l0=0.0):
        self.p_term = 0.0 * y0

    def step(self, y, p_l, yd, yd1, yd2, yd3):
        self.p_term = self.kp * (yd - y)
        return self.ops.clip(self.p_term + self.kv * yd1, -self.u_max, self.u_max)
'''

CHECK = '''
import json, logging, sys
from pathlib import Path

from hild.cli import main
from hild.commission.experiment import safe_controller
from hild.commission.tune import Tuner, TuneSpec
from hild.commission.tune_check import monte_carlo_plants
from hild.model import controllers
from hild.model.gains import load_gains
from hild.model.scenario import load_scenario

out = Path(sys.argv[1])
result = {}
entry = controllers.REGISTRY["p-law"]
result["names"] = list(controllers.NAMES)
result["entry"] = [entry.cls.__module__, entry.section, [p.name for p in entry.search], list(entry.scale),
                   [s.name for s in entry.signals], entry.defaults.kp]
shipped = {name: load_gains(name) for name in ("tuned", "paper")}  # no [p_law] in either: they still load
result["available"] = shipped["tuned"].available()
result["simulate"] = main(["simulate", "--controller", "p-law", "--trajectory", "sine", "--duration", "1",
                           "--seeds", "1", "--quiet", "--json", str(out / "sim.json")])
sc = load_scenario("realistic")
g0 = shipped["tuned"].for_controller("p-law")
spec = TuneSpec("p-law", ("sine",), plants=4, duration=1.0, delay=0, evaluations=6)
tuner = Tuner(sc, g0, spec, monte_carlo_plants(sc, None, 4, 0.3, spec.seed))
best = tuner.run()
result["tune"] = [tuner.start_eval.cost, best.cost, best.gains.kp, best.gains.kv, len(tuner.history)]
result["cli_tune"] = main(["tune", "--controller", "p-law", "--trajectory", "sine", "--plants", "2",
                           "--duration", "0.5", "--evaluations", "2", "--delay", "0", "--no-check", "--quiet",
                           "--out", str(out / "g.toml")])
written = load_gains(str(out / "g.toml"))
result["written"] = list(written.gains)
result["scaled_kp"] = safe_controller("p-law", "tuned", 0.5, sc.nominal, sc.rate).kp
(out / "result.json").write_text(json.dumps(result))
'''


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Install the law as a package would be (a module and its dist-info) and run the checks on a fresh
    interpreter, where the registry reads the entry points."""
    site = tmp_path_factory.mktemp("site")
    (site / "mylab_laws.py").write_text(LAW)
    info = site / "mylab_laws-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab-laws\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[hild.controllers]\np-law = mylab_laws:P\n")
    out = tmp_path_factory.mktemp("out")
    proc = subprocess.run(
        [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(site)!r})\n" + textwrap.dedent(CHECK), str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"out": out, "stderr": proc.stderr, **json.loads((out / "result.json").read_text())}


def test_an_entry_point_law_is_in_the_registry_with_what_it_declares(installed: dict[str, Any]) -> None:
    assert installed["names"] == ["pid", "backstepping", "eso-bsmc", "p-law"]
    assert installed["entry"] == ["mylab_laws", "p_law", ["kp", "kv"], ["kp"], ["p_term"], 500.0]


def test_the_shipped_gains_files_still_load_and_the_law_runs_on_its_defaults(installed: dict[str, Any]) -> None:
    assert installed["available"] == ["pid", "backstepping", "eso-bsmc", "p-law"]
    # Said once per file, where it matters: the operator sees which law runs on defaults.
    assert "configs/gains/tuned.toml: no [p_law] section: controller 'p-law' runs on its default gains" in (
        installed["stderr"]
    )
    assert installed["simulate"] == 0
    (row,) = json.loads((installed["out"] / "sim.json").read_text())
    assert row["controller"] == "p-law" and 0.0 < row["mu_mm"] < 5.0  # it tracked the sine


def test_the_tuner_tunes_it_in_its_declared_space(installed: dict[str, Any]) -> None:
    start, best, kp, kv, evaluations = installed["tune"]
    assert evaluations == 6 and best <= start
    assert 50.0 <= kp <= 5000.0 and 0.0 <= kv <= 50.0
    assert installed["cli_tune"] == 0
    # its section beside the others, the force laws' of the shipped file too
    assert installed["written"] == ["pid", "backstepping", "eso-bsmc", "pid-force", "eso-force", "p-law"]
    assert installed["scaled_kp"] == 250.0  # SCALE: kp times the experiment's gain_scale


class _Gains(Section):
    kp: float = Field(1.0, gt=0.0)


class _Law(Controller):
    Gains = _Gains

    def __init__(self, gains: _Gains, nominal: Any, ts: float, ops: Ops = FLOAT) -> None:
        super().__init__(nominal, ts, 10.0, ops)


class _BadSearch(_Law):
    SEARCH: ClassVar[tuple[Search, ...]] = (Search("kd", 1.0, 10.0), Search("kp", 0.0, 10.0))


class _BadScale(_Law):
    SCALE = ("ki",)


class _NoSearch(_Law):
    pass


class _Hostile(_Law):
    SEARCH: ClassVar[tuple[Search, ...]] = (
        Search("kp", float("nan"), 10.0),
        Search("kp", "1", 10.0),  # type: ignore[arg-type]
        Search("kp", 1.0, float("inf")),
        Search("kp", 10.0, 1.0),
        Search("kp", True, 10.0),
        ("kp", 1.0, 10.0),  # type: ignore[arg-type]
    )
    SIGNALS = ("p_term",)  # type: ignore[assignment]


class _BadDefaultGains(Section):
    kp: float = Field(float("nan"), gt=0.0)


class _BadDefault(_Law):
    Gains = _BadDefaultGains


class _NotTuples(_Law):
    SEARCH = [Search("kp", 1.0, 10.0)]  # type: ignore[assignment]
    SCALE = "kp"  # type: ignore[assignment]


def test_a_law_declaring_a_gain_it_does_not_have_is_refused_naming_it() -> None:
    reg = Registry({"s": f"{__name__}:_BadSearch", "c": f"{__name__}:_BadScale"})
    with pytest.raises(ConfigError, match=r"controller 's' .*SEARCH 'kp': 0\.0\.\.10\.0 is not a finite range .*"
                       r"SEARCH names 'kd', not a gain of _Gains"):  # fmt: skip
        reg["s"]
    with pytest.raises(ConfigError, match=r"controller 'c' .*SCALE names 'ki', not a gain of _Gains"):
        reg["c"]


def test_hostile_declarations_are_refused_each_named() -> None:
    reg = Registry({"h": f"{__name__}:_Hostile", "t": f"{__name__}:_NotTuples"})
    with pytest.raises(ConfigError) as err:
        reg["h"]
    text = str(err.value)
    assert "SIGNALS entry 'p_term' is not a Signal" in text and "SEARCH entry ('kp', 1.0, 10.0) is not a Search" in text
    for bad in ("nan..10.0", "'1'..10.0", "1.0..inf", "10.0..1.0", "True..10.0"):
        assert f"SEARCH 'kp': {bad} is not a finite range" in text, bad
    with pytest.raises(ConfigError, match=r"controller 't': .*: SEARCH, SCALE must be a tuple"):
        reg["t"]
    with pytest.raises(ConfigError, match=r"controller 'd' .*: default kp = nan: out of range"):
        Registry({"d": f"{__name__}:_BadDefault"})["d"]  # its defaults are checked as a file's values would be


def test_a_law_without_a_search_is_not_tuned_and_without_scale_runs_unscaled_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from hild.commission.experiment import safe_controller
    from hild.commission.tune import Tuner, TuneSpec

    monkeypatch.setattr(controllers, "REGISTRY", Registry({**controllers.BACKENDS, "plain": f"{__name__}:_NoSearch"}))
    with pytest.raises(ConfigError, match="controller 'plain' declares no SEARCH: nothing to tune"):
        Tuner(None, _Gains(), TuneSpec("plain"), None)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="gain_scale = 0.5: controller 'plain' declares no SCALE; use 1"):
        safe_controller("plain", "tuned", 0.5, None, 1000.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"pid": {"kp": 1.0, "ki": 1.0, "kd": 1.0}, "PID": {}}, r"\[PID\]: no controller has this section"),
        ({"pid": 5}, r"\[pid\] must be a table, got int"),
        ({"pid": {"kp": 1.0, "ki": 1.0}}, r"pid\.kd"),
        ({"description": ["x"]}, r"description = \['x'\]: expected a string"),
        ({"description": list(range(10**5))}, r"description = \[0, 1, 2, 3, 4, 5, \.\.\.\]: expected a string$"),
        ({"x" * 10**5: {}}, r"\[xxxxxxxxxxxx\.\.\.xxxxxxxxxxxxx\]: no controller has this section"),
        ({"pid": {"kp": {"deep": {"deeper": 1}}, "ki": 1.0, "kd": 1.0}}, r"pid\.kp = \{'deep': .*expected number"),
        ({"pid": {"kp": float("inf"), "ki": 1.0, "kd": 1.0}}, r"pid\.kp = inf: out of range"),
        ({"eso_bsmc": {"k1": float("nan")}, "backstepping": {"k1": "fast"}}, r"(?s)eso_bsmc\.k1 = nan.*backstepping"),
    ],
)
def test_a_bad_gains_file_is_refused_naming_every_section_and_key(raw: dict[str, Any], message: str) -> None:
    with pytest.raises(GainsError, match=message):
        gains_from_dict(raw, "g", "g.toml")
