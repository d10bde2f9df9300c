"""The model file ``hild identify`` writes: the identified plant as a scenario's ``[nominal]`` table, plus
what the tuner needs (uncertainties, noise) and the estimates with their intervals. Layout::

    [model]        source, method, samples, rate_Hz, nrmse_position, nrmse_load_pressure, description
    [nominal]      every PlantParams field, SI: what a scenario's [nominal] holds (hild.model.params.params_spec)
    [uncertainty]  relative 95% half-widths of [nominal] fields (m, B, K, C_d, beta_e, C_t, valve_tau, P_s)
    [noise]        position [m rms], input [V rms], pressure [Pa rms per chamber]: a scenario's [noise]
    [estimates.NAME]  value, low, high (95%), unit, interval: the lumped estimates and noise levels
    [specimen]     k, c, y0, softening, x_ref: a scenario's [specimen] (only when the recording had the load
                   cell's force); its stiffness's relative half-width is [uncertainty] specimen_k

A scenario uses it with ``nominal_file = "model.toml"`` under ``[scenario]`` (its own ``[nominal]`` values and
scales then apply on top); ``hild simulate --nominal model.toml`` swaps the controllers' model of any scenario
for it while the simulated plant stays the scenario's truth.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tomli_w
from pydantic import Field, create_model

from hild.commission.estimate import LUMPED, Estimate
from hild.commission.specimen_fit import SPECIMEN_LUMPED
from hild.configcore import unit
from hild.errors import ConfigError
from hild.model.params import ParamsTable, PlantParams, params_from_table
from hild.model.scenario import Noise, SpecimenSection
from hild.model.specimen import SpecimenParams
from hild.tables import Section, check, load_toml

if TYPE_CHECKING:
    from hild.commission.identify import Identification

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
#: [uncertainty] keys of the specimen -> its estimate.
SPECIMEN_UNCERTAINTY_OF = {"specimen_k": "specimen_k"}
NOISE_KEYS = ("position", "input", "pressure")
NOISE_UNITS = {"position": "m rms", "input": "V rms", "pressure": "Pa rms per chamber"}
MAX_REL = 10.0


class ModelInfo(Section):
    """``[model]``: where the model came from and how well it fits."""

    source: str = Field("", description="the recording")
    method: str = Field("", description="the identification method")
    description: str = Field("", description="free text")
    samples: int = Field(0, ge=0, le=10**12, description="samples used")
    rate_Hz: float = Field(0.0, ge=0.0, le=1e6, description="their rate", json_schema_extra=unit("Hz"))
    nrmse_position: float | None = Field(None, ge=0.0, le=1e6, description="normalised RMS error of the fit")
    nrmse_load_pressure: float | None = Field(None, ge=0.0, le=1e6, description="normalised RMS error of the fit")


class EstimateTable(Section):
    """``[estimates.NAME]``: one estimate and its 95% interval."""

    value: float | None = Field(None, description="the estimate")
    low: float | None = Field(None, description="95% low")
    high: float | None = Field(None, description="95% high")
    unit: str = Field("", description="its unit")
    interval: str = Field("", description="how the interval was found")


#: ``[uncertainty]``: relative 95% half-widths of [nominal] fields, each at most MAX_REL.
Uncertainty: type[Section] = create_model(  # type: ignore[call-overload]
    "Uncertainty",
    __base__=Section,
    **{
        k: (float | None, Field(None, ge=0.0, le=MAX_REL, json_schema_extra=unit("relative")))
        for k in (*UNCERTAINTY_OF, *SPECIMEN_UNCERTAINTY_OF)
    },
)

#: ``[estimates]``: one table per lumped estimate and noise level.
Estimates: type[Section] = create_model(  # type: ignore[call-overload]
    "Estimates",
    __base__=Section,
    **{k: (EstimateTable, EstimateTable()) for k in (*LUMPED, *SPECIMEN_LUMPED, *(f"noise_{n}" for n in NOISE_KEYS))},
)


class ModelFile(Section):
    """A model file; its ``[nominal]`` is a scenario's (:data:`hild.model.params.ParamsTable`), its ``[noise]``
    a scenario's :class:`~hild.model.scenario.Noise`."""

    model: ModelInfo = ModelInfo()
    nominal: ParamsTable = Field(default_factory=ParamsTable)  # type: ignore[valid-type]
    uncertainty: Uncertainty = Field(default_factory=Uncertainty)  # type: ignore[valid-type]
    noise: Noise = Noise()
    estimates: Estimates = Field(default_factory=Estimates)  # type: ignore[valid-type]
    specimen: SpecimenSection | None = None


@dataclass(frozen=True)
class Model:
    """A model file, read back: the parameter set, its relative uncertainties and the noise levels."""

    nominal: PlantParams
    uncertainty: dict[str, float]
    noise: dict[str, float]
    info: dict[str, object]
    estimates: dict[str, Estimate]
    source: str = ""
    #: the identified specimen (a model file's [specimen]); None: the recording had no force
    specimen: SpecimenParams | None = None


def model_toml(ident: Identification, description: str = "") -> str:
    """Render an :class:`~hild.commission.identify.Identification` as a model file (written by tomli_w)."""
    fit = ident.fit.get(ident.method, {})
    info: dict[str, Any] = {
        "source": str(ident.source),
        "method": str(ident.method),
        "description": description,
        "samples": int(ident.samples),
        "rate_Hz": float(round(ident.rate, 6)),
    }
    for key, name in (("nrmse_y", "nrmse_position"), ("nrmse_p_l", "nrmse_load_pressure")):
        if key in fit and math.isfinite(fit[key]):
            info[name] = float(fit[key])
    nominal = {f.name: float(getattr(ident.params, f.name)) for f in dataclasses.fields(PlantParams)}
    uncertainty: dict[str, float] = {}
    for field_name, est_name in UNCERTAINTY_OF.items():
        e = ident.estimates.get(est_name)
        if e is not None and e.interval not in ("given", "fixed"):
            rel = e.rel_halfwidth
            uncertainty[field_name] = float(min(rel, MAX_REL) if math.isfinite(rel) else MAX_REL)
    noise = {k: float(v) if math.isfinite(v := ident.noise[k].value) else 0.0 for k in NOISE_KEYS}
    entries = [(k, e, LUMPED[k][0]) for k, e in ident.estimates.items()]
    fit_s = getattr(ident, "specimen", None)
    specimen: dict[str, float] = {}
    if fit_s is not None:
        entries += [(k, e, SPECIMEN_LUMPED[k][0]) for k, e in fit_s.estimates.items()]
        for key, est_name in SPECIMEN_UNCERTAINTY_OF.items():
            rel = fit_s.estimates[est_name].rel_halfwidth
            uncertainty[key] = float(min(rel, MAX_REL) if math.isfinite(rel) else MAX_REL)
        specimen = {
            "k": float(fit_s.k),
            "c": float(fit_s.c),
            "y0": float(fit_s.y0),
            "softening": float(fit_s.softening),
            "x_ref": float(max(fit_s.x_ref, 1e-6)),
        }
    entries += [(f"noise_{k}", e, NOISE_UNITS[k]) for k, e in ident.noise.items()]
    estimates: dict[str, dict[str, Any]] = {}
    for name, e, unit_name in entries:
        table: dict[str, Any] = {k: float(x) for k in ("value", "low", "high") if math.isfinite(x := getattr(e, k))}
        estimates[name] = {**table, "unit": unit_name, "interval": str(e.interval)}
    doc: dict[str, Any] = {
        "model": info,
        "nominal": nominal,
        "uncertainty": uncertainty,
        "noise": noise,
        "estimates": estimates,
    }
    if specimen:
        doc["specimen"] = specimen
    header = (
        "# The plant identified by `hild identify`; a scenario's [nominal] model (see hild.commission.model).\n"
        "# [uncertainty]: relative 95% half-widths; [noise]: "
        + ", ".join(f"{k} [{u}]" for k, u in NOISE_UNITS.items())
        + "\n"
    )
    return header + tomli_w.dumps(doc)


def model_from_dict(raw: dict[str, object], source: str = "<model>") -> Model:
    v = check(ModelFile, raw, source)
    nom = v.nominal
    if all(getattr(nom, f.name) is None for f in dataclasses.fields(PlantParams)):
        raise ConfigError(f"{source}: [nominal] is empty: not a model file")
    nominal = params_from_table(nom, PlantParams())
    estimates = {}
    for k in Estimates.model_fields:
        e = getattr(v.estimates, k)
        if e.value is not None:
            low = e.low if e.low is not None else e.value
            high = e.high if e.high is not None else e.value
            estimates[k] = Estimate(e.value, low, high, e.interval)
    unc = {k: x for k in Uncertainty.model_fields if (x := getattr(v.uncertainty, k)) is not None}
    spec = v.specimen.params(0.0) if v.specimen is not None else None
    return Model(nominal, unc, v.noise.model_dump(), v.model.model_dump(), estimates, source, spec)


def load_model(path: str | Path) -> Model:
    """Read a model file ``hild identify`` wrote; a wrong one raises :class:`ConfigError` naming the key."""
    return model_from_dict(load_toml(path), str(path))
