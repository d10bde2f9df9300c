"""The model file ``hild identify`` writes: the identified plant as a scenario's ``[nominal]`` table, plus
what the tuner needs (uncertainties, noise) and the estimates with their intervals. Layout::

    [model]        source, method, samples, rate_Hz, nrmse_position, nrmse_load_pressure, description
    [nominal]      every PlantParams field, SI: what a scenario's [nominal] holds (hild.model.params.params_spec)
    [uncertainty]  relative 95% half-widths of [nominal] fields (m, B, K, C_d, beta_e, C_t, valve_tau, P_s)
    [noise]        position [m rms], input [V rms], pressure [Pa rms per chamber]: a scenario's [noise]
    [estimates.NAME]  value, low, high (95%), unit, interval: the lumped estimates and noise levels

A scenario uses it with ``nominal_file = "model.toml"`` under ``[scenario]`` (its own ``[nominal]`` values and
scales then apply on top); ``hild simulate --nominal model.toml`` swaps the controllers' model of any scenario
for it while the simulated plant stays the scenario's truth.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hild.commission.estimate import LUMPED, Estimate
from hild.errors import ConfigError
from hild.model.params import PlantParams, params_from_table, params_spec
from hild.schema import Field, load_toml, validate

#: [nominal] field -> the lumped estimate its uncertainty comes from.
UNCERTAINTY_OF = {
    "m": "m",
    "B": "B",
    "K": "K",
    "C_d": "flow_gain",
    "beta_e": "beta_over_vt",
    "C_t": "C_t",
    "valve_tau": "valve_tau",
    "P_s": "P_s",
}
NOISE_KEYS = ("position", "input", "pressure")
NOISE_UNITS = {"position": "m rms", "input": "V rms", "pressure": "Pa rms per chamber"}
MAX_REL = 10.0

_EST = {
    "value": Field(float, default=None),
    "low": Field(float, default=None),
    "high": Field(float, default=None),
    "unit": Field(str, default=""),
    "interval": Field(str, default=""),
}

MODEL_SPEC: dict[str, Any] = {
    "model": {
        "source": Field(str, default=""),
        "method": Field(str, default=""),
        "description": Field(str, default=""),
        "samples": Field(int, default=0, min=0),
        "rate_Hz": Field(float, default=0.0, min=0.0),
        "nrmse_position": Field(float, default=None, min=0.0),
        "nrmse_load_pressure": Field(float, default=None, min=0.0),
    },
    "nominal": params_spec(),
    "uncertainty": {k: Field(float, default=None, min=0.0, max=MAX_REL, unit="relative") for k in UNCERTAINTY_OF},
    "noise": {k: Field(float, default=0.0, min=0.0, unit=u) for k, u in NOISE_UNITS.items()},
    "estimates": {k: dict(_EST) for k in (*LUMPED, *(f"noise_{n}" for n in NOISE_KEYS))},
}


@dataclass(frozen=True)
class Model:
    """A model file, read back: the parameter set, its relative uncertainties and the noise levels."""

    nominal: PlantParams
    uncertainty: dict[str, float]
    noise: dict[str, float]
    info: dict[str, Any]
    estimates: dict[str, Estimate]
    source: str = ""


def _num(x: float) -> str:
    return repr(float(x))


def model_toml(ident: Any, description: str = "") -> str:
    """Render an :class:`~hild.commission.identify.Identification` as a model file."""
    fit = ident.fit.get(ident.method, {})
    lines = [
        "# The plant identified by `hild identify`; a scenario's [nominal] model (see hild.commission.model).",
        "",
        "[model]",
        f"source = {_quote(ident.source)}",
        f"method = {_quote(ident.method)}",
        f"description = {_quote(description)}",
        f"samples = {int(ident.samples)}",
        f"rate_Hz = {_num(round(ident.rate, 6))}",
    ]
    for key, name in (("nrmse_y", "nrmse_position"), ("nrmse_p_l", "nrmse_load_pressure")):
        if key in fit and math.isfinite(fit[key]):
            lines.append(f"{name} = {_num(fit[key])}")
    lines += ["", "[nominal]"]
    for f in dataclasses.fields(PlantParams):
        lines.append(f"{f.name} = {_num(getattr(ident.params, f.name))}")
    lines += ["", "[uncertainty]   # relative 95% half-widths"]
    for field_name, est_name in UNCERTAINTY_OF.items():
        e = ident.estimates.get(est_name)
        if e is not None and e.interval not in ("given", "fixed"):
            rel = e.rel_halfwidth
            lines.append(f"{field_name} = {_num(min(rel, MAX_REL) if math.isfinite(rel) else MAX_REL)}")
    lines += ["", "[noise]"]
    for k in NOISE_KEYS:
        v = ident.noise[k].value
        lines.append(f"{k} = {_num(v if math.isfinite(v) else 0.0)}   # {NOISE_UNITS[k]}")
    entries = [(k, e, LUMPED[k][0]) for k, e in ident.estimates.items()]
    entries += [(f"noise_{k}", e, NOISE_UNITS[k]) for k, e in ident.noise.items()]
    for name, e, unit in entries:
        lines += ["", f"[estimates.{name}]"]
        for key in ("value", "low", "high"):
            x = getattr(e, key)
            if math.isfinite(x):
                lines.append(f"{key} = {_num(x)}")
        lines += [f"unit = {_quote(unit)}", f"interval = {_quote(e.interval)}"]
    return "\n".join(lines) + "\n"


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def model_from_dict(raw: dict[str, Any], source: str = "<model>") -> Model:
    v = validate(raw, MODEL_SPEC, source)
    if not any(x is not None for x in v["nominal"].values() if not isinstance(x, dict)):
        raise ConfigError(f"{source}: [nominal] is empty: not a model file")
    nominal = params_from_table(v["nominal"], PlantParams())
    estimates = {
        k: Estimate(
            e["value"],
            e["low"] if e["low"] is not None else e["value"],
            e["high"] if e["high"] is not None else e["value"],
            e["interval"],
        )
        for k, e in v["estimates"].items()
        if e["value"] is not None
    }
    unc = {k: x for k, x in v["uncertainty"].items() if x is not None}
    return Model(nominal, unc, dict(v["noise"]), dict(v["model"]), estimates, source)


def load_model(path: str | Path) -> Model:
    """Read a model file ``hild identify`` wrote; a wrong one raises :class:`ConfigError` naming the key."""
    return model_from_dict(load_toml(path), str(path))
