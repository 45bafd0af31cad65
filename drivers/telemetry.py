"""Telemetry samples joined from their frames by sample counter; a gap is counted, never filled in.

An EMA sample travels as four frames (A, B, C, D) sent back to back; frame A carries the 16-bit
sample counter and the others its low byte. A load-simulator sample is one frame. The host
unwraps the 16-bit counter into a run-long count (gaps shorter than 32768 samples are unambiguous;
a 100 ms telemetry timeout ends a run long before that).
"""

from __future__ import annotations

from typing import Callable, NamedTuple


class EmaSample(NamedTuple):
    sample_counter: int  # samples since START
    t_s: float  # device time: sample_counter / telemetry rate
    theta_s_rad: float
    theta_s_ref_rad: float
    theta_rad: float
    omega_rad_s: float
    omega_s_rad_s: float
    i_q_a: float
    i_q_ref_a: float
    i_d_a: float
    voltage_saturated: int
    current_saturated: int
    u_q_v: float
    u_d_v: float
    # The controller's two terms keep generic names here: this is the wire's shape, frame D's two last slots,
    # whichever frame D (controller) the EMA sends, so one sample type, one assembler and one listener
    # protocol serve every controller, and a sample's meaning cannot hang on a name picked before the first
    # frame D arrives. What they are is frame D's signal names (drivers.ema.controller_terms), which the log,
    # the exports and the views use (bench/schemas.py).
    ctrl_a: float  # CNFTSMC: s1_rad; PID: omega_ref_rad_s (motor-speed demand); BINV: load_torque_hat_nm (at the flap)
    ctrl_b: float  # CNFTSMC: s2_rad; PID: speed_int_a (speed-PI integrator); BINV: flank_offset_rad (motor side)
    host_time_ns: int  # when frame A arrived


class LoadSample(NamedTuple):
    sample_counter: int
    t_s: float
    torque_cmd_nm: float
    torque_meas_nm: float
    theta_s_load_rad: float
    host_time_ns: int


EMA_CHANNELS = EmaSample._fields
LOAD_CHANNELS = LoadSample._fields


class SampleAssembler:
    """Joins ``n_parts`` frames per sample; calls ``emit(counter, parts, host_time_ns)`` per whole sample."""

    def __init__(self, n_parts: int, emit: Callable[[int, list, int], None]):
        self.n_parts = n_parts
        self._emit = emit
        self.reset()

    def reset(self) -> None:
        """Start of a run: the next counter expected is 0."""
        self._next = 0
        self._pending: list | None = None
        self._missing = 0
        self._counter = 0
        self._host_ns = 0
        self.samples = 0
        self.dropped = 0  # samples lost: never seen, or seen in part
        self.stray_frames = 0  # frames that fit no sample (late, duplicated or out of order)

    def first(self, counter16: int, values: tuple, host_time_ns: int) -> None:
        if self._pending is not None:
            self.dropped += 1  # the previous sample never completed
            self._pending = None
        ahead = (counter16 - self._next) & 0xFFFF
        if ahead >= 0x8000:  # behind what we already have: a duplicate or a stale frame
            self.stray_frames += 1
            return
        counter = self._next + ahead
        self.dropped += ahead
        self._next = counter + 1
        if self.n_parts == 1:
            self.samples += 1
            self._emit(counter, [values], host_time_ns)
            return
        self._pending = [values] + [None] * (self.n_parts - 1)
        self._missing = self.n_parts - 1
        self._counter = counter
        self._host_ns = host_time_ns

    def part(self, index: int, seq8: int, values: tuple) -> None:
        pending = self._pending
        if pending is None or seq8 != (self._counter & 0xFF) or pending[index] is not None:
            self.stray_frames += 1
            return
        pending[index] = values
        self._missing -= 1
        if self._missing == 0:
            self._pending = None
            self.samples += 1
            self._emit(self._counter, pending, self._host_ns)

    def following(self, parts, seq) -> int:
        """How many whole samples the frames ``parts`` (each one's part index, arrays) with ``seq`` (frame A's
        16-bit counter, the others' low byte) make from the first on, in order, following on from the last
        sample without a gap: what :meth:`take` may count at once. 0 when the frames need :meth:`first` and
        :meth:`part` one at a time (a sample in part, a gap, a frame out of place)."""
        import numpy as np

        n = self.n_parts
        whole = len(parts) // n
        if self._pending is not None or whole == 0:
            return 0
        p, s = parts[:whole * n].reshape(whole, n), seq[:whole * n].reshape(whole, n)
        counters = (self._next + np.arange(whole)) & 0xFFFF
        good = (p == np.arange(n)).all(axis=1) & (s[:, 0] == counters)
        if n > 1:
            good &= (s[:, 1:] == (counters & 0xFF)[:, None]).all(axis=1)
        return whole if good.all() else int(good.argmin())

    def take(self, k: int):
        """The run-long counters of the next ``k`` whole samples (see :meth:`following`), counted."""
        import numpy as np

        counters = self._next + np.arange(k, dtype=np.int64)
        self._next += k
        self.samples += k
        return counters

    def finish(self) -> None:
        """End of a run: a sample still incomplete is dropped."""
        if self._pending is not None:
            self.dropped += 1
            self._pending = None
