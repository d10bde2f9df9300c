"""Physical parameters of the electro-hydraulic servo axis (SI units throughout).

The paper's set (m, V_t, rho, A, K, B, k_sv, C_d, beta_e) with the corrections of the project's reading of it:
C_t = 4e-12 m^3/(s Pa) (the paper's 4e-3 is impossible in SI), P_s = 10 MPa and w = 0.5 m (missing in the paper),
u in +-10 V, and a first-order valve lag. The same object describes the controllers' nominal model and the
emulated "true" plant; for the Monte Carlo its fields may be numpy arrays (one value per plant).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field, create_model

from hild.configcore import unit
from hild.model.ops import Scalar
from hild.tables import Section



@dataclass(frozen=True)
class PlantParams:
    """Parameters of the valve-controlled symmetric cylinder, eq. (1)-(5) of the paper.

    Attributes
    ----------
    m : kg, moving mass.
    V_t : m^3, total actuator volume.
    rho : kg/m^3, oil density.
    A : m^2, piston area.
    K : N/m, load spring stiffness.
    B : N s/m, viscous damping.
    C_t : m^3/(s Pa), total leakage coefficient.
    k_sv : m/V, valve spool gain (x_v = k_sv u).
    C_d : -, discharge coefficient.
    beta_e : Pa, effective bulk modulus.
    P_s : Pa, supply pressure (return at 0 Pa); also the relief bound on |P_L|.
    w : m, area gradient of the spool.
    u_max : V, amplifier input range (+-).
    valve_tau : s, first-order valve lag (0: the valve follows u at once, as eq. 1 assumes).
    """

    m: Scalar = 300.0
    V_t: Scalar = 9e-5
    rho: Scalar = 900.0
    A: Scalar = 3.14e-4
    K: Scalar = 1500.0
    B: Scalar = 1200.0
    C_t: Scalar = 4e-12
    k_sv: Scalar = 5.9e-7
    C_d: Scalar = 0.62
    beta_e: Scalar = 6.9e8
    P_s: Scalar = 1.0e7
    w: Scalar = 0.5
    u_max: Scalar = 10.0
    valve_tau: Scalar = 0.0

    # -- lumped values used by the model, the controllers and identification ---------------------------------
    @property
    def flow_gain(self) -> Scalar:
        """C_d w k_sv / sqrt(rho) [m^3/(s V sqrt(Pa))]: Q_L = flow_gain * u * sqrt(P_s - sign(u) P_L)."""
        return self.C_d * self.w * self.k_sv / self.rho**0.5  # ** keeps a float a float (np.sqrt would not)

    @property
    def beta_over_vt(self) -> Scalar:
        """beta_e / V_t [Pa/m^3]."""
        return self.beta_e / self.V_t

    @property
    def natural_frequency(self) -> Scalar:
        """Hydraulic natural frequency sqrt(4 beta_e A^2 / (V_t m)) [rad/s]."""
        return (4.0 * self.beta_e * self.A**2 / (self.V_t * self.m)) ** 0.5

    def no_load_flow(self, u: float) -> Scalar:
        """Valve flow at command ``u`` [V] with P_L = 0 [m^3/s]."""
        return self.flow_gain * u * self.P_s**0.5

    def scaled(self, **factors: float) -> PlantParams:
        """A copy with fields multiplied by ``factors`` (e.g. ``B=1.3``)."""
        return dataclasses.replace(self, **{k: getattr(self, k) * f for k, f in factors.items()})

    def replace(self, **values: Scalar) -> PlantParams:
        return dataclasses.replace(self, **values)

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def spread(self, rng: np.random.Generator, n: int, rel: float, names: tuple[str, ...]) -> PlantParams:
        """``n`` plants with the named fields drawn uniformly in [1-rel, 1+rel] x their value (arrays)."""
        values: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            base = getattr(self, f.name)
            if f.name in names:
                values[f.name] = base * rng.uniform(1.0 - rel, 1.0 + rel, n)
            else:
                values[f.name] = np.full(n, float(base))
        return PlantParams(**values)

    def pick(self, i: int) -> PlantParams:
        """Plant ``i`` of a vectorised set, as plain floats."""
        return PlantParams(**{f.name: float(np.asarray(getattr(self, f.name))[i]) for f in dataclasses.fields(self)})


#: Field names that identification and Monte Carlo spread act on.
UNCERTAIN = ("m", "K", "B", "C_t", "C_d", "beta_e")

_UNITS = {
    "m": "kg",
    "V_t": "m^3",
    "rho": "kg/m^3",
    "A": "m^2",
    "K": "N/m",
    "B": "N s/m",
    "C_t": "m^3/(s Pa)",
    "k_sv": "m/V",
    "C_d": "-",
    "beta_e": "Pa",
    "P_s": "Pa",
    "w": "m",
    "u_max": "V",
    "valve_tau": "s",
}


def _param(name: str) -> Any:
    ge, gt = (0.0, None) if name == "valve_tau" else (None, 0.0)
    doc = f"PlantParams.{name}"
    return (float | None, Field(None, ge=ge, gt=gt, description=doc, json_schema_extra=unit(_UNITS[name])))


#: A ``scale`` sub-table: factors (> 0) that multiply parameters after the explicit values are applied.
ParamScale: type[Section] = create_model(  # type: ignore[call-overload]
    "ParamScale",
    __base__=Section,
    __doc__="Factors (> 0) that multiply plant parameters.",
    **{
        f.name: (float | None, Field(None, gt=0.0, description=f"x PlantParams.{f.name}", json_schema_extra=unit("x")))
        for f in dataclasses.fields(PlantParams)
    },
)

#: A ``[nominal]``/``[truth]`` table: every :class:`PlantParams` field optional, positive (``valve_tau`` >= 0) and
#: finite, with its unit; ``scale`` multiplies. The keys are the dataclass's fields: declared there once.
ParamsTable: type[Section] = create_model(  # type: ignore[call-overload]
    "ParamsTable",
    __base__=Section,
    __doc__="Plant parameters overriding a base set, then scaled.",
    scale=(ParamScale, Field(default_factory=ParamScale, description="factors applied after the values")),
    **{f.name: _param(f.name) for f in dataclasses.fields(PlantParams)},
)


def params_from_table(table: Section, base: PlantParams) -> PlantParams:
    """Apply a validated :data:`ParamsTable`: explicit values override ``base``, then ``scale`` multiplies."""
    values = {f.name: getattr(table, f.name) for f in dataclasses.fields(PlantParams)}
    factors = {f.name: getattr(table.scale, f.name) for f in dataclasses.fields(PlantParams)}
    return base.replace(**{k: v for k, v in values.items() if v is not None}).scaled(
        **{k: v for k, v in factors.items() if v is not None}
    )
