"""CRC-8 SAE J1850 as used by AUTOSAR E2E profile 1, and the E2E CRC of a hild frame.

Polynomial 0x1D (x^8 + x^4 + x^3 + x^2 + 1), initial value 0xFF, final XOR 0xFF, not reflected
(CRC-8/SAE-J1850 in the CRC catalogue; check value of ``b"123456789"`` is 0x4B).

The E2E CRC of a frame covers the data ID (the frame ID as 2 bytes, little-endian) followed by the payload
bytes except the CRC byte. The register after the two data-ID bytes depends only on the frame ID, so the codec
precomputes it per message (:func:`data_id_register`) and the hot path only runs the payload bytes through
:data:`TABLE`.
"""

from __future__ import annotations

from collections.abc import Iterable

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ POLY) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


#: ``TABLE[reg ^ byte]`` is the register after feeding ``byte`` into register ``reg``.
TABLE: tuple[int, ...] = _make_table()


def crc8_register(data: Iterable[int], register: int = INIT) -> int:
    """Feed ``data`` into a CRC register and return the register (before the final XOR)."""
    for byte in data:
        register = TABLE[register ^ byte]
    return register


def crc8_sae_j1850(data: Iterable[int]) -> int:
    """CRC-8 SAE J1850 of ``data`` (init 0xFF, final XOR 0xFF): the AUTOSAR ``Crc_CalculateCRC8`` value."""
    return crc8_register(data) ^ XOR_OUT


def data_id_bytes(frame_id: int) -> bytes:
    """The E2E data ID of a frame: its 11-bit identifier as 2 bytes, little-endian."""
    if not 0 <= frame_id <= 0x7FF:
        raise ValueError(f"frame ID {frame_id:#x} is not an 11-bit identifier (0..0x7ff)")
    return frame_id.to_bytes(2, "little")


def data_id_register(frame_id: int) -> int:
    """The CRC register after the data ID of ``frame_id``: the start value for that message's payload."""
    return crc8_register(data_id_bytes(frame_id))


def e2e_crc(frame_id: int, payload: bytes) -> int:
    """The E2E CRC of a frame: CRC-8 SAE J1850 over the data ID and ``payload`` (without the CRC byte)."""
    return crc8_register(payload, data_id_register(frame_id)) ^ XOR_OUT
