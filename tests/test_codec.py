"""The generated codec agrees with cantools for every message; the serial envelope and the assembler hold up to abuse."""

import math
import random

import pytest
from hypothesis import given, strategies as st

from drivers import catalogue
from drivers.codec import Codec
from drivers.errors import CodecError
from drivers.framing import Deframer, encode_frame
from drivers.telemetry import SampleAssembler

DB = catalogue.database()
CODEC = Codec(DB)
MESSAGES = [m.name for m in DB.messages]


def _physical(signal, draw):
    """A value cantools accepts for ``signal``: its raw range, scaled."""
    if signal.is_float:
        return draw(st.floats(width=32, allow_nan=False, allow_infinity=False))
    lo = -(1 << (signal.length - 1)) if signal.is_signed else 0
    hi = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
    raw = draw(st.integers(lo, hi))
    return raw if signal.scale == 1 and signal.offset == 0 else raw * signal.scale + signal.offset


@pytest.mark.parametrize("name", MESSAGES)
@given(data=st.data())
def test_round_trip_against_cantools(name, data):
    message = DB.get_message_by_name(name)
    values = {s.name: _physical(s, data.draw) for s in message.signals}
    ours = CODEC[name].encode([values[s.name] for s in message.signals])
    theirs = message.encode(values, scaling=True, strict=True)
    assert ours == theirs
    decoded = CODEC[name].decode(theirs)
    expected = message.decode(theirs, decode_choices=False, scaling=True)
    assert decoded == tuple(expected[s.name] for s in message.signals)


@pytest.mark.parametrize("name", MESSAGES)
@given(blob=st.binary(max_size=12))
def test_random_bytes_decode_or_give_a_clear_error(name, blob):
    codec = CODEC[name]
    try:
        values = codec.decode(blob)
    except CodecError as err:
        assert name in str(err) and "expected" in str(err)
        assert len(blob) != codec.length
    else:
        assert len(values) == len(codec.signals)


def test_unknown_frame_id_is_a_codec_error():
    with pytest.raises(CodecError, match="0x7FF is not in the message catalogue"):
        CODEC.decode(0x7FF, bytes(8))


def test_out_of_range_values_saturate_instead_of_wrapping():
    codec = CODEC["EMA_TLM_B"]
    seq, theta, omega, omega_s = codec.decode(codec.encode((3, 1e6, -1e6, 99.0)))
    assert theta == pytest.approx((2**23 - 1) * 5e-5)
    assert omega == pytest.approx(-(2**15) * 0.01)
    assert omega_s == pytest.approx(32.767)


def test_nan_is_a_clear_error():
    with pytest.raises(CodecError, match="theta_s_rad: expected a finite number"):
        CODEC["EMA_TLM_A"].encode((0, math.nan, 0.0))


def test_encode_dict_names_missing_and_unknown_signals():
    with pytest.raises(CodecError, match="expected a value for run_token"):
        CODEC["START"].encode_dict({})
    with pytest.raises(CodecError, match="unknown signal 'x'"):
        CODEC["START"].encode_dict({"run_token": 1, "x": 2})


def test_the_profiles_codes_are_the_dbc_s_value_tables():
    """profiles/ may not import the drivers, so it names the codes itself; the DBC is their definition on the wire."""
    from profiles import waveforms
    from profiles.model import CONTROLLERS

    for table, names in ((catalogue.ReferenceKind, waveforms.REFERENCE_KINDS),
                         (catalogue.LoadKind, waveforms.LOAD_KINDS), (catalogue.Controller, CONTROLLERS)):
        assert {m.value: m.name.lower() for m in table} == dict(enumerate(names)), table.__name__
    assert set(catalogue.FRAME_D) == {m.name.lower() for m in catalogue.Controller}  # a frame D per controller
    assert set(waveforms.REFERENCE_PARAMS) == set(waveforms.REFERENCE_KINDS)
    assert set(waveforms.LOAD_PARAMS) == set(waveforms.LOAD_KINDS)


def test_the_enumerations_are_built_when_used_and_once():
    import pickle

    assert catalogue.State is catalogue.State and catalogue.State.FAULT.name == "FAULT"
    assert pickle.loads(pickle.dumps(catalogue.Controller.PID)) is catalogue.Controller.PID
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        catalogue.Nope


def test_parameter_tables_cover_every_dsp_parameter():
    from drivers.dsp_params import DspParams
    from drivers.device_params import EMA_DEVICE_PARAMS as EMA_DEVICE, LOAD_SIM_DEVICE_PARAMS as LOAD_DEVICE

    ema = catalogue.parameter_table(catalogue.NODE_EMA)
    assert set(ema) == set(DspParams.dsp_names()) | set(EMA_DEVICE)
    assert set(catalogue.parameter_table(catalogue.NODE_LOAD_SIM)) == set(LOAD_DEVICE)


# --- the serial envelope

CATALOGUE_FRAMES = st.sampled_from(sorted(catalogue.frame_lengths().items())).flatmap(
    lambda item: st.tuples(st.just(item[0]), st.binary(min_size=item[1], max_size=item[1])))


@given(st.lists(CATALOGUE_FRAMES, max_size=20), st.integers(1, 40))
def test_frames_survive_any_chunking(frames, chunk):
    stream = b"".join(encode_frame(i, d) for i, d in frames)
    deframer = Deframer()
    out = []
    for k in range(0, len(stream), chunk):
        out += deframer.feed(stream[k:k + chunk])
    assert out == [(i, bytes(d)) for i, d in frames]
    assert deframer.crc_errors == deframer.framing_errors == 0


@given(st.binary(max_size=300))
def test_garbage_never_raises_and_the_link_resynchronises(garbage):
    deframer = Deframer()
    deframer.feed(garbage)
    # after garbage, the first delimiter ends the damaged packet; the frame after it is whole
    out = deframer.feed(b"\x00" + encode_frame(0x110, bytes(range(8))))
    assert out == [(0x110, bytes(range(8)))]


def test_a_flipped_bit_is_a_crc_error_and_costs_one_frame():
    good = encode_frame(0x111, bytes(range(8)))
    bad = bytearray(good)
    bad[3] ^= 0x10
    deframer = Deframer()
    out = deframer.feed(bytes(bad) + good)
    assert out == [(0x111, bytes(range(8)))]
    assert deframer.crc_errors + deframer.framing_errors == 1


def test_random_corruption_is_counted_not_crashed():
    rng = random.Random(7)
    ids = sorted(catalogue.frame_lengths())
    frames = []
    for _ in range(2000):
        fid = rng.choice(ids)
        frames.append(encode_frame(fid, bytes(rng.randrange(256) for _ in range(catalogue.frame_lengths()[fid]))))
    stream = bytearray(b"".join(frames))
    for _ in range(100):
        stream[rng.randrange(len(stream))] ^= 1 << rng.randrange(8)
    deframer = Deframer()
    out = deframer.feed(bytes(stream))
    lost = len(frames) - len(out)
    assert 0 < lost <= 200  # each flipped bit costs at most two frames (a flipped delimiter joins two)
    assert deframer.crc_errors + deframer.framing_errors >= lost // 2


@pytest.mark.parametrize("fid, n, why", [
    (0x190, 9, "with 9 data bytes; the catalogue defines 8"),  # 14 encoded bytes: under the packet bound
    (0x110, 2, "with 2 data bytes; the catalogue defines 8"),
    (0x020, 0, "with 0 data bytes; the catalogue defines 2"),
    (0x333, 8, "0x333 is not in the message catalogue"),
])
def test_a_frame_the_catalogue_does_not_define_is_a_framing_error_though_its_crc_holds(fid, n, why):
    deframer = Deframer()
    good = encode_frame(0x190, bytes(8))
    assert deframer.feed(encode_frame(fid, bytes(range(n))) + good) == [(0x190, bytes(8))]
    assert (deframer.crc_errors, deframer.framing_errors) == (0, 1)
    ((kind, detail),) = deframer.take_errors()
    assert kind == "framing_error" and why in detail


def test_error_records_are_bounded_and_every_error_counted():
    from drivers.framing import MAX_ERROR_RECORDS

    deframer = Deframer()
    bad = encode_frame(0x110, bytes(3))
    deframer.feed(bad * (3 * MAX_ERROR_RECORDS))
    assert deframer.framing_errors == 3 * MAX_ERROR_RECORDS
    assert len(deframer.take_errors()) == MAX_ERROR_RECORDS and deframer.take_errors() == []


# --- the sample assembler

def _assembler():
    got = []
    return SampleAssembler(4, lambda counter, parts, t: got.append((counter, parts))), got


def _send(asm, counter, parts=(0, 1, 2, 3)):
    for p in parts:
        if p == 0:
            asm.first(counter & 0xFFFF, ("A", counter), 0)
        else:
            asm.part(p, counter & 0xFF, (p, counter))


def test_whole_samples_are_emitted_in_order():
    asm, got = _assembler()
    for k in range(5):
        _send(asm, k)
    assert [c for c, _ in got] == [0, 1, 2, 3, 4] and asm.dropped == 0


def test_a_missing_frame_drops_its_sample_and_is_never_filled_in():
    asm, got = _assembler()
    _send(asm, 0)
    _send(asm, 1, parts=(0, 1, 3))  # C lost
    _send(asm, 2)
    assert [c for c, _ in got] == [0, 2]
    assert asm.dropped == 1


def test_a_gap_of_whole_samples_is_counted():
    asm, got = _assembler()
    _send(asm, 0)
    _send(asm, 5)
    assert [c for c, _ in got] == [0, 5] and asm.dropped == 4


def test_the_counter_unwraps_past_65536():
    asm, got = _assembler()
    for k in range(0, 70000, 1000):
        _send(asm, k)
    assert got[-1][0] == 69000 and asm.dropped == 69001 - 70


def test_stale_and_stray_frames_are_counted():
    asm, got = _assembler()
    _send(asm, 10)
    asm.first(3, ("A", 3), 0)  # behind: stale
    asm.part(2, 99, (2, 99))  # fits no sample
    assert asm.stray_frames == 2 and [c for c, _ in got] == [10]
