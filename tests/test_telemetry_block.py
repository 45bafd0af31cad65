"""The virtual devices' telemetry encoded a chunk at a time in compiled code (drivers/blockcodec.py ``encode``)
puts the same frames on the line as the generated encode frame by frame, the trips' truncation included."""

import numpy as np
import pytest

from drivers.catalogue import Fault
from sim_backend.engine import COL, N_LOG
from wire_helpers import make_wire


def _chunk(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.normal(0.0, 0.5, (n, N_LOG))
    rows[:, COL["t_s"]] = np.arange(n) * 1e-3
    rows[:, COL["voltage_saturated"]] = rng.integers(0, 2, n)
    rows[:, COL["current_saturated"]] = rng.integers(0, 2, n)
    rows[::7, COL["i_q_a"]] = 40.0  # beyond the raw range: saturated, not refused
    rows[3, COL["ctrl_a"]] = 0.5e-6  # a tie, rounded half to even
    return rows


def _sent(device, method, *args):
    frames = []
    link = device.link
    real_blob, real_each = link.send_blob, link.send_encoded
    link.send_blob = lambda ids, blob, offsets: frames.extend(
        (i, bytes(blob[offsets[k]:offsets[k + 1]])) for k, i in enumerate(ids.tolist()))
    link.send_encoded = frames.extend
    try:
        result = method(*args)
    finally:
        link.send_blob, link.send_encoded = real_blob, real_each
    return result, frames


@pytest.mark.parametrize("trip", [None, "overcurrent", "over_travel"])
def test_the_emas_block_path_sends_what_the_frame_by_frame_path_sends(trip):
    wire = make_wire("serial")
    try:
        ema = wire.bench.ema
        rows = _chunk(50, 1)
        trip_a, travel = 1e9, 1e9
        if trip == "overcurrent":
            trip_a = 30.0  # row 0 has i_q 40 A
            rows[:, COL["i_q_a"]] = np.clip(rows[:, COL["i_q_a"]], -1, 1)
            rows[20, COL["i_q_a"]] = 40.0
        elif trip == "over_travel":
            travel = 2.0
            rows[33, COL["theta_s_rad"]] = -2.5
        d_codec = ema._frame_d["cnftsmc"]
        block_fault, block = _sent(ema, ema._send_block, rows, 70000, d_codec, trip_a, travel)
        each_fault, each = _sent(ema, ema._send_each, rows.tolist(), 70000, d_codec, trip_a, travel)
        assert block == each and len(block) == 4 * {None: 50, "overcurrent": 21, "over_travel": 34}[trip]
        assert block_fault == each_fault == {None: None, "overcurrent": Fault.OVERCURRENT,
                                             "over_travel": Fault.OVER_TRAVEL}[trip]
    finally:
        wire.close()


def test_a_value_only_the_generated_encode_refuses_goes_frame_by_frame():
    from drivers.errors import CodecError

    wire = make_wire("serial")
    try:
        ema = wire.bench.ema
        rows = _chunk(10, 2)
        rows[4, COL["u_q_v"]] = np.nan
        result, frames = _sent(ema, ema._send_block, rows, 0, ema._frame_d["pid"], 1e9, 1e9)
        assert result is False and frames == []  # nothing sent by the block path
        with pytest.raises(CodecError, match="finite"):  # what the device did before the block path
            _sent(ema, ema._send_telemetry, rows, 0, ema._frame_d["pid"], 1e9, 1e9)
    finally:
        wire.close()


@pytest.mark.parametrize("limit", [1e9, 0.9])
def test_the_load_simulators_block_path_sends_what_the_frame_by_frame_path_sends(limit):
    wire = make_wire("serial")
    try:
        load = wire.bench.load_sim
        load.params["torque_limit_nm"] = limit
        rows = _chunk(40, 3)
        rows[:, COL["load_torque_nm"]] = np.linspace(-0.5, 1.2, 40)
        block_result, block = _sent(load, load._send_block, rows, 65530)
        each_result, each = _sent(load, load._send_each, rows.tolist(), 65530)
        assert block == each and block_result == each_result
        assert block_result == ((40, False) if limit > 1 else (int(np.argmax(rows[:, COL["load_torque_nm"]] > 0.9)) + 1,
                                                               True))
    finally:
        wire.close()
