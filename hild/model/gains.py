"""Gain sets: one TOML file per set, one section per controller, SI units.

Shipped: ``configs/gains/tuned.toml`` (the default, tuned on the realistic scenario) and
``configs/gains/paper.toml`` (the paper's Section 4 numbers read in SI). ``--gains NAME|PATH`` selects one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from hild import paths
from hild.errors import ConfigError, GainsError
from hild.model.controllers import REGISTRY
from hild.schema import Field, load_toml, validate


@dataclass(frozen=True)
class GainSet:
    """The gains of every controller, as read from one file."""

    name: str
    gains: dict[str, Any]  # controller name -> gains dataclass
    source: str = ""

    def for_controller(self, controller: str) -> Any:
        try:
            return self.gains[controller]
        except KeyError as err:
            raise GainsError(f"{self.source or self.name}: no gains for controller {controller!r}") from err


def _spec() -> dict[str, Any]:
    spec: dict[str, Any] = {"description": Field(str, default="")}
    for _, gains_cls, section in REGISTRY.values():
        spec[section] = dict(gains_cls.SPEC)  # type: ignore[attr-defined]
    return spec


def gains_from_dict(raw: dict[str, Any], name: str, source: str = "<gains>") -> GainSet:
    """Validate a gains table; every controller section is required; unknown keys are rejected."""
    missing = [section for _, _, section in REGISTRY.values() if section not in raw]
    if missing:
        raise GainsError(f"{source}: missing section(s) {', '.join('[' + m + ']' for m in missing)}")
    try:
        v = validate(raw, _spec(), source)
    except ConfigError as err:
        raise GainsError(str(err)) from err
    gains = {}
    for cname, (_, gains_cls, section) in REGISTRY.items():
        gains[cname] = gains_cls(**v[section])
    return GainSet(name=name, gains=gains, source=source)


def load_gains(name_or_path: str) -> GainSet:
    """Load a shipped gain set by name (``tuned``, ``paper``) or a gains file by path."""
    try:
        path = paths.resolve(name_or_path, "gains")
        raw = load_toml(path)
    except ConfigError as err:
        raise GainsError(str(err)) from err
    return gains_from_dict(raw, Path(path).stem, str(path))


def gains_to_toml(gs: GainSet, description: str = "") -> str:
    """Render a gain set as TOML that :func:`load_gains` reads back (written by tomli_w: any description,
    quotes and backslashes included, is quoted correctly). Units are SI, as each gains class declares them."""
    doc: dict[str, Any] = {}
    if description:
        doc["description"] = description
    for cname, (_, gains_cls, section) in REGISTRY.items():
        g = gs.gains[cname]
        doc[section] = {name: float(getattr(g, name)) for name in gains_cls.SPEC}  # type: ignore[attr-defined]
    units = "; ".join(
        f"[{section}] " + ", ".join(f"{n} {f.unit}" for n, f in cls.SPEC.items() if f.unit)  # type: ignore[attr-defined]
        for _, cls, section in REGISTRY.values()
    )
    return f"# A gain set of hild (SI units: {units})\n" + tomli_w.dumps(doc)
