"""Python source of the fast pack/decode functions of one message, generated from its :class:`MessageLayout`.

Each message gets two straight-line functions, compiled once at load time (:mod:`drivers.codec`):

``pack(counter, v0, v1, ...) -> bytes``
    Range-checks every physical value (NaN and infinities fail the comparison), converts with the same
    expression as cantools (``round((v - offset) / factor)``), shifts the raw fields into one integer, runs
    the payload bytes through the CRC table starting from the message's data-ID register, returns the frame.
``decode_into(data, out) -> FrameStatus``
    Checks the DLC and the CRC, then extracts the counter into ``out[n]`` and the raw fields, checks their raw
    ranges (integer compares) and writes the physical values into ``out[0..n-1]``
    (``raw * factor + offset``, as cantools). It never raises for a bad frame.

Nothing is copied from the DBC by hand: every constant below is formatted from the layout with ``repr``, which
round-trips floats exactly. The names the source refers to (``T``, ``C0``, the statuses and the error
factories) are supplied by the caller's namespace: :data:`NAMESPACE_NAMES`.
"""

from __future__ import annotations

from drivers.layout import COUNTER_BITS, MessageLayout, SignalLayout

#: Names the generated source expects in its global namespace.
NAMESPACE_NAMES = ("T", "C0", "OK", "WRONG_DLC", "BAD_CRC", "OUT_OF_RANGE", "_range_error", "_counter_error")


def _to_raw(sig: SignalLayout, var: str) -> str:
    if sig.identity:
        return f"round({var})"
    if sig.offset == 0:
        return f"round({var} / {sig.factor!r})"
    return f"round(({var} - {sig.offset!r}) / {sig.factor!r})"


def _to_physical(sig: SignalLayout, var: str) -> str:
    if sig.identity:
        return var
    if sig.offset == 0:
        return f"{var} * {sig.factor!r}"
    return f"{var} * {sig.factor!r} + {sig.offset!r}"


def _field(sig: SignalLayout, raw: str) -> str:
    """The raw value placed at its bit position (two's complement for signed fields)."""
    value = f"({raw} & {(1 << sig.length) - 1})" if sig.signed else raw
    return f"({value} << {sig.start})" if sig.start else value


def _extract(sig: SignalLayout, var: str) -> str:
    """The raw value of the field read from ``x``, sign-extended for signed fields."""
    shifted = f"(x >> {sig.start})" if sig.start else "x"
    masked = f"({shifted} & {(1 << sig.length) - 1})"
    if not sig.signed:
        return f"{var} = {masked}"
    sign = 1 << (sig.length - 1)
    return f"{var} = ({masked} ^ {sign}) - {sign}"


def _range_test(sig: SignalLayout, var: str) -> list[str]:
    tests = []
    if sig.raw_min > sig.bit_min:
        tests.append(f"{var} < {sig.raw_min}")
    if sig.raw_max < sig.bit_max:
        tests.append(f"{var} > {sig.raw_max}")
    return tests


def pack_source(layout: MessageLayout) -> str:
    """Source of ``pack(counter, v0, ...)`` for ``layout``."""
    args = ", ".join(["counter", *(f"v{i}" for i in range(len(layout.signals)))])
    doc = f'    """Pack {layout.name} (id {layout.frame_id:#x}, DLC {layout.dlc})."""'
    lines = [f"def pack({args}):", doc]
    for i, sig in enumerate(layout.signals):
        lo, hi = sig.encode_min, sig.encode_max
        lines += [
            f"    # v{i}: {sig.name} [{sig.unit}] in [{sig.minimum!r}, {sig.maximum!r}]",
            f"    if not ({lo!r} <= v{i} <= {hi!r}):",
            f"        raise _range_error({i}, v{i})",
        ]
    counter_mask = (1 << COUNTER_BITS) - 1
    lines += [f"    if (counter & {counter_mask}) != counter:", "        raise _counter_error(counter)"]
    fields = [_field(sig, _to_raw(sig, f"v{i}")) for i, sig in enumerate(layout.signals)]
    fields.append(f"(counter << {layout.counter_start})")
    lines.append("    x = " + " | ".join(fields))
    payload_bytes = layout.dlc - 1
    for k in range(payload_bytes):
        byte = "x" if k == 0 else f"(x >> {8 * k})"
        if k < payload_bytes - 1 or k == 0:
            byte = f"({byte} & 255)"
        lines.append(f"    c = T[{'C0' if k == 0 else 'c'} ^ {byte}]")
    lines.append(f"    return (x | ((c ^ 255) << {8 * payload_bytes})).to_bytes({layout.dlc}, 'little')")
    return "\n".join(lines) + "\n"


def decode_source(layout: MessageLayout) -> str:
    """Source of ``decode_into(data, out)`` for ``layout``."""
    n = len(layout.signals)
    lines = [
        "def decode_into(data, out):",
        f'    """Decode {layout.name}: out[0..{n - 1}] = physical values, out[{n}] = alive counter."""',
        f"    if len(data) != {layout.dlc}:",
        "        return WRONG_DLC",
    ]
    for k in range(layout.dlc - 1):
        lines.append(f"    c = T[{'C0' if k == 0 else 'c'} ^ data[{k}]]")
    lines += [
        f"    if (c ^ 255) != data[{layout.dlc - 1}]:",
        "        return BAD_CRC",
        "    x = int.from_bytes(data, 'little')",
        f"    out[{n}] = (x >> {layout.counter_start}) & {(1 << COUNTER_BITS) - 1}",
    ]
    tests: list[str] = []
    for i, sig in enumerate(layout.signals):
        lines.append(f"    {_extract(sig, f'r{i}')}  # {sig.name}")
        tests += _range_test(sig, f"r{i}")
    if tests:
        lines += [f"    if {' or '.join(tests)}:", "        return OUT_OF_RANGE"]
    for i, sig in enumerate(layout.signals):
        lines.append(f"    out[{i}] = {_to_physical(sig, f'r{i}')}")
    lines.append("    return OK")
    return "\n".join(lines) + "\n"


def generate_source(layout: MessageLayout) -> str:
    """The module source holding both functions of ``layout``."""
    header = f"# Generated from the DBC layout of {layout.name}; do not edit.\n"
    return header + pack_source(layout) + "\n\n" + decode_source(layout)
