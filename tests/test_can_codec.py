"""drivers.can_codec: crc8, the DBC, and the compiled layouts against cantools."""

from __future__ import annotations

from importlib import resources

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import can_codec as codec


def crc8_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 straight from its definition (the codec uses a table)."""
    c = 0xFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c ^ 0xFF


def test_crc8_check_value():
    assert codec.crc8(b"123456789") == 0x4B


@given(st.binary(max_size=16))
def test_crc8_table_matches_definition(data):
    assert codec.crc8(data) == crc8_bitwise(data)


def test_dbc_is_package_data_and_describes_node_1():
    assert resources.files("drivers").joinpath("tankdaq.dbc").is_file()
    db = codec.database()
    want = {"NMT": (0x000, 2), "PUMP_CMD": (0x201, 8), "LEVELS": (0x181, 8),
            "STATUS": (0x281, 8), "HEARTBEAT": (0x701, 1)}
    got = {m.name: (m.frame_id, m.length) for m in db.messages}
    assert got == want
    for m in db.messages:
        for s in m.signals:
            assert s.byte_order == "little_endian" and not s.is_signed, (m.name, s.name)
    levels = db.get_message_by_name("LEVELS")
    assert [s.unit for s in levels.signals] == ["counts"] * 4
    assert db.get_message_by_name("STATUS").get_signal_by_name("device_time").unit == "s"


@pytest.mark.parametrize("node", [1, 2, 7, 15])
def test_frame_ids_offset_by_node(node):
    ids = codec.frame_ids(node)
    assert ids == (0x000, 0x200 + node, 0x180 + node, 0x280 + node, 0x700 + node)


@pytest.mark.parametrize("node", [0, 16, -1])
def test_frame_ids_reject_bad_node(node):
    with pytest.raises(ValueError, match="1..15"):
        codec.frame_ids(node)


def _raw_values(msg: cantools.database.can.Message, draw) -> dict[str, int]:
    return {s.name: draw(st.integers(0, (1 << s.length) - 1)) for s in msg.signals}


@settings(max_examples=300)
@given(st.data())
def test_compiled_layouts_code_like_cantools(data):
    db = codec.database()
    msg = data.draw(st.sampled_from(db.messages))
    values = _raw_values(msg, data.draw)
    layout = codec.layouts()[msg.name]
    want = msg.encode(values, scaling=False, strict=False)
    assert layout.encode(values) == want
    assert layout.decode(want) == msg.decode(want, scaling=False, decode_choices=False)


def test_pump_cmd_layout():
    data = codec.encode_pump_cmd(0x0123, 4095, 0xAB, codec.FLAG_ESTOP | codec.FLAG_CLEAR_FAULTS)
    assert data[:7] == bytes([0x23, 0x01, 0xFF, 0x0F, 0xAB, 0x03, 0x00])
    assert data[7] == crc8_bitwise(data[:7])
    decoded = codec.database().get_message_by_name("PUMP_CMD").decode(data)
    assert decoded["ESTOP"] == 1 and decoded["CLEAR_FAULTS"] == 1 and decoded["seq"] == 0xAB
    assert codec.decode_pump_cmd(data) == (0x0123, 4095, 0xAB, 3)


def test_pump_cmd_rejects_dac_over_4095():
    with pytest.raises(ValueError):
        codec.encode_pump_cmd(4096, 0, 1)


def test_status_roundtrip_and_bits():
    data = codec.encode_status(7, 0x15, 1000, 4095, 200)
    assert codec.decode_status(data) == (7, 0x15, 1000, 4095, 200)
    d = codec.database().get_message_by_name("STATUS").decode(data)
    assert (d["WDT_TRIPPED"], d["ESTOP"], d["HIGH_LEVEL"], d["ADC_FAULT"],
            d["OUTPUT_CLAMPED"]) == (1, 0, 1, 0, 1)
    assert d["device_time"] == pytest.approx(2.0)


@pytest.mark.parametrize("decode,frame", [
    (codec.decode_status, codec.encode_status(9, 0x1F, 12, 34, 56)),
    (codec.decode_pump_cmd, codec.encode_pump_cmd(12, 34, 9, 1)),
])
def test_every_single_byte_corruption_is_caught(decode, frame):
    for i in range(8):
        for mask in range(1, 256):
            bad = bytearray(frame)
            bad[i] ^= mask
            with pytest.raises(codec.CrcError):
                decode(bytes(bad))


def test_wrong_lengths_are_frame_errors():
    with pytest.raises(codec.FrameError):
        codec.decode_status(b"\x00" * 7)
    with pytest.raises(codec.FrameError):
        codec.decode_levels(b"\x00" * 6)
    with pytest.raises(codec.FrameError):
        codec.decode_heartbeat(b"")
    with pytest.raises(codec.FrameError):
        codec.decode_nmt(b"\x01")


def test_nmt_heartbeat_levels():
    assert codec.encode_nmt(codec.NMT_START, 3) == b"\x01\x03"
    assert codec.decode_nmt(b"\x81\x00") == (codec.NMT_RESET, 0)
    assert codec.encode_heartbeat(codec.STATE_OPERATIONAL) == b"\x05"
    assert codec.decode_heartbeat(b"\x7f") == codec.STATE_PRE_OPERATIONAL
    ai = (410, 1000, 3686, 4095)
    assert codec.decode_levels(codec.encode_levels(ai)) == ai
    assert codec.encode_levels(ai) == b"\x9a\x01\xe8\x03\x66\x0e\xff\x0f"


def test_compile_refuses_what_it_cannot_code():
    db = cantools.database.load_string(
        'VERSION ""\nBS_:\nBU_: A\nBO_ 1 X: 8 A\n SG_ s : 4|12@1+ (1,0) [0|0] "" A\n',
        database_format="dbc")
    with pytest.raises(ValueError, match="byte-aligned"):
        codec.compile_layout(db.messages[0])
