"""A run's MCAP file as ASAM MDF4, for measurement tools (asammdf's viewer, CANape, INCA, MATLAB's mdfRead).

One channel group per telemetry topic, each channel with its unit from the DBC and the device's time
since START as its time base (the log's integer-nanosecond device time, in seconds); and the raw frames
as an MDF4 bus log, one CAN bus-logging group per bus in ASAM's ``CAN_DataFrame`` layout, which
tools decode with the DBC. Frames carry host receive and send times: their time base is the host
clock less the host time at which START was sent, so t = 0 is the synchronous start in both.

Not python-can's ``MF4Writer``: it is a live logger, whose time base is the wall clock when the writer
is created and which extends the file one frame at a time; an export has the run's own time base and
writes each bus in one append.
"""

from __future__ import annotations

import sys

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers import catalogue
from drivers.catalogue import FRAME_D

from . import mcaplog, schemas
from .errors import BenchError
from .outfiles import scratch_path
from .scope_data import METADATA as SCOPE_METADATA
from .scope_data import TOPIC as SCOPE_TOPIC
from .scope_data import channel_label, from_log

# topic -> (channel group, the messages its fields come from; frame D is the run's controller's)
TELEMETRY = {"/ema/telemetry": ("EMA telemetry", ("EMA_TLM_A", "EMA_TLM_B", "EMA_TLM_C", "frame D")),
             "/load_sim/telemetry": ("load simulator telemetry", ("LOAD_TLM",))}
MAX_DATA_BYTES = 8  # classic CAN
# Fields of the telemetry samples that are no DBC signal: (unit, comment).
HOST_FIELDS = {"host_time_ns": ("ns", "host clock (ns since the epoch) when the sample's first frame arrived")}
FLAGS = {"voltage_saturated", "current_saturated"}
SCOPE_GROUP = "EMA scope"


@dataclass(frozen=True)
class Mdf4Export:
    path: Path
    samples: dict[str, int]  # channel group -> samples
    frames: dict[str, int]  # bus -> frames
    start_ns: int  # host time (ns since the epoch) of the START frame: the file's start time


def allow_asammdf() -> None:
    """Take away the CLI's start-up sentinel (bench/cli/__init__.py: _defer_asammdf) so asammdf can load."""
    if "asammdf" in sys.modules and sys.modules["asammdf"] is None:
        del sys.modules["asammdf"]


def export(src: str | Path, dst: str | Path) -> Mdf4Export:
    """Write ``src``'s telemetry and raw frames to ``dst`` (which must end in .mf4)."""
    dst = Path(dst)
    if dst.suffix.lower() != ".mf4":
        raise BenchError(f"expected an output file ending in .mf4, but got '{dst}'; asammdf writes MDF4 under"
                         " that name only")
    allow_asammdf()
    try:
        from asammdf import MDF
    except ImportError as err:
        raise BenchError(f"MDF4 export needs asammdf ({err}); install it: pip install 'ema-bench[mf4]'") from err
    log = mcaplog.read(src, topics={"/frames", *TELEMETRY, SCOPE_TOPIC})
    frames = sorted(log.frames(), key=lambda f: f[4])
    if not frames and not any(log.messages.get(t) for t in TELEMETRY):
        raise BenchError(f"'{src}' holds no telemetry and no frames to export")
    start_ns = start_time_ns(frames)
    mdf = MDF(version="4.10")
    try:
        samples, counts = _fill(mdf, log, frames, start_ns)
        mdf.header.comment = f"EMA Bench run {Path(src).name}; t = 0 s is the synchronous START"
        mdf.header.abs_time = start_ns  # ns since the epoch, UTC (start_time's setter keeps microseconds only)
        mdf.header.tz_offset = mdf.header.daylight_save_time = 0
        with scratch_path(dst, "-o", suffix=".mf4") as scratch:  # whole or absent on a full disk
            mdf.save(scratch, overwrite=True)
    finally:
        mdf.close()
    return Mdf4Export(dst, samples, counts, start_ns)


def _fill(mdf, log: mcaplog.RunLog, frames: list, start_ns: int) -> tuple[dict[str, int], dict[str, int]]:
    controller = log.metadata.get("run", {}).get("controller", "")
    samples = {}
    for topic, (label, messages) in TELEMETRY.items():
        columns = log.telemetry(topic)
        if columns:
            mdf.append(telemetry_signals(columns, messages, controller), acq_name=label,
                       comment=f"{label} from {topic}; time: device time since START")
            samples[label] = int(columns["t_s"].size)
    capture = from_log(log.metadata.get(SCOPE_METADATA, {}), log.telemetry(SCOPE_TOPIC))
    if capture is not None:  # the DSP's capture at its own rate: a channel group of its own
        mdf.append(scope_signals(capture, controller), acq_name=SCOPE_GROUP,
                   comment=f"the EMA's scope from {SCOPE_TOPIC}: {capture.samples} samples at {capture.sample_rate_hz:g}"
                           f" Hz, trigger {capture.trigger} at t = {capture.trigger_t_s:.6f} s; time: device time since START")
        samples[SCOPE_GROUP] = capture.samples
    counts = {}
    for channel, (bus, rows) in enumerate(_by_bus(frames).items(), start=1):
        mdf.append([can_signal(rows, channel, bus, start_ns)], acq_name=bus, acq_source=_bus_source(bus),
                   comment=f"raw frames of '{bus}' (BusChannel {channel}); time: host clock less START's send time")
        counts[bus] = len(rows)
    return samples, counts


def start_time_ns(frames: list) -> int:
    """Host time at which the first START frame was sent; the first frame's if no START was sent."""
    start_id = catalogue.frame_id("START")
    sent = [f[4] for f in frames if f[2] == start_id and not f[1]]
    if sent:
        return int(min(sent))
    return int(frames[0][4]) if frames else 0


def channel_units(messages: tuple[str, ...], controller: str) -> dict[str, tuple[str, str]]:
    """Telemetry field -> (unit, comment), from the DBC signals that carry the field; frame D is the
    controller's (its terms: s1_rad, ...). Without a known controller its terms stay ctrl_a, ctrl_b, unitless."""
    db = catalogue.database()
    units = {field: ("", "the controller's term (the log does not say which controller ran)") for field in schemas.TERMS}
    for name in messages:
        message = db.get_message_by_name(FRAME_D.get(controller, "EMA_TLM_D_SMC") if name == "frame D" else name)
        for s in message.signals:
            units[s.name] = (s.unit or "", f"{message.name}.{s.name}")
    return units


def telemetry_signals(columns: dict[str, np.ndarray], messages: tuple[str, ...], controller: str) -> list:
    from asammdf import Signal

    t = device_time_ns(columns["t_s"]) / 1e9
    units = {**channel_units(messages, controller), **HOST_FIELDS}
    signals = []
    for field, values in schemas.logged_names(columns, controller).items():  # a log from before: ctrl_a is s1_rad
        if field == "t_s":
            continue
        unit, comment = units.get(field, ("", ""))
        if field in FLAGS:
            values = values.astype(np.uint8)
        signals.append(Signal(values, t, name=field, unit=unit, comment=comment))
    return signals


def scope_signals(capture, controller: str) -> list:
    """Each captured channel in its SI unit on the capture's device time (the int16 LSB in the comment)."""
    from asammdf import Signal

    t = device_time_ns(capture.t_s) / 1e9
    signals = []
    for name, lsb in zip(capture.channels, capture.scales):
        label, unit = channel_label(name, controller)
        signals.append(Signal(capture.values(name), t, name=f"scope.{label}", unit=unit,
                              comment=f"EMA scope channel {name}, int16 LSB {lsb:g}"))
    return signals


def device_time_ns(t_s: np.ndarray) -> np.ndarray:
    """The device time as the log holds it (a telemetry message's publish time, ns since START)."""
    return np.rint(t_s * 1e9).astype(np.int64)


def _by_bus(frames: list) -> dict[str, list]:
    buses: dict[str, list] = {}
    for frame in frames:
        buses.setdefault(frame[0], []).append(frame)
    return buses


def _bus_source(bus: str):
    from asammdf.blocks.source_utils import Source

    # A serial line carries the same CAN messages in an envelope (docs/protocol.md): logged as CAN frames
    # so that tools decode both with the one DBC.
    return Source(name=bus, path=bus, comment="EMA Bench frames", source_type=Source.SOURCE_BUS,
                  bus_type=Source.BUS_TYPE_CAN)


CAN_DATAFRAME = np.dtype([("CAN_DataFrame.BusChannel", "<u1"), ("CAN_DataFrame.ID", "<u4"),
                          ("CAN_DataFrame.IDE", "<u1"), ("CAN_DataFrame.DLC", "<u1"),
                          ("CAN_DataFrame.DataLength", "<u1"), ("CAN_DataFrame.DataBytes", "<u1", (MAX_DATA_BYTES,)),
                          ("CAN_DataFrame.Dir", "<u1")])


def can_signal(rows: list, channel: int, bus: str, start_ns: int):
    """One bus's frames as ASAM MDF4 bus logging's CAN_DataFrame structure (Dir: 0 received, 1 sent)."""
    from asammdf import Signal

    records = np.zeros(len(rows), dtype=CAN_DATAFRAME)
    records["CAN_DataFrame.BusChannel"] = channel
    records["CAN_DataFrame.ID"] = [r[2] for r in rows]
    lengths = np.array([len(r[3]) for r in rows])
    if lengths.size and lengths.max() > MAX_DATA_BYTES:
        raise BenchError(f"a frame on '{bus}' carries {lengths.max()} data bytes; classic CAN holds {MAX_DATA_BYTES}")
    records["CAN_DataFrame.DLC"] = records["CAN_DataFrame.DataLength"] = lengths
    padded = b"".join(bytes(r[3]).ljust(MAX_DATA_BYTES, b"\0") for r in rows)
    records["CAN_DataFrame.DataBytes"] = np.frombuffer(padded, dtype=np.uint8).reshape(len(rows), MAX_DATA_BYTES)
    records["CAN_DataFrame.Dir"] = [0 if r[1] else 1 for r in rows]
    t = (np.array([r[4] for r in rows], dtype=np.int64) - start_ns) / 1e9
    dbc = catalogue.DBC_PATH.read_bytes()  # attached, as bus loggers do, so that the file carries its own decoding
    return Signal(records, t, name="CAN_DataFrame", source=_bus_source(bus), comment=f"frames of '{bus}'",
                  attachment=(dbc, catalogue.DBC_PATH.name, hashlib.md5(dbc).digest()))

