"""Gain sets: one TOML file per set, one section per controller, SI units.

Shipped: ``configs/gains/tuned.toml`` (the default, tuned on the realistic scenario) and
``configs/gains/paper.toml`` (the paper's Section 4 numbers read in SI). ``--gains NAME|PATH`` selects one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import Field, create_model

from drivers.config_model import unit_of
from hild import paths
from hild.errors import ConfigError, GainsError
from hild.model.controllers import REGISTRY
from hild.tables import Section, check, load_toml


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


#: A gains file: a description and one required section per controller, each its gains class (declared there).
GainsFile: type[Section] = create_model(  # type: ignore[call-overload]
    "GainsFile",
    __base__=Section,
    description=(str, Field("", description="free text")),
    **{section: (gains_cls, ...) for _, gains_cls, section in REGISTRY.values()},
)


def gains_from_dict(raw: dict[str, Any], name: str, source: str = "<gains>") -> GainSet:
    """Validate a gains table; every controller section is required; unknown keys are rejected."""
    missing = [section for _, _, section in REGISTRY.values() if section not in raw]
    if missing:
        raise GainsError(f"{source}: missing section(s) {', '.join('[' + m + ']' for m in missing)}")
    v = check(GainsFile, raw, source, error=GainsError)
    gains = {cname: getattr(v, section) for cname, (_, _, section) in REGISTRY.items()}
    return GainSet(name=name, gains=gains, source=source)


def load_gains(name_or_path: str) -> GainSet:
    """Load a shipped gain set by name (``tuned``, ``paper``) or a gains file by path."""
    try:
        path = paths.resolve(name_or_path, "gains")
        raw = load_toml(path)
    except ConfigError as err:
        raise GainsError(str(err)) from err
    return gains_from_dict(raw, Path(path).stem, str(path))


def _keys(gains_cls: Any) -> list[str]:
    """The keys of a gains class, its own gains first (as in the files), then the shared ones."""
    return [*gains_cls.positional, *(k for k in gains_cls.model_fields if k not in gains_cls.positional)]


def gains_to_toml(gs: GainSet, description: str = "") -> str:
    """Render a gain set as TOML that :func:`load_gains` reads back (written by tomli_w: any description,
    quotes and backslashes included, is quoted correctly). Units are SI, as each gains class declares them."""
    doc: dict[str, Any] = {}
    if description:
        doc["description"] = description
    header = ["# A gain set of hild, SI units:"]
    for cname, (_, gains_cls, section) in REGISTRY.items():
        g = gs.gains[cname]
        doc[section] = {k: float(getattr(g, k)) for k in _keys(gains_cls)}
        units = (f"{k} {unit_of(gains_cls.model_fields[k])}" for k in _keys(gains_cls))
        header.append(f"#   [{section}] " + ", ".join(units))
    return "\n".join(header) + "\n" + tomli_w.dumps(doc)
