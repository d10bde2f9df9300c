"""Tables of an identification: estimates with intervals (against a known truth when there is one), noise,
fit."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from hild.commission.estimate import LUMPED, lumped_of
from hild.commission.identify import Identification
from hild.commission.model import NOISE_UNITS
from hild.commission.specimen_fit import SPECIMEN_LUMPED
from hild.model.params import PlantParams
from hild.model.report import table
from hild.model.specimen import SpecimenParams


def specimen_truth(spec: SpecimenParams | None) -> dict[str, float]:
    """A scenario's specimen as the specimen estimates (its load cell's zero is not one: it has none here)."""
    if spec is None:
        return {}
    return {"specimen_k": float(spec.k), "specimen_c": float(spec.c), "specimen_softening": float(spec.a)}


def estimate_rows(
    ident: Identification,
    truth: PlantParams | None = None,
    truth_noise: dict[str, float] | None = None,
    truth_specimen: SpecimenParams | None = None,
) -> list[dict[str, object]]:
    """One row per estimate (lumped parameters, the specimen's when there is one, then noise levels)."""
    true = lumped_of(truth) if truth is not None else {}
    true.update(specimen_truth(truth_specimen))
    rows = []
    items = [(k, e, LUMPED[k][0]) for k, e in ident.estimates.items()]
    if ident.specimen is not None:
        items += [(k, e, SPECIMEN_LUMPED[k][0]) for k, e in ident.specimen.estimates.items()]
    items += [(f"noise {k}", e, NOISE_UNITS[k]) for k, e in ident.noise.items()]
    for name, e, unit in items:
        row: dict[str, Any] = {
            "name": name,
            "value": e.value,
            "low": e.low,
            "high": e.high,
            "pm": 100.0 * e.rel_halfwidth if math.isfinite(e.rel_halfwidth) else math.nan,
            "unit": unit,
            "interval": e.interval,
        }
        tv = true.get(name)
        if tv is None and truth_noise is not None and name.startswith("noise "):
            tv = truth_noise.get(name[6:])
        if tv is not None:
            row["truth"] = tv
            row["error"] = 100.0 * (e.value / tv - 1.0) if tv else math.nan
            row["inside"] = "yes" if e.contains(tv) else "NO"
        rows.append(row)
    return rows


ESTIMATE_COLUMNS = (
    ("name", "parameter", "{}"),
    ("value", "estimate", "{:.5g}"),
    ("low", "95% low", "{:.5g}"),
    ("high", "95% high", "{:.5g}"),
    ("pm", "+-%", "{:.2f}"),
    ("unit", "unit", "{}"),
)
TRUTH_COLUMNS = (
    ("truth", "true", "{:.5g}"),
    ("error", "error %", "{:+.2f}"),
    ("inside", "in CI", "{}"),
)


def estimate_table(rows: Sequence[Mapping[str, object]]) -> str:
    cols = ESTIMATE_COLUMNS + (TRUTH_COLUMNS if any("truth" in r for r in rows) else ())
    return table(rows, cols)


def fit_table(ident: Identification) -> str:
    rows = [{"method": m, "nrmse_y": q["nrmse_y"], "nrmse_p_l": q["nrmse_p_l"]} for m, q in ident.fit.items()]
    return table(
        rows,
        (
            ("method", "method", "{}"),
            ("nrmse_y", "nrmse position", "{:.4f}"),
            ("nrmse_p_l", "nrmse load pressure", "{:.4f}"),
        ),
    )


def summary(ident: Identification) -> dict[str, object]:
    """JSON-able summary."""
    return {
        "source": ident.source,
        "method": ident.method,
        "samples": ident.samples,
        "rate_Hz": ident.rate,
        "wall_s": ident.wall_s,
        "fit": ident.fit,
        "band_snr": {k: list(v) for k, v in ident.snr.items()},
        "estimates": {k: vars(e) | {"unit": LUMPED[k][0]} for k, e in ident.estimates.items()},
        "equation_error": {k: vars(e) for k, e in ident.ee.items()},
        "noise": {k: vars(e) | {"unit": NOISE_UNITS[k]} for k, e in ident.noise.items()},
        "nominal": ident.params.as_dict(),
        "specimen": None
        if ident.specimen is None
        else {
            "estimates": {k: vars(e) | {"unit": SPECIMEN_LUMPED[k][0]} for k, e in ident.specimen.estimates.items()},
            "model": {"k": ident.specimen.k, "c": ident.specimen.c, "softening": ident.specimen.softening,
                      "y0": ident.specimen.y0, "x_ref": ident.specimen.x_ref},
            "resolved": {k: ident.specimen.resolved(k) for k in ("specimen_c", "specimen_softening")},
            "nrmse_force": ident.specimen.nrmse_force,
        },
    }
