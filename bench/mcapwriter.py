"""The MCAP writing half of the recorder: items in, protobuf messages and MCAP records out.

:class:`McapSink` does the writing; :func:`serve` runs it in the recorder's child process, fed
batches of items over a pipe. A chunk is closed and flushed to the file once it spans
``FLUSH_DEVICE_S`` of device time or ``FLUSH_WALL_S`` of wall time (whichever comes first: the one as fast
as possible, the other in real time), and at least every ``FLUSH_S``; after each flush the
journal's progress notes how many of the recorder's items the file now holds (bench/journal.py), so
that what a kill of everything finds in the open chunk is recovered from the journal. Each batch is
answered ("written") once it is in the file or in that open chunk: the recorder sends the next one
only then, so that no more than one batch waits here (bench/recorder.py). When the pipe
ends without a ``close`` (the bench was killed), the sink writes the journal's records after the last
batch received and finishes the file: it then holds everything the recorder was given.
"""

from __future__ import annotations

import errno
import io
import os
import pickle
import signal
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType
from mcap_protobuf.schema import register_schema

from drivers.link import default_codec
from drivers.telemetry import EmaSample, LoadSample
from drivers.transport import Frame

from . import journal, pbencode, schemas
from .batch import of_records, sample_dtype
from .mcapbatch import BatchWriter
from .signals import STOP_SIGNALS

FLUSH_S = 0.5  # wall time: events and frames reach the disk this often when no telemetry flows
FLUSH_DEVICE_S = 0.4  # device time spanned by one chunk of telemetry at most (a kill's loss is the journal's to bound)
FLUSH_WALL_S = 0.05  # and wall time since the last flush, looked at as each batch comes, once the chunk holds telemetry:
# in real time, chunks of 0.05 s, as before the journal (a log killed with its writer, not recovered, lacks that much)
TOPICS = {"/frames": "RawFrames", "/load_sim/telemetry": "LoadTelemetry", "/commands": "Command", "/events": "Event",
          "/metrics": "Metrics"}
# the EMA's topics: their message type names the controller's terms (bench/schemas.py), so they are registered
# when the recorder is told the run's controller (before anything moves), or else generic at their first message
CONTROLLER_TOPICS = {"/ema/telemetry": schemas.telemetry_type, "/ema/scope": schemas.scope_type}
QUIET = {"HOST_HEARTBEAT", "EMA_SCOPE_FLOW"}  # the heartbeat every 50 ms, ISO-TP flow control: raw frames only
EMA_FIELDS, LOAD_FIELDS = EmaSample._fields, LoadSample._fields
class DiskQuota(io.RawIOBase):
    """A file that takes at most ``limit`` bytes, then fails as a full disk does (ENOSPC): the fault
    plan's "log's disk filling", and the tests of a logging failure."""

    def __init__(self, path: Path, limit: int):
        self._raw = io.FileIO(path, "wb")
        self._left = limit

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def write(self, data) -> int:
        n = min(len(data), self._left)
        if n == 0 and len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written = self._raw.write(memoryview(data)[:n])
        self._left -= written
        return written

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._raw.seek(offset, whence)

    def tell(self) -> int:
        return self._raw.tell()

    def fileno(self) -> int:
        return self._raw.fileno()

    def close(self) -> None:
        self._raw.close()
        super().close()


class McapSink:
    def __init__(self, path: Path | None, library: str, quota_bytes: int | None = None, full_at_s: float | None = None,
                 file=None):
        """``quota_bytes``, ``full_at_s``: the disk fills after that many bytes, or at that device time
        (fault injection: a plan's ``disk_full``). ``file``: an open binary file to write instead of ``path``
        (left open by ``finish``: bench/mcaprecover.py's)."""
        self._full_at_s = full_at_s
        self._owns_file = file is None
        if file is not None:
            self._file = file
        else:
            self._file = open(path, "wb") if quota_bytes is None else io.BufferedWriter(DiskQuota(path, quota_bytes))
        # data CRCs: a flipped byte anywhere before the summary is found (bench/mcaplog.py)
        self._writer = BatchWriter(self._file, chunk_size=4 * 2**20, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile="ema-bench", library=library)
        self._classes = schemas.message_classes()
        self._channels = {}
        for topic, type_name in TOPICS.items():
            schema_id = register_schema(self._writer, self._classes[type_name])
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id)
        self._controller: str | None = None
        self._types = {"/load_sim/telemetry": (self._classes["LoadTelemetry"], list(LOAD_FIELDS))}
        self._layouts = {"/load_sim/telemetry": pbencode.layout(self._classes["LoadTelemetry"])}
        self._codec = default_codec()
        self.messages_written = 0
        self.frames_written = 0
        self._chunk_t0_s: float | None = None  # device time of the first sample in the open chunk
        self._chunk_t1_s = 0.0

    @property
    def writer(self) -> BatchWriter:
        return self._writer

    def tell(self) -> int:
        """The file's length so far (after ``flush``: every record before it whole, at a record's boundary)."""
        return self._file.tell()

    @property
    def controller(self) -> str | None:
        return self._controller

    def channel_of(self, topic: str, schema_name: str) -> int | None:
        """This file's channel of ``topic`` if its messages are of type ``schema_name`` (bench recover's copy)."""
        if topic in CONTROLLER_TOPICS and topic not in self._channels:
            return None
        channel = self._channels.get(topic)
        cls = self._types[topic][0] if topic in self._types else self._classes.get(TOPICS.get(topic, ""))
        return channel if channel is not None and cls is not None and cls.DESCRIPTOR.full_name == schema_name else None

    @property
    def holds_telemetry(self) -> bool:
        """The open chunk holds telemetry (before the run's first sample, chunks of frames and events close
        only at a sync or ``FLUSH_S``: what the recorder writes before the run stays ahead of the first
        chunk, where ``bench replay`` reads the run's description: bench/replay.py's ``head``)."""
        return self._chunk_t0_s is not None

    @property
    def chunk_span_s(self) -> float:
        """Device time spanned by the telemetry in the chunk not yet flushed."""
        return 0.0 if self._chunk_t0_s is None else self._chunk_t1_s - self._chunk_t0_s

    def _register(self, topic: str) -> None:
        """The channel of an EMA topic, with the message type of the run's controller (generic if not told)."""
        cls = self._classes[CONTROLLER_TOPICS[topic](self._controller)]
        schema_id = register_schema(self._writer, cls)
        self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id)
        # its fields in EmaSample's (the scope's) order: the controller's terms where ctrl_a, ctrl_b stand
        self._types[topic] = cls, [f.name for f in cls.DESCRIPTOR.fields]
        if topic == "/ema/telemetry":
            self._layouts[topic] = pbencode.layout(cls)

    def _type(self, topic: str) -> tuple[type, list[str]]:
        if topic not in self._types:
            self._register(topic)
        return self._types[topic]

    def write_batch(self, batch: dict) -> None:
        """``batch``: {"frames": {bus: [(id, data, host ns, is_rx, interface ns)]}, "ema": samples, "load": samples,
        "other": [item]}; samples are rows (tuples in EmaSample's, LoadSample's order), a block of columns
        (field -> array, bench/listener.py's on_ema_columns) or a structured array (``sample_dtype``)."""
        if self._full_at_s is not None and _count(batch["ema"]) and _column(batch["ema"], EMA_FIELDS, "t_s")[-1] >= self._full_at_s:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        for item in batch["other"]:
            if item[0] == "controller":  # before the telemetry of the same batch, whose type it names
                self._write(item)
        for topic, fields, samples in (("/ema/telemetry", EMA_FIELDS, batch["ema"]),
                                       ("/load_sim/telemetry", LOAD_FIELDS, batch["load"])):
            if _count(samples):
                self._write_telemetry(topic, fields, samples)
        for item in batch["other"]:
            self._write(item)
        for bus, frames in batch["frames"].items():
            if frames:
                self._write_frames(bus, frames)

    def _write_telemetry(self, topic: str, fields: tuple, samples) -> None:
        """One message per sample, the batch's records built at once (bench/pbencode.py)."""
        _, names = self._type(topic)  # the logged names, in the sample's field order
        lay = self._layouts[topic]
        if not isinstance(samples, (dict, np.ndarray)):  # rows: one conversion, each field at its own type
            samples = np.array(samples, dtype=sample_dtype(fields))
        columns = dict(zip(names, (samples[f] for f in fields)))
        floats = np.column_stack([np.asarray(columns[n], np.float64) for n in lay.floats])
        ints = np.column_stack([np.asarray(columns[n], np.int64) for n in lay.ints])
        t_s = floats[:, lay.floats.index("t_s")]
        log_times = ints[:, lay.ints.index("host_time_ns")]
        publish_times = np.rint(t_s * 1e9).astype(np.int64)  # device time, ns (rint: round half to even, as round)
        data, starts = pbencode.records(lay, floats, ints, self._channels[topic], log_times, publish_times)
        self._writer.add_records(self._channels[topic], data, starts, log_times)
        self.messages_written += len(starts)
        if self._chunk_t0_s is None:
            self._chunk_t0_s = float(t_s[0])
        self._chunk_t1_s = max(self._chunk_t1_s, float(t_s[-1]))

    def _write(self, item: tuple) -> None:
        kind = item[0]
        cls = self._classes
        if kind == "controller":
            if self._controller is None and not set(CONTROLLER_TOPICS) & set(self._channels):
                self._controller = item[1]
                for topic in CONTROLLER_TOPICS:
                    self._register(topic)
        elif kind == "event":
            _, source, ev, detail, state, t_ns, t_s = item
            self._add("/events", cls["Event"](source=source, kind=ev, detail=detail, state=state, host_time_ns=t_ns,
                                              t_s=t_s), t_ns)
        elif kind == "metadata":
            self._writer.add_metadata(item[1], item[2])
        elif kind == "attachment":
            _, name, media_type, data, t_ns = item
            self._writer.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media_type, data=data)
        elif kind == "scope":  # published at the sample's device time, logged at the upload's host time
            _, t_s, channels, t_ns = item
            (cls, names), nan = self._type("/ema/scope"), float("nan")
            channels = schemas.logged_names(channels, self._controller)  # ctrl_a: s1_rad, ... as the type has it
            names = names[3:]
            for i, t in enumerate(t_s):
                values = {name: channels[name][i] if name in channels else nan for name in names}
                self._add("/ema/scope", cls(sample_counter=i, t_s=t, host_time_ns=t_ns, **values), t_ns,
                          int(round(t * 1e9)))
        elif kind == "metrics":
            _, values, passed, cause, t_ns = item
            fields = {k: (float("nan") if v is None else float(v)) for k, v in values.items()}
            self._add("/metrics", cls["Metrics"](passed=passed, end_cause=cause, **fields), t_ns)

    def _write_frames(self, bus: str, frames: list[tuple]) -> None:
        """``frames``: each (id, data, host ns, is_rx, interface ns), or reads' blocks of received ones
        ("block", ids, data rows, lengths, host ns: one for all, or an array of one a frame: bench/recorder.py)."""
        ids, data, times, is_rx, interface_times, sent = [], [], [], [], [], []
        for frame in frames:
            if frame[0] == "block":
                _, block_ids, rows, lengths, t_ns = frame
                n = len(block_ids)
                raw = rows.tobytes()
                width = rows.shape[1]
                ids += block_ids.tolist()
                data += [raw[width * i:width * i + length] for i, length in enumerate(lengths.tolist())]
                times += t_ns.tolist() if isinstance(t_ns, np.ndarray) else [t_ns] * n
                is_rx += [True] * n
                interface_times += [0] * n
            else:
                ids.append(frame[0])
                data.append(frame[1])
                times.append(frame[2])
                is_rx.append(frame[3])
                interface_times.append(frame[4])
                if not frame[3]:
                    sent.append(frame)
        msg = self._classes["RawFrames"](bus=bus, is_rx=is_rx, arbitration_id=ids, data=data, host_time_ns=times,
                                         interface_time_ns=interface_times)
        self._add("/frames", msg, times[0])
        self.frames_written += len(ids)
        for frame in sent:
            self._command(Frame(*frame))

    def _command(self, frame: Frame) -> None:
        codec = self._codec.by_id.get(frame.arbitration_id)
        if codec is None or codec.name in QUIET:
            return
        try:
            values = codec.decode(frame.data)
        except ValueError:
            return
        signals = " ".join(f"{n}={v:g}" if isinstance(v, float) else f"{n}={v}" for n, v in zip(codec.signal_names, values))
        device = {"EMA": "ema", "LOAD": "load_sim"}.get(codec.name.split("_")[0], "all")
        self._add("/commands", self._classes["Command"](device=device, message=codec.name, signals=signals,
                                                        host_time_ns=frame.host_time_ns), frame.host_time_ns)

    def _add(self, topic: str, message, log_time: int, publish_time: int | None = None) -> None:
        self._writer.add_message(self._channels[topic], log_time, message.SerializeToString(),
                                 log_time if publish_time is None else publish_time)
        self.messages_written += 1

    def flush(self) -> None:
        self._writer.flush()
        self._chunk_t0_s = None

    def finish(self) -> None:
        try:
            self._writer.finish()
        finally:
            if self._owns_file:
                self._file.close()

    def abandon(self) -> None:
        """After a failed write: close the file as it is (what reached the disk is read up to the cut)."""
        try:
            self._file.close()  # its flush fails again; the descriptor is closed all the same
        except OSError:
            pass


def _count(samples) -> int:
    """Samples in a batch's rows, columns or structured array."""
    return len(samples["t_s"]) if isinstance(samples, dict) else len(samples)


def _column(samples, fields: tuple, name: str):
    """One field of a batch's rows, columns or structured array."""
    if isinstance(samples, (dict, np.ndarray)):
        return samples[name]
    k = fields.index(name)
    return [row[k] for row in samples]


def serve(path: str, library: str, conn, parent_end=None, quota_bytes: int | None = None,
          full_at_s: float | None = None, journal_dir: str | None = None) -> None:
    """The child process: batches from ``conn`` until ``close`` or the end of the pipe.

    It ignores SIGINT, SIGTERM and SIGHUP (blocked by the parent across the start): the bench closes
    the log after a stop signal. It still ends with the bench: the pipe's end finishes the file.
    A write that fails (no space, an I/O error) is reported at once as ``failed`` with the OS's
    reason, and the file is left as it is: every record before the failing one stays readable.
    With ``journal_dir`` (bench/journal.py): each flush is noted in its progress, and when the pipe ends
    without a ``close`` the journal's records after the last batch are written before the file is
    finished, and the journal is then deleted.
    """
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    if parent_end is not None:
        parent_end.close()  # a fork copies the bench's end too (spawn is handed it): hold it and the pipe never ends
    start_cpu = time.process_time()
    status = {"messages_written": 0, "frames_written": 0, "cpu_s": 0.0, "error": None}
    sink = None
    final = "closed"
    try:
        sink = McapSink(Path(path), library, quota_bytes, full_at_s)
        progress = _Marks(sink, Path(journal_dir) if journal_dir else None, status)
        sink.flush()  # the header on disk before anything moves: a log that cannot be written stops the run
        progress.flushed()
        conn.send(("ready", status))
        pbencode.warm()  # while the run is being set up, before its first batch
        if not _loop(sink, conn, status, start_cpu, progress):
            progress.write_tail()  # the bench was killed: what it journaled and never handed over
            final = "journaled"
    except Exception as err:  # reported to the parent, which turns it into one line
        status["error"] = write_error(err)
        final = "failed"
    finally:
        if sink is not None:
            try:
                if final == "failed":
                    sink.abandon()
                else:
                    sink.finish()
            except Exception as err:
                status["error"] = status["error"] or write_error(err)
                final = "failed"
        status.update(cpu_s=time.process_time() - start_cpu)
        if sink is not None:
            status.update(messages_written=sink.messages_written, frames_written=sink.frames_written)
        if final == "journaled":  # the file is finished with the journal's tail: the journal is redundant
            progress.remove()
            final = "closed"
        try:
            conn.send((final, status))
        except (OSError, EOFError):
            pass


class _Marks:
    """The writer's side of the journal (bench/journal.py): the records the file holds, noted at each flush."""

    def __init__(self, sink: McapSink, directory: Path | None, status: dict):
        self.sink, self.directory, self.status = sink, directory, status
        self.through = 0  # records in the batches written so far
        self._progress = journal.Progress(directory) if directory is not None else None
        status["durable"] = 0

    def flushed(self) -> None:
        """After ``sink.flush()``: the records so far are in the file, which ends at a record's boundary."""
        if self._progress is not None:
            self._progress.mark(self.through, self.sink.tell(), self.sink.controller)
        self.status["durable"] = self.through

    def write_tail(self) -> None:
        if self.directory is not None:
            tail = of_records(journal.records(self.directory, self.through))
            self.sink.write_batch(tail)

    def remove(self) -> None:
        if self._progress is not None:
            self._progress.close()
            journal.delete(self.directory)


def _loop(sink: McapSink, conn, status: dict, start_cpu: float, marks: _Marks | None = None) -> bool:
    """Batches until ``close`` (True), or until the bench is gone (False): finish what we have."""
    marks = marks or _Marks(sink, None, status)
    last_flush = time.monotonic()
    while True:
        if not conn.poll(FLUSH_S / 5):
            message = None
        else:
            try:
                message = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError):
                return False
        if message is not None:
            kind, payload = message
            sink.write_batch(payload)
            marks.through = payload.get("through", marks.through)
        since_s = time.monotonic() - last_flush
        if (message is not None and (message[0] in ("sync", "close") or (since_s >= FLUSH_WALL_S and sink.holds_telemetry))) \
                or sink.chunk_span_s >= FLUSH_DEVICE_S or since_s >= FLUSH_S:
            sink.flush()
            marks.flushed()
            last_flush = time.monotonic()
        if message is not None:
            status.update(messages_written=sink.messages_written, frames_written=sink.frames_written,
                          cpu_s=time.process_time() - start_cpu)
            if kind == "close":
                return True
            try:
                conn.send(({"batch": "written", "sync": "synced"}[kind], status))
            except OSError:  # the bench is gone (killed while this batch was written): finish the file
                return False


def write_error(err: BaseException) -> str:
    """One line: the OS's reason for an OSError ("No space left on device (ENOSPC)"), else the exception."""
    if isinstance(err, OSError) and err.errno:
        return f"{err.strerror or os.strerror(err.errno)} ({errno.errorcode.get(err.errno, err.errno)})"
    return f"{type(err).__name__}: {err}"
