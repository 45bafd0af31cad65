"""The host's block path (drivers/blockcodec.py, Deframer.feed_block, the clients' block assembly) against the
frame-by-frame path it stands in for: the same frames, the same signals bit for bit, the same errors counted,
the same samples."""

import binascii
import math
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import blockcodec
from drivers._blockkernels import CRC_TABLE
from drivers.framing import Deframer, encode_frame
from drivers.link import default_codec
from drivers.telemetry import SampleAssembler

CODEC = default_codec()
MESSAGES = [m for m in CODEC.messages]


def test_crc_table_is_crc_hqx():
    for payload in (b"", b"\x00", b"\x12\x34\x56", bytes(range(12))):
        crc = 0xFFFF
        for b in payload:
            crc = ((crc << 8) & 0xFFFF) ^ int(CRC_TABLE[((crc >> 8) ^ b) & 0xFF])
        assert crc == binascii.crc_hqx(payload, 0xFFFF)


frames = st.lists(st.tuples(st.sampled_from(MESSAGES), st.binary(min_size=8, max_size=8)), min_size=1, max_size=60)


@settings(max_examples=150, deadline=None)
@given(frames)
def test_every_signal_as_the_generated_decode_gives_it(items):
    ids = np.array([m.frame_id for m, _ in items], np.int64)
    data = np.zeros((len(items), 8), np.uint8)
    lens = np.array([m.length for m, _ in items], np.int64)
    for i, (m, raw) in enumerate(items):
        data[i, :m.length] = np.frombuffer(raw[:m.length], np.uint8)
    values, ok = blockcodec.decode(blockcodec.tables(CODEC), ids, data, lens)
    for i, (m, raw) in enumerate(items):
        if not ok[i]:
            assert any(s.length == 64 and not s.is_float for s in m.signals)
            continue
        expected = m.decode(raw[:m.length])
        got = values[i, :len(expected)]
        for x, y in zip(expected, got):
            assert struct.pack("<d", float(x)) == struct.pack("<d", float(y)) or (math.isnan(x) and math.isnan(y)), (m.name, raw)


def _noisy_stream(draw_frames, garbage):
    out = b""
    for (m, raw), junk in zip(draw_frames, garbage):
        out += encode_frame(m.frame_id, raw[:m.length])
        out += junk
    return out


@settings(max_examples=150, deadline=None)
@given(frames, st.lists(st.sampled_from([b"", b"", b"", b"\x00", b"\x01\x02", b"\x05\x00", b"\xff" * 20, b"\x03\x01\x01"]),
                        min_size=60, max_size=60), st.integers(1, 40))
def test_feed_block_finds_what_feed_finds(items, garbage, cut):
    stream = _noisy_stream(items, garbage)
    a, b = Deframer(), Deframer()
    expected, got = [], []
    for k in range(0, len(stream), cut):
        expected += a.feed(stream[k:k + cut])
        ids, data, lens = b.feed_block(stream[k:k + cut])
        got += [(int(i), data[j, :lens[j]].tobytes()) for j, i in enumerate(ids)]
    assert got == [(i, bytes(d)) for i, d in expected]
    assert (a.crc_errors, a.framing_errors) == (b.crc_errors, b.framing_errors)
    assert list(a.errors) == list(b.errors)


def test_following_stops_where_the_frame_by_frame_path_is_needed():
    asm = SampleAssembler(4, lambda *args: None)
    parts = np.array([0, 1, 2, 3] * 3)
    seq = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])
    assert asm.following(parts, seq) == 3
    assert asm.following(parts[:10], seq[:10]) == 2  # the third sample is not whole yet
    bad = seq.copy()
    bad[5] = 7  # frame B of sample 1 is stray
    assert asm.following(parts, bad) == 1
    gap = seq + 1  # sample 0 never came: the assembler counts the gap itself
    assert asm.following(parts, gap) == 0
    assert list(asm.take(2)) == [0, 1] and asm.samples == 2
    asm.first(2, (2,), 0)  # a sample in part
    assert asm.following(parts, seq + 3) == 0


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)), min_size=1, max_size=50))
def test_enframe_writes_what_encode_frame_writes(items):
    assert blockcodec.enframe(items) == b"".join(encode_frame(i, d) for i, d in items)


_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-2**40, 2**40).map(float),
                    st.floats(-5.0, 5.0), st.sampled_from([0.5, -0.5, 1.5, 2.5, -2.5, 0.0, -0.0, 3.4e38, 3.5e38]))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([m for m in MESSAGES if blockcodec.tables(CODEC).count[m.frame_id] >= 0]),
                          st.lists(_VALUES, min_size=8, max_size=8)), min_size=1, max_size=40))
def test_encode_writes_the_generated_encodes_bytes_or_hands_the_frame_back(items):
    """Rounding half to even, saturation at the raw range, float32's own rounding: the same bytes as the
    generated encode; where that raises (not finite, beyond float32), the first such frame is handed back."""
    from drivers.errors import CodecError

    ids = np.array([m.frame_id for m, _ in items], np.int64)
    values = np.array([v for _, v in items])
    blob, offsets, bad = blockcodec.encode(blockcodec.tables(CODEC), ids, values)
    expected_bad = -1
    for i, (m, v) in enumerate(items):
        try:
            data = m.encode(tuple(v[:len(m.signals)]))
        except CodecError:
            expected_bad = i
            break
        assert blob[offsets[i]:offsets[i + 1]].tobytes() == data, (m.name, v)
    assert bad == expected_bad
