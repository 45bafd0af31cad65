"""Re-simulate a recorded run from what its log holds: the model held against the measurement.

The DSP's parameters are the ones read back at the run (the ``parameters`` metadata); the plant model
starts from the same values (the DSP's model of the actuator) and takes ``plant`` overrides on top (the
values ``bench identify`` fits); the load is the load simulator's measured torque, applied as recorded.
The reference is the profile as the device held it (float32). The simulation's samples are aligned to
the log's by the device's sample counter, so dropped samples stay dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_backend.engine import LOG_CHANNELS, Scenario, Simulation
from sim_backend.params import SimParams

from .errors import BenchError
from .rundata import RunData
from .simrun import scenario_for

# What the model and the measurement are compared on: (channel, label, unit)
SIGNALS = (
    ("theta_s_rad", "flap angle θs", "rad"),
    ("theta_rad", "motor angle θ", "rad"),
    ("gap_rad", "gear deflection θ − η·θs", "rad"),
    ("i_q_a", "q current", "A"),
    ("u_q_v", "q voltage", "V"),
    ("u_d_v", "d voltage", "V"),
)


@dataclass(frozen=True)
class Setup:
    """Everything a re-simulation needs, taken from the log once (identify re-simulates many times)."""

    dsp: SimParams  # what the DSP held
    controller: str
    scenario: Scenario
    log_every: int
    periods: int
    counters: np.ndarray  # the logged samples' device sample counters
    measured: dict[str, np.ndarray]  # SIGNALS' channels as logged, at those samples
    assumed: tuple[str, ...] = ()  # DSP parameters the log did not hold (an older protocol): defaults


def setup(run: RunData) -> Setup:
    """Check the log has what a re-simulation needs and gather it; one line naming what is missing."""
    where = f"'{run.path}'"
    if not run.parameters:
        raise BenchError(f"{where} holds no parameter readback (metadata 'parameters'); re-simulation needs"
                         " the values the DSP held: record the run with bench run")
    known = set(SimParams.dsp_names())
    read = known & set(run.parameters)
    # a log of an older protocol lacks the parameters added since: they take their defaults, and say so
    assumed = tuple(sorted(known - read))
    if run.controller not in ("pid", "cnftsmc"):
        raise BenchError(f"{where} does not name its controller (got '{run.controller}')")
    try:
        dsp = SimParams().with_dsp_values({n: run.parameters[n] for n in read})
    except Exception as err:  # a ParameterError: the readback is not a valid parameter set
        raise BenchError(f"{where}: the parameter readback is not a valid set: {err}") from err
    e = run.ema
    counters = e["sample_counter"].astype(np.int64)
    rate_hz = round(run.sample_rate_hz)
    ratio = dsp.current_loop_hz / rate_hz
    if not rate_hz > 0 or abs(ratio - round(ratio)) > 1e-6:
        raise BenchError(f"{where}: telemetry at {rate_hz} Hz does not divide the current loop's {dsp.current_loop_hz:g} Hz")
    end = run.log.end_cause
    if end != "complete":
        raise BenchError(f"{where} ended '{end}', not complete: validate a whole run (re-simulating a truncated or"
                         " aborted one would compare a model against a run the host cut short)")
    n = int(counters[-1]) + 1
    scenario = _scenario(run, n, rate_hz)
    measured = {name: e[name] for name, _, _ in SIGNALS if name in e}
    measured["gap_rad"] = e["theta_rad"] - dsp.gear_ratio * e["theta_s_rad"]
    return Setup(dsp, run.controller, scenario, int(round(ratio)), n * int(round(ratio)), counters, measured, assumed)


def _scenario(run: RunData, n: int, rate_hz: float) -> Scenario:
    device = scenario_for(run.profile)
    rk, rp = device.reference_kind, device.reference_params
    load = run.load
    if not load or load["sample_counter"].size == 0:
        return Scenario(rk, rp)  # no load simulator in the run: no load torque
    k = load["sample_counter"].astype(np.int64)
    torque = np.interp(np.arange(n), k, load["torque_meas_nm"])  # a dropped sample is bridged, not zero
    return Scenario.with_recorded_load(rk, rp, torque, rate_hz)


def simulate(s: Setup, plant: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """The model's SIGNALS at the logged samples, for the plant model ``s.dsp`` with ``plant`` overrides."""
    rig = s.dsp.with_overrides(plant or {})
    sim = Simulation(rig, s.controller, s.scenario, log_every=s.log_every, dsp_params=s.dsp)
    log = sim.advance(s.periods)
    cols = {name: log[i] for i, name in enumerate(LOG_CHANNELS)}
    out = {name: cols[name][s.counters] for name, _, _ in SIGNALS if name in cols}
    out["gap_rad"] = out["theta_rad"] - rig.gear_ratio * out["theta_s_rad"]
    out["t_s"] = cols["t_s"][s.counters]
    return out
