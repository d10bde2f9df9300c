"""CRC-8 SAE J1850 against published vectors, a bitwise reference, and the E2E framing of the protocol."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import crc

# AUTOSAR "Specification of CRC Routines", Crc_CalculateCRC8 (SAE J1850) examples.
AUTOSAR_VECTORS = [
    ("00 00 00 00", 0x59),
    ("F2 01 83", 0x37),
    ("0F AA 00 55", 0x79),
    ("00 FF 55 11", 0xB8),
    ("33 22 55 AA BB CC DD EE FF", 0xCB),
    ("92 6B 55", 0x8C),
    ("FF FF FF FF", 0x74),
]


def bitwise_crc8(data: bytes) -> int:
    """Textbook MSB-first CRC: poly 0x1D, init 0xFF, xor-out 0xFF."""
    reg = 0xFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


@pytest.mark.parametrize(("hexdata", "expected"), AUTOSAR_VECTORS)
def test_autosar_vectors(hexdata: str, expected: int) -> None:
    assert crc.crc8_sae_j1850(bytes.fromhex(hexdata)) == expected


def test_catalogue_check_value() -> None:
    assert crc.crc8_sae_j1850(b"123456789") == 0x4B


@given(st.binary(max_size=16))
def test_table_matches_bitwise_reference(data: bytes) -> None:
    assert crc.crc8_sae_j1850(data) == bitwise_crc8(data)


@given(st.integers(0, 0x7FF), st.binary(max_size=7))
def test_e2e_crc_is_crc_over_data_id_then_payload(frame_id: int, payload: bytes) -> None:
    expected = bitwise_crc8(frame_id.to_bytes(2, "little") + payload)
    assert crc.e2e_crc(frame_id, payload) == expected


@given(st.integers(0, 0x7FF), st.binary(min_size=1, max_size=7), st.integers(0, 55))
def test_every_single_bit_error_changes_the_crc(frame_id: int, payload: bytes, bit: int) -> None:
    bit %= 8 * len(payload)
    flipped = bytearray(payload)
    flipped[bit // 8] ^= 1 << (bit % 8)
    assert crc.e2e_crc(frame_id, bytes(flipped)) != crc.e2e_crc(frame_id, payload)


def test_worked_example_of_the_protocol_page() -> None:
    # VALVE_COMMAND 1.234 V, enable, counter 5: payload D2 04 51 -> CRC 0xD8 (docs/can-protocol.md).
    assert crc.data_id_bytes(0x100) == b"\x00\x01"
    assert crc.e2e_crc(0x100, bytes.fromhex("D20451")) == 0xD8
    registers = []
    reg = crc.INIT
    for byte in bytes.fromhex("0001D20451"):
        reg = crc.TABLE[reg ^ byte]
        registers.append(reg)
    assert registers == [0xC4, 0x5C, 0x80, 0x52, 0x27]


@pytest.mark.parametrize("frame_id", [-1, 0x800, 0x1FFFFFFF])
def test_data_id_needs_an_11_bit_identifier(frame_id: int) -> None:
    with pytest.raises(ValueError, match="11-bit"):
        crc.data_id_bytes(frame_id)
