"""The TankDAQ serial codec: CRC, frames, payloads, and the incremental decoder under noise."""

from __future__ import annotations

import binascii
import random
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import serial_codec as sc


def crc16_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE, straight from its definition."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc_check_value():
    assert sc.crc16(b"123456789") == 0x29B1


@given(st.binary(max_size=80))
def test_crc_matches_definition(data):
    assert sc.crc16(data) == crc16_reference(data)


def test_frame_layout_matches_spec():
    f = sc.encode_frame(sc.SET_WATCHDOG, 0x42, struct.pack("<H", 500))
    assert f[:2] == b"\xa5\x5a"
    assert f[2] == 2 and f[3] == 0x03 and f[4] == 0x42
    assert f[5:7] == (500).to_bytes(2, "little")
    assert int.from_bytes(f[7:9], "little") == crc16_reference(f[2:7])
    assert len(f) == sc.OVERHEAD + 2


def test_encode_rejects_oversize_payload():
    with pytest.raises(sc.CodecError):
        sc.encode_frame(sc.EXCHANGE, 1, bytes(65))
    assert len(sc.encode_frame(sc.EXCHANGE, 1, bytes(64))) == sc.MAX_FRAME


def test_payload_round_trips():
    h = sc.Hello(1, 0x0102, 0x7A2C0001, 4, 2, 12, 12, 1000)
    p = sc.pack_hello(h)
    assert len(p) == 15 and sc.unpack_hello(p) == h
    assert sc.unpack_exchange_request(sc.pack_exchange_request((0, 4095))) == (0, 4095)
    p = sc.pack_exchange_answer(0xFFFFFFFF, (410, 3686, 1, 4095), 0x15, (0, 4095))
    assert len(p) == 17 == sc.exchange_answer_size(4, 2)
    assert sc.unpack_exchange_answer(p) == (0xFFFFFFFF, (410, 3686, 1, 4095), 0x15, (0, 4095))
    assert sc.unpack_set_watchdog(sc.pack_set_watchdog(65535)) == 65535
    assert sc.unpack_status(sc.pack_status(0x1F)) == 0x1F
    r = sc.StatusReport(0x03, 123456789, 7, 2)
    assert len(sc.pack_read_status(r)) == 9 and sc.unpack_read_status(sc.pack_read_status(r)) == r
    for code in range(1, 6):
        assert sc.unpack_nack(sc.pack_nack(code)) == code
        assert code in sc.NACK_CODES


def test_unpack_rejects_wrong_lengths():
    for fn, n in ((sc.unpack_hello, 14), (sc.unpack_exchange_answer, 16),
                  (sc.unpack_exchange_request, 3), (sc.unpack_set_watchdog, 1),
                  (sc.unpack_status, 0), (sc.unpack_read_status, 10), (sc.unpack_nack, 2)):
        with pytest.raises(sc.CodecError):
            fn(bytes(n))
    with pytest.raises(sc.CodecError):
        sc.pack_exchange_request((70000, 0))


def test_decoder_resyncs_after_garbage_bad_crc_and_oversize():
    good = [sc.encode_frame(sc.EXCHANGE | sc.ANSWER, i, bytes([i]) * 17) for i in range(4)]
    bad_crc = bytearray(good[1])
    bad_crc[-1] ^= 0xFF
    oversize = b"\xa5\x5a\x41\x02\x00"  # LEN 65
    stream = (b"\x00\x13garbage" + good[0] + bytes(bad_crc) + oversize + good[2]
              + b"\xa5" + good[3])
    d = sc.FrameDecoder()
    frames = []
    for i in range(0, len(stream), 5):  # arbitrary chunking
        frames += d.feed(stream[i:i + 5])
    frames += d.flush()
    assert [f.seq for f in frames] == [0, 2, 3]
    assert d.crc_errors == 1 and d.oversize == 1
    # everything that was not a delivered frame was counted as garbage
    assert d.garbage_bytes == len(stream) - len(good[0]) - len(good[2]) - len(good[3])


def test_decoder_finds_frame_inside_span_a_corrupted_header_claims():
    # A header whose LEN claims 64 bytes swallows the next frame; the CRC fails, the decoder
    # rescans after the false SOF and still finds the frame.
    inner = sc.encode_frame(sc.HELLO | sc.ANSWER, 9, bytes(15))
    stream = b"\xa5\x5a\x40\x82\x01" + inner + bytes(70)
    d = sc.FrameDecoder()
    assert d.feed(stream) == [sc.Frame(sc.HELLO | sc.ANSWER, 9, bytes(15))]
    assert d.crc_errors == 1


def test_decoder_waits_for_a_split_frame_and_flush_drops_an_incomplete_one():
    f = sc.encode_frame(sc.READ_STATUS | sc.ANSWER, 3, bytes(9))
    d = sc.FrameDecoder()
    assert d.feed(f[:1]) == [] and d.feed(f[1:10]) == [] and d.pending == 10
    assert d.head_length() == len(f)
    assert d.feed(f[10:]) == [sc.Frame(0x86, 3, bytes(9))]
    assert d.pending == 0
    # an incomplete header followed by a complete frame: flush (line quiet) finds the frame
    assert d.feed(b"\xa5\x5a\x30\x01" + f) == []
    assert d.flush() == [sc.Frame(0x86, 3, bytes(9))]
    assert d.pending == 0


def test_report_bad_gives_the_seq_of_a_bad_frame_in_order():
    a = sc.encode_frame(sc.HELLO, 1)
    b = bytearray(sc.encode_frame(sc.ESTOP, 77))
    b[-2] ^= 1
    d = sc.FrameDecoder(report_bad=True)
    out = d.feed(bytes(b) + a)
    assert out == [sc.BadFrame(77), sc.Frame(sc.HELLO, 1, b"")]


# ---------------------------------------------------------------------------------------------
# Fuzzing: at least 100 000 random and mutated byte strings.


def reference_decode(buf: bytes) -> list[tuple[int, sc.Frame]]:
    """The spec's receiver, written as plainly as possible: (offset, frame) for each frame."""
    out, p = [], 0
    while True:
        p = buf.find(sc.SOF, p)  # any other position cannot start a frame
        if p < 0:
            break
        if p + 3 <= len(buf):
            n = buf[p + 2]
            end = p + 7 + n
            if n <= 64 and end <= len(buf):
                crc = int.from_bytes(buf[end - 2:end], "little")
                if binascii.crc_hqx(buf[p + 2:end - 2], 0xFFFF) == crc:  # == the definition
                    out.append((p, sc.Frame(buf[p + 3], buf[p + 4], bytes(buf[p + 5:end - 2]))))
                    p = end
                    continue
        p += 1
    return out


def random_frame(rng: random.Random) -> bytes:
    return sc.encode_frame(rng.randrange(256), rng.randrange(256),
                           rng.randbytes(rng.randrange(65)))


def noise(rng: random.Random, n: int) -> bytes:
    """Random bytes rich in false starts: SOFs, SOF+LEN, lone 0xA5."""
    out = bytearray()
    while len(out) < n:
        r = rng.random()
        if r < 0.1:
            out += sc.SOF
        elif r < 0.15:
            out += sc.SOF + bytes([rng.randrange(256)])
        elif r < 0.2:
            out.append(0xA5)
        else:
            out += rng.randbytes(rng.randrange(1, 8))
    return bytes(out)


def mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randrange(1, 6)):
        if not b:
            break
        op = rng.randrange(5)
        i = rng.randrange(len(b))
        if op == 0:
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            b[i] = rng.randrange(256)
        elif op == 2:
            del b[i:i + rng.randrange(1, 4)]
        elif op == 3:
            b[i:i] = rng.randbytes(rng.randrange(1, 4))
        else:
            b[i:i] = sc.SOF
    return bytes(b)


def decode_chunked(rng: random.Random, stream: bytes) -> tuple[list[sc.Frame], sc.FrameDecoder]:
    d = sc.FrameDecoder()
    out: list[sc.Frame] = []
    i = 0
    while i < len(stream):
        k = rng.choice((1, 2, 3, 7, 24, 100, 1000))
        out += d.feed(stream[i:i + k])
        i += k
    out += d.flush()
    return out, d


def check_stream(rng: random.Random, stream: bytes, planted: list[tuple[int, bytes]]) -> int:
    """Feed `stream` in random chunks. The decoder must find exactly what the plain reference
    receiver finds; every planted (offset, frame) must be among them unless a frame that
    arose by chance in the noise (valid CRC) overlaps it. Returns the number of those."""
    t0 = time.perf_counter()
    got, d = decode_chunked(rng, stream)
    assert time.perf_counter() - t0 < 1.0  # no hang
    ref = reference_decode(stream)
    assert got == [f for _, f in ref]
    assert d.pending == 0
    assert d.garbage_bytes + sum(7 + len(f.payload) for f in got) == len(stream)
    found = {off for off, _ in ref}
    chance = 0
    for off, raw in planted:
        if off in found:
            continue
        # Not found: only acceptable if a chance frame in the noise swallowed it.
        spans = [(o, o + 7 + len(f.payload)) for o, f in ref if o not in {p for p, _ in planted}]
        assert any(a < off + len(raw) and off < b for a, b in spans), (
            f"planted frame at {off} missed")
        chance += 1
    return chance


@pytest.mark.slow
def test_fuzz_decoder_100k_strings():
    counts = {"strings": 0, "planted": 0, "chance_overlaps": 0}

    @settings(max_examples=1000, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(seed=st.integers(0, 2**64 - 1), kind=st.sampled_from(["random", "planted", "mutated"]))
    def run(seed: int, kind: str) -> None:
        rng = random.Random(seed)
        for _ in range(100):
            planted: list[tuple[int, bytes]] = []
            if kind == "random":
                stream = rng.randbytes(rng.randrange(300))
            elif kind == "planted":
                buf = bytearray()
                for _ in range(rng.randrange(1, 5)):
                    buf += noise(rng, rng.randrange(40))
                    f = random_frame(rng)
                    planted.append((len(buf), f))
                    buf += f
                buf += noise(rng, rng.randrange(40))
                stream = bytes(buf)
                counts["planted"] += len(planted)
            else:
                # A valid stream with a few frames mutated; the untouched frames must be found.
                parts = [random_frame(rng) for _ in range(rng.randrange(1, 6))]
                buf = bytearray()
                for f in parts:
                    if rng.random() < 0.4:
                        buf += mutate(rng, f)
                    else:
                        planted.append((len(buf), f))
                        buf += f
                stream = bytes(buf)
                counts["planted"] += len(planted)
            counts["chance_overlaps"] += check_stream(rng, stream, planted)
            counts["strings"] += 1

    run()
    print("fuzz:", counts)
    assert counts["strings"] >= 100_000
    # Chance frames need a 16-bit CRC to match: they must stay rare.
    assert counts["chance_overlaps"] <= counts["planted"] * 1e-3


@given(st.binary(max_size=400), st.lists(st.integers(1, 64), min_size=1, max_size=20))
def test_decoder_never_raises_on_hypothesis_bytes(data, chunks):
    d = sc.FrameDecoder(report_bad=True)
    i = 0
    for k in chunks * 20:
        if i >= len(data):
            break
        d.feed(data[i:i + k])
        i += k
    d.feed(data[i:])
    d.flush()
    assert d.pending == 0
