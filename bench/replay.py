"""A recorded run as a stream again: the samples and events of an MCAP file, fed to the listeners
(bench/listener.py) as a live run feeds them.

:func:`stream` is ``bench replay``'s way: one pass over the file, the telemetry decoded a chunk at a
time (bench/pbcolumns.py), put in counter order (bench/ordered.py) and handed on in blocks, so that
memory does not grow with the log and the listener (the Rerun stream, whose own threads encode)
works while the rest of the file is read. :func:`load` holds the whole run instead (tests, and
``from_raw``, which decodes the raw frames again through the clients' own assembly, ``drivers``, so
a changed DBC can be checked against an old run); :func:`feed` hands such a run on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.ema import TELEMETRY_PARTS, ema_sample
from drivers.link import default_codec
from drivers.loadsim import load_sample
from drivers.telemetry import EmaSample, LoadSample, SampleAssembler
from profiles.model import METRIC_NAMES

from . import mcaplog, rundata, schemas
from .errors import BenchError
from .judge import judge
from .listener import Event, Listener, RunEnd, RunStart
from .metrics import Metrics
from .ordered import Ordered
from .rerun_view import RunInfo, describe_unit, run_info

TELEMETRY = ("/ema/telemetry", "/load_sim/telemetry")


@dataclass
class Recorded:
    info: RunInfo  # the run's profile, controller, parameters and limits, as its log holds them
    ema: dict  # channel-major arrays, EmaSample's fields, in sample order
    load: dict
    events: list[Event]
    end: RunEnd | None  # the verdict as the run judged it; None for a log cut short before its end
    identities: dict  # device -> its identity, as the run recorded it when it connected

    @property
    def name(self) -> str:
        return self.info.profile.name

    @property
    def controller(self) -> str:
        return self.info.controller

    @property
    def ema_count(self) -> int:
        return len(self.ema["t_s"])

    @property
    def load_count(self) -> int:
        return len(self.load["t_s"]) if self.load else 0


def load(path: str, from_raw: bool = False) -> Recorded:
    if from_raw:
        log = mcaplog.read(path, topics={"/events", "/metrics", "/frames"})
    else:  # the telemetry decoded a chunk at a time into arrays (bench/pbcolumns.py)
        log = mcaplog.read(path, topics={"/events", "/metrics"}, columns=set(TELEMETRY))
    meta = log.metadata.get("run", {})
    params = log.metadata.get("parameters", {})
    telemetry_hz = float(params.get("telemetry_hz", 1000.0))
    if from_raw:
        ema, load_samples = (_columns(samples, cls) for samples, cls in zip(_from_frames(log, telemetry_hz),
                                                                              (EmaSample, LoadSample)))
    else:
        # EmaSample's names, what the listeners take, from a log of either age (bench/schemas.py)
        ema, load_samples = (schemas.sample_names(log.telemetry(topic)) for topic in TELEMETRY)
    if not ema:
        raise BenchError(f"'{path}' holds no EMA telemetry to replay")
    recorded = log.events()
    t_of = _device_time(ema, load_samples)
    events = [Event(t_of(m), m.source, m.kind, m.detail, m.state, m.host_time_ns) for m in recorded]
    info = _info(log, path, meta, params)
    identities = {d: log.metadata[f"{d}_identity"] for d in ("ema", "load_sim") if f"{d}_identity" in log.metadata}
    return Recorded(info, ema, load_samples, events, _end(log, info, recorded), identities)


def _info(log: mcaplog.RunLog, path: str, meta: dict, params: dict) -> RunInfo:
    """The run's identity and limits from its log: the attached profile, the parameters read back
    from the DSP, the configuration in force (its values are logged as 'VALUE (SOURCE)')."""
    from drivers.dsp_params import DspParams

    from .config import BenchLimits

    profile = rundata.profile_of(log, meta.get("profile", ""), Path(path))
    dsp = DspParams().with_dsp_values({k: float(v) for k, v in params.items() if k in DspParams.dsp_names()})
    config = {k: v.rsplit(" (", 1)[0] for k, v in log.metadata.get("config", {}).items()}
    limits = BenchLimits(*(float(config.get(f"limits.{k}", d)) for k, d in
                           (("travel_rad", 1.2), ("current_a", 15.0), ("load_torque_nm", 200.0))))
    return run_info(profile, meta.get("controller", "?"), dsp, limits, operator=meta.get("operator", ""),
                    backend=meta.get("backend", ""), unit=describe_unit(log.metadata.get("unit", {})),
                    source=Path(path).name)


def _end(log: mcaplog.RunLog, info: RunInfo, events: list) -> RunEnd | None:
    return _end_of(info, [e for e in events if e.kind == "end"], [m for _, m in log.messages.get("/metrics", [])])


def _columns(samples: list, cls) -> dict:
    if not samples:
        return {}
    rows = list(zip(*samples))
    return {name: np.array(col, dtype=np.int64 if name in ("sample_counter", "host_time_ns") else float)
            for name, col in zip(cls._fields, rows)}


def _device_time(ema: dict, load: dict):
    """An event's device time: as recorded; in logs from before events carried it, the latest sample
    of the event's own device (the host's: the EMA's) that had arrived by the event's host time."""
    pairs = {"ema": (ema["host_time_ns"], ema["t_s"])}
    if load:
        pairs["load_sim"] = (load["host_time_ns"], load["t_s"])

    def t_of(event) -> float:
        if "t_s" in event.DESCRIPTOR.fields_by_name:
            return float(event.t_s)
        host, t = pairs.get(event.source, pairs["ema"])
        i = int(np.searchsorted(host, event.host_time_ns, side="right")) - 1
        return float(t[i]) if i >= 0 else 0.0
    return t_of


def _from_frames(log: mcaplog.RunLog, telemetry_hz: float) -> tuple[list, list]:
    codec = default_codec()
    ema_out, load_out = [], []

    def emit_ema(counter, parts, host_ns):
        ema_out.append(ema_sample(counter, parts, host_ns, telemetry_hz))

    def emit_load(counter, parts, host_ns):
        load_out.append(load_sample(counter, parts, host_ns, telemetry_hz))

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


def feed(data: Recorded, listener: Listener, speed: float = 0.0, block_s: float = 0.1) -> None:
    """The run's start, samples (as column blocks) and events to ``listener`` in device-time order,
    then its end; ``speed`` > 0 paces them to the wall clock, else everything goes at once."""
    t0 = time.perf_counter()
    listener.on_start(RunStart(data.identities, data.controller))
    events = sorted(data.events, key=lambda ev: ev.t_s)  # stable: same-time events keep the logged order
    t = data.ema["t_s"]
    t_load = data.load["t_s"] if data.load else np.zeros(0)
    edges = np.arange(t[0], t[-1] + block_s, block_s) if speed > 0 else np.array([t[0]])
    e = i = li = 0
    for k in range(len(edges)):
        t_end = edges[k + 1] if k + 1 < len(edges) else np.inf
        j, lj = int(np.searchsorted(t, t_end)), int(np.searchsorted(t_load, t_end))
        while e < len(events) and events[e][0] < t_end:
            listener.on_event(events[e])
            e += 1
        if j > i:
            listener.on_ema_columns({n: v[i:j] for n, v in data.ema.items()})
        if lj > li:
            listener.on_load_columns({n: v[li:lj] for n, v in data.load.items()})
        i, li = j, lj
        if speed > 0 and np.isfinite(t_end):
            delay = t0 + (t_end - t[0]) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    if data.end is not None:
        listener.on_end(data.end)


# --- one pass over the file (bench replay)

PACE_S = 0.1  # a paced replay hands samples on in pieces of this much device time, as a live run would


@dataclass(frozen=True)
class Head:
    """What a listener needs before the first sample: read from the file's start, before its first chunk."""

    info: RunInfo
    identities: dict


@dataclass
class Replayed:
    ema_count: int = 0
    load_count: int = 0
    event_count: int = 0
    late: int = 0  # samples logged so late that the counter order could not be restored (bench/ordered.py)


def head(path: str) -> Head:
    log = mcaplog.read(path, topics=set(), until_data=True)
    info = _info(log, path, log.metadata.get("run", {}), log.metadata.get("parameters", {}))
    identities = {d: log.metadata[f"{d}_identity"] for d in ("ema", "load_sim") if f"{d}_identity" in log.metadata}
    return Head(info, identities)


def stream(path: str, listener: Listener, speed: float = 0.0, start: Head | None = None) -> Replayed:
    """The run's start, its samples in blocks (counter order) and its events (each when the samples
    reach its device time), then its end, in one pass; ``speed`` > 0 paces them to the wall clock."""
    start = start or head(path)
    listener.on_start(RunStart(start.identities, start.info.controller))
    out = Replayed()
    events = _Events(listener)
    pace = _Pace(speed)
    ends, metrics = [], []

    def on_ema(block: dict) -> None:
        block = schemas.sample_names(block)
        for piece in pace.pieces(block):
            listener.on_ema_columns(piece)
            events.reach("ema", piece)  # after the samples up to their time, as live
        out.ema_count += len(block["t_s"])

    def on_load(block: dict) -> None:
        listener.on_load_columns(block)
        events.reach("load_sim", block)  # an older log's events of the load simulator: at its own time
        out.load_count += len(block["t_s"])

    def on_event(_log_time: int, message) -> None:
        events.add(message)
        if message.kind == "end":
            ends.append(message)

    ema, load = Ordered(on_ema), Ordered(on_load)
    mcaplog.read(path, topics=set(), handlers={"/events": on_event, "/metrics": lambda _t, m: metrics.append(m)},
                 blocks={TELEMETRY[0]: ema.add, TELEMETRY[1]: load.add}, columns=set(TELEMETRY))
    ema.finish()
    load.finish()
    if not out.ema_count:
        raise BenchError(f"'{path}' holds no EMA telemetry to replay")
    events.finish()
    out.event_count, out.late = events.count, ema.late + load.late
    end = _end_of(start.info, ends, metrics)
    if end is not None:
        listener.on_end(end)
    return out


class _Pace:
    """Blocks cut into PACE_S pieces, each handed on at its device time / speed (speed 0: at once)."""

    def __init__(self, speed: float):
        self.speed = speed
        self.t0 = self.first_t_s = None

    def pieces(self, block: dict):
        if self.speed <= 0:
            yield block
            return
        t = block["t_s"]
        if self.t0 is None:
            self.t0, self.first_t_s = time.perf_counter(), float(t[0])
        edges = np.searchsorted(t, np.arange(t[0] + PACE_S, t[-1] + PACE_S, PACE_S))
        begin = 0
        for end in [*edges.tolist(), t.size]:
            if end <= begin:
                continue
            delay = self.t0 + (float(t[begin]) - self.first_t_s) / self.speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            yield {n: v[begin:end] for n, v in block.items()}
            begin = end


class _Events:
    """The run's events, each handed on once its device's samples have reached its device time.

    Events carry their device time (since issue 12); an older log's event gets the latest sample of
    its own device (the host's: the EMA's) that had arrived by the event's host time, as :func:`load`
    gives it, found in the blocks as they pass."""

    def __init__(self, listener: Listener):
        self.listener = listener
        self.pending: list[Event] = []  # device time known, not yet reached
        self.unplaced: list = []  # older logs: (message, device) waiting for their host time to pass
        self.reached = {"ema": -np.inf, "load_sim": -np.inf}
        self.last_t = {"ema": 0.0, "load_sim": None}  # each device's latest sample so far
        self.count = 0

    def add(self, m) -> None:
        self.count += 1
        if "t_s" in m.DESCRIPTOR.fields_by_name:
            self.pending.append(Event(float(m.t_s), m.source, m.kind, m.detail, m.state, m.host_time_ns))
        else:
            self.unplaced.append(m)

    def reach(self, device: str, block: dict) -> None:
        t, host = block["t_s"], block["host_time_ns"]
        for m in [m for m in self.unplaced if self._device(m) == device]:
            if m.host_time_ns >= host[-1]:
                continue  # its samples are still to come
            i = int(np.searchsorted(host, m.host_time_ns, side="right")) - 1
            t_s = float(t[i]) if i >= 0 else (self.last_t[device] if self.last_t[device] is not None else 0.0)
            self.unplaced.remove(m)
            self.pending.append(Event(t_s, m.source, m.kind, m.detail, m.state, m.host_time_ns))
        self.last_t[device] = float(t[-1])
        if device == "ema":  # the timeline a live run's events follow: the EMA's
            self._release(float(t[-1]))

    def finish(self) -> None:
        for m in self.unplaced:
            t_s = self.last_t[self._device(m)]
            self.pending.append(Event(t_s if t_s is not None else self.last_t["ema"], m.source, m.kind, m.detail,
                                      m.state, m.host_time_ns))
        self.unplaced = []
        self._release(np.inf)

    @staticmethod
    def _device(m) -> str:
        return "load_sim" if m.source == "load_sim" else "ema"

    def _release(self, up_to_t_s: float) -> None:
        due = sorted((e for e in self.pending if e.t_s <= up_to_t_s), key=lambda e: e.t_s)  # stable
        if due:
            self.pending = [e for e in self.pending if e.t_s > up_to_t_s]
            for e in due:
                self.listener.on_event(e)


def _end_of(info: RunInfo, ends: list, metrics: list) -> RunEnd | None:
    """The verdict as the run judged it: its last end event and metrics record; None for a cut log."""
    if not ends:
        return None
    cause, detail = ends[-1].detail, ends[-1].state
    if not metrics:
        return RunEnd(cause, detail, {}, [], False)
    m = metrics[-1]
    values = Metrics(**{name: getattr(m, name) for name in METRIC_NAMES})
    return RunEnd(cause, detail, values.as_dict(), judge(values, info.profile.limits), bool(m.passed))
