"""Hostile DBC text: the shipped DBC with attacker-chosen strings in each of its text fields, and broken DBCs.

:func:`hostile_cases` puts each :func:`payloads` string into each field of :data:`FIELDS` (message and signal
names through the ``System*LongSymbol`` attributes, which cantools lets replace a name with any string; units;
comments of the database, nodes, messages and signals; value-table labels; node names; the version string).
Several payloads are Python that creates a marker file if it is ever executed, including through the
restricted-builtins escape and a newline that ends a generated comment line; a test asserts the marker never
appears. :func:`bad_dbcs` are DBCs that are unusable for the daemon, each for one reason.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[2] / "configs" / "hild.dbc"


def payloads(marker: Path) -> dict[str, str]:
    """Strings that would do harm if a DBC's text reached code, by name. ``marker`` is what they create."""
    cmd = f"touch {marker}"
    call = f"__import__('os').system('{cmd}')"
    escape = (
        "[c for c in ().__class__.__base__.__subclasses__() if c.__name__ == 'catch_warnings'][0]()"
        f"._module.__builtins__['__import__']('os').system('{cmd}')"
    )
    return {
        "python": call,
        "newline-python": f"V\n    {call}\n    #",
        "newline-escape": f"V\n    {escape}\n    #",
        "quotes": r"""a\"b'c\"\"\"'''""",  # \" is how a DBC string holds a double quote
        "unbalanced quote": 'V" ; BO_ 1 X: 8 Y\n SG_ Z : 0|8@1+ (1,0) [0|1] "',
        "backslashes": "\\n \\x00 \\\\ \\u0041 C:\\Windows",
        "latin-1": "µm °C ±ß",  # what cp1252, cantools' DBC encoding, can hold
        "unicode": "µm °C ✓ \u202e\u200b ﬁ 𝔘",
        "format": "{0.__class__} %s %(x)s ${HOME} $(touch " + str(marker) + ")",
        "control": "a\x00b\x1b[2J\rc\td",
        "long": "x" * 5000,
    }


#: Field -> the DBC lines to add or replace; ``{s}`` is the payload.
FIELDS: dict[str, tuple[str, str]] = {
    # (text of the shipped DBC to replace, its replacement); "" appends the replacement
    "message name": (
        "",
        'BA_DEF_ BO_ "SystemMessageLongSymbol" STRING ;\nBA_ "SystemMessageLongSymbol" BO_ 256 "{s}";',
    ),
    "signal name": (
        "",
        'BA_DEF_ SG_ "SystemSignalLongSymbol" STRING ;\nBA_ "SystemSignalLongSymbol" SG_ 256 VALVE_Command "{s}";',
    ),
    "unit": ('[-10|10] "V" VALVE_AMP', '[-10|10] "{s}" VALVE_AMP'),
    "database comment": ("", 'CM_ "{s}";'),
    "node comment": ("", 'CM_ BU_ RIG "{s}";'),
    "message comment": ("", 'CM_ BO_ 272 "{s}";'),
    "signal comment": ("", 'CM_ SG_ 272 POS_Position "{s}";'),
    "value label": ('VAL_ 256 VALVE_Enable 1 "ENABLE"', 'VAL_ 256 VALVE_Enable 1 "{s}"'),
    "value table label": ('VAL_TABLE_ SensorStatus 1 "SENSOR_FAULT"', 'VAL_TABLE_ SensorStatus 1 "{s}"'),
    "node name": ("", 'BA_DEF_ BU_ "SystemNodeLongSymbol" STRING ;\nBA_ "SystemNodeLongSymbol" BU_ RIG "{s}";'),
    "string attribute": ('BA_ "BusType" "CAN";', 'BA_ "BusType" "{s}";'),
    "version": ('VERSION "hild-can-1.0"', 'VERSION "{s}"'),
}
#: Fields whose text the protocol checks (names must be identifiers, units short printable text).
CHECKED_FIELDS = ("message name", "signal name", "unit")


@dataclass(frozen=True)
class HostileCase:
    field: str
    payload_name: str
    payload: str  #: as the DBC's reader will see it (a ``\\"`` in the file is one ``"``)
    text: str  #: the whole DBC

    @property
    def id(self) -> str:
        return f"{self.field}/{self.payload_name}"


def with_text(field: str, value: str) -> str:
    """The shipped DBC with ``value`` (written as it goes into the file) in ``field``."""
    text = SHIPPED.read_text(encoding="utf-8")
    old, new = FIELDS[field]
    new = new.replace("{s}", value)
    if not old:
        return text.rstrip("\n") + "\n" + new + "\n"
    if old not in text:
        raise AssertionError(f"the shipped DBC no longer has {old!r}: update tests/hostile")
    return text.replace(old, new, 1)


def hostile_cases(marker: Path) -> Iterator[HostileCase]:
    for field in FIELDS:
        for name, value in payloads(marker).items():
            yield HostileCase(field, name, value.replace('\\"', '"'), with_text(field, value))


def write(path: Path, text: str) -> Path:
    """Write a DBC as cp1252 where it can be (cantools' default reading), else as UTF-8 bytes."""
    try:
        path.write_bytes(text.encode("cp1252"))
    except UnicodeEncodeError:
        path.write_bytes(text.encode("utf-8"))
    return path


def _drop_message(text: str, frame_id: int, name: str) -> str:
    lines = text.splitlines(keepends=True)
    out, skipping = [], False
    for line in lines:
        if line.startswith(f"BO_ {frame_id} {name}:"):
            skipping = True
            continue
        if skipping and line.startswith(" SG_ "):
            continue
        skipping = False
        if f" {frame_id} " in line and line.split()[0] in ("CM_", "BA_", "VAL_"):
            continue
        out.append(line)
    return "".join(out)


def bad_dbcs(system_text_file: Path | None = None) -> dict[str, tuple[str, str]]:
    """DBCs the daemon cannot use, by name: ``(text, what the error must name)``.

    ``system_text_file``: a text file of the system to copy (its lines must not be echoed back); default
    ``/etc/passwd``-like lines made here."""
    shipped = SHIPPED.read_text(encoding="utf-8")
    system = (
        system_text_file.read_text(encoding="utf-8", errors="replace")
        if system_text_file is not None
        else "root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n"
    )
    return {
        "garbage": ("\x00\x01 }{ BO_ :: [[[ \xff garbage ;;;\n", "syntax error at line 1"),
        "system text file": (system, "syntax error at line "),
        "truncated": (shipped[: shipped.index("BO_ 272 SENSOR_POSITION") + 30], "GenMsgCycleTime"),
        "missing message": (_drop_message(shipped, 304, "HILD_HEARTBEAT"), "no message 'HILD_HEARTBEAT'"),
        "duplicate ID": (shipped.replace(" 304 ", " 256 "), "ID 0x100 is already used by 'VALVE_COMMAND'"),
        "missing signal": (
            shipped.replace(' SG_ AMP_RxErrors : 16|8@1+ (1,0) [0|255] "frames" HILD\n', ""),
            "'VALVE_STATUS' has signals",
        ),
        "wrong DLC": (shipped.replace("BO_ 256 VALVE_COMMAND: 4 HILD", "BO_ 256 VALVE_COMMAND: 8 HILD"), "CRC"),
        "renamed signal": (shipped.replace("POS_Position", "POS_Pos"), "'SENSOR_POSITION' has signals"),
        "empty": ("", "syntax error at line 1"),
        # numbers no signal can have: cantools reads 1e400 as infinity; each is named with its message and signal
        "factor 1e400": (_signal(shipped, "(1e400,0) [-10|10]"), "signal 'VALVE_Command': factor inf is not finite"),
        "factor 1e-320": (_signal(shipped, "(1e-320,0) [-10|10]"), "factor 9.99989e-321 is outside"),
        "factor 1e20": (_signal(shipped, "(1e20,0) [-10|10]"), "signal 'VALVE_Command': factor 1e+20 is outside"),
        "offset 1e400": (_signal(shipped, "(0.001,1e400) [-10|10]"), "signal 'VALVE_Command': offset inf is not"),
        "offset -1e300": (_signal(shipped, "(0.001,-1e300) [-10|10]"), "signal 'VALVE_Command': offset -1e+300 is"),
        "minimum -1e400": (_signal(shipped, "(0.001,0) [-1e400|10]"), "signal 'VALVE_Command': range [-inf, 10"),
        "maximum 1e300": (_signal(shipped, "(0.001,0) [-10|1e300]"), "signal 'VALVE_Command': range [-10, 1e+300"),
    }


#: The command signal's factor, offset and range as the shipped DBC has them.
_COMMAND_NUMBERS = "(0.001,0) [-10|10]"


def _signal(shipped: str, numbers: str) -> str:
    """The shipped DBC with ``numbers`` (``(factor,offset) [min|max]``) for VALVE_Command."""
    line = ' SG_ VALVE_Command : 0|16@1- '
    assert shipped.count(line + _COMMAND_NUMBERS) == 1
    return shipped.replace(line + _COMMAND_NUMBERS, line + numbers)
