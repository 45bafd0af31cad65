"""A recorded run as a stream again: the samples and events of an MCAP file, fed to the listeners
(bench/listener.py) as a live run feeds them.

The logged telemetry is used as it was recorded; ``from_raw`` decodes the raw frames again through
the clients' own assembly (``drivers``), so a changed DBC can be checked against an old run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.ema import TELEMETRY_PARTS, ema_sample
from drivers.loadsim import load_sample
from drivers.link import default_codec
from drivers.telemetry import EmaSample, LoadSample, SampleAssembler

from profiles.model import METRIC_NAMES

from . import mcaplog, rundata, schemas
from .errors import BenchError
from .listener import Event, Listener, RunEnd, RunStart
from .metrics import Metrics
from .rerun_view import RunInfo, describe_unit, run_info
from .judge import judge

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
    ends = [e for e in events if e.kind == "end"]
    if not ends:
        return None
    cause, detail = ends[-1].detail, ends[-1].state
    recorded = log.messages.get("/metrics", [])
    if not recorded:
        return RunEnd(cause, detail, {}, [], False)
    m = recorded[-1][1]
    metrics = Metrics(**{name: getattr(m, name) for name in METRIC_NAMES})
    return RunEnd(cause, detail, metrics.as_dict(), judge(metrics, info.profile.limits), bool(m.passed))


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
