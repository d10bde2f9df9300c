"""TOML files of hild: read them, and check a table against its pydantic model in the project's words.

Every config, scenario, gains and model file is read with :func:`load_toml` (a missing file, a file that is not
UTF-8 or not TOML becomes a :class:`~hild.errors.ConfigError` naming the file and what is wrong) and checked
with :func:`check` against a :class:`hild.configcore.Section` model: all problems of a file are raised
together as one ``ConfigError`` whose lines name the file, the dotted key path, the value and what was
expected (type, choices, range, unit). Unknown keys are refused: a typo never falls back to a default.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from hild.configcore import Section as _Section
from hild.configcore import MAX_FILE_BYTES, parse_toml, problems, read_bounded, read_toml
from hild.configcore import InputFileError
from hild.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class Section(_Section):
    """A config table of hild: made directly with a wrong value, it raises :class:`ConfigError` naming the key."""

    @classmethod
    def refused(cls, err: ValidationError) -> Exception:
        return ConfigError(f"{cls.__name__}: " + "; ".join(problems(err, cls)))


def fail(source: str, lines: list[str], error: type[ConfigError] = ConfigError) -> ConfigError:
    """One error listing ``lines`` under ``source`` (one line inline, several indented below)."""
    return error(f"{source}: " + ("\n  " if len(lines) > 1 else "") + "\n  ".join(lines))


def check(model: type[M], table: object, source: str, prefix: str = "", error: type[ConfigError] = ConfigError) -> M:
    """``table`` validated as ``model``; else ``error`` listing every problem, keys named under ``prefix``."""
    if not isinstance(table, Mapping):
        raise fail(source, [f"[{prefix or 'file'}] must be a table, got {type(table).__name__}"], error)
    try:
        return model.model_validate(dict(table))
    except ValidationError as err:
        raise fail(source, problems(err, model, prefix), error) from err


def load_toml(path: str | Path, *, max_bytes: int = MAX_FILE_BYTES, what: str = "TOML file") -> dict[str, object]:
    """Read a TOML file with :func:`hild.configcore.read_toml`: a missing, non-regular (FIFO, device),
    oversized (over ``max_bytes``, 1 MiB by default), deeply nested, non-UTF-8 or malformed file is a
    :class:`ConfigError` naming it, refused before ``tomllib`` runs wherever a bound is broken."""
    try:
        return read_toml(path, max_bytes=max_bytes, what=what)
    except InputFileError as err:
        raise ConfigError(str(err)) from err


def load_toml_bytes(
    path: str | Path, *, max_bytes: int = MAX_FILE_BYTES, what: str = "TOML file"
) -> tuple[dict[str, object], bytes]:
    """As :func:`load_toml`, with the bytes that were parsed (read once: a digest of them is of what was used)."""
    try:
        data = read_bounded(path, max_bytes=max_bytes, what=what)
        return parse_toml(data, str(path)), data
    except InputFileError as err:
        raise ConfigError(str(err)) from err
