"""Gain sets: one TOML file per set, one section per controller it tunes, SI units.

Shipped: ``configs/gains/tuned.toml`` (the default, tuned on the realistic scenario) and
``configs/gains/paper.toml`` (the paper's Section 4 numbers read in SI). ``--gains NAME|PATH`` selects one.

A file holds the sections of the laws it tunes (``[pid]``, ``[eso_bsmc]``: the law's name with ``-`` as ``_``).
A law without a section runs on its declared default gains, with a warning naming the file; a law that
declares none (a required gain: every shipped law, whose gains depend on the rig) is refused, naming the
section. A section no registered law owns is refused (a typo never falls back to defaults). The force laws
(``[pid_force]``, ``[eso_force]``) declare defaults: a file without their sections loads as before and they run on
their defaults, said once.
"""

from __future__ import annotations

import logging
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import ValidationError

from hild import paths
from hild.configcore import problems, unit_of
from hild.errors import ConfigError, GainsError
from hild.model.controllers import REGISTRY, section_of
from hild.tables import Section, fail, load_toml

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GainSet:
    """The gains of the controllers one file tunes."""

    name: str
    gains: dict[str, Section]  # controller name -> its gains model, for the sections the file holds
    source: str = ""
    _said: set[str] = field(default_factory=set, compare=False, repr=False)  # laws warned of running on defaults

    def available(self, mode: str = "position") -> list[str]:
        """The registered laws of ``mode`` (``"position"`` or ``"force"``) this set gives gains for: those it has a
        section for, and those with defaults."""
        return [n for n in REGISTRY.names(mode) if n in self.gains or REGISTRY[n].defaults is not None]

    def for_controller(self, controller: str) -> Section:
        """The file's gains for ``controller``, else the law's default gains (a warning), else GainsError."""
        g = self.gains.get(controller)
        if g is not None:
            return g
        entry = REGISTRY[controller]
        if entry.defaults is None:
            raise GainsError(
                f"{self.source or self.name}: no [{entry.section}] section for controller {controller!r}, which "
                f"declares no default gains (it needs {', '.join(entry.required)})"
            )
        if controller not in self._said:
            self._said.add(controller)
            log.warning("%s: no [%s] section: controller %r runs on its default gains", self.source or self.name,
                        entry.section, controller)  # fmt: skip
        return entry.defaults


def gains_from_dict(raw: dict[str, object], name: str, source: str = "<gains>") -> GainSet:
    """Validate a gains table: ``description`` and sections of registered laws, each checked against the law's
    gains model; every problem of the file is listed together."""
    laws = {section_of(n): n for n in REGISTRY}
    lines: list[str] = []
    gains: dict[str, Any] = {}
    for key, table in raw.items():
        if key == "description":
            if not isinstance(table, str):
                lines.append(f"description = {reprlib.repr(table)}: expected a string")
        elif key not in laws:
            known = ", ".join(f"[{s}]" for s in laws)
            lines.append(f"[{reprlib.repr(key)[1:-1]}]: no controller has this section (expected {known})")
        elif not isinstance(table, dict):
            lines.append(f"[{key}] must be a table, got {type(table).__name__}")
        else:
            model = REGISTRY[laws[key]].gains
            try:
                gains[laws[key]] = model.model_validate(table)
            except ValidationError as err:
                lines.extend(problems(err, model, key))
    if lines:
        raise fail(source, lines, GainsError)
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
    for cname, g in gs.gains.items():
        entry = REGISTRY[cname]
        doc[entry.section] = {k: float(getattr(g, k)) for k in _keys(entry.gains)}
        units = (f"{k} {unit_of(entry.gains.model_fields[k])}" for k in _keys(entry.gains))
        header.append(f"#   [{entry.section}] " + ", ".join(units))
    return "\n".join(header) + "\n" + tomli_w.dumps(doc)
