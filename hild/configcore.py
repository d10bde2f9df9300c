"""Config tables declared once, as pydantic v2 models, and their errors in the project's words.

A section of a TOML file is a :class:`Section`: frozen, unknown keys refused, every float finite, strict types
(``1`` is not ``true``, ``"5"`` is not a number; an integer is accepted for a float). Each key is declared
exactly once, with its type, bound, default, unit and doc::

    rate: float = Field(1000.0, ge=100.0, le=10000.0, description="loop rate", json_schema_extra={"unit": "Hz"})

:func:`problems` turns a :class:`pydantic.ValidationError` into one line per problem, each naming the dotted key
path, the value given and what was expected (type, choices, range and unit, read back from the model), in
the form the project's messages have always had::

    loop.rate = 50.0: out of range, expected number in [100, 10000] [Hz]
    unknown key 'loop.rat' (known keys here: duration, overrun_streak_trip, rate, spin_margin, wait)
    missing key 'scenario.name': expected string

Why pydantic: it reports every error of a table at once, each with its location, from one declaration that
is also the default, the bound and the doc; the alternatives weighed (msgspec: fast, but stops at the first
error; attrs+cattrs: two libraries and hand-written bound validators; voluptuous/cerberus: a second schema
beside the dataclass, which is what is being removed) do not. Its own message lines (and documentation URLs)
are never shown. The bounded file reader (:func:`read_bounded`) is the one reader of configs, DBCs, programs and
drive files. This module is the bottom layer (the import contract in pyproject.toml): ``drivers`` declares its
``[can]`` section with it, ``hild.model`` the parameters, gains and laws' tables; it imports neither.
"""

from __future__ import annotations

import dataclasses
import os
import re
import stat
import sys
import tomllib
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar, Literal, Self

import annotated_types
from pydantic import BaseModel, ConfigDict, JsonValue, ValidationError
from pydantic.fields import FieldInfo

JsonDict = dict[str, JsonValue]

__all__ = [
    "MAX_FILE_BYTES", "MAX_TOML_DEPTH", "MAX_TOML_KEY_PARTS", "SECTION_CONFIG", "InputFileError", "Section",
    "describe", "field_table", "parse_toml", "prescan_toml", "problems", "read_bounded", "read_toml", "unit", "unit_of",
]  # fmt: skip


class InputFileError(ValueError):
    """A file could not be read as what it must be: missing, not a regular file (a FIFO, a device), larger than
    its bound, nested deeper than a parser is given, not UTF-8, not TOML. The file is refused before a parser
    sees it whenever a bound is broken. The message names the file, the value and the limit, never its text."""


#: The model config of every section: frozen, unknown keys refused, no NaN or infinity, strict types.
SECTION_CONFIG = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True, validate_default=False)


_PLAIN: dict[type, Any] = {}


class Section(BaseModel):
    """Base of every config table: see the module docstring.

    Made directly (``CanConfig(channel="x")``), a wrong value raises what :meth:`refused` makes of the
    :class:`~pydantic.ValidationError` (a section overrides it to raise its package's config error). Nested in
    another model, the outer model's validation reports it with its full key path instead.
    """

    model_config = SECTION_CONFIG
    #: Keys that may also be given by position, in this order (``FaultSpec("drop", "position", at=1.0)``).
    positional: ClassVar[tuple[str, ...]] = ()

    def __init__(self, /, *args: object, **data: object) -> None:
        if len(args) > len(self.positional):
            raise TypeError(
                f"{type(self).__name__} takes at most {len(self.positional)} positional arguments "
                f"({', '.join(self.positional) or 'none'}), got {len(args)}"
            )
        for name, value in zip(self.positional, args, strict=False):
            if name in data:
                raise TypeError(f"{type(self).__name__} got {name!r} by position and by keyword")
            data[name] = value
        try:
            super().__init__(**data)
        except ValidationError as err:
            exc = self.refused(err)
            if exc is err:
                raise
            raise exc from err

    # Validation of a nested section, or model_validate, must not run this __init__ (pydantic's own flag, as
    # RootModel sets it): it only translates the error of a direct construction.
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    @classmethod
    def refused(cls, err: ValidationError) -> Exception:
        """The error a direct construction raises for ``err`` (default: ``err`` itself)."""
        return err

    def plain(self) -> Any:
        """The same values as a frozen, slotted dataclass instance, for a hot path (a supervisor or a control
        law reading its limits or gains every cycle). ``BaseModel`` defines ``__getattr__``, which keeps the
        interpreter from specialising attribute reads: a field read of a model costs ~4-6x one of a slotted
        dataclass (measured: ``benchmarks/bench_config.py --reads``). The dataclass is generated from the model
        (its fields, in order), so nothing is declared twice."""
        cls = type(self)
        view = _PLAIN.get(cls)
        if view is None:
            view = _PLAIN[cls] = dataclasses.make_dataclass(
                f"{cls.__name__}Values", [(k, Any) for k in cls.model_fields], frozen=True, slots=True
            )
        return view(**{k: getattr(self, k) for k in cls.model_fields})

    def replace(self, **changes: object) -> Self:
        """A copy with ``changes``, validated like any other (``model_copy`` would not check them)."""
        return type(self)(**{**{k: getattr(self, k) for k in type(self).model_fields}, **changes})


def unit(name: str) -> JsonDict:
    """``json_schema_extra`` of a field with a unit: ``Field(..., json_schema_extra=unit("Hz"))``."""
    return {"unit": name}


_TYPE_NAMES = {float: "number", int: "integer", str: "string", bool: "boolean", list: "array", dict: "table",
               tuple: "array", Path: "path"}  # fmt: skip


def _num(x: float) -> str:
    """A bound as written in a config: ``1000000``, ``0.0002``, ``4e+07``."""
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e7):
        return str(int(x))
    return f"{x:g}"


def _type_text(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _type_text(typing.get_args(tp)[0])
    if origin is Literal:
        return "string one of " + ", ".join(repr(c) for c in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) for a in typing.get_args(tp) if a is not type(None))
    if origin in (list, tuple):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return "array" + (f" of {_type_text(args[0])}" if args else "")
    if origin is dict:
        return "table"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return "table"
    return _TYPE_NAMES.get(tp, getattr(tp, "__name__", str(tp)))


def _bounds(metadata: list[Any]) -> str:
    lo: Any = None
    hi: Any = None
    lo_open = hi_open = False
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            lo = m.ge
        elif isinstance(m, annotated_types.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, annotated_types.Le):
            hi = m.le
        elif isinstance(m, annotated_types.Lt):
            hi, hi_open = m.lt, True
    if lo is None and hi is None:
        return ""
    lo_t = "-inf" if lo is None else _num(lo)
    hi_t = "inf" if hi is None else _num(hi)
    return f" in {'(' if lo_open else '['}{lo_t}, {hi_t}{')' if hi_open else ']'}"


def _item_metadata(tp: Any) -> list[Any]:
    """Bounds of the items of ``list[Annotated[int, Field(ge=0)]]``."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (list, tuple) and args and typing.get_origin(args[0]) is typing.Annotated:
        return [m for a in typing.get_args(args[0])[1:] for m in getattr(a, "metadata", [a])]
    return []


def unit_of(fld: FieldInfo) -> str:
    """The unit a field declares (``json_schema_extra=unit(...)``), or ``""``."""
    extra = fld.json_schema_extra
    value = extra.get("unit") if isinstance(extra, dict) else None
    return value if isinstance(value, str) else ""


def describe(fld: FieldInfo) -> str:
    """What a field expects: ``number in [100, 10000] [Hz]``."""
    text = _type_text(fld.annotation) + _bounds(list(fld.metadata) or _item_metadata(fld.annotation))
    lo = next((m.min_length for m in fld.metadata if isinstance(m, annotated_types.MinLen)), 0)
    hi = next((m.max_length for m in fld.metadata if isinstance(m, annotated_types.MaxLen)), None)
    if text.startswith("string") and lo > 0:
        text = "non-empty " + text
    elif text.startswith("array") and (lo > 0 or hi is not None):
        if hi is None:
            text += f" (at least {lo} items)"
        else:
            text += f" (at most {hi} items)" if lo == 0 else f" ({lo}..{hi} items)"
    return text + (f" [{unit_of(fld)}]" if unit_of(fld) else "")


def field_table(model: type[BaseModel], title: str = "") -> str:
    """A reST table of a section's keys (key, expected, default, doc), generated from the model."""
    rows = [("key", "expected", "default", "meaning")]
    for name, fld in model.model_fields.items():
        default = "(required)" if fld.is_required() else repr(fld.get_default(call_default_factory=True))
        rows.append((name, describe(fld), default, fld.description or ""))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    rule = "  ".join("=" * w for w in widths)
    lines = [title] if title else []
    lines.append(rule)
    for i, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if i == 0:
            lines.append(rule)
    lines.append(rule)
    return "\n".join(lines)


def _model_of(tp: Any) -> type[BaseModel] | None:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return tp
    for a in typing.get_args(tp):
        m = _model_of(a)
        if m is not None:
            return m
    return None


def _walk(model: type[BaseModel], loc: tuple[Any, ...]) -> tuple[type[BaseModel] | None, FieldInfo | None]:
    """The model holding the key ``loc`` ends at, and its field: None when that key is not a field (unknown).

    A list index or a dict key (``faults[0]``, ``trajectories.NAME``) keeps the field of its container."""
    current: type[BaseModel] | None = model
    holder: type[BaseModel] | None = model
    fld: FieldInfo | None = None
    for i, part in enumerate(loc):
        last = i == len(loc) - 1
        if current is not None and isinstance(part, str) and part in current.model_fields:
            holder, fld = current, current.model_fields[part]
            current = _model_of(fld.annotation)
        elif last and isinstance(part, str) and current is not None:
            return current, None
    return holder, fld


def _path(prefix: str, loc: tuple[Any, ...]) -> str:
    text = prefix
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text = f"{text}.{part}" if text else str(part)
    return text


_RANGE_TYPES = {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number"}


def problems(err: ValidationError, model: type[BaseModel], prefix: str = "") -> list[str]:
    """One line per error of ``err`` (raised validating ``model``), each naming the key path under ``prefix``."""
    return list(_lines(err, model, prefix))


#: Longest repr of a wrong value in a message (a path is shown whole; a 100,000-item list as a gain is cut).
MAX_SHOWN = 400


class _Shown:
    """A wrong value as a message shows it: its repr, cut to :data:`MAX_SHOWN` characters."""

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value

    def __repr__(self) -> str:
        text = _repr(self.value)
        return text if len(text) <= MAX_SHOWN else f"{text[: MAX_SHOWN - 20]}... ({len(text)} characters)"


def _repr(value: Any) -> str:
    """``repr(value)``; an integer longer than Python's decimal repr (``0x`` and 5000 digits in a TOML file: more
    than 4300 decimal digits, a ValueError) shown by its size, in the list or table that holds it too."""
    try:
        return repr(value)
    except ValueError:
        if isinstance(value, int):
            return f"an integer of {value.bit_length()} bits"
        if isinstance(value, list | tuple):
            return "[" + ", ".join(map(_repr, value)) + "]"
        if isinstance(value, dict):
            return "{" + ", ".join(f"{_repr(k)}: {_repr(v)}" for k, v in value.items()) + "}"
        return f"a {type(value).__name__}"


def _lines(err: ValidationError, model: type[BaseModel], prefix: str) -> Iterator[str]:
    seen: set[str] = set()
    for e in err.errors(include_url=False):
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and ("[" in p or p.startswith("function-"))))
        where = _path(prefix, loc)
        parent, fld = _walk(model, loc)
        kind = e["type"]
        value = _Shown(e.get("input"))
        if kind == "extra_forbidden":
            known = ", ".join(sorted(parent.model_fields)) if parent is not None and fld is None else ""
            line = f"unknown key {_Shown(where)!r} (known keys here: {known or 'none'})"  # a 1 MiB key is cut
        elif kind == "missing":
            line = f"missing key {where!r}" + (f": expected {describe(fld)}" if fld is not None else "")
        elif kind == "value_error":
            msg = e["msg"].removeprefix("Value error, ")
            # a check of a whole table names its keys in its message; one of a key gets the key and value first
            line = msg if fld is None or isinstance(value.value, dict) else f"{where} = {value!r}: {msg}"
        elif kind == "assertion_error":
            line = f"{where}: {e['msg'].removeprefix('Assertion failed, ')}"
        elif fld is not None and isinstance(loc[-1], int) and fld.description:
            # an item of an array: what an item is, from the field's doc ("[time s, position m] waypoints")
            range_word = "out of range, " if kind in _RANGE_TYPES else ""
            line = f"{where} = {value!r}: {range_word}expected {fld.description}"
        elif fld is not None:
            range_word = "out of range, " if kind in _RANGE_TYPES else ""
            line = f"{where} = {value!r}: {range_word}expected {describe(fld)}"
        elif kind == "model_type" or kind == "dict_type":
            line = f"[{where}] must be a table, got {type(value.value).__name__}"
        else:
            line = f"{where} = {value!r}: {e['msg'].lower()}"
        if line not in seen:
            seen.add(line)
            yield line


# --- bounded reading of the files configs are made of ----------------------------------------------------------
#
# Every TOML file (daemon, scenario, gains, excitation, emulator configs) and every DBC is read through
# :func:`read_bounded`: opened without blocking (a FIFO cannot hang the open), checked with ``fstat`` on the
# open descriptor to be a regular file (no FIFO, socket, /dev/zero or /dev/urandom) no larger than its bound,
# and read to at most one byte past that bound (a file that grows while read is refused too). A TOML text is
# then pre-scanned (:func:`prescan_toml`) before ``tomllib`` runs: tomllib recurses once per level of nested
# arrays and inline tables (500 levels: RecursionError) and takes time and memory that grow faster than
# linearly with the parts of a dotted key (one key of 20,000 parts in a 40 KB file: 1.6 GB and 12 s).

#: Largest config, scenario, gains or DBC file read [bytes]: the shipped ones are 1-10 KB.
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of arrays and inline tables in a TOML file (a scenario's waypoints use 2).
MAX_TOML_DEPTH = 32
#: Most parts of one dotted key or table header (``[trajectories.sine]`` has 2).
MAX_TOML_KEY_PARTS = 16

_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
)  # fmt: skip


def read_bounded(
    path: str | os.PathLike[str],
    *,
    max_bytes: int = MAX_FILE_BYTES,
    what: str = "file",
    shown: str = "",
    nofollow: bool = False,
) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them; else :class:`InputFileError`
    naming the file, what it is and the bound. Opened with ``O_NONBLOCK`` (opening a FIFO does not wait for a
    writer) and checked with ``fstat`` on the open descriptor, so that what is checked is what is read.
    ``shown``: the name messages give the file (default its path), e.g. as a request named it; ``nofollow``: a
    symbolic link as the last part of the path is refused (for files confined to a folder by their real path)."""
    p = shown or os.fspath(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC | (os.O_NOFOLLOW if nofollow else 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError as err:
        raise InputFileError(f"{p}: no such {what}") from err
    except OSError as err:
        raise InputFileError(f"{p}: cannot be read: {err.strerror}") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((name for test, name in _FILE_KINDS if test(st.st_mode)), "not a regular file")
            raise InputFileError(f"{p}: is {kind}, not a {what} (a {what} must be a regular file)")
        if st.st_size > max_bytes:
            raise InputFileError(f"{p}: {st.st_size} bytes, more than the {max_bytes}-byte bound of a {what}")
        chunks: list[bytes] = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 16))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        if left <= 0:
            raise InputFileError(f"{p}: grew past the {max_bytes}-byte bound of a {what} while it was read")
        return b"".join(chunks)
    except IsADirectoryError as err:
        raise InputFileError(f"{p}: is a directory, not a {what}") from err
    except OSError as err:
        raise InputFileError(f"{p}: cannot be read: {err.strerror}") from err
    finally:
        os.close(fd)


# a token that changes what the scanner is in: strings, comments, brackets, braces, key separators, lines
_TOML_TOKEN = re.compile(r"\"\"\"|'''|[\"'#\[\]{}=,.\n]")
_BASIC_END = re.compile(r'\\.|"|\n', re.S)
_MULTI_BASIC_END = re.compile(r'\\.|"""', re.S)


def _skip_string(text: str, i: int, tok: str) -> int:
    """The index just past the string starting at ``text[i]`` (opened by ``tok``); ``len(text)`` if unclosed."""
    n = len(text)
    if tok == "'":
        end = text.find("'", i + 1)
        nl = text.find("\n", i + 1)
        return n if end < 0 else (nl if 0 <= nl < end else end + 1)  # unclosed on its line: tomllib refuses
    if tok == "'''":
        end = text.find("'''", i + 3)
        if end < 0:
            return n
        end, extra = end + 3, 0
        while end < n and extra < 2 and text[end] == "'":  # up to two more quotes belong to the content
            end, extra = end + 1, extra + 1
        return end
    pattern = _BASIC_END if tok == '"' else _MULTI_BASIC_END
    pos = i + len(tok)
    while True:
        m = pattern.search(text, pos)
        if m is None:
            return n
        if m.group() == "\n":
            return m.start()
        if not m.group().startswith("\\"):
            end = m.end()
            if tok == '"""':
                extra = 0
                while end < n and extra < 2 and text[end] == '"':
                    end, extra = end + 1, extra + 1
            return end
        pos = m.end()


def prescan_toml(text: str, *, max_depth: int = MAX_TOML_DEPTH, max_key_parts: int = MAX_TOML_KEY_PARTS) -> str:
    """What makes ``text`` too costly to hand to ``tomllib``, or ``""``: arrays and inline tables nested deeper
    than ``max_depth``, or a dotted key (or table header) of more than ``max_key_parts`` parts. One pass over
    the tokens that matter (strings and comments are skipped as TOML defines them); it checks nothing else,
    which ``tomllib`` does next."""
    stack: list[str] = []  # "a" array, "t" inline table
    in_key, header, line_start = True, False, True
    parts, line, pos, n = 1, 1, 0, len(text)
    while pos < n:
        m = _TOML_TOKEN.search(text, pos)
        if m is None:
            return ""
        tok, i = m.group(), m.start()
        if line_start and text[pos:i].strip(" \t\r"):
            line_start = False
        pos = m.end()
        if tok == "\n":
            line += 1
            if not stack:
                in_key, header, line_start, parts = True, False, True, 1
        elif tok == "#":
            end = text.find("\n", pos)
            pos = n if end < 0 else end
        elif tok in ('"', "'", '"""', "'''"):
            pos = _skip_string(text, i, tok)
            line += text.count("\n", i, pos)
            line_start = False
        elif tok == "[" and line_start and not stack:
            header, in_key, line_start, parts = True, True, False, 1
            if text.startswith("[", pos):
                pos += 1
        elif tok == ".":
            if in_key:
                parts += 1
                if parts > max_key_parts:
                    return f"line {line}: a dotted key of more than {max_key_parts} parts (the bound of a key)"
        elif tok == "=":
            if in_key and not header:
                in_key = False
        elif tok in "[{":
            line_start = False
            if not in_key:
                stack.append("a" if tok == "[" else "t")
                if len(stack) > max_depth:
                    return f"line {line}: arrays or inline tables nested more than {max_depth} deep (the bound)"
                if tok == "{":
                    in_key, parts = True, 1
        elif tok == "]":
            if header:
                header, in_key = False, False
            elif stack and stack[-1] == "a":
                stack.pop()
        elif tok == "}":
            if stack and stack[-1] == "t":
                stack.pop()
                in_key = False
        elif tok == "," and stack and stack[-1] == "t":
            in_key, parts = True, 1
    return ""


def read_toml(
    path: str | os.PathLike[str],
    *,
    max_bytes: int = MAX_FILE_BYTES,
    what: str = "TOML file",
    max_depth: int = MAX_TOML_DEPTH,
    max_key_parts: int = MAX_TOML_KEY_PARTS,
    shown: str = "",
    nofollow: bool = False,
) -> dict[str, object]:
    """The table of the TOML file ``path``, read with :func:`read_bounded` (``shown``, ``nofollow`` as there) and
    pre-scanned with :func:`prescan_toml` before ``tomllib`` parses it; :class:`InputFileError` naming the file
    otherwise (a missing, non-regular, oversized, deeply nested, non-UTF-8 or malformed file). Errors never quote
    the file."""
    p = shown or os.fspath(path)
    data = read_bounded(path, max_bytes=max_bytes, what=what, shown=p, nofollow=nofollow)
    return parse_toml(data, p, max_depth=max_depth, max_key_parts=max_key_parts)


def parse_toml(
    data: bytes, source: str, *, max_depth: int = MAX_TOML_DEPTH, max_key_parts: int = MAX_TOML_KEY_PARTS
) -> dict[str, object]:
    """``data`` (the bytes of the file ``source``, already read within its bound) pre-scanned and parsed as
    :func:`read_toml` does."""
    p = source
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise InputFileError(
            f"{p}: not UTF-8 text (byte 0x{data[err.start]:02x} on line {line}); TOML files are UTF-8"
        ) from err
    problem = prescan_toml(text, max_depth=max_depth, max_key_parts=max_key_parts)
    if problem:
        raise InputFileError(f"{p}: refused before parsing: {problem}")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputFileError(f"{p}: not valid TOML: {err}") from err
    except ValueError as err:  # tomllib's int() of a decimal integer longer than Python reads: not its own error
        raise InputFileError(
            f"{p}: not valid TOML: an integer of more than {sys.get_int_max_str_digits()} digits "
            "(the bound of a number)"
        ) from err
    except RecursionError as err:  # not reached within the bounds above; kept so that it can never escape
        raise InputFileError(f"{p}: nested too deep for the TOML parser") from err
