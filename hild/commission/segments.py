"""The identified model's simulated response: the recording cut into segments, each simulated from its
measured initial state with the recorded command, all segments (and all parameter variants) at once on numpy
arrays.

A free run over a whole recording is meaningless for this plant: it is an integrator (the spring's pole sits
at C_t K / A^2 ~ 0.06 1/s) driven by an input noise nobody measured, so any simulation drifts off by
random-walk millimetres that say nothing about the model. Segments of about a second, each started from the
measured position, velocity (a local cubic fit) and load pressure, keep what the model predicts and drop that
drift. The same simulation serves the output-error fit (:mod:`hild.commission.output_error`) and the fit quality of
any estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from hild.commission.filters import nrmse, valve_lag
from hild.commission.recording import Recording
from hild.model.ops import ARRAY
from hild.model.params import PlantParams
from hild.model.plant import Plant
from hild.model.specimen import SpecimenParams

#: Lumped parameters a simulation takes, in this order.
SIM_PARAMS = ("m", "B", "K", "flow_gain", "beta_over_vt", "C_t", "valve_tau", "load_offset", "valve_offset")
TAU_MIN = 3e-4  # s: RK4 with 2 substeps per millisecond stays accurate on the lag above this


@dataclass(frozen=True)
class Response:
    """Measured and simulated position [m] and load pressure [Pa], shape (segments, samples)."""

    y: np.ndarray
    p_l: np.ndarray
    y_sim: np.ndarray
    p_l_sim: np.ndarray
    t: np.ndarray  # (segments, samples) s

    @property
    def nrmse_y(self) -> float:
        return nrmse(self.y.ravel(), self.y_sim.ravel())

    @property
    def nrmse_p_l(self) -> float:
        return nrmse(self.p_l.ravel(), self.p_l_sim.ravel())


class SegmentSimulator:
    """Simulates the recording's segments for arrays of parameter sets."""

    def __init__(
        self,
        rec: Recording,
        base: PlantParams,
        p_s: float,
        segment_s: float = 1.0,
        skip_s: float = 0.5,
        substeps: int = 2,
        specimen: SpecimenParams | None = None,
        force_offset: float = 0.0,
    ) -> None:
        self.rec, self.base, self.p_s, self.substeps = rec, base, p_s, substeps
        # an identified specimen pushes back in the simulation; the load cell's reading at its mount (zero error
        # and preload) is a constant load beside the identified load_offset
        self.specimen, self.force_offset = specimen, force_offset
        self.rate = rec.rate
        length = max(round(segment_s * self.rate), 10)
        skip = round(skip_s * self.rate)
        count = (rec.n - skip) // length
        if count < 2:
            raise ValueError(f"recording of {rec.n} samples too short for segments of {length}")
        self.length, self.count = length, count
        self.starts = skip + length * np.arange(count)
        idx = self.starts[:, None] + np.arange(length)[None, :]
        self.idx = idx
        win = max(5, round(0.02 * self.rate) | 1)
        ys = savgol_filter(rec.y, win, 3)
        self.y0 = ys[self.starts]
        self.v0 = savgol_filter(rec.y, win, 3, deriv=1, delta=1.0 / self.rate)[self.starts]
        self.pl0 = savgol_filter(rec.p_l, win, 3)[self.starts]
        self.u = rec.u[idx]
        self.y_meas = rec.y[idx]
        self.pl_meas = rec.p_l[idx]

    def params(self, values: np.ndarray) -> PlantParams:
        """Parameter arrays for ``values`` of shape (variants, len(SIM_PARAMS)), each repeated per segment."""
        v = np.repeat(np.atleast_2d(values), self.count, axis=0)
        b = self.base
        n = v.shape[0]
        return b.replace(
            m=v[:, 0],
            B=v[:, 1],
            K=v[:, 2],
            C_d=v[:, 3] * math.sqrt(b.rho) / (b.w * b.k_sv),
            beta_e=v[:, 4] * b.V_t,
            C_t=v[:, 5],
            valve_tau=np.maximum(v[:, 6], TAU_MIN),
            P_s=np.full(n, self.p_s),
            A=np.full(n, float(b.A)),
            V_t=np.full(n, float(b.V_t)),
            rho=np.full(n, float(b.rho)),
            w=np.full(n, float(b.w)),
            k_sv=np.full(n, float(b.k_sv)),
            u_max=np.full(n, float(b.u_max)),
        )

    def run(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simulated (y, P_L) of shape (variants, segments, samples)."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        nv = values.shape[0]
        plant = Plant(self.params(values), ARRAY, specimen=self.specimen, count_cycles=False)
        uv0 = np.concatenate([valve_lag(self.rec.u, max(v[6], TAU_MIN), self.rate)[self.starts] for v in values])
        tile = (nv, 1)
        plant.reset(np.tile(self.y0, nv), np.tile(self.v0, nv), np.tile(self.pl0, nv), uv0)
        u = np.tile(self.u, tile) + np.repeat(values[:, 8], self.count)[:, None]
        f_load = np.repeat(values[:, 7], self.count) + self.force_offset
        ys = np.empty((nv * self.count, self.length))
        pls = np.empty_like(ys)
        ts = 1.0 / self.rate
        with np.errstate(all="ignore"):
            for j in range(self.length):
                ys[:, j] = plant.y
                pls[:, j] = plant.p_l
                plant.step(u[:, j], f_load, ts, self.substeps)
        shape = (nv, self.count, self.length)
        return ys.reshape(shape), pls.reshape(shape)

    def response(self, values: np.ndarray) -> Response:
        y, pl = self.run(values)
        return Response(self.y_meas, self.pl_meas, y[0], pl[0], self.rec.t[self.idx])


def values_vector(values: dict[str, float]) -> np.ndarray:
    """The :data:`SIM_PARAMS` vector of a dict of lumped values (nuisances default to 0)."""
    return np.array([float(values.get(k, 0.0)) for k in SIM_PARAMS])
