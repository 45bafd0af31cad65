"""The Rerun stream: samples and events to a viewer (spawned, served, connected to) or an .rrd file.

A listener (bench/listener.py) like the recorder: its calls only append to queues; a thread sends what has gathered every ``BATCH_S`` as columns (``send_columns``), on the
device's timeline ``device_time``. If sending fails (the viewer went away), the run goes on and the
sink says so once. ``bench replay`` feeds a recorded run to the same sink, so live and replay look
alike. What is drawn is planned once per run (:mod:`bench.rerun_view`, :mod:`bench.rerun_layout`);
the verdict panel's text comes from :mod:`bench.rerun_verdict`.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from typing import Callable

import numpy as np

from drivers.telemetry import EmaSample, LoadSample

from . import rerun_verdict, schemas
from .errors import BenchError
from .listener import Event, Listener, RunEnd, RunStart
from .rerun_layout import GREEN, RED, TIMELINE, TRAJECTORY, blueprint, log_static
from .rerun_view import RunInfo, ViewPlan, plan

EMA_FIELDS, LOAD_FIELDS = EmaSample._fields, LoadSample._fields
BATCH_S = 0.25  # a quarter second of samples per send: the viewer stays live, the calls stay few
# A replay reads faster than the stream sends: past this many rows waiting, its blocks wait for the
# sender (``paced_by_sender``), so that memory does not grow with the log. A live run never waits.
MAX_WAITING_ROWS = 50_000
MODES = ("spawn", "serve", "connect", "save", "off")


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


class RerunSink(Listener):
    def __init__(self, mode: str, target: str | None, *, info: RunInfo, recording_name: str = "ema-bench run",
                 bind_ip: str = "127.0.0.1", warn: Callable[[str], None] | None = None,
                 paced_by_sender: bool = False):
        try:
            import rerun as rr
        except ImportError as err:
            raise BenchError(f"the Rerun SDK is not installed ({err}); install it: pip install rerun-sdk") from err

        self.rr = rr
        self.info = info
        self.plan: ViewPlan = plan(info)
        self.terms = schemas.term_names(info.controller)  # ctrl_a, ctrl_b as frame D names them
        self.warn = warn or (lambda text: None)
        self._warned = False
        self.rec = rr.RecordingStream("ema_bench", send_properties=False)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        bp = blueprint(self.plan, self.terms)
        self.url = None
        try:
            if mode == "save":
                self.rec.save(target, default_blueprint=bp)
            elif mode == "serve":
                # rerun-sdk 0.47 renamed GrpcServerSink (its URL's path is /relay there, /proxy before)
                server = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
                sink = server(bind_ip=bind_ip, port=int(target) if target else 9876)
                self.rec.set_sinks(sink, default_blueprint=bp)
                self.url = sink.uri
            elif mode == "connect":
                self.rec.connect_grpc(target, default_blueprint=bp)
            elif mode == "spawn":
                self.rec.spawn(default_blueprint=bp)
        except Exception as err:
            raise BenchError(f"cannot start the Rerun stream ({mode}): {err}") from err
        self.rec.send_recording_name(recording_name)
        log_static(self.rec, self.plan, self.terms, info.profile.duration_s)
        self._document(0.0, rerun_verdict.identity(info) + "\n\n### waiting for START")
        self._ema: collections.deque = collections.deque()
        self._load: collections.deque = collections.deque()
        self._events: collections.deque = collections.deque()
        self._ends: collections.deque = collections.deque()
        self._identities: collections.deque = collections.deque()
        self._last = None  # (t, e or −θs) of the last sample sent: where the next block's error rate starts
        self._segment: list = []  # the x-y points of the current quarter second, not sent yet
        self._strip_start: dict = {}  # path -> the last point sent: where its next strip starts
        self._t_s = 0.0
        self._ended = False
        self._peak_iq = self._max_error = 0.0
        self._peak = (-np.inf, 0.0)  # step: the largest θs − target seen (signed by the step), and when
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._paced = paced_by_sender
        self._waiting_rows = 0  # a replay's rows queued, not sent yet
        self._sent = threading.Condition()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rerun", daemon=True)
        self._thread.start()

    # --- producers (any thread)
    def on_ema(self, sample) -> None:
        self._ema.append(sample)

    def on_load(self, sample) -> None:
        self._load.append(sample)

    def on_ema_columns(self, columns: dict) -> None:
        """A block of samples at once, channel-major (bench replay, a live read's block): sent as it is, no rows
        made, in order with the samples that came one by one (one queue: the strips are cut in device time)."""
        self._add_block(self._ema, columns)

    def on_load_columns(self, columns: dict) -> None:
        self._add_block(self._load, columns)

    def _add_block(self, queue: collections.deque, columns: dict) -> None:
        queue.append(columns)
        if not self._paced:
            return
        with self._sent:  # a replay: wait while the sender is behind (memory flat in the log's length)
            self._waiting_rows += len(columns["t_s"])
            while self._waiting_rows > MAX_WAITING_ROWS and self._thread.is_alive():
                self._wake.set()
                self._sent.wait(BATCH_S)

    def on_event(self, event: Event) -> None:
        self._events.append(event)

    def on_start(self, start: RunStart) -> None:
        """The devices as they identified themselves (the verdict panel names the EMA's serial number)."""
        for device, identity in start.identities.items():
            self._identities.append((device, dict(identity)))

    def on_end(self, end: RunEnd) -> None:
        """The run's verdict: the metrics against the limits and the end cause, after the last sample."""
        self._ends.append(end)

    # --- the sender
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(BATCH_S)  # a quarter second, or at once when a replay's blocks wait
            self._wake.clear()
            if not self._stop.is_set():
                self.flush()

    def flush(self) -> None:
        with self._lock:
            try:
                for device, identity in _take(self._identities):
                    self._send_identity(device, identity)
                ema, load = _take(self._ema), _take(self._load)
                if self._paced:  # taken: no longer waiting, even if sending them fails (a replay must not hang)
                    with self._sent:
                        self._waiting_rows -= sum(len(c["t_s"]) for c in (*ema, *load) if type(c) is dict)
                        self._sent.notify_all()
                for columns in _in_order(ema, EMA_FIELDS):
                    self._send_ema(columns)
                for columns in _in_order(load, LOAD_FIELDS):
                    self._send_load(columns)
                self._send_events(_take(self._events))
                for end in _take(self._ends):
                    self._send_end(end)
                    self._ended = True
            except Exception as err:  # the viewer went away: the run goes on
                self._warn_once(f"the Rerun stream stopped ({err}); the run goes on without it")

    def _warn_once(self, text: str) -> None:
        if not self._warned:
            self._warned = True
            self.warn(text)

    def _columns(self, path: str, t: np.ndarray, values: np.ndarray) -> None:
        rr = self.rr
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                        columns=rr.Scalars.columns(scalars=values), recording=self.rec)

    def _send_ema(self, c: dict) -> None:
        t = np.asarray(c["t_s"], dtype=float)
        if t.size == 0:
            return
        theta_s, ref, theta = c["theta_s_rad"], c["theta_s_ref_rad"], c["theta_rad"]
        err = ref - theta_s
        delta = theta / self.info.gear_ratio - theta_s
        last = self._last
        # ė by differences (central inside a block, reaching back to the previous block's last sample).
        # A stepped reference is constant between its jumps: there ė = −dθs/dt, and the jumps (a
        # whole step in one sample) are not a rate of the error.
        q = -theta_s if self.info.profile.reference.kind in ("step", "multistep") else err
        tt = np.concatenate([[last[0]], t]) if last is not None else t
        qq = np.concatenate([[last[1]], q]) if last is not None else q
        rate = np.gradient(qq, tt)[-t.size:] if tt.size > 1 else np.zeros(1)
        a, b = self.terms
        for path, values in (("/flap/theta_s", theta_s), ("/flap/theta_s_ref", ref), ("/error/tracking", err),
                             ("/backlash/delta", delta), ("/current/i_q", c["i_q_a"]), ("/current/i_q_ref", c["i_q_ref_a"]),
                             ("/current/i_d", c["i_d_a"]), ("/voltage/u_q", c["u_q_v"]), ("/voltage/u_d", c["u_d_v"]),
                             (f"/controller/{a}", c["ctrl_a"]), (f"/controller/{b}", c["ctrl_b"])):
            self._columns(path, t, values)
        ph, lp = self.plan.phase, self.plan.loop
        self._segment.append((t, np.column_stack([err / ph.x.factor, rate / ph.y.factor]),
                              np.column_stack([theta_s / lp.x.factor, delta / lp.y.factor]),
                              np.abs(c["i_q_a"]), np.abs(err)))
        self._send_segments()
        self._last = (t[-1], q[-1])
        self._t_s = float(t[-1])
        step = self.plan.step
        if step is not None:
            past = np.sign(step["amplitude"]) * (theta_s - step["target"])
            i = int(np.argmax(past))
            if past[i] > self._peak[0]:
                self._peak = (float(past[i]), float(t[i]))

    def _send_segments(self, final: bool = False) -> None:
        """The x-y trajectories as line strips, one per ``BATCH_S`` of device time, each logged at its
        last sample (the views show every strip up to the cursor), and the live status with each.
        Cut by device time, not by arrival, so that a replay draws the very strips the run drew; the
        last, incomplete quarter second waits for the next block (or the stream's close)."""
        if not self._segment:
            return
        t, phase, loop, abs_iq, abs_e = (np.concatenate(parts) for parts in zip(*self._segment))
        key = np.floor(t / BATCH_S + 1e-9)
        done = t.size if final else int(np.searchsorted(key, key[-1]))
        self._segment = [] if done == t.size else [(t[done:], phase[done:], loop[done:], abs_iq[done:], abs_e[done:])]
        if done == 0:
            return
        bounds = [int(i) for i in np.flatnonzero(np.diff(key[:done])) + 1] + [done]
        for path, xy in (("/phase_plane/trajectory", phase), ("/backlash_loop/trajectory", loop)):
            strips, begin, start = [], 0, self._strip_start.get(path)
            for end in bounds:
                strips.append(xy[begin:end] if start is None else np.vstack([start, xy[begin:end]]))
                start, begin = xy[end - 1], end
            self._strip_start[path] = start
            self._send_strips(path, t[np.array(bounds) - 1], strips)
        begin = 0
        for end in bounds if not self._ended else ():  # after the verdict, the verdict stays on screen
            self._peak_iq = max(self._peak_iq, float(abs_iq[begin:end].max()))
            self._max_error = max(self._max_error, float(abs_e[begin:end].max()))
            self._document(float(t[end - 1]), rerun_verdict.status(self.info, float(t[end - 1]), self._peak_iq,
                                                                   self._max_error))
            begin = end

    def _send_strips(self, path: str, t: np.ndarray, strips: list) -> None:
        rr = self.rr
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                        columns=rr.LineStrips2D.columns(strips=self._strips_array(strips),
                                                        colors=np.tile(TRAJECTORY, (len(strips), 1)),
                                                        radii=np.full(len(strips), -1.0, dtype=np.float32)),
                        recording=self.rec)

    def _strips_array(self, strips: list):
        """The strips as one Arrow list array, as the SDK would build it strip by strip (a replay sends
        thousands at once, and the SDK's per-strip conversion cost more than sending them)."""
        import pyarrow as pa

        dtype = self.rr.components.LineStrip2DBatch._ARROW_DATATYPE
        offsets = np.zeros(len(strips) + 1, np.int32)
        np.cumsum([len(strip) for strip in strips], out=offsets[1:])
        points = np.concatenate(strips).astype(np.float32).ravel()
        return pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(points, type=dtype.value_type),
                                        type=dtype)

    def _send_load(self, c: dict) -> None:
        t = np.asarray(c["t_s"], dtype=float)
        if t.size == 0 or not self.plan.has_load:
            return
        self._columns("/load/torque_cmd", t, c["torque_cmd_nm"])
        self._columns("/load/torque_meas", t, c["torque_meas_nm"])

    def _send_events(self, events: list) -> None:
        for e in events:
            text = rerun_verdict.event_text(e.kind, e.detail, e.state)
            self._text(e.t_s, f"{e.source} {e.kind}: {text}", rerun_verdict.level(e.source, e.kind, text))

    def _text(self, t_s: float, text: str, level: str) -> None:
        self.rec.set_time(TIMELINE, duration=t_s)
        self.rec.log("/events", self.rr.TextLog(text, level=level))

    def _document(self, t_s: float, markdown: str) -> None:
        self.rec.set_time(TIMELINE, duration=t_s)
        self.rec.log("/verdict", self.rr.TextDocument(markdown, media_type=self.rr.MediaType.MARKDOWN))

    def _send_identity(self, device: str, identity: dict) -> None:
        if device != "ema":
            return
        device = f"{identity.get('serial_number', '?')} (hw {identity.get('hw_revision', '?')}, fw {identity.get('firmware', '?')})"
        self.info = dataclasses.replace(self.info, device=device)
        self._document(self._t_s, rerun_verdict.identity(self.info) + "\n\n### waiting for START")

    def _send_end(self, end: RunEnd) -> None:
        self._document(self._t_s, rerun_verdict.verdict(self.info, end))
        for level, text in rerun_verdict.failures(end):
            self._text(self._t_s, text, level)
        step = self.plan.step
        if step is None or not end.metrics:
            return
        rr = self.rr
        overshoot, settling = end.metrics.get("overshoot_pct"), end.metrics.get("settling_time_s")
        if overshoot and self._peak[0] > 0:  # a response that never passed its target has no peak to mark
            value = step["target"] + np.sign(step["amplitude"]) * self._peak[0]
            self.rec.log("/flap/marks/overshoot", rr.SeriesPoints(names=f"overshoot {overshoot:.3g} %", colors=[RED],
                                                                  markers="Down", marker_sizes=6.0), static=True)
            self._columns("/flap/marks/overshoot", np.array([self._peak[1]]), np.array([value]))
        if settling is not None and np.isfinite(settling):
            self.rec.log("/flap/marks/settled", rr.SeriesPoints(names=f"settled at {settling:.3g} s", colors=[GREEN],
                                                                markers="Circle", marker_sizes=5.0), static=True)
            self._columns("/flap/marks/settled", np.array([step["start_s"] + settling]), np.array([step["target"]]))

    def close(self) -> None:
        """Send what is left and let the stream go; twice is harmless."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._thread.join()
        self.flush()
        with self._lock:
            try:
                # the last quarter second: after the last sample, which may come after the verdict
                self._send_segments(final=True)
            except Exception as err:
                self._warn_once(f"the Rerun stream stopped ({err})")
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as err:
            self._warn_once(f"the Rerun stream did not close cleanly: {err}")


def _in_order(items: list, fields: tuple) -> list[dict]:
    """Samples and blocks as they came, as one block of columns (none if nothing came): each run of samples
    made a block, and the blocks joined, so that a flush sends each series once however the samples came."""
    parts, rows = [], []
    for item in items:
        if type(item) is dict:
            if rows:
                parts.append(_from_rows(rows, fields))
                rows = []
            parts.append(item)
        else:
            rows.append(item)
    if rows:
        parts.append(_from_rows(rows, fields))
    if len(parts) <= 1:
        return parts
    return [{name: np.concatenate([p[name] for p in parts]) for name in parts[0]}]


def _from_rows(samples: list, fields: tuple) -> dict:
    a = np.array(samples, dtype=float)
    return {name: a[:, i] for i, name in enumerate(fields)}


def _take(queue: collections.deque) -> list:
    return [queue.popleft() for _ in range(len(queue))]
