"""Bounded reading of input files: regular files only, size from the open descriptor, TOML pre-scanned.

Every file an operator or a request names (a test program, a drive file) is read here, so that no input can hang
the reader (a FIFO), grow it without end (``/dev/zero``: its size reads 0) or make the TOML parser run away (a
20,000-part dotted key costs tomllib 1.6 GB and 12 s; 500 nested arrays raise RecursionError)::

    data = read_bounded(path, 64 << 20, what="drive file", shown="road.csv")   # bytes, or ConfigError
    table = read_toml_bounded(path, 1 << 20, max_depth=32, what="program file")

A refusal names the file as the caller shows it (``shown``), what is wrong and the bound; it never quotes the
file's bytes.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Any

from hild.errors import ConfigError

#: Dots outside strings and numbers on one line of a TOML file (the parts of its dotted keys, in all).
MAX_KEY_DOTS = 32
#: Nesting of arrays and inline tables in a TOML file.
MAX_TOML_DEPTH = 32

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISDIR, "a directory"), (stat.S_ISSOCK, "a socket"))  # fmt: skip


def read_bounded(path: str | os.PathLike[str], max_bytes: int, *, what: str = "file", shown: str = "") -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes``; :class:`ConfigError` otherwise.

    Opened without following a symbolic link in its last part and without blocking (a FIFO opens at once and
    is refused), checked on the open descriptor (regular file, size), read to at most ``max_bytes + 1`` bytes
    (a file that grows past the bound while read is refused too)."""
    name = shown or str(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError as err:
        raise ConfigError(f"{name}: no such {what}") from err
    except OSError as err:
        raise ConfigError(f"{name}: {what} cannot be opened: {err.strerror or type(err).__name__}") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _KINDS if test(st.st_mode)), "not a regular file")
            raise ConfigError(f"{name}: {what} is {kind}: expected a regular file")
        if st.st_size > max_bytes:
            raise ConfigError(f"{name}: {what} of {st.st_size} bytes, above the bound of {max_bytes} bytes")
        chunks: list[bytes] = []
        got = 0
        while got <= max_bytes:
            chunk = os.read(fd, min(max_bytes + 1 - got, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        if got > max_bytes:
            raise ConfigError(f"{name}: {what} grew past the bound of {max_bytes} bytes while it was read")
        return b"".join(chunks)
    except OSError as err:
        raise ConfigError(f"{name}: {what} cannot be read: {err.strerror or type(err).__name__}") from err
    finally:
        os.close(fd)


def copy_bounded(path: str | os.PathLike[str], dest: str | os.PathLike[str], max_bytes: int) -> str:
    """Copy the regular file ``path`` (at most ``max_bytes``) to ``dest`` a megabyte at a time, the GIL released
    in every read, write and hash of a chunk; returns the sha256 of what was copied. :class:`ConfigError` as
    :func:`read_bounded` otherwise (``dest`` then may hold part of the file: the caller removes it)."""
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as err:
        raise ConfigError(f"{path}: cannot be opened: {err.strerror or type(err).__name__}") from err
    digest = hashlib.sha256()
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
            raise ConfigError(f"{path}: not a regular file of at most {max_bytes} bytes")
        got = 0
        with open(dest, "wb") as out:
            while chunk := os.read(fd, 1 << 20):
                got += len(chunk)
                if got > max_bytes:
                    raise ConfigError(f"{path}: grew past the bound of {max_bytes} bytes while it was copied")
                digest.update(chunk)
                out.write(chunk)
    except OSError as err:
        raise ConfigError(f"{path}: cannot be copied: {err.strerror or type(err).__name__}") from err
    finally:
        os.close(fd)
    return digest.hexdigest()


# Strings and comments (skipped), brackets, newlines and dots that are not a decimal point.
_TOKENS = re.compile(
    rb'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*'
    rb"|[\[\]{}\n]|(?<![0-9])\.|\.(?![0-9])",
    re.S,
)


def toml_prescan(data: bytes, *, max_depth: int = MAX_TOML_DEPTH, max_dots: int = MAX_KEY_DOTS) -> str:
    """What makes ``data`` too costly to parse (too deep, too many dotted-key parts on a line), or ``""``.

    A linear scan before tomllib sees the text; strings and comments are skipped, so brackets and dots inside
    them do not count."""
    depth = top = dots = 0
    line = 1
    for m in _TOKENS.finditer(data):
        tok = m.group()
        c = tok[:1]
        if c in (b"[", b"{"):
            depth += 1
            if depth > max_depth:
                return f"line {line}: arrays or tables nested deeper than {max_depth}"
            top = max(top, depth)
        elif c in (b"]", b"}"):
            depth = max(0, depth - 1)
        elif c == b"\n":
            line += 1
            dots = 0
        elif c == b".":
            dots += 1
            if dots > max_dots:
                return f"line {line}: more than {max_dots} dotted-key parts on one line"
        elif c in (b'"', b"'"):
            line += tok.count(b"\n")
    return ""


def read_toml_bounded(
    path: str | os.PathLike[str],
    max_bytes: int,
    max_depth: int = MAX_TOML_DEPTH,
    *,
    what: str = "TOML file",
    shown: str = "",
) -> dict[str, Any]:
    """The table of the TOML file ``path``: read by :func:`read_bounded`, UTF-8, pre-scanned
    (:func:`toml_prescan`), then parsed. :class:`ConfigError` naming the file and the bound otherwise."""
    name = shown or str(Path(path))
    data = read_bounded(path, max_bytes, what=what, shown=shown)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{name}: not UTF-8 text (at byte {err.start}); TOML files are UTF-8") from err
    problem = toml_prescan(data, max_depth=max_depth)
    if problem:
        raise ConfigError(f"{name}: {what} refused before parsing: {problem}")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:  # tomllib's messages name the line and column, not the text
        raise ConfigError(f"{name}: not valid TOML: {err}") from err
    except RecursionError as err:
        raise ConfigError(f"{name}: {what} nested too deeply to parse") from err
