"""The MCAP recorder: everything about one run in one file, written off the acquisition path.

Producers (link taps, sample listeners, the runner) only append to a queue; one writer thread turns
the items into protobuf messages and MCAP records. A chunk is closed and flushed to the file at
least every ``FLUSH_S`` seconds, so a killed bench loses at most that much (plus what was queued):
``bench inspect`` and ``bench recover`` read such a file (bench/mcaplog.py).

Topics: ``/frames`` (every raw frame, both directions, batched per bus per writer cycle: a
``RawFrames`` message holds parallel arrays), ``/ema/telemetry``, ``/load_sim/telemetry``
(one message per sample), ``/commands`` (the host's frames to the devices, decoded), ``/events``
(state transitions, faults, the end cause), ``/metrics``. Log time: host clock, ns; publish time
of telemetry: device time since START, ns.
"""

from __future__ import annotations

import collections
import struct
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from drivers.link import Link, default_codec
from drivers.telemetry import EmaSample, LoadSample
from drivers.transport import Frame

from .errors import BenchError
from .schemas import message_classes

FLUSH_S = 0.5
POLL_S = 0.02
TOPICS = {"/frames": "RawFrames", "/ema/telemetry": "EmaTelemetry", "/load_sim/telemetry": "LoadTelemetry",
          "/commands": "Command", "/events": "Event", "/metrics": "Metrics"}
QUIET = {"HOST_HEARTBEAT"}  # sent every 50 ms: raw frames only, not /commands


class Recorder:
    def __init__(self, path: str | Path, *, library: str = "ema-bench"):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as err:
            raise BenchError(f"cannot write the run log '{self.path}': {err.strerror or err}; check run.output_dir") from err
        self._writer = Writer(self._file, chunk_size=4 * 2**20, compression=CompressionType.ZSTD)
        self._writer.start(profile="ema-bench", library=library)
        self._classes = message_classes()
        self._channels = {}
        for topic, type_name in TOPICS.items():
            schema_id = register_schema(self._writer, self._classes[type_name])
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id)
        self._codec = default_codec()
        # The EMA's samples, also as raw float64 rows in a temporary file: the run's metrics read them
        # back at once, and memory stays flat however long the run (bench/runner.py).
        self._spool = tempfile.TemporaryFile()
        self._row = struct.Struct(f"<{len(EmaSample._fields)}d")
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._closed = False
        self.messages_written = 0
        self.frames_written = 0
        self.flushes = 0
        self.cpu_s = 0.0  # CPU time of the writer thread so far
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # --- producers: any thread, never blocking
    def attach(self, link: Link, bus: str) -> None:
        """Record every frame that crosses ``link``, both directions."""
        link.add_tap(lambda frame: self._queue.append(("frame", bus, frame)))

    def ema_sample(self, sample: EmaSample) -> None:
        self._queue.append(("ema", sample))

    def load_sample(self, sample: LoadSample) -> None:
        self._queue.append(("load", sample))

    def event(self, source: str, kind: str, detail: str = "", state: str = "") -> None:
        self._queue.append(("event", source, kind, detail, state, time.time_ns()))

    def metadata(self, name: str, data: dict) -> None:
        self._queue.append(("metadata", name, {str(k): str(v) for k, v in data.items()}))

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        self._queue.append(("attachment", name, media_type, bytes(data), time.time_ns()))

    def metrics(self, values: dict, passed: bool, end_cause: str) -> None:
        self._queue.append(("metrics", dict(values), passed, end_cause, time.time_ns()))

    def sync(self, timeout_s: float = 10.0) -> None:
        """Wait until everything queued so far is in the file (a chunk closed and flushed)."""
        done = threading.Event()
        self._queue.append(("sync", done))
        if not done.wait(timeout_s) and self.error is None:
            raise BenchError(f"the run log '{self.path}' did not catch up within {timeout_s:g} s")

    # --- the writer thread
    def _run(self) -> None:
        last_flush = time.monotonic()
        start_cpu = time.thread_time()
        try:
            while True:
                stopping = self._stop.wait(POLL_S)
                self._drain()
                now = time.monotonic()
                if now - last_flush >= FLUSH_S or stopping:
                    self._writer.flush()
                    self.flushes += 1
                    last_flush = now
                self.cpu_s = time.thread_time() - start_cpu
                if stopping and not self._queue:
                    return
        except Exception as err:  # a full disk must not take the run down: the runner reads .error
            self.error = err

    def _drain(self) -> None:
        queue, write = self._queue, self._write
        frames: dict[str, list[Frame]] = {}
        while queue:
            item = queue.popleft()
            if item[0] == "frame":
                frames.setdefault(item[1], []).append(item[2])
                continue
            if item[0] == "sync":
                self._write_frames(frames)
                frames = {}
            write(item)
        self._write_frames(frames)

    def _write_frames(self, by_bus: dict[str, list[Frame]]) -> None:
        cls = self._classes["RawFrames"]
        for bus, frames in by_bus.items():
            msg = cls(bus=bus, is_rx=[f.is_rx for f in frames], arbitration_id=[f.arbitration_id for f in frames],
                      data=[f.data for f in frames], host_time_ns=[f.timestamp_ns for f in frames])
            self._add("/frames", msg, frames[0].timestamp_ns)
            self.frames_written += len(frames)
            for frame in frames:
                if not frame.is_rx:
                    self._command(bus, frame)

    def _write(self, item: tuple) -> None:
        kind = item[0]
        w, cls = self._writer, self._classes
        if kind == "ema" or kind == "load":
            sample = item[1]
            topic, name = ("/ema/telemetry", "EmaTelemetry") if kind == "ema" else ("/load_sim/telemetry", "LoadTelemetry")
            if kind == "ema":
                self._spool.write(self._row.pack(*sample))
            self._add(topic, cls[name](**sample._asdict()), sample.host_time_ns, int(round(sample.t_s * 1e9)))
        elif kind == "event":
            _, source, ev, detail, state, t_ns = item
            self._add("/events", cls["Event"](source=source, kind=ev, detail=detail, state=state, host_time_ns=t_ns), t_ns)
        elif kind == "metadata":
            w.add_metadata(item[1], item[2])
        elif kind == "attachment":
            _, name, media_type, data, t_ns = item
            w.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media_type, data=data)
        elif kind == "sync":
            self._writer.flush()
            self.flushes += 1
            item[1].set()
        elif kind == "metrics":
            _, values, passed, cause, t_ns = item
            fields = {k: (float("nan") if v is None else float(v)) for k, v in values.items()}
            self._add("/metrics", cls["Metrics"](passed=passed, end_cause=cause, **fields), t_ns)

    def _command(self, bus: str, frame: Frame) -> None:
        codec = self._codec.by_id.get(frame.arbitration_id)
        if codec is None or codec.name in QUIET:
            return
        try:
            values = codec.decode(frame.data)
        except Exception:
            return
        signals = " ".join(f"{n}={v:g}" if isinstance(v, float) else f"{n}={v}" for n, v in zip(codec.signal_names, values))
        device = {"EMA": "ema", "LOAD": "load_sim"}.get(codec.name.split("_")[0], "all")
        self._add("/commands", self._classes["Command"](device=device, message=codec.name, signals=signals,
                                                        host_time_ns=frame.timestamp_ns), frame.timestamp_ns)

    def _add(self, topic: str, message, log_time: int, publish_time: int | None = None) -> None:
        self._writer.add_message(self._channels[topic], log_time, message.SerializeToString(),
                                 log_time if publish_time is None else publish_time)
        self.messages_written += 1

    def ema_telemetry(self) -> dict[str, np.ndarray]:
        """Every EMA sample recorded so far, channel-major, in sample order (call :meth:`sync` first)."""
        self._spool.flush()
        self._spool.seek(0)
        rows = np.frombuffer(self._spool.read(), dtype="<f8").reshape(-1, len(EmaSample._fields))
        self._spool.seek(0, 2)
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        return {name: rows[:, i] for i, name in enumerate(EmaSample._fields)}

    # --- lifetime
    @property
    def backlog(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        """Write what is queued, the summary and the footer; the file is complete. Twice is harmless."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join()
        try:
            if self.error is None:
                self._drain()
                self._writer.finish()
        finally:
            self._file.close()
            self._spool.close()
        if self.error is not None:
            raise BenchError(f"the run log '{self.path}' could not be written: {self.error}") from self.error
