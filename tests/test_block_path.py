"""A whole run as fast as possible with the devices in their own process (both on ptys): the host's block path
(a read deframed, decoded and assembled at once; listeners told blocks of samples) records the same log as the
frame-by-frame path it stands in for: the same telemetry, sample for sample, and the same frames received."""

import numpy as np

from bench import mcaplog
from bench.config import load_config
from bench.devices import open_devices
from bench.recorder import Recorder
from bench.runner import Runner
from drivers.link import default_codec
from drivers.serial_transport import SerialTransport
from profiles import model
from sim_backend.params import SimParams

EMA_TELEMETRY = {m.frame_id for m in default_codec().messages if m.name.startswith("EMA_TLM")}


def _run(tmp_path, name):
    config = load_config(None, env={}, overrides={"backend.realtime": False, "run.output_dir": str(tmp_path),
                                                  "backend.devices": "process", "run.telemetry_timeout_s": 2.0})
    recorder = Recorder(tmp_path / f"{name}.mcap")
    devices = open_devices(config)
    try:
        blocks = [0]
        original = devices.ema.link._dispatch_block
        devices.ema.link._dispatch_block = lambda block: (blocks.__setitem__(0, blocks[0] + 1), original(block))
        result = Runner(devices, config, recorder).run(model.load("step").with_duration(1.5), SimParams())
    finally:
        devices.close()
        recorder.close()
    assert result.end_cause.value == "complete", result.detail
    return mcaplog.read(tmp_path / f"{name}.mcap"), blocks[0], result


def test_the_block_path_records_what_the_frame_path_records(tmp_path, monkeypatch):
    blocks_log, blocks, blocks_result = _run(tmp_path, "blocks")
    assert blocks > 10  # the run went through the block path
    monkeypatch.delattr(SerialTransport, "recv_block")  # the host reads frame by frame, as before
    frames_log, none, frames_result = _run(tmp_path, "frames")
    assert none == 0
    a, b = blocks_log.telemetry(), frames_log.telemetry()
    assert set(a) == set(b) and len(a["t_s"]) == len(b["t_s"]) == 1500
    for name in a:
        if name != "host_time_ns":
            assert np.array_equal(a[name], b[name], equal_nan=True), name
    load_a, load_b = blocks_log.telemetry("/load_sim/telemetry"), frames_log.telemetry("/load_sim/telemetry")
    for name in load_a:
        if name != "host_time_ns":
            assert np.array_equal(load_a[name], load_b[name], equal_nan=True), name
    # the telemetry frames as received, in order: the raw record of the wire is the same
    rx = [[(fid, data) for _, is_rx, fid, data, _ in log.frames() if is_rx and fid in EMA_TELEMETRY]
          for log in (blocks_log, frames_log)]
    assert rx[0] == rx[1] and len(rx[0]) == 4 * 1500
    assert blocks_result.metrics == frames_result.metrics
