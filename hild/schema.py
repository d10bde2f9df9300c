"""A small declarative validator for TOML-shaped tables.

Every config, scenario and gains file of hild is checked against a spec made of :class:`Field` and nested
dicts of fields. All problems of a file are collected and raised together as one :class:`~hild.errors.ConfigError`
whose lines name the file, the key path, the value, and the expected type, range or choices. Unknown keys are
rejected: a typo must never fall back silently to a default.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hild.errors import ConfigError
from hild.tables import load_toml

__all__ = ["REQUIRED", "Field", "load_toml", "positive", "validate"]

REQUIRED: Any = object()


@dataclass(frozen=True)
class Field:
    """One key of a table: its type, default, range and unit (for the messages)."""

    kind: type | tuple[type, ...]
    default: Any = REQUIRED
    min: float | None = None
    max: float | None = None
    choices: tuple[Any, ...] | None = None
    unit: str = ""
    min_exclusive: bool = False
    item: type | None = None  # element type when kind is list

    def describe(self) -> str:
        kinds = self.kind if isinstance(self.kind, tuple) else (self.kind,)
        text = " or ".join(_type_name(k) for k in kinds)
        if self.item is not None:
            text += f" of {_type_name(self.item)}"
        if self.choices is not None:
            text += " one of " + ", ".join(repr(c) for c in self.choices)
        if self.min is not None or self.max is not None:
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            text += f" in {'(' if self.min_exclusive else '['}{lo}, {hi}]"
        if self.unit:
            text += f" [{self.unit}]"
        return text


Spec = Mapping[str, "Field | Spec"]


def positive(
    kind: type = float,
    default: Any = REQUIRED,
    *,
    max: float | None = None,
    unit: str = "",
) -> Field:
    """A field that must be > 0."""
    return Field(kind, default=default, min=0.0, min_exclusive=True, max=max, unit=unit)


def _type_name(kind: type) -> str:
    return {float: "number", int: "integer", str: "string", bool: "boolean", list: "array", dict: "table"}.get(
        kind, kind.__name__
    )


def _coerce(value: Any, fld: Field) -> tuple[bool, Any]:
    kinds = fld.kind if isinstance(fld.kind, tuple) else (fld.kind,)
    for kind in kinds:
        if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
            return True, float(value)
        if kind is int and isinstance(value, int) and not isinstance(value, bool):
            return True, value
        if kind is list and isinstance(value, list):
            if fld.item is None:
                return True, value
            ok, items = True, []
            for v in value:
                good, cv = _coerce(v, Field(fld.item))
                ok &= good
                items.append(cv)
            if ok:
                return True, items
            continue
        if kind not in (float, int, list) and isinstance(value, kind):
            return True, value
    return False, value


def _check_range(value: Any, fld: Field) -> bool:
    values = value if isinstance(value, list) else [value]
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if fld.min is not None and (v < fld.min or (fld.min_exclusive and v <= fld.min)):
            return False
        if fld.max is not None and v > fld.max:
            return False
    return True


def validate(table: Mapping[str, Any], spec: Spec, source: str, path: str = "") -> dict[str, Any]:
    """Check ``table`` against ``spec``; return a new dict with defaults filled in.

    Raises :class:`ConfigError` listing every problem found, each naming ``source`` and the key path.
    """
    problems: list[str] = []
    out = _validate(table, spec, path, problems)
    if problems:
        raise ConfigError(f"{source}: " + ("\n  " if len(problems) > 1 else "") + "\n  ".join(problems))
    return out


def _validate(table: Mapping[str, Any], spec: Spec, path: str, problems: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if not isinstance(table, Mapping):
        problems.append(f"[{path}] must be a table, got {type(table).__name__}")
        return out
    for key in table:
        if key not in spec:
            known = ", ".join(sorted(spec)) or "none"
            problems.append(f"unknown key {_join(path, key)!r} (known keys here: {known})")
    for key, sub in spec.items():
        where = _join(path, key)
        if isinstance(sub, Mapping):
            out[key] = _validate(table.get(key, {}), sub, where, problems)
            continue
        if key not in table:
            if sub.default is REQUIRED:
                problems.append(f"missing key {where!r}: expected {sub.describe()}")
            else:
                out[key] = sub.default
            continue
        ok, value = _coerce(table[key], sub)
        if not ok:
            problems.append(f"{where} = {table[key]!r}: expected {sub.describe()}")
        elif sub.choices is not None and value not in sub.choices:
            problems.append(f"{where} = {value!r}: expected {sub.describe()}")
        elif not _check_range(value, sub):
            problems.append(f"{where} = {value!r}: out of range, expected {sub.describe()}")
        else:
            out[key] = value
    return out


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key
