"""The excitation config: an ``[excite]`` table (and ``[limits]``) in a TOML file, validated by
:mod:`hild.schema`.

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
from typing import Any

from hild import paths
from hild.commission.excitation import ExcitationProfile, Multisine, OpenLoopCommand, Shape, Sweep
from hild.commission.limits import LIMITS_SPEC, Limits
from hild.errors import ConfigError
from hild.model.controllers import NAMES
from hild.schema import Field, load_toml, validate

_POS: dict[str, Any] = {"min": 0.0, "min_exclusive": True}

EXCITE_SPEC: dict[str, Any] = {
    "kind": Field(str, default="multisine", choices=("multisine", "chirp")),
    "amplitude": Field(float, default=0.005, **_POS, max=0.5, unit="m"),
    "amplitude_v": Field(float, default=0.2, **_POS, max=10.0, unit="V"),
    "offset": Field(float, default=0.0, min=-0.5, max=0.5, unit="m"),
    "f_lo": Field(float, default=0.2, **_POS, max=1000.0, unit="Hz"),
    "f_hi": Field(float, default=20.0, **_POS, max=1000.0, unit="Hz"),
    "duration": Field(float, default=20.0, **_POS, max=3600.0, unit="s"),
    "ramp": Field(float, default=1.0, min=0.0, max=60.0, unit="s"),
    "slope": Field(float, default=None, min=0.0, max=2.0, unit="-"),
    "period": Field(float, default=10.0, **_POS, max=600.0, unit="s"),
    "components": Field(int, default=40, min=1, max=2000),
    "sweep": Field(str, default="log", choices=("log", "linear")),
    "controller": Field(str, default="pid", choices=NAMES),
    "gains": Field(str, default="tuned"),
    "gain_scale": Field(float, default=0.5, **_POS, max=1.0, unit="x"),
}

FILE_SPEC: dict[str, Any] = {"excite": EXCITE_SPEC, "limits": LIMITS_SPEC}


@dataclass(frozen=True)
class ExciteConfig:
    """A validated excitation config."""

    values: dict[str, Any]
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
    raw: dict[str, Any], source: str = "<excite>", overrides: dict[str, Any] | None = None
) -> ExciteConfig:
    """Validate an excitation table (``overrides``: CLI values applied to ``[excite]`` before validation)."""
    raw = dict(raw)
    if overrides:
        raw["excite"] = {**raw.get("excite", {}), **{k: v for k, v in overrides.items() if v is not None}}
    v = validate(raw, FILE_SPEC, source)
    e = v["excite"]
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
        limits = Limits.from_table(v["limits"])
    except ConfigError as err:
        problems.append(str(err))
        limits = Limits()
    if problems:
        raise ConfigError(f"{source}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    return ExciteConfig(e, limits, source)


def load_config(name_or_path: str | Path = "excite", overrides: dict[str, Any] | None = None) -> ExciteConfig:
    """Load the shipped ``excite`` config or a file by path."""
    path = paths.resolve(str(name_or_path), "", what="excitation config")
    return config_from_dict(load_toml(path), str(path), overrides)
