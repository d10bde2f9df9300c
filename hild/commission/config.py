"""The excitation config: an ``[excite]`` table (and ``[limits]``) in a TOML file, each key declared once in
:class:`ExciteSection` and :class:`~hild.commission.limits.LimitsTable`.

Shipped default: ``configs/excite.toml``. Layout (SI)::

    [excite]
    kind = "multisine"        # or "chirp"
    amplitude = 0.005         # m, peak position excursion about `offset` (closed loop)
    amplitude_v = 0.2         # V, peak command (open loop only)
    offset = 0.0              # m
    f_lo = 0.2                # Hz
    f_hi = 20.0               # Hz
    duration = 20.0           # s
    ramp = 1.0                # s, raised-cosine soft start and stop
    slope = 1.0               # amplitude ~ f^-slope (default: 1 closed loop, 0 open loop)
    period = 10.0             # s, multisine period (frequency resolution 1/period)
    components = 40           # multisine lines, log-spaced
    sweep = "log"             # chirp law: "log" or "linear"
    controller = "pid"        # the safe controller tracking the profile
    gains = "tuned"           # its gain set (name or path)
    gain_scale = 0.5          # its gains times this (conservative)

    [limits]                  # the supervisor's envelope (see hild.commission.limits.Limits)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from hild import paths
from hild.commission.excitation import ExcitationProfile, Multisine, OpenLoopCommand, Shape, Sweep
from hild.commission.limits import Limits, LimitsTable
from hild.configcore import unit
from hild.errors import ConfigError
from hild.model.controllers import NAMES
from hild.tables import Section, check, fail, load_toml


def _f(default: Any, unit_: str = "", desc: str = "", **bounds: Any) -> Any:
    return Field(default, description=desc, json_schema_extra=unit(unit_), **bounds)


class ExciteSection(Section):
    """``[excite]``: the profile and the safe controller that tracks it."""

    kind: Literal["multisine", "chirp"] = _f("multisine")
    amplitude: float = _f(0.005, "m", "peak position excursion about offset (closed loop)", gt=0.0, le=0.5)
    amplitude_v: float = _f(0.2, "V", "peak command (open loop only)", gt=0.0, le=10.0)
    offset: float = _f(0.0, "m", ge=-0.5, le=0.5)
    f_lo: float = _f(0.2, "Hz", gt=0.0, le=1000.0)
    f_hi: float = _f(20.0, "Hz", gt=0.0, le=1000.0)
    duration: float = _f(20.0, "s", gt=0.0, le=3600.0)
    ramp: float = _f(1.0, "s", "raised-cosine soft start and stop", ge=0.0, le=60.0)
    slope: float | None = _f(None, "-", "amplitude ~ f^-slope (absent: 1 closed loop, 0 open loop)", ge=0.0, le=2.0)
    period: float = _f(10.0, "s", "multisine period (frequency resolution 1/period)", gt=0.0, le=600.0)
    components: int = _f(40, "", "multisine lines, log-spaced", ge=1, le=2000)
    sweep: Literal["log", "linear"] = _f("log", "", "chirp law")
    controller: Literal[NAMES] = _f("pid", "", "the safe controller tracking the profile")  # type: ignore[valid-type]
    gains: str = _f("tuned", "", "its gain set (name or path)")
    gain_scale: float = _f(0.5, "x", "its gains times this (conservative)", gt=0.0, le=1.0)


class ExciteFile(Section):
    """An excitation config file."""

    excite: ExciteSection = ExciteSection()
    limits: LimitsTable = LimitsTable()


@dataclass(frozen=True)
class ExciteConfig:
    """A validated excitation config."""

    values: dict[str, object]
    limits: Limits
    source: str = ""

    def shape(self, open_loop: bool = False) -> Shape:
        v = self.values
        slope = v["slope"] if v["slope"] is not None else (0.0 if open_loop else 1.0)
        if v["kind"] == "chirp":
            return Sweep(v["f_lo"], v["f_hi"], v["duration"], v["sweep"], slope)
        return Multisine(v["f_lo"], v["f_hi"], v["period"], v["components"], slope)

    def profile(self) -> ExcitationProfile:
        """The closed-loop position reference."""
        v = self.values
        return ExcitationProfile(self.shape(), v["amplitude"], v["duration"], v["ramp"], v["offset"])

    def open_loop(self, amplitude_v: float | None = None) -> OpenLoopCommand:
        """The open-loop command; ``amplitude_v`` overrides the file's."""
        v = self.values
        amp = v["amplitude_v"] if amplitude_v is None else amplitude_v
        return OpenLoopCommand(self.shape(open_loop=True), amp, v["duration"], v["ramp"])


def config_from_dict(
    raw: dict[str, object], source: str = "<excite>", overrides: dict[str, object] | None = None
) -> ExciteConfig:
    """Validate an excitation table (``overrides``: CLI values applied to ``[excite]`` before validation)."""
    raw = dict(raw)
    if overrides:
        raw["excite"] = {**raw.get("excite", {}), **{k: v for k, v in overrides.items() if v is not None}}
    v = check(ExciteFile, raw, source)
    e = v.excite.model_dump()
    problems = []
    if e["f_hi"] <= e["f_lo"]:
        problems.append(f"excite.f_hi = {e['f_hi']!r}: must be above excite.f_lo = {e['f_lo']!r} [Hz]")
    if 2.0 * e["ramp"] >= e["duration"]:
        problems.append(f"excite.ramp = {e['ramp']!r}: two ramps must fit in excite.duration = {e['duration']!r} [s]")
    if e["kind"] == "multisine":
        if e["f_lo"] * e["period"] < 1.0 - 1e-9:
            problems.append(
                f"excite.period = {e['period']!r}: shorter than one cycle of excite.f_lo = {e['f_lo']!r} Hz"
            )
        if e["period"] > e["duration"]:
            problems.append(f"excite.period = {e['period']!r}: longer than excite.duration = {e['duration']!r} [s]")
    try:
        limits = Limits.from_table(v.limits)
    except ConfigError as err:
        problems.append(str(err))
        limits = Limits()
    if problems:
        raise fail(source, problems)
    return ExciteConfig(e, limits, source)


def load_config(name_or_path: str | Path = "excite", overrides: dict[str, object] | None = None) -> ExciteConfig:
    """Load the shipped ``excite`` config or a file by path; a relative path of ``[excite] gains`` is read from the
    file's own folder, as a daemon config's (a name without ``.toml`` or ``/`` is a shipped gain set)."""
    path = paths.resolve(str(name_or_path), "", what="excitation config")
    raw = load_toml(path)
    excite = raw.get("excite")
    gains = excite.get("gains") if isinstance(excite, dict) else None
    if isinstance(gains, str) and paths.is_path(gains):
        excite["gains"] = paths.beside(gains, Path(path).absolute().parent)
    return config_from_dict(raw, str(path), overrides)
