"""The EMA's scope (capture buffer) as the protocol defines it: channels, configuration fields, states, the
RAM it may use on the F28335, and the block format of its upload (docs/protocol.md, section "Scope").

The codes come from the DBC (value tables ``ScopeChannels``, ``ScopeTriggers`` and the scope messages'
value descriptions); what a code cannot say is defined here once: each channel's int16 scale, the
capacity, the block header. The device (sim_backend/virtual_scope.py) and the host
(drivers/scope_client.py, bench/scope.py) both use this module.
"""

from __future__ import annotations

import enum
import functools
import struct
import zlib
from dataclasses import dataclass

from . import catalogue
from .errors import ProtocolError

CAPACITY_WORDS = 16_384  # int16 samples of all channels together: 4 x 4096, half the F28335's L0-L7 SARAM
MAX_CHANNELS = 4
MAX_DECIMATION = 100
NO_CHANNEL = 255  # a channel slot left empty
NO_TRIGGER_INDEX = 0xFFFF  # EMA_SCOPE_STATUS.scope_trigger_index before the trigger fired
BLOCK_DATA_BYTES = 4000  # sample data per block: a block (header + data) stays within classic ISO-TP's 4095 bytes
FORMAT = 1

# int16 LSB of each channel, in the channel's SI unit. The range (±32767 LSB) covers what the drive can
# do: |i| <= 32.8 A (overcurrent trip 20 A), |u| <= 327 V (V_dc 270 V), motor angle ±65.5 rad (travel
# ±45 rad at the motor), flap angle ±1.64 rad (travel ±1.5 rad; the 17-bit encoder's count is 4.8e-5 rad),
# motor speed ±327 rad/s (the back-EMF limit is 218 rad/s). The controller's two terms take their scale
# from the controller, as frame D does, with two more bits.
SCALES: dict[str, float] = {
    "i_q_a": 1e-3, "i_d_a": 1e-3, "i_q_ref_a": 1e-3, "u_q_v": 1e-2, "u_d_v": 1e-2,
    "theta_rad": 2e-3, "theta_s_rad": 5e-5, "omega_rad_s": 1e-2,
}
CONTROLLER_SCALES: dict[str, dict[str, float]] = {
    "cnftsmc": {"ctrl_a": 5e-3, "ctrl_b": 5e-3},  # s1, s2
    "pid": {"ctrl_a": 1e-2, "ctrl_b": 5e-4},  # motor-speed demand rad/s, speed-PI integrator A
    "binv": {"ctrl_a": 1e-2, "ctrl_b": 5e-6},  # load-torque estimate N·m (±328), flank offset rad (±0.16)
}
UNITS = {"i_q_a": "A", "i_d_a": "A", "i_q_ref_a": "A", "u_q_v": "V", "u_d_v": "V", "theta_rad": "rad",
         "theta_s_rad": "rad", "omega_rad_s": "rad/s", "ctrl_a": "", "ctrl_b": ""}


@functools.cache
def field_enum() -> type[enum.IntEnum]:
    """EMA_SCOPE_SET.scope_field: CHANNEL_0 .. CHANNEL_3, LENGTH_SAMPLES, ..., TRIGGER_TIME_S."""
    return enum.IntEnum("ScopeField", {v.upper(): k for k, v in catalogue.choices("EMA_SCOPE_SET", "scope_field").items()})


@functools.cache
def state_enum() -> type[enum.IntEnum]:
    """EMA_SCOPE_STATUS.scope_state: OFF, CONFIGURED, ARMED, TRIGGERED, COMPLETE, UNTRIGGERED."""
    return enum.IntEnum("ScopeState", {v.upper(): k for k, v in catalogue.choices("EMA_SCOPE_STATUS", "scope_state").items()})


@functools.cache
def command_enum() -> type[enum.IntEnum]:
    """EMA_SCOPE_REQUEST.scope_command: STATUS, UPLOAD, CLEAR."""
    return enum.IntEnum("ScopeCommand", {v.upper(): k for k, v in catalogue.choices("EMA_SCOPE_REQUEST", "scope_command").items()})


@functools.cache
def channel_codes() -> dict[str, int]:
    """Channel name -> code (the DBC's ScopeChannels, without 'none')."""
    return {name: code for code, name in catalogue.table("ScopeChannels").items() if code != NO_CHANNEL}


@functools.cache
def trigger_codes() -> dict[str, int]:
    """Trigger kind -> code (the DBC's ScopeTriggers): start, time, rising, falling, fault."""
    return {name: code for code, name in catalogue.table("ScopeTriggers").items()}


def channel_name(code: int) -> str:
    for name, c in channel_codes().items():
        if c == code:
            return name
    raise ProtocolError(f"expected a scope channel code ({', '.join(map(str, channel_codes().values()))}),"
                        f" but got {code}")


def scale_of(channel: str, controller: str) -> float:
    """The int16 LSB of ``channel`` while ``controller`` runs."""
    return CONTROLLER_SCALES[controller][channel] if channel in CONTROLLER_SCALES[controller] else SCALES[channel]


def block_samples(n_channels: int) -> int:
    """Samples (of every channel) one block carries."""
    return BLOCK_DATA_BYTES // (2 * n_channels)


def block_count(samples: int, n_channels: int) -> int:
    return max(1, -(-samples // block_samples(n_channels)))


_HEADER = struct.Struct("<BBHHHHHHBBIf4B4fI")
HEADER_BYTES = _HEADER.size


@dataclass(frozen=True)
class BlockHeader:
    """What each uploaded block says about the capture and about itself (all blocks of a capture agree
    on everything but ``block_index``, ``first_sample``, ``block_samples`` and ``crc32``)."""

    n_channels: int
    block_index: int
    block_count: int
    samples: int  # samples the capture holds
    first_sample: int  # index of this block's first sample
    block_samples: int
    trigger_index: int  # the capture sample at which the trigger fired
    trigger_kind: int
    decimation: int
    first_period: int  # current-loop period since START of capture sample 0
    current_loop_hz: float
    channels: tuple[int, ...]  # codes, NO_CHANNEL for an empty slot
    scales: tuple[float, ...]
    crc32: int  # of this block's sample data

    def pack(self) -> bytes:
        return _HEADER.pack(FORMAT, self.n_channels, self.block_index, self.block_count, self.samples,
                            self.first_sample, self.block_samples, self.trigger_index, self.trigger_kind,
                            self.decimation, self.first_period, self.current_loop_hz, *self.channels,
                            *self.scales, self.crc32)


def pack_block(header: BlockHeader, data: bytes) -> bytes:
    """One block as it travels: the header (with the data's CRC-32) and the int16 samples, sample-major."""
    return header.pack() + data


def unpack_block(block: bytes) -> tuple[BlockHeader, bytes]:
    """Header and sample data of a received block, checked: format, length, CRC-32. A ProtocolError
    says what is wrong (the caller asks for the block again)."""
    if len(block) < HEADER_BYTES:
        raise ProtocolError(f"expected a scope block of at least {HEADER_BYTES} bytes, but got {len(block)}")
    fields = _HEADER.unpack_from(block)
    if fields[0] != FORMAT:
        raise ProtocolError(f"expected scope block format {FORMAT}, but got {fields[0]}")
    (_, n, index, count, samples, first, n_samples, trigger_index, kind, decimation, period, rate_hz,
     *rest) = fields
    channels, scales, crc = tuple(rest[:4]), tuple(rest[4:8]), rest[8]
    header = BlockHeader(n, index, count, samples, first, n_samples, trigger_index, kind, decimation, period,
                         rate_hz, channels, scales, crc)
    data = bytes(block[HEADER_BYTES:])
    if not 1 <= n <= MAX_CHANNELS:
        raise ProtocolError(f"scope block {index}: expected 1 to {MAX_CHANNELS} channels, but got {n}")
    if len(data) != 2 * n * n_samples:
        raise ProtocolError(f"scope block {index}: expected {2 * n * n_samples} data bytes for {n_samples} samples,"
                            f" but got {len(data)}")
    if zlib.crc32(data) != crc:
        raise ProtocolError(f"scope block {index}: CRC-32 0x{zlib.crc32(data):08X} of the data, but the header"
                            f" says 0x{crc:08X}")
    return header, data


def crc32(data: bytes) -> int:
    """CRC-32 (ISO-HDLC, as zlib and Ethernet: reflected polynomial 0xEDB88320, initial and final XOR 0xFFFFFFFF)."""
    return zlib.crc32(data)
