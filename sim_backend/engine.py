"""The closed loop as the DSP runs it: plant, sensors, current loop and a position controller, in chunks.

:class:`Simulation` owns every state array; :meth:`Simulation.advance` runs a whole number of
current-loop periods in one compiled call and returns the logged samples. Advancing in one chunk or
in many gives the same numbers (the virtual device of the wire protocol relies on that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers import aot
from profiles import waveforms
from profiles.jit import njit
from profiles.model import CONTROLLERS

from . import binv, cnftsmc, dsp, jit_cache, pid, plant
from .params import SimParams

# Logged channels: one row per logged current-loop period, at the device's time t_s.
LOG_CHANNELS = (
    "t_s",
    "theta_s_ref_rad",
    "theta_s_rad",  # flap encoder
    "omega_s_rad_s",  # flap speed estimate
    "theta_rad",  # motor encoder
    "omega_rad_s",  # motor speed estimate
    "i_q_a",  # sampled currents
    "i_q_ref_a",
    "i_d_a",
    "u_q_v",  # voltage applied over this period
    "u_d_v",
    "gear_torque_nm",  # plant truth: T_L at the motor side
    "load_torque_nm",  # T_s applied by the load simulator
    "ctrl_a",  # CNFTSMC: s1; PID: motor-speed demand, rad/s; BINV: load-torque estimate, N·m at the flap
    "ctrl_b",  # CNFTSMC: s2; PID: speed-PI integrator, A; BINV: flank offset demand, motor rad
    "voltage_saturated",
    "current_saturated",
    "theta_s_true_rad",
    "theta_true_rad",
    "omega_s_true_rad_s",
    "theta_s_ref_rate_rad_s",
)
COL = {name: i for i, name in enumerate(LOG_CHANNELS)}
# The controllers' kernel codes (profiles.model.CONTROLLERS: the wire's controller code).
CTRL_CNFTSMC = CONTROLLERS.index("cnftsmc")
CTRL_PID = CONTROLLERS.index("pid")
CTRL_BINV = CONTROLLERS.index("binv")  # issue 11
N_LOG = len(LOG_CHANNELS)
# Each channel's row, looked up by its name once: reordering LOG_CHANNELS moves the data with its label
# (tests/test_controllers.py feeds every source a distinct value and reads each back by name).
_T_S = COL["t_s"]
_THETA_S_REF = COL["theta_s_ref_rad"]
_THETA_S = COL["theta_s_rad"]
_OMEGA_S = COL["omega_s_rad_s"]
_THETA = COL["theta_rad"]
_OMEGA = COL["omega_rad_s"]
_I_Q = COL["i_q_a"]
_I_Q_REF = COL["i_q_ref_a"]
_I_D = COL["i_d_a"]
_U_Q = COL["u_q_v"]
_U_D = COL["u_d_v"]
_GEAR_TORQUE = COL["gear_torque_nm"]
_LOAD_TORQUE = COL["load_torque_nm"]
_CTRL_A = COL["ctrl_a"]
_CTRL_B = COL["ctrl_b"]
_VOLT_SAT = COL["voltage_saturated"]
_CUR_SAT = COL["current_saturated"]
_THETA_S_TRUE = COL["theta_s_true_rad"]
_THETA_TRUE = COL["theta_true_rad"]
_OMEGA_S_TRUE = COL["omega_s_true_rad_s"]
_THETA_S_REF_RATE = COL["theta_s_ref_rate_rad_s"]
# A load torque given as samples (a recorded run's measured torque, for bench validate and identify):
# simulation only, never uploaded, so its code lies outside the wire's load kinds.
LOAD_TABLE = -1
# Plant RK4 steps per compiled call, counted at substeps per period (the most a period takes): at most
# about 10 ms of work here (docs/PERFORMANCE.md), so that a signal waits about that long, well within
# 100 ms on a loaded machine too (benchmarks/signal_latency.py measures it); the call itself costs
# microseconds, so chunks are free.
CHUNK_RK4_STEPS = 100_000


@njit(cache=True)
def table_torque(table, rate_hz, t_s):
    """The tabulated torque at t_s, linear between samples (sample k at k / rate_hz), held past the end."""
    x = t_s * rate_hz
    k = int(math.floor(x))
    if k < 0:
        return table[0]
    if k >= table.shape[0] - 1:
        return table[table.shape[0] - 1]
    f = x - k
    return table[k] + f * (table[k + 1] - table[k])


@njit(cache=True, inline="always")
def _log_row(r, t_s, ref, d, x, gear_torque_nm, load_torque_nm, ctrl_a, ctrl_b):
    """One logged row: what the DSP measured and commanded, and the plant's truth, each by channel name."""
    r[_T_S] = t_s
    r[_THETA_S_REF] = ref[0]
    r[_THETA_S_REF_RATE] = ref[1]
    r[_THETA_S] = d[dsp.THETA_S]
    r[_OMEGA_S] = d[dsp.OMEGA_S_HAT]
    r[_THETA] = d[dsp.THETA_M]
    r[_OMEGA] = d[dsp.OMEGA_HAT]
    r[_I_Q] = d[dsp.I_Q]
    r[_I_Q_REF] = d[dsp.IQ_REF_ACTIVE]
    r[_I_D] = d[dsp.I_D]
    r[_U_Q] = d[dsp.U_Q_APPLIED]
    r[_U_D] = d[dsp.U_D_APPLIED]
    r[_GEAR_TORQUE] = gear_torque_nm
    r[_LOAD_TORQUE] = load_torque_nm
    r[_CTRL_A] = ctrl_a
    r[_CTRL_B] = ctrl_b
    r[_VOLT_SAT] = d[dsp.VOLT_SAT]
    r[_CUR_SAT] = d[dsp.CUR_SAT]
    r[_THETA_S_TRUE] = x[plant.THETA_S]
    r[_THETA_TRUE] = x[plant.THETA]
    r[_OMEGA_S_TRUE] = x[plant.OMEGA_S]


@njit(cache=True, inline="always")
def _controller_constants(ctrl_kind, m, t_p):
    """The chosen controller's per-run constants (filter gains), as a float array; computed once per call."""
    if ctrl_kind == CTRL_CNFTSMC:
        return cnftsmc.coefficients(m, t_p)
    return np.zeros(0)


@njit(cache=True, inline="always")
def _controller_update(ctrl_kind, m, k, c, d, ref, t_p):
    """One position-loop step of the chosen controller on what the DSP measured; returns i_q* in A."""
    if ctrl_kind == CTRL_CNFTSMC:
        return cnftsmc.step(
            m, k, c, d[dsp.THETA_M], d[dsp.THETA_S], d[dsp.OMEGA_HAT], d[dsp.OMEGA_S_HAT], d[dsp.I_Q], ref, t_p
        )
    if ctrl_kind == CTRL_BINV:
        return binv.update(
            m, c, d[dsp.THETA_M], d[dsp.THETA_S], d[dsp.OMEGA_HAT], d[dsp.OMEGA_S_HAT], d[dsp.I_Q], ref, t_p
        )
    return pid.update(m, c, d[dsp.THETA_S], d[dsp.OMEGA_HAT], d[dsp.OMEGA_S_HAT], ref, t_p)


@njit(cache=True, inline="always")
def _controller_channels(ctrl_kind, c):
    """ctrl_a, ctrl_b: the controller's two logged internals (CNFTSMC: s1, s2; PID: speed demand, integrator;
    BINV: load-torque estimate, flank offset)."""
    if ctrl_kind == CTRL_CNFTSMC:
        return c[cnftsmc.S1], c[cnftsmc.S2]
    if ctrl_kind == CTRL_BINV:
        return c[binv.LOAD_HAT], c[binv.GAP_X]
    return c[pid.OMEGA_REF], c[pid.SPEED_INT]


@njit(cache=True)
def _run(p, m, x, d, c, rng, ctrl_kind, ref_kind, ref_p, load_kind, load_p, load_table, table_rate_hz, k0, n_periods,
         log, log_every, n_smooth):
    """Advance ``n_periods`` current-loop periods from period index ``k0``; returns rows logged.

    ``p``: the simulated hardware (plant, sensors, inverter); ``m``: the parameters the DSP holds
    (timing, gains, and the plant model its controller uses).
    """
    t_i = 1.0 / m.current_loop_hz
    n_pos = int(round(m.current_loop_hz / m.position_loop_hz))
    t_p = t_i * n_pos
    n_sub = int(p.substeps)
    h = t_i / n_sub
    ref = np.zeros(4)
    row = 0
    # per-run constants, computed once rather than every period
    q = plant.reciprocals(p)
    scales = dsp.sensor_scales(p)
    speed_gain = dsp.speed_filter_gain(m, t_p)
    per_t_p = 1.0 / t_p
    v_max = p.v_dc_v / math.sqrt(3.0)  # the averaged inverter's limit
    ctrl_k = _controller_constants(ctrl_kind, m, t_p)
    # the period's place in the position loop and in the log decimation (counters: a division per period costs)
    pos_phase = k0 % n_pos
    log_phase = k0 % log_every
    for j in range(n_periods):
        k = k0 + j
        t = k * t_i
        dsp.sample_sensors(p, scales, x, d, rng)
        waveforms.reference(ref_kind, ref_p, t, ref)
        if pos_phase == 0:
            dsp.estimate_speeds(d, speed_gain, per_t_p)
            dsp.set_current_reference(m, d, _controller_update(ctrl_kind, m, ctrl_k, c, d, ref, t_p))
        pos_phase += 1
        if pos_phase == n_pos:
            pos_phase = 0
        dsp.current_loop(m, d, t_i)
        if load_kind == LOAD_TABLE:
            t_load = table_torque(load_table, table_rate_hz, t)
        else:
            t_load = waveforms.load_torque(load_kind, load_p, t, x[plant.THETA_S], x[plant.OMEGA_S])
        if log_phase == 0 and row < log.shape[1]:
            ctrl_a, ctrl_b = _controller_channels(ctrl_kind, c)
            _log_row(log[:, row], t, ref, d, x, plant.gear_torque(p, x), t_load, ctrl_a, ctrl_b)
            row += 1
        u_d, u_q = plant.limit_voltage(d[dsp.U_D_APPLIED], d[dsp.U_Q_APPLIED], v_max)
        if load_kind == waveforms.LOAD_SPRING or load_kind == waveforms.LOAD_DAMPER or load_kind == LOAD_TABLE:
            # spring and damper follow the flap within the period, a table its samples: re-read every substep
            for i in range(n_sub):
                if i > 0 and load_kind == LOAD_TABLE:
                    t_load = table_torque(load_table, table_rate_hz, t + i * h)
                elif i > 0:
                    t_load = waveforms.load_torque(load_kind, load_p, t + i * h, x[plant.THETA_S], x[plant.OMEGA_S])
                plant.step_through_contact(p, q, x, u_d, u_q, t_load, h)
        else:
            plant.advance_period(p, q, x, u_d, u_q, t_load, t_i, n_smooth, n_sub)
        dsp.end_period(d)
        log_phase += 1
        if log_phase == log_every:
            log_phase = 0
    return row


# The kernel ahead of time (drivers/aot.py): what it depends on is what numba's cache checks (jit_cache.py).
KERNELS = aot.KernelSet("sim", home=__name__, module=__name__, functions=("_run",), warm="_warm",
                        sources=(*(f"{d}/*.py" for d in jit_cache.KERNEL_DIRS), *jit_cache.KERNEL_FILES))


def _kernel():
    """``_run`` from the build when there is a fresh one (no numba in this process), else numba's."""
    return KERNELS.choose("_run", _run)


def _warm() -> None:
    """``_run`` through numba once, with the argument types :class:`Simulation` passes (the build's)."""
    sim = Simulation(SimParams(), "pid", Scenario(0, np.zeros(waveforms.MAX_PARAMS)))
    _run(*sim._args(0, 1, np.empty((N_LOG, 1))))


@dataclass(frozen=True)
class Scenario:
    """What to run: reference and load as kind codes plus parameter arrays (a profile's upload)."""

    reference_kind: int
    reference_params: np.ndarray
    load_kind: int = 0
    load_params: np.ndarray = field(default_factory=lambda: np.zeros(waveforms.MAX_PARAMS))
    load_table_nm: np.ndarray = field(default_factory=lambda: np.zeros(1))  # for load_kind LOAD_TABLE
    load_table_rate_hz: float = 0.0

    @classmethod
    def with_recorded_load(cls, reference_kind: int, reference_params: np.ndarray, torque_nm: np.ndarray,
                           rate_hz: float) -> "Scenario":
        """A scenario whose load is a recorded torque, sample k at k / rate_hz."""
        table = np.ascontiguousarray(torque_nm, dtype=float)
        if table.size == 0 or not rate_hz > 0:
            from .errors import ParameterError

            raise ParameterError("expected a recorded load of at least one sample and a rate > 0")
        return cls(reference_kind, reference_params, LOAD_TABLE, np.zeros(waveforms.MAX_PARAMS), table, float(rate_hz))


@dataclass(frozen=True)
class SimResult:
    """Logged samples of a run; ``data[name]`` for any of LOG_CHANNELS."""

    data: dict[str, np.ndarray]
    params: SimParams
    controller: str
    sample_rate_hz: float

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def save_npz(self, path: str, names: dict[str, str] | None = None) -> None:
        """Every channel, ``names`` renaming some (the controller's two terms, as frame D names them)."""
        names = names or {}
        np.savez_compressed(path, controller=self.controller, sample_rate_hz=self.sample_rate_hz,
                            **{names.get(k, k): v for k, v in self.data.items()})


class Simulation:
    """One closed-loop run, advanced period by period; deterministic for given params and scenario."""

    def __init__(
        self, params: SimParams, controller: str, scenario: Scenario, log_every: int = 1,
        dsp_params: SimParams | None = None, fixed_step: bool = False,
    ):
        """``params``: the simulated hardware; ``dsp_params``: what the DSP holds (default: ``params.dsp_view()``).

        ``fixed_step``: every period in ``substeps`` RK4 steps, as before issue 14, instead of the long step
        between contact changes (:func:`plant.advance_period`); for the benchmarks and tests that compare them.
        """
        if controller not in CONTROLLERS:
            from .errors import ParameterError

            raise ParameterError(f"expected controller one of {', '.join(CONTROLLERS)}, but got '{controller}'")
        params.validate()
        self.params = params
        self.controller = controller
        self.scenario = scenario
        self.log_every = int(log_every)
        self.dsp_params = params.dsp_view() if dsp_params is None else dsp_params
        self._p = params.kernel_tuple()
        self._m = self.dsp_params.kernel_tuple()
        self.load_kind = scenario.load_kind
        self.load_params = scenario.load_params
        self._x = plant.new_state()
        self._d = dsp.new_state()
        self._c = {"cnftsmc": cnftsmc, "pid": pid, "binv": binv}[controller].new_state()
        self._rng = dsp.new_rng(params.noise_seed)
        self._ctrl_kind = CONTROLLERS.index(controller)
        n_smooth, n_impact = plant.steps_per_period(params)
        self._n_smooth = n_impact if fixed_step else n_smooth
        self.period_index = 0
        self.advance(0)  # load (or compile) the kernel now, so that start-up is not counted as run time

    @property
    def current_period_s(self) -> float:
        return 1.0 / self.dsp_params.current_loop_hz

    def periods_for(self, duration_s: float) -> int:
        return int(round(duration_s * self.dsp_params.current_loop_hz))

    def advance(self, n_periods: int) -> np.ndarray:
        """Run ``n_periods`` current-loop periods; returns the log, shape (N_LOG, rows), one row per channel.

        The work goes to the compiled kernel in calls of at most CHUNK_RK4_STEPS plant steps, because
        Python runs signal handlers (Ctrl-C, SIGTERM) and switches threads only between calls.
        """
        first = self.period_index
        n_rows = len(range(-first % self.log_every, n_periods, self.log_every))
        log = np.empty((N_LOG, n_rows))
        if n_periods <= self.periods_per_call:  # the common case: one call, straight into the log
            rows = self._call(first, n_periods, log)
        else:
            rows = done = 0
            while done < n_periods:
                n = min(self.periods_per_call, n_periods - done)
                part = np.empty((N_LOG, len(range(-(first + done) % self.log_every, n, self.log_every))))
                got = self._call(first + done, n, part)
                log[:, rows:rows + got] = part[:, :got]
                rows += got
                done += n
        self.period_index += n_periods
        return log[:, :rows]

    def limit_current(self, i_max_a: float) -> None:
        """The DSP's current limit (its clamp of i_q*) from the next period on: a watchdog's ramp-down."""
        self._m = self._m._replace(i_max_a=float(i_max_a))

    @property
    def periods_per_call(self) -> int:
        return max(1, CHUNK_RK4_STEPS // int(self.params.substeps))

    def _call(self, k0: int, n_periods: int, log: np.ndarray) -> int:
        return _kernel()(*self._args(k0, n_periods, log))

    def _args(self, k0: int, n_periods: int, log: np.ndarray) -> tuple:
        s = self.scenario
        return (self._p, self._m, self._x, self._d, self._c, self._rng, self._ctrl_kind,
                s.reference_kind, s.reference_params, self.load_kind, self.load_params,
                s.load_table_nm, s.load_table_rate_hz, k0, n_periods, log, self.log_every, self._n_smooth)

    def set_load(self, kind: int, params: np.ndarray) -> None:
        """Change the load torque from the next period on (a load simulator that stops or faults)."""
        self.load_kind = int(kind)
        self.load_params = params

    def run(self, duration_s: float) -> SimResult:
        log = self.advance(self.periods_for(duration_s))
        data = {name: log[i] for i, name in enumerate(LOG_CHANNELS)}
        return SimResult(data, self.params, self.controller, self.dsp_params.current_loop_hz / self.log_every)
