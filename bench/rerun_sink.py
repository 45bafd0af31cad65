"""The Rerun stream: samples and events to a viewer (spawned, served, connected to) or an .rrd file.

A listener like the recorder: ``on_ema``, ``on_load`` and ``on_event`` only append to queues; a
thread sends what has gathered every ``BATCH_S`` as columns (``send_columns``), on the device's
timeline ``device_time``. If sending fails (the viewer went away), the run goes on and the sink
says so once. ``bench replay`` feeds a recorded run to the same sink, so live and replay look alike.
"""

from __future__ import annotations

import collections
import threading
from typing import Callable

import numpy as np

from drivers.telemetry import EmaSample, LoadSample

from .errors import BenchError

EMA_FIELDS, LOAD_FIELDS = EmaSample._fields, LoadSample._fields
BATCH_S = 0.25  # a quarter second of samples per send: the viewer stays live, the calls stay few
TIMELINE = "device_time"
MODES = ("spawn", "serve", "connect", "save", "off")


def blueprint(controller: str):
    import rerun.blueprint as rrb

    a, b = _terms(controller)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/flap", name="flap angle θs and reference θs*, rad"),
                rrb.TimeSeriesView(origin="/error", name="tracking error θs* − θs, rad"),
                rrb.TimeSeriesView(origin="/current", name="i_q, i_q*, i_d, A"),
                rrb.TimeSeriesView(origin="/voltage", name="u_q, u_d, V"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/backlash/delta", name="backlash: θ/η − θs, rad"),
                rrb.TimeSeriesView(origin="/load", name="load torque, N·m"),
                rrb.TimeSeriesView(origin="/controller", name=f"controller: {a}, {b}"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/phase_plane", name="phase plane: e against ė"),
                rrb.Spatial2DView(origin="/backlash/loop", name="backlash loop: θ/η − θs against θs"),
            ),
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=True,
    )


def parse_mode(spec: str) -> tuple[str, str | None]:
    """``spawn``, ``serve``, ``serve:PORT``, ``connect:URL``, ``save:FILE.rrd``, ``off`` (or a space for the colon)."""
    mode, _, target = spec.strip().replace(" ", ":", 1).partition(":")
    target = target.strip()
    if mode not in MODES:
        raise BenchError(f"expected --rerun one of spawn, serve[:PORT], connect:URL, save:FILE.rrd, off, but got '{spec}'")
    if mode in ("connect", "save") and not target:
        raise BenchError(f"--rerun {mode} needs a target: {mode}:{'URL' if mode == 'connect' else 'FILE.rrd'}")
    if mode == "serve" and target and not (target.isascii() and target.isdigit() and 1 <= int(target) <= 65535):
        raise BenchError(f"expected --rerun serve:PORT with a port in 1..65535, but got '{target}'")
    return mode, target or None


class RerunSink:
    def __init__(self, mode: str, target: str | None, *, controller: str, gear_ratio: float = 30.0,
                 recording_name: str = "ema-bench run", bind_ip: str = "127.0.0.1",
                 warn: Callable[[str], None] | None = None):
        try:
            import rerun as rr
        except ImportError as err:
            raise BenchError(f"the Rerun SDK is not installed ({err}); install it: pip install rerun-sdk") from err

        self.rr = rr
        self.controller = controller
        self.gear_ratio = gear_ratio
        self.warn = warn or (lambda text: None)
        self._warned = False
        self.rec = rr.RecordingStream("ema_bench", send_properties=False)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        bp = blueprint(controller)
        self.url = None
        try:
            if mode == "save":
                self.rec.save(target, default_blueprint=bp)
            elif mode == "serve":
                sink = rr.GrpcServerSink(bind_ip=bind_ip, port=int(target) if target else 9876)
                self.rec.set_sinks(sink, default_blueprint=bp)
                self.url = sink.uri
            elif mode == "connect":
                self.rec.connect_grpc(target, default_blueprint=bp)
            elif mode == "spawn":
                self.rec.spawn(default_blueprint=bp)
        except Exception as err:
            raise BenchError(f"cannot start the Rerun stream ({mode}): {err}") from err
        self.rec.send_recording_name(recording_name)
        self._ema: collections.deque = collections.deque()
        self._load: collections.deque = collections.deque()
        self._events: collections.deque = collections.deque()
        self._blocks: collections.deque = collections.deque()
        self._last_error = None  # (t, e) of the last sample sent, for the phase plane's rate
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.rows_sent = 0
        self._thread = threading.Thread(target=self._run, name="rerun", daemon=True)
        self._thread.start()

    # --- producers (any thread)
    def on_ema(self, sample) -> None:
        self._ema.append(sample)

    def on_load(self, sample) -> None:
        self._load.append(sample)

    def on_ema_columns(self, columns: dict) -> None:
        """A block of samples at once, channel-major (bench replay)."""
        self._blocks.append(("ema", columns))

    def on_load_columns(self, columns: dict) -> None:
        self._blocks.append(("load", columns))

    def on_event(self, t_s: float, source: str, kind: str, detail: str) -> None:
        self._events.append((t_s, source, kind, detail))

    # --- the sender
    def _run(self) -> None:
        while not self._stop.wait(BATCH_S):
            self.flush()

    def flush(self) -> None:
        with self._lock:
            try:
                samples = _take(self._ema)
                if samples:
                    self._send_ema(_from_rows(samples, EMA_FIELDS))
                samples = _take(self._load)
                if samples:
                    self._send_load(_from_rows(samples, LOAD_FIELDS))
                for kind, columns in _take(self._blocks):
                    (self._send_ema if kind == "ema" else self._send_load)(columns)
                self._send_events(_take(self._events))
            except Exception as err:  # the viewer went away: the run goes on
                if not self._warned:
                    self._warned = True
                    self.warn(f"the Rerun stream stopped ({err}); the run goes on without it")

    def _columns(self, path: str, t: np.ndarray, values: np.ndarray) -> None:
        rr = self.rr
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                        columns=rr.Scalars.columns(scalars=values), recording=self.rec)

    def _points(self, path: str, t: np.ndarray, xy: np.ndarray) -> None:
        rr = self.rr
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                        columns=rr.Points2D.columns(positions=xy, radii=np.full(len(t), 0.5e-3, dtype=np.float32)),
                        recording=self.rec)

    def _send_ema(self, c: dict) -> None:
        t = np.asarray(c["t_s"], dtype=float)
        if t.size == 0:
            return
        theta_s, ref, theta = c["theta_s_rad"], c["theta_s_ref_rad"], c["theta_rad"]
        err = ref - theta_s
        prev_t, prev_e = self._last_error if self._last_error is not None else (t[0], err[0])
        rate = np.diff(np.concatenate([[prev_e], err])) / np.maximum(np.diff(np.concatenate([[prev_t], t])), 1e-9)
        self._last_error = (t[-1], err[-1])
        delta = theta / self.gear_ratio - theta_s
        ca, cb = _terms(self.controller)
        for path, values in (("/flap/theta_s", theta_s), ("/flap/theta_s_ref", ref), ("/error/tracking", err),
                             ("/backlash/delta", delta), ("/current/i_q", c["i_q_a"]), ("/current/i_q_ref", c["i_q_ref_a"]),
                             ("/current/i_d", c["i_d_a"]), ("/voltage/u_q", c["u_q_v"]), ("/voltage/u_d", c["u_d_v"]),
                             (f"/controller/{ca}", c["ctrl_a"]), (f"/controller/{cb}", c["ctrl_b"])):
            self._columns(path, t, values)
        self._points("/phase_plane", t, np.column_stack([err, rate]))
        self._points("/backlash/loop", t, np.column_stack([theta_s, delta]))
        self.rows_sent += t.size

    def _send_load(self, c: dict) -> None:
        t = np.asarray(c["t_s"], dtype=float)
        if t.size == 0:
            return
        self._columns("/load/torque_cmd", t, c["torque_cmd_nm"])
        self._columns("/load/torque_meas", t, c["torque_meas_nm"])

    def _send_events(self, events: list) -> None:
        rr = self.rr
        for t_s, source, kind, detail in events:
            self.rec.set_time(TIMELINE, duration=t_s)
            level = "ERROR" if kind in ("fault", "abort", "refused", "exception") else "INFO"
            self.rec.log("/events", rr.TextLog(f"{source} {kind}: {detail}", level=level))

    def close(self) -> None:
        """Send what is left and let the stream go; twice is harmless."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        self.flush()
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as err:
            if not self._warned:
                self.warn(f"the Rerun stream did not close cleanly: {err}")


def _terms(controller: str) -> tuple[str, str]:
    from drivers.ema import FRAME_D, controller_terms

    return controller_terms(controller) if controller in FRAME_D else ("ctrl_a", "ctrl_b")


def _from_rows(samples: list, fields: tuple) -> dict:
    a = np.array(samples, dtype=float)
    return {name: a[:, i] for i, name in enumerate(fields)}


def _take(queue: collections.deque) -> list:
    return [queue.popleft() for _ in range(len(queue))]
