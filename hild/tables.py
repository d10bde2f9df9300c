"""TOML files of hild: read them, and check a table against its pydantic model in the project's words.

Every config, scenario, gains and model file is read with :func:`load_toml` (a missing file, a file that is not
UTF-8 or not TOML becomes a :class:`~hild.errors.ConfigError` naming the file and what is wrong) and checked
with :func:`check` against a :class:`drivers.config_model.Section` model: all problems of a file are raised
together as one ``ConfigError`` whose lines name the file, the dotted key path, the value and what was
expected (type, choices, range, unit). Unknown keys are refused: a typo never falls back to a default.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from drivers.config_model import Section as _Section
from drivers.config_model import problems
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


def check(model: type[M], table: Any, source: str, prefix: str = "", error: type[ConfigError] = ConfigError) -> M:
    """``table`` validated as ``model``; else ``error`` listing every problem, keys named under ``prefix``."""
    if not isinstance(table, Mapping):
        raise fail(source, [f"[{prefix or 'file'}] must be a table, got {type(table).__name__}"], error)
    try:
        return model.model_validate(dict(table))
    except ValidationError as err:
        raise fail(source, problems(err, model, prefix), error) from err


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing, unreadable, non-UTF-8 or malformed file is a :class:`ConfigError` naming it."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: no such file") from err
    except IsADirectoryError as err:
        raise ConfigError(f"{p}: is a directory, not a TOML file") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot be read: {err.strerror}") from err
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{data[err.start]:02x} on line {line}); TOML files are UTF-8"
        ) from err
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
