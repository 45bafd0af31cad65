"""A fast codec built from the DBC at load time: one generated encode and decode function per message.

cantools' generic decode walks signal objects for every frame (about 3 µs here); on the telemetry
path that is the budget of the whole host. Here each message becomes straight-line Python: the
payload is one little-endian integer, each signal a shift, a mask, a sign extension and the DBC's
scaling (``raw * scale + offset``, as cantools computes it, so the two agree to the bit). Encoding
rounds as cantools does and saturates at the signal's raw range instead of raising, because a
telemetry value beyond its range is a clipped sample, not a reason to stop a test.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from .errors import CodecError

if TYPE_CHECKING:  # a cantools message, or the DBC's summary of one (drivers/dbc_summary.py): the same attributes
    import cantools

    from . import dbc_summary

_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")


@dataclass(frozen=True)
class SignalSpec:
    name: str
    start: int  # bit position of the least significant bit (DBC little-endian numbering)
    length: int
    signed: bool
    scale: float
    offset: float
    is_float: bool
    unit: str

    @property
    def is_integer(self) -> bool:
        """Decodes to an int: an unscaled integer signal (enumerations, counters)."""
        return not self.is_float and self.scale == 1 and self.offset == 0

    @property
    def raw_range(self) -> tuple[int, int]:
        if self.signed:
            return -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        return 0, (1 << self.length) - 1


class MessageCodec:
    """Encode and decode one message; values are in the DBC's signal order."""

    def __init__(self, message: cantools.database.can.Message | dbc_summary.Message):
        if message.is_multiplexed():
            raise CodecError(f"message '{message.name}' is multiplexed; this codec supports plain messages")
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.length: int = message.length
        self.signals: tuple[SignalSpec, ...] = tuple(_spec(message, s) for s in message.signals)
        self.signal_names: tuple[str, ...] = tuple(s.name for s in self.signals)
        self.decode: Callable[[bytes], tuple] = _compile_decode(self)
        self.encode: Callable[[Sequence[Any]], bytes] = _compile_encode(self)

    def decode_dict(self, data: bytes) -> dict[str, Any]:
        return dict(zip(self.signal_names, self.decode(data)))

    def encode_dict(self, values: Mapping[str, Any]) -> bytes:
        missing = [n for n in self.signal_names if n not in values]
        if missing:
            raise CodecError(f"{self.name}: expected a value for {', '.join(missing)}")
        unknown = sorted(set(values) - set(self.signal_names))
        if unknown:
            raise CodecError(
                f"{self.name}: unknown signal '{unknown[0]}'; its signals are {', '.join(self.signal_names)}"
            )
        return self.encode([values[n] for n in self.signal_names])

    def __repr__(self) -> str:
        return f"MessageCodec({self.name!r}, 0x{self.frame_id:03X}, {len(self.signals)} signals)"


class Codec:
    """All messages of a database, by frame ID and by name."""

    def __init__(self, db: cantools.database.can.Database | dbc_summary.Summary):
        self.messages = tuple(MessageCodec(m) for m in db.messages)
        self.by_id: dict[int, MessageCodec] = {m.frame_id: m for m in self.messages}
        self.by_name: dict[str, MessageCodec] = {m.name: m for m in self.messages}

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self.by_name[name]
        except KeyError:
            raise CodecError(f"unknown message '{name}'") from None

    def decode(self, frame_id: int, data: bytes) -> tuple[MessageCodec, tuple]:
        """Decode a frame; an ID that is not in the catalogue is a CodecError (callers may skip it)."""
        codec = self.by_id.get(frame_id)
        if codec is None:
            raise CodecError(f"frame ID 0x{frame_id:X} is not in the message catalogue")
        return codec, codec.decode(data)


def _spec(message, s) -> SignalSpec:
    if s.byte_order != "little_endian":
        raise CodecError(f"{message.name}.{s.name}: expected little-endian (Intel) signals, but got {s.byte_order}")
    if s.is_float and s.length not in (32, 64):
        raise CodecError(f"{message.name}.{s.name}: float signals must be 32 or 64 bits, but got {s.length}")
    return SignalSpec(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.is_float, s.unit or "")


def _compile_decode(m: MessageCodec) -> Callable[[bytes], tuple]:
    terms = []
    for s in m.signals:
        field = f"((v >> {s.start}) & {(1 << s.length) - 1:#x})" if s.start else f"(v & {(1 << s.length) - 1:#x})"
        if s.is_float:
            fmt = "_F32" if s.length == 32 else "_F64"
            raw = f"{fmt}.unpack({field}.to_bytes({s.length // 8}, 'little'))[0]"
        elif s.signed:
            sign = 1 << (s.length - 1)
            raw = f"(({field} ^ {sign:#x}) - {sign:#x})"
        else:
            raw = field
        if s.is_float or s.is_integer:
            terms.append(raw)
        else:
            terms.append(f"{raw} * {s.scale!r} + {s.offset!r}")
    src = (
        "def decode(data):\n"
        f"    if len(data) != {m.length}:\n"
        f"        raise CodecError(f'{m.name}: expected {m.length} data bytes, but got {{len(data)}}')\n"
        "    v = int.from_bytes(data, 'little')\n"
        f"    return ({', '.join(terms)}{',' if len(terms) == 1 else ''})\n"
    )
    return _exec(src, "decode", m.name)


def _compile_encode(m: MessageCodec) -> Callable[[Sequence[Any]], bytes]:
    names = ", ".join(f"x{i}" for i in range(len(m.signals))) + ("," if len(m.signals) == 1 else "")
    lines = [
        "def encode(values):",
        f"    if len(values) != {len(m.signals)}:",
        f"        raise CodecError(f'{m.name}: expected {len(m.signals)} values, but got {{len(values)}}')",
        f"    ({names}) = values",
        "    try:",
        "        v = 0",
    ]
    for i, s in enumerate(m.signals):
        mask = (1 << s.length) - 1
        if s.is_float:
            fmt = "_F32" if s.length == 32 else "_F64"
            lines.append(f"        r = int.from_bytes({fmt}.pack(x{i}), 'little')")
        else:
            lo, hi = s.raw_range
            scaled = f"x{i}" if s.is_integer else f"(x{i} - {s.offset!r}) / {s.scale!r}"
            lines.append(f"        r = round({scaled})")
            lines.append(f"        r = {lo} if r < {lo} else ({hi} if r > {hi} else r)")
        lines.append(f"        v |= (r & {mask:#x}) << {s.start}")
    lines += [
        "    except (ValueError, OverflowError, TypeError, struct.error):",
        f"        _bad_value({m.name!r}, {list(m.signal_names)!r}, values)",
        f"    return v.to_bytes({m.length}, 'little')",
    ]
    return _exec("\n".join(lines) + "\n", "encode", m.name)


def _bad_value(message: str, names: list[str], values: Sequence[Any]) -> None:
    """The slow path of a failed encode: name the signal whose value is not a finite number."""
    for name, x in zip(names, values):
        try:
            finite = math.isfinite(x)
        except TypeError:
            finite = False
        if not finite:
            raise CodecError(f"{message}.{name}: expected a finite number, but got {x!r}")
    raise CodecError(f"{message}: a value is out of what its signal can carry: {list(values)!r}")


def _exec(src: str, name: str, message: str) -> Callable:
    namespace = {"CodecError": CodecError, "_F32": _F32, "_F64": _F64, "_bad_value": _bad_value, "struct": struct}
    exec(compile(src, f"<codec {message}.{name}>", "exec"), namespace)  # noqa: S102 - source built from the DBC
    return namespace[name]
