"""Every parameter has a declared range, checked before anything runs, and every DSP value fits the wire."""

import dataclasses
import math
import struct

import numpy as np
import pytest

from sim_backend.errors import ParameterError
from sim_backend.params import Range, SimParams

FIELDS = dataclasses.fields(SimParams)
NUMERIC = [f.name for f in FIELDS if "choices" not in f.metadata]
FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT32_TINY = float(np.finfo(np.float32).tiny)


def _edge_values(bounds: Range) -> list[float]:
    """The smallest and largest accepted values."""
    return [bounds.lo, bounds.hi]


def _outside_values(bounds: Range) -> list[float]:
    # beyond the ends by more than float32's rounding (which the ranges forgive)
    below, above = bounds.lo - 1e-6 * max(abs(bounds.lo), 1e-3), bounds.hi + 1e-6 * max(abs(bounds.hi), 1e-3)
    return [below, above, math.nan, math.inf, -math.inf]


def test_every_numeric_parameter_declares_a_range():
    missing = [name for name in NUMERIC if SimParams.bounds(name) is None]
    assert not missing, f"declare bounds=_r(lo, hi) for: {', '.join(missing)}"


def test_defaults_are_within_their_ranges():
    for name in NUMERIC:
        assert SimParams.bounds(name).contains(getattr(SimParams(), name)), name


@pytest.mark.parametrize("name", [n for n in NUMERIC if n in SimParams.dsp_names()])
def test_dsp_ranges_fit_float32_and_survive_its_rounding(name):
    bounds = SimParams.bounds(name)
    assert abs(bounds.lo) <= FLOAT32_MAX and abs(bounds.hi) <= FLOAT32_MAX
    assert bounds.lo == 0 or abs(bounds.lo) >= FLOAT32_TINY  # a lower bound that float32 does not flush to 0
    for value in _edge_values(bounds):
        params = _with(name, value)
        dsp = params.dsp_view()  # validates the float32 view too
        struct.pack("<f", dsp.dsp_values()[name])  # what the wire does: never an OverflowError


@pytest.mark.parametrize("name", NUMERIC)
def test_values_outside_the_range_are_refused_with_one_line(name):
    for value in _outside_values(SimParams.bounds(name)):
        with pytest.raises(ParameterError) as err:
            SimParams().with_overrides({name: repr(value)})
        assert name in str(err.value) and "\n" not in str(err.value)


def test_whole_number_parameters_refuse_fractions():
    with pytest.raises(ParameterError, match="whole number"):
        SimParams().with_overrides({"substeps": "2.5"})


@pytest.mark.parametrize("text", ["1e39", "1e30", "1e9", "-1", "nan", "inf"])
def test_the_issue_s_values_are_refused(text):
    for name in ("pid_pos_kp_per_s", "gear_ratio", "substeps", "current_loop_hz"):
        if not SimParams.bounds(name).contains(float(text)):
            with pytest.raises(ParameterError, match=name):
                SimParams().with_overrides({name: text})


FASTEST = {"current_loop_hz": 100_000.0, "position_loop_hz": 10_000.0, "substeps": 100.0}


def _with(name: str, value: float) -> SimParams:
    # the loop rates constrain each other: move the partner so that the edge value alone is tested
    changes = {name: value}
    if name == "current_loop_hz":
        changes["position_loop_hz"] = value / 10 if value >= 1000 else value
    elif name == "position_loop_hz":
        changes["current_loop_hz"] = value * 10 if value * 10 <= 100_000 else value
    # the tracking differentiators (CNFTSMC's, BINV's) must be stable at the position-loop rate (w·T <= 0.5)
    position_hz = changes.get("position_loop_hz", SimParams().position_loop_hz)
    for td in ("smc_td_bandwidth_rad_s", "binv_gap_bandwidth_rad_s"):
        if name != td:
            changes[td] = min(getattr(SimParams(), td), 0.5 * position_hz)
        elif value > 0.5 * position_hz:
            changes["position_loop_hz"] = changes["current_loop_hz"] = 100_000.0
    try:
        return SimParams().with_overrides(changes)
    except ParameterError as err:
        if "plant step" not in str(err):
            raise
    # a stiff edge needs a finer plant step: every range's edge must be integrable at the finest one
    return SimParams().with_overrides({**FASTEST, **changes})


@pytest.mark.parametrize("changes", [{"k_t_nm_per_rad": 1e7}, {"r_ohm": 1000, "l_h": 1e-7},
                                     {"gear_damping_nms_per_rad": 1000}, {"j_flap_kgm2": 1e-6}])
def test_a_plant_too_stiff_for_the_step_is_refused_and_a_finer_step_accepts_it(changes):
    with pytest.raises(ParameterError, match=r"plant step 20 µs is too long .*RK4 would diverge"):
        SimParams().with_overrides(changes)
    if "l_h" not in changes:  # R/L = 1e10 /s is beyond any step the ranges allow
        SimParams().with_overrides({**FASTEST, **changes})


def test_a_stiff_plant_that_is_accepted_stays_finite():
    import numpy as np

    from bench.simrun import run_profile
    from profiles import model

    params = SimParams().with_overrides({"k_t_nm_per_rad": 1e6})  # |λ|·h = 1.5: inside the region
    result = run_profile(model.load("step").with_duration(0.2), params).result
    assert all(np.isfinite(v).all() for v in result.data.values())


def test_the_dsp_s_parameters_lead_the_simulation_s_and_only_they_go_on_the_wire():
    from drivers.dsp_params import DspParams

    dsp = [f.name for f in dataclasses.fields(DspParams)]
    assert [f.name for f in FIELDS][:len(dsp)] == dsp and SimParams.dsp_names() == tuple(dsp)
    assert SimParams().dsp_values() == DspParams().dsp_values()
    assert {f.name for f in FIELDS} - set(dsp) >= {"substeps", "current_noise_a", "enc_motor_counts"}
    with pytest.raises(ParameterError, match="'substeps' is not a DSP parameter"):
        SimParams().with_dsp_values({"substeps": 10.0})
    with pytest.raises(ParameterError, match="unknown parameter 'substeps'"):
        DspParams().with_overrides({"substeps": "10"})  # the bench's DSP has no integration step
    view = SimParams().with_overrides({"substeps": "10", "k_t_nm_per_rad": "150.1"}).dsp_view()
    assert view.substeps == 10 and view.k_t_nm_per_rad == float(np.float32(150.1))
