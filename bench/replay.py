"""A recorded run as a stream again: the samples and events of an MCAP file, fed to the live sinks.

The logged telemetry is used as it was recorded; ``from_raw`` decodes the raw frames again through
the clients' own assembly (``drivers``), so a changed DBC can be checked against an old run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from drivers.ema import TELEMETRY_PARTS
from drivers.link import default_codec
from drivers.telemetry import EmaSample, LoadSample, SampleAssembler

from . import mcaplog
from .errors import BenchError


@dataclass
class Recorded:
    name: str
    controller: str
    gear_ratio: float
    ema: list  # EmaSample values, in sample order
    load: list
    events: list  # (t_s, source, kind, detail)

    @property
    def ema_count(self) -> int:
        return len(self.ema)

    @property
    def load_count(self) -> int:
        return len(self.load)


def load(path: str, from_raw: bool = False) -> Recorded:
    topics = {"/events", "/frames"} if from_raw else {"/events", "/ema/telemetry", "/load_sim/telemetry"}
    log = mcaplog.read(path, topics=topics)
    meta = log.metadata.get("run", {})
    params = log.metadata.get("parameters", {})
    telemetry_hz = float(params.get("telemetry_hz", 1000.0))
    if from_raw:
        ema, load_samples = _from_frames(log, telemetry_hz)
    else:
        ema = [EmaSample(*(getattr(m, f) for f in EmaSample._fields)) for _, m in log.messages.get("/ema/telemetry", [])]
        load_samples = [LoadSample(*(getattr(m, f) for f in LoadSample._fields)) for _, m in log.messages.get("/load_sim/telemetry", [])]
        ema.sort(key=lambda s: s.sample_counter)
        load_samples.sort(key=lambda s: s.sample_counter)
    if not ema:
        raise BenchError(f"'{path}' holds no EMA telemetry to replay")
    t_of = _device_time(ema)
    events = [(t_of(m.host_time_ns), m.source, m.kind, m.detail or m.state) for _, m in log.messages.get("/events", [])]
    return Recorded(meta.get("profile", path), meta.get("controller", "?"), float(params.get("gear_ratio", 30.0)),
                    ema, load_samples, events)


def _device_time(ema: list):
    """Host time -> device time, from the samples' own pairs (events carry host time only)."""
    first, last = ema[0], ema[-1]

    def t_of(host_ns: int) -> float:
        if host_ns <= first.host_time_ns:
            return first.t_s
        if host_ns >= last.host_time_ns:
            return last.t_s
        span = last.host_time_ns - first.host_time_ns
        return first.t_s + (host_ns - first.host_time_ns) / span * (last.t_s - first.t_s) if span else first.t_s
    return t_of


def _from_frames(log: mcaplog.RunLog, telemetry_hz: float) -> tuple[list, list]:
    codec = default_codec()
    ema_out, load_out = [], []

    def emit_ema(counter, parts, host_ns):
        a, b, c, d = parts
        ema_out.append(EmaSample(counter, counter / telemetry_hz, a[1], a[2], b[1], b[2], b[3], c[1], c[2], c[3], c[4],
                                 c[5], d[1], d[2], d[3], d[4], host_ns))

    def emit_load(counter, parts, host_ns):
        v = parts[0]
        load_out.append(LoadSample(counter, counter / telemetry_hz, v[1], v[2], v[3], host_ns))

    ema_asm, load_asm = SampleAssembler(4, emit_ema), SampleAssembler(1, emit_load)
    parts = {codec[name].frame_id: index for name, index in TELEMETRY_PARTS.items()}
    load_id = codec["LOAD_TLM"].frame_id
    for _, is_rx, fid, data, t_ns in log.frames():
        if not is_rx:
            continue
        if fid in parts:
            values = codec.by_id[fid].decode(bytes(data))
            if parts[fid] == 0:
                ema_asm.first(values[0], values, t_ns)
            else:
                ema_asm.part(parts[fid], values[0], values)
        elif fid == load_id:
            values = codec.by_id[fid].decode(bytes(data))
            load_asm.first(values[0], values, t_ns)
    return ema_out, load_out


def feed(data: Recorded, sink, speed: float = 0.0, chunk: int = 100) -> None:
    """Samples and events to ``sink`` in device-time order; ``speed`` > 0 paces them to the wall clock."""
    t0 = time.perf_counter()
    events = sorted(data.events, key=lambda ev: ev[0])  # stable: same-time events keep the logged order
    e = 0
    li = 0
    for i in range(0, len(data.ema), chunk):
        block = data.ema[i:i + chunk]
        t_end = block[-1].t_s
        while e < len(events) and events[e][0] <= t_end:
            sink.on_event(*events[e])
            e += 1
        for s in block:
            sink.on_ema(s)
        while li < len(data.load) and data.load[li].t_s <= t_end:
            sink.on_load(data.load[li])
            li += 1
        if speed > 0:
            delay = t0 + (t_end - data.ema[0].t_s) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    for ev in events[e:]:
        sink.on_event(*ev)
    for s in data.load[li:]:
        sink.on_load(s)
