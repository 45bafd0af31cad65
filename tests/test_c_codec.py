"""The firmware's C, generated from the DBC, against the host's codec: compiled here, driven through ctypes.

Both directions: what the host sends, unpacked and decoded by the C; what the DSP packs from its
float32 values, decoded by the host. The C computes in float32 (as the F28335 does) and rounds half
away from zero, the host in double with round-half-even: the two agree exactly except where the
exact quotient lies within float32's error of a half LSB, and there by one LSB. A second build, byte
per word as the F28335's firmware builds it (docs/protocol.md), must do what the first does.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import re
import shutil
import struct
import subprocess

import numpy as np
import pytest
from cantools.database.can.c_source import CodeGenSignal, camel_to_snake_case
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from bench import dbc_c
from bench.cli import cli
from drivers import catalogue
from drivers.link import default_codec

CC = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc, or $CC) to build the generated C")
CFLAGS = ["-std=c99", "-O1", "-Wall", "-Wextra", "-Wpedantic", "-Werror"]
MESSAGES = catalogue.database().messages
CTYPES = {"uint8_t": ctypes.c_uint8, "uint16_t": ctypes.c_uint16, "uint32_t": ctypes.c_uint32,
          "uint64_t": ctypes.c_uint64, "int8_t": ctypes.c_int8, "int16_t": ctypes.c_int16,
          "int32_t": ctypes.c_int32, "int64_t": ctypes.c_int64, "float": ctypes.c_float, "double": ctypes.c_double}
F32_REL = 2.0 ** -22  # float32: value / scale carries two roundings of 2**-24 each; a factor 2 to spare
EXAMPLES = 80  # per message and direction: 32 messages x 2 directions x 80 = 5120 messages


def f32(x: float) -> float:
    return float(np.float32(x))


def f32_inside(lo: float, hi: float) -> tuple[float, float]:
    """The float32 values nearest to [lo, hi] that lie inside it."""
    a, b = np.float32(lo), np.float32(hi)
    if float(a) < lo:  # compared as float64: NumPy would compare a float32 with a Python float in float32
        a = np.nextafter(a, np.float32(np.inf))
    if float(b) > hi:
        b = np.nextafter(b, np.float32(-np.inf))
    return float(a), float(b)


class CMessage:
    """One message's generated struct and functions, as ctypes sees them. ``byte_per_word``: the build of
    C28X_BUILD, where uint8_t is 16 bits wide."""

    def __init__(self, lib: ctypes.CDLL, message, byte_per_word: bool = False):
        self.message = message
        self.codec = default_codec()[message.name]
        snake = f"ema_bench_{camel_to_snake_case(message.name)}"
        self.cg = [CodeGenSignal(s) for s in message.signals]
        types = {**CTYPES, "uint8_t": ctypes.c_uint16, "int8_t": ctypes.c_int16} if byte_per_word else CTYPES
        self.byte = types["uint8_t"]
        self.struct = type(snake, (ctypes.Structure,),
                           {"_fields_": [(c.snake_name, types[c.type_name]) for c in self.cg]})
        buf, ptr = ctypes.POINTER(self.byte), ctypes.POINTER(self.struct)
        self._pack = self._fn(lib, f"{snake}_pack", ctypes.c_int, [buf, ptr, ctypes.c_size_t])
        self._unpack = self._fn(lib, f"{snake}_unpack", ctypes.c_int, [ptr, buf, ctypes.c_size_t])
        self.encode = {c.snake_name: self._fn(lib, f"{snake}_{c.snake_name}_encode", types[c.type_name],
                                              [ctypes.c_float]) for c in self.cg}
        self.decode = {c.snake_name: self._fn(lib, f"{snake}_{c.snake_name}_decode", ctypes.c_float,
                                              [types[c.type_name]]) for c in self.cg}

    @staticmethod
    def _fn(lib, name, restype, argtypes):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes
        return fn

    def pack(self, raws: list) -> bytes:
        return self.pack_struct(self.struct(*raws))

    def pack_struct(self, src) -> bytes:
        return bytes(self.pack_elements(src))

    def pack_elements(self, src) -> list[int]:
        """The frame buffer's elements, written over a buffer that starts with every bit set."""
        ones = (1 << 8 * ctypes.sizeof(self.byte)) - 1
        buf = (self.byte * self.message.length)(*([ones] * self.message.length))
        assert self._pack(buf, ctypes.byref(src), self.message.length) == self.message.length
        return list(buf)

    def unpack_struct(self, data: bytes | list[int]):
        dst = self.struct()
        buf = (self.byte * len(data))(*data)
        assert self._unpack(ctypes.byref(dst), buf, len(data)) == 0
        return dst

    def unpack(self, data: bytes) -> list:
        dst = self.unpack_struct(data)
        return [getattr(dst, c.snake_name) for c in self.cg]


# The generated code built byte per word, as docs/protocol.md tells the F28335 firmware to build it: uint8_t
# 16 bits wide, and memset counting 16-bit elements (the C28x's char) where it clears a frame buffer.
# What this cannot show is the C28x's 16-bit int; test_the_generated_c_suits_a_16_bit_char covers that.
C28X_BUILD = """#include <stdint.h>
#include <string.h>
#define uint8_t uint16_t
#define int8_t int16_t
#define memset(p, c, n) (memset)((p), (c), _Generic((p), uint16_t *: (n) * sizeof(uint16_t), default: (n)))
#include "ema_bench.c"
"""


def _build(out, source, std) -> ctypes.CDLL:
    so = out / f"{source.stem}.so"
    cflags = [f if f != "-std=c99" else std for f in CFLAGS]
    build = subprocess.run([CC, *cflags, "-shared", "-fPIC", f"-I{out}", "-o", str(so), str(source), "-lm"],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    return ctypes.CDLL(str(so))


@pytest.fixture(scope="module")
def c_lib(tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler (cc, gcc, or $CC) to build the generated C")
    out = tmp_path_factory.mktemp("c")
    dbc_c.write(out)
    lib = _build(out, out / dbc_c.SOURCE, "-std=c99")
    return out, {m.name: CMessage(lib, m) for m in MESSAGES}


@pytest.fixture(scope="module")
def c28x_lib(c_lib):
    out = c_lib[0]
    (out / "c28x_build.c").write_text(C28X_BUILD)
    lib = _build(out, out / "c28x_build.c", "-std=c11")  # _Generic
    return {m.name: CMessage(lib, m, byte_per_word=True) for m in MESSAGES}


def used_mask(message) -> int:
    mask = 0
    for s in message.signals:
        mask |= ((1 << s.length) - 1) << s.start
    return mask


def raw_of(spec, value) -> int:
    """The host codec's decoded value back to its raw integer (exact: |raw| < 2**53)."""
    return int(value) if spec.is_integer else round((value - spec.offset) / spec.scale)


def check_host_to_c(cm: CMessage, data: bytes) -> None:
    """A frame as the host decodes it and as the C unpacks and decodes it."""
    py = cm.codec.decode(data)
    unpacked = cm.unpack_struct(data)
    c_raw = [getattr(unpacked, c.snake_name) for c in cm.cg]
    for spec, cg, v, r in zip(cm.codec.signals, cm.cg, py, c_raw):
        where = f"{cm.message.name}.{spec.name} from {data.hex()}"
        if spec.is_float:
            assert struct.pack("<f", r) == struct.pack("<f", v) or (math.isnan(r) and math.isnan(v)), where
            continue
        assert r == raw_of(spec, v), where
        decoded = cm.decode[cg.snake_name](r)
        assert abs(decoded - v) <= F32_REL * abs(v) + 1e-30, where
    mask = used_mask(cm.message)
    expected = (int.from_bytes(data, "little") & mask).to_bytes(cm.message.length, "little")
    # the struct itself, not its values: Python's float would quiet a signalling NaN on the way back
    assert cm.pack_struct(unpacked) == expected, f"{cm.message.name}: C unpack then pack of {data.hex()}"


def check_c_to_host(cm: CMessage, values: list) -> None:
    """The DSP's float32 values, encoded and packed by the C, against the host's encoding of the same values.
    Unscaled integer signals are set as raw struct fields (their encode goes through float32)."""
    raws = []
    for spec, cg, x in zip(cm.codec.signals, cm.cg, values):
        raws.append(x if spec.is_integer or spec.is_float else cm.encode[cg.snake_name](x))
    c_bytes = cm.pack(raws)
    py_bytes = cm.codec.encode(values)
    if c_bytes == py_bytes:
        return
    for spec, x, c, p in zip(cm.codec.signals, values, cm.codec.decode(c_bytes), cm.codec.decode(py_bytes)):
        if c == p:
            continue
        where = f"{cm.message.name}.{spec.name} = {x!r}: C {c!r}, host {p!r}"
        assert not (spec.is_integer or spec.is_float), where
        q = (x - spec.offset) / spec.scale
        tie_distance = abs(abs(q - math.floor(q)) - 0.5)
        assert tie_distance <= F32_REL * abs(q) and abs(raw_of(spec, c) - raw_of(spec, p)) == 1, where


def physical(spec) -> st.SearchStrategy:
    """A value the DSP may send for a signal: within its limits, float32."""
    if spec.is_float:
        return st.floats(width=32, allow_nan=False, allow_infinity=False)
    lo, hi = spec.raw_range
    if spec.is_integer:
        return st.integers(lo, hi)
    x_lo, x_hi = f32_inside(lo * spec.scale + spec.offset, hi * spec.scale + spec.offset)
    return st.one_of(st.sampled_from([x_lo, x_hi]), st.floats(x_lo, x_hi, width=32))


@needs_cc
@pytest.mark.parametrize("name", [m.name for m in MESSAGES])
def test_host_frames_decode_alike_in_c(c_lib, name):
    cm = c_lib[1][name]
    frames = st.one_of(st.binary(min_size=cm.message.length, max_size=cm.message.length),
                       st.tuples(*[physical(s) for s in cm.codec.signals]).map(lambda v: cm.codec.encode(list(v))))

    @settings(max_examples=EXAMPLES, database=None)
    @given(frames)
    def run(data):
        check_host_to_c(cm, data)

    run()


@needs_cc
@pytest.mark.parametrize("name", [m.name for m in MESSAGES])
def test_dsp_frames_decode_alike_on_the_host(c_lib, name):
    cm = c_lib[1][name]

    @settings(max_examples=EXAMPLES, database=None)
    @given(st.tuples(*[physical(s) for s in cm.codec.signals]))
    def run(values):
        check_c_to_host(cm, list(values))

    run()


@needs_cc
@pytest.mark.parametrize("name", [m.name for m in MESSAGES])
def test_every_signal_at_its_limits(c_lib, name):
    """Every signal at its lowest and its highest raw value, and at the float32 values nearest its limits,
    both directions. (A 24-bit signal's last LSB lies below float32's resolution there: the raw limits are
    reached by setting the raw field, which is what the raw path checks.)"""
    cm = c_lib[1][name]
    for end in (0, 1):
        raws, exact, nearest = [], [], []
        for spec in cm.codec.signals:
            lo, hi = spec.raw_range
            if spec.is_float:
                x = float(np.finfo(np.float32).max) * (1 if end else -1)
                raws.append(x), exact.append(x), nearest.append(x)
                continue
            raws.append((lo, hi)[end])
            exact.append(raws[-1] if spec.is_integer else raws[-1] * spec.scale + spec.offset)
            nearest.append(raws[-1] if spec.is_integer else
                           f32_inside(lo * spec.scale + spec.offset, hi * spec.scale + spec.offset)[end])
        assert cm.codec.decode(cm.pack(raws)) == cm.codec.decode(cm.codec.encode(exact)), f"{name}: C pack, limits"
        assert cm.unpack(cm.codec.encode(exact)) == raws, f"{name}: C unpack at the limits"
        check_host_to_c(cm, cm.codec.encode(exact))
        check_c_to_host(cm, nearest)
        check_host_to_c(cm, cm.codec.encode(nearest))


@needs_cc
@pytest.mark.parametrize("name", [m.name for m in MESSAGES if any(s.is_float for s in m.signals)])
def test_float_signals_keep_their_bits(c_lib, name):
    """Parameter and profile values: infinities, the smallest subnormal, quiet and signalling NaNs."""
    cm = c_lib[1][name]
    for bits in (0x7F800000, 0xFF800000, 0x00000001, 0x7FC00000, 0x7F800001, 0xFFFFFFFF):
        values = [struct.unpack("<f", struct.pack("<I", bits))[0] if s.is_float else 0 for s in cm.codec.signals]
        data = cm.codec.encode(values)
        index = next(i for i, s in enumerate(cm.codec.signals) if s.is_float)
        start = cm.codec.signals[index].start
        raw = (int.from_bytes(data, "little") & ~(0xFFFFFFFF << start)) | bits << start
        check_host_to_c(cm, raw.to_bytes(cm.message.length, "little"))


@needs_cc
def test_the_c_encode_does_not_saturate(c_lib):
    """Unlike the host's codec, cantools' C wraps a value beyond its signal's range (docs/protocol.md tells the
    firmware to clamp the raw value): one float32 step above theta_rad's limit arrives as its lowest value."""
    cm = c_lib[1]["EMA_TLM_B"]
    spec = cm.codec.signals[1]
    beyond = float(np.nextafter(np.float32(spec.raw_range[1] * spec.scale), np.float32(np.inf)))
    raw = cm.encode["theta_rad"](beyond)
    assert cm.codec.decode(cm.pack([0, raw, 0, 0]))[1] == spec.raw_range[0] * spec.scale
    assert cm.codec.decode(cm.codec.encode([0, beyond, 0, 0]))[1] == spec.raw_range[1] * spec.scale


@needs_cc
@pytest.mark.parametrize("name", [m.name for m in MESSAGES])
def test_byte_per_word_as_on_the_c28x(c_lib, c28x_lib, name):
    """Built with a 16-bit uint8_t, the code ignores whatever the upper half of each received element holds,
    never writes one, and unpacks and packs what the 8-bit build does."""
    narrow, wide = c_lib[1][name], c28x_lib[name]
    n = narrow.message.length

    @settings(max_examples=40, database=None)
    @given(st.binary(min_size=n, max_size=n), st.lists(st.integers(1, 255), min_size=n, max_size=n))
    def run(data, upper):
        unpacked = wide.unpack_struct([b | u << 8 for b, u in zip(data, upper)])
        expected = narrow.unpack_struct(data)
        for spec, c in zip(narrow.codec.signals, narrow.cg):
            if not spec.is_float:
                assert getattr(unpacked, c.snake_name) == getattr(expected, c.snake_name), c.snake_name
        words = wide.pack_elements(unpacked)
        assert all(w <= 0xFF for w in words), f"{name}: an upper half written: {[hex(w) for w in words]}"
        assert bytes(words) == narrow.pack_struct(expected)

    run()


@needs_cc
def test_the_constants_header_holds_the_catalogue(c_lib, tmp_path):
    """Compiled with ema_bench.h: every constant as the catalogue defines it, and the IDs as cantools does."""
    out = c_lib[0]
    expected = {"EMA_BENCH_PROTOCOL_MAJOR": catalogue.protocol_version()[0],
                "EMA_BENCH_PROTOCOL_MINOR": catalogue.protocol_version()[1],
                "EMA_BENCH_NODE_EMA": catalogue.NODE_EMA, "EMA_BENCH_NODE_LOAD_SIM": catalogue.NODE_LOAD_SIM,
                "EMA_BENCH_STATE_FAULT": catalogue.State.FAULT, "EMA_BENCH_FAULT_WATCHDOG": catalogue.Fault.WATCHDOG,
                "EMA_BENCH_COMMAND_ARM": catalogue.Command.ARM,
                "EMA_BENCH_ACCESS_STATUS_WRONG_STATE": catalogue.AccessStatus.WRONG_STATE,
                "EMA_BENCH_PROFILE_FIELD_PARAM_7": catalogue.ProfileField.PARAM_7,
                "EMA_BENCH_ABORT_REASON_DROPPED_SAMPLES": catalogue.AbortReason.DROPPED_SAMPLES,
                "EMA_BENCH_HOST_STATE_RUNNING": catalogue.HostState.RUNNING}
    for m in MESSAGES:
        expected[f"EMA_BENCH_ID_{m.name}"] = m.frame_id
        expected[f"EMA_BENCH_{m.name}_FRAME_ID"] = m.frame_id
        expected[f"EMA_BENCH_{m.name}_LENGTH"] = m.length
    for node, label in ((catalogue.NODE_EMA, "EMA"), (catalogue.NODE_LOAD_SIM, "LOAD")):
        for name, index in catalogue.parameter_table(node).items():
            expected[f"EMA_BENCH_{label}_PARAM_{name.upper()}"] = index
    prints = "\n".join(f'    printf("{n} %lld\\n", (long long)({n}));' for n in expected)
    program = tmp_path / "constants.c"
    sha = '    printf("SHA %s\\n", EMA_BENCH_DBC_SHA256);'
    program.write_text(f'#include <stdio.h>\n#include "ema_bench.h"\n#include "ema_bench_protocol.h"\n'
                       f'int main(void) {{\n{prints}\n{sha}\n    return 0;\n}}\n')
    exe = tmp_path / "constants"
    build = subprocess.run([CC, *CFLAGS, f"-I{out}", "-o", str(exe), str(program)], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    lines = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    got = dict(line.split(" ", 1) for line in lines)
    assert got.pop("SHA") == hashlib.sha256(catalogue.DBC_PATH.read_bytes()).hexdigest()
    assert {k: int(v) for k, v in got.items()} == {k: int(v) for k, v in expected.items()}


def test_generation_is_a_function_of_the_dbc(tmp_path):
    """The same text every time (no date), a stale copy is found, a changed DBC makes every file stale."""
    assert dbc_c.sources() == dbc_c.sources()
    dbc_c.write(tmp_path)
    assert dbc_c.stale(tmp_path) == []
    changed = catalogue.DBC_PATH.read_text().replace("i_q_a : 8|16@1- (0.001,0)", "i_q_a : 8|16@1- (0.002,0)")
    assert changed != catalogue.DBC_PATH.read_text()
    assert dbc_c.stale(tmp_path, dbc_c.sources(changed)) == [dbc_c.HEADER, dbc_c.SOURCE, dbc_c.PROTOCOL_HEADER]
    (tmp_path / dbc_c.PROTOCOL_HEADER).unlink()
    assert dbc_c.stale(tmp_path) == [dbc_c.PROTOCOL_HEADER]


def test_the_cli_writes_and_checks(tmp_path):
    runner = CliRunner()
    out = tmp_path / "c"
    assert runner.invoke(cli, ["dbc", "c-source", str(out), "--check"]).exit_code == 1  # nothing there yet
    res = runner.invoke(cli, ["dbc", "c-source", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == sorted(dbc_c.sources())
    assert runner.invoke(cli, ["dbc", "c-source", str(out), "--check"]).exit_code == 0
    with open(out / dbc_c.SOURCE, "a") as f:
        f.write("/* edited by hand */\n")
    res = runner.invoke(cli, ["dbc", "c-source", str(out), "--check"])
    assert res.exit_code == 1 and "ema_bench.c" in res.output


def test_the_generated_c_suits_a_16_bit_char():
    """What docs/protocol.md's F28335 section relies on: every byte stored is masked to 8 bits, every byte
    read is masked before use, and no constant shift needs more than a 16-bit unsigned int."""
    source = dbc_c.sources()[dbc_c.SOURCE]
    stores = re.findall(r"dst_p\[\d+\] \|= (.*);", source)
    assert stores and all(re.fullmatch(r"pack_(left|right)_shift_u\d+\(\w+(->\w+)?, \d+u, 0x[0-9a-f]{2}u\)", s)
                          for s in stores)
    reads = re.findall(r"src_p\[\d+\]", source)
    masked = re.findall(r"unpack_(?:left|right)_shift_u\d+\(src_p\[\d+\], \d+u, 0x[0-9a-f]{2}u\)", source)
    assert reads and len(reads) == len(masked)
    assert not re.search(r"\b1u << (1[6-9]|[2-9]\d)\b", source)
    assert "(1ul << 23)" in source  # the 24-bit signals' sign extension, widened
