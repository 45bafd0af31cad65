"""The parameters the DSP holds: what the wire's parameter messages carry, each float32, each with its range.

This is the protocol's parameter model (the indices are the DBC's ``EmaParameters`` table): the host
uploads and reads back these values on the bench and in simulation alike. The simulated hardware's
own parameters (encoders, noise, the plant's extras, the integration step) extend it in
``sim_backend/params.py``. Defaults are the paper's Table 1 and section 4 (with the unit corrections
of docs/PAPER.md); every value is overridable by name (``--set k_t_nm_per_rad=150``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Self

from .bounds import Range, closed as _r
from .catalogue import f32
from .errors import ParameterError


def param(default, unit: str, doc: str, group: str, choices: tuple[str, ...] | None = None,
          bounds: Range | None = None):
    """A parameter field; every numeric one declares its ``bounds`` (tests/test_param_bounds.py checks)."""
    meta = {"unit": unit, "doc": doc, "group": group}
    if choices is not None:
        meta["choices"] = choices
    if bounds is not None:
        meta["bounds"] = bounds
    return field(default=default, metadata=meta)


_p = param  # short: the field table below is long

# Option values of the string parameters, in the order of their integer code.
# New options are appended: the code is what the wire carries (docs/protocol.md).
DERIVATIVE_SCHEMES = ("model", "command_filter", "difference", "design")
ACCEL_SOURCES = ("scheme", "design", "model", "difference", "blend")
VIRTUAL_CONTROLS = ("paper", "inverse")


@dataclass(frozen=True)
class DspParams:
    # --- PMSM, eq. (1), Table 1
    pole_pairs: float = _p(5.0, "-", "number of pole pairs p", "plant", bounds=_r(1, 64, integer=True))
    flux_wb: float = _p(0.143, "Wb", "permanent-magnet flux linkage phi_f", "plant", bounds=_r(1e-4, 10))
    j_motor_kgm2: float = _p(2.8e-4, "kg·m²", "rotor inertia J", "plant", bounds=_r(1e-9, 10))
    b_motor_nms_per_rad: float = _p(1.0e-4, "N·m·s/rad", "rotor viscous friction B", "plant", bounds=_r(0, 100))
    r_ohm: float = _p(1.73, "Ω", "stator resistance R", "plant", bounds=_r(1e-4, 1e3))
    l_h: float = _p(7.0e-3, "H", "stator inductance L (L_d = L_q)", "plant", bounds=_r(1e-7, 10))
    # --- flap and gear, eqs. (2)-(3)
    j_flap_kgm2: float = _p(0.4, "kg·m²", "flap inertia J_s", "plant", bounds=_r(1e-6, 1e4))
    b_flap_nms_per_rad: float = _p(0.12, "N·m·s/rad", "flap viscous friction B_s", "plant", bounds=_r(0, 1e5))
    gear_ratio: float = _p(30.0, "-", "gear reduction ratio eta", "plant", bounds=_r(1, 1000))
    k_t_nm_per_rad: float = _p(
        160.0, "N·m/rad", "gear stiffness k_T at the motor side (Table 1 prints N·m/rad/s: a typo); the paper's"
        " symbol, not the torque constant 1.5·p·phi_f (N·m/A)", "plant",
        bounds=_r(1e-3, 1e7),
    )
    alpha_rad: float = _p(
        0.02, "rad", "half backlash width alpha at the motor side (2·alpha = 0.04 rad)", "plant",
        bounds=_r(0, 1),
    )
    # --- inverter and drive limits
    v_dc_v: float = _p(
        270.0, "V", "DC-link voltage; the averaged inverter limits |u_dq| to V_dc/sqrt(3)", "inverter",
        bounds=_r(1, 2000),
    )
    i_max_a: float = _p(
        13.0, "A", "current limit on i_q*: 3x the rated current 4.38 A (4.7 N·m / 1.5·p·phi_f)", "inverter",
        bounds=_r(0.01, 1000),
    )
    # --- the speed estimate from the encoders
    speed_filter_hz: float = _p(
        800.0, "Hz", "first-order filter on the encoder-difference speed estimates", "sensors", bounds=_r(0.01, 1e5),
    )
    # --- DSP timing
    current_loop_hz: float = _p(10000.0, "Hz", "current-loop (PWM) rate", "timing", bounds=_r(1000, 100_000))
    position_loop_hz: float = _p(
        5000.0, "Hz", "position-loop rate; a divisor of current_loop_hz", "timing",
        bounds=_r(100, 100_000),
    )
    # --- current loops (PI with decoupling), tuned for 1 kHz bandwidth: kp = L·w_c, ki = R·w_c
    cur_kp_v_per_a: float = _p(43.98, "V/A", "current PI proportional gain", "current_loop", bounds=_r(0, 1e5))
    cur_ki_v_per_as: float = _p(10870.0, "V/(A·s)", "current PI integral gain", "current_loop", bounds=_r(0, 1e8))
    # --- CNFTSMC, eqs. (8)-(14) corrected, paper section 4 values
    smc_lambda1: float = _p(
        0.1, "s", "surface constant lambda_1 and time constant of the v1 filter", "cnftsmc",
        bounds=_r(1e-6, 1e3),
    )
    smc_lambda2: float = _p(
        0.1, "s", "surface constant lambda_2 and time constant of the v2 filter", "cnftsmc",
        bounds=_r(1e-6, 1e3),
    )
    smc_beta11: float = _p(10.0, "-", "beta_11", "cnftsmc", bounds=_r(0, 1e6))
    smc_beta12: float = _p(0.4, "-", "beta_12", "cnftsmc", bounds=_r(1e-6, 1e6))
    smc_gamma11: float = _p(2.0, "-", "gamma_11", "cnftsmc", bounds=_r(0, 10))
    smc_gamma12: float = _p(1.5, "-", "gamma_12 (1 < gamma_12 < 2)", "cnftsmc", bounds=_r(1.001, 1.999))
    smc_beta21: float = _p(10.0, "-", "beta_21", "cnftsmc", bounds=_r(0, 1e6))
    smc_beta22: float = _p(0.4, "-", "beta_22", "cnftsmc", bounds=_r(1e-6, 1e6))
    smc_gamma21: float = _p(2.0, "-", "gamma_21", "cnftsmc", bounds=_r(0, 10))
    smc_gamma22: float = _p(1.5, "-", "gamma_22 (1 < gamma_22 < 2)", "cnftsmc", bounds=_r(1.001, 1.999))
    smc_k1: float = _p(120.0, "1/s²", "k_1", "cnftsmc", bounds=_r(0, 1e8))
    smc_k2: float = _p(400.0, "1/s²", "k_2", "cnftsmc", bounds=_r(0, 1e8))
    smc_big_k1: float = _p(20.0, "rad/s²", "K_1 = k_d1 + k_l1 + k_n1", "cnftsmc", bounds=_r(0, 1e8))
    smc_big_k2: float = _p(35.0, "rad/s²", "K_2 = k_d2 + k_l2 + k_n2", "cnftsmc", bounds=_r(0, 1e8))
    smc_h: float = _p(200.0, "1/rad", "smooth degree h of the backlash model (4)", "cnftsmc", bounds=_r(1e-3, 1e6))
    smc_derivatives: str = _p(
        "design",
        "-",
        "how the derivatives of theta* are obtained: 'design' (a third-order tracking differentiator on the"
        " gap demand theta* - eta·theta_s; sigma-dot from the design's closed-loop equations), 'model'"
        " (chain rule, accelerations from model (7)), 'command_filter' (model accelerations, theta* through a"
        " second-order filter) or 'difference' (filtered backward differences); docs/PAPER.md compares them",
        "cnftsmc",
        DERIVATIVE_SCHEMES,
    )
    smc_virtual_control: str = _p(
        "paper",
        "-",
        "theta* as eq. (9) ('paper', tau at the measured gap) or as eta·theta_s + T_f^-1(T*) ('inverse')",
        "cnftsmc",
        VIRTUAL_CONTROLS,
    )
    smc_sw1_limit_rad_s2: float = _p(
        640.0, "rad/s²", "anti-windup: |theta_sw| limit, the flap acceleration the drive can reach at i_max"
        " (eta·1.5·p·phi_f·i_max/(J_s + eta²·J)); 0 = none, as printed in the paper", "cnftsmc",
        bounds=_r(0, 1e9),
    )
    smc_sw2_limit_rad_s2: float = _p(
        50000.0, "rad/s²", "anti-windup: |i_qsw| limit, the motor acceleration 1.5·p·phi_f·i_max/J; 0 = none",
        "cnftsmc",
        bounds=_r(0, 1e9),
    )
    smc_motor_accel_measured: float = _p(
        0.0, "-", "1: stage 2's motor acceleration from the sampled i_q through model (7); 0: from i_q* (the"
        " design's i_q = i_q* assumption), which keeps the current loop's lag out of sigma2-dot", "cnftsmc",
        bounds=_r(0, 1, integer=True),
    )
    smc_cmd_filter_hz: float = _p(
        150.0, "Hz", "natural frequency of the theta* command filter ('command_filter')", "cnftsmc",
        bounds=_r(0.01, 1e5),
    )
    smc_diff_filter_hz: float = _p(
        150.0, "Hz", "cut-off of the difference filters ('difference')", "cnftsmc",
        bounds=_r(0.01, 1e5),
    )
    smc_td_bandwidth_rad_s: float = _p(
        500.0, "rad/s", "triple pole of the tracking differentiator on the gap demand ('design'); at most"
        " 0.5·position_loop_hz, where its step stays stable", "cnftsmc", bounds=_r(1, 5e4),
    )
    smc_blend_hz: float = _p(
        5.0, "Hz", "'blend' flap acceleration: below this the measured (differenced) one, above it the design's",
        "cnftsmc", bounds=_r(0.01, 1000),
    )
    smc_sigma1_accel: str = _p(
        "scheme",
        "-",
        "the flap acceleration in sigma1-dot: 'design' (theta_s** + theta_sw), 'model' (eq. (7) at the measured"
        " gap), 'difference' (of the encoder speed), 'blend' (the design's above smc_blend_hz, the measured below)"
        " or 'scheme' (the one smc_derivatives implies); docs/PAPER.md compares them",
        "cnftsmc",
        ACCEL_SOURCES,
    )
    smc_ref_accel: str = _p(
        "scheme",
        "-",
        "the flap acceleration in theta*'' = eta·(flap acceleration) + gap demand'' ('design' and 'model'"
        " derivatives only): same choices as smc_sigma1_accel; an ablation",
        "cnftsmc",
        ACCEL_SOURCES,
    )
    # --- PID baseline: cascaded position (flap) -> speed (motor) -> current
    pid_pos_kp_per_s: float = _p(
        40.0, "1/s", "position P gain: flap speed demand per rad of flap error", "pid",
        bounds=_r(0, 1e6),
    )
    pid_pos_ki_per_s2: float = _p(
        0.0, "1/s²", "position I gain (0: none; an I here drives a limit cycle)", "pid",
        bounds=_r(0, 1e8),
    )
    pid_pos_kd: float = _p(0.0, "-", "position D gain on the flap speed error", "pid", bounds=_r(0, 1e4))
    pid_vel_ff: float = _p(1.0, "-", "velocity feed-forward of the reference rate (0..1)", "pid", bounds=_r(0, 2))
    pid_speed_kp_as_per_rad: float = _p(
        0.15, "A·s/rad", "speed PI proportional gain (motor side)", "pid",
        bounds=_r(0, 1e4),
    )
    pid_speed_ki_a_per_rad: float = _p(6.0, "A/rad", "speed PI integral gain", "pid", bounds=_r(0, 1e7))
    pid_speed_limit_rad_s: float = _p(
        200.0, "rad/s", "motor speed-demand limit (back-EMF reaches V_dc/sqrt(3) at 218 rad/s)", "pid",
        bounds=_r(0, 1e5),
    )

    # --- BINV (issue 11): motor position through a backlash inverse anchored to the reference torque (binv.py)
    binv_traj_bandwidth_rad_s: float = _p(
        22.0, "rad/s", "triple pole of the reference generator's error filter: how fast a step is taken (a smooth"
        " reference passes without lag, its derivatives fed forward)", "binv", bounds=_r(0.1, 2000),
    )
    binv_traj_speed_limit_rad_s: float = _p(
        6.0, "rad/s", "flap speed limit of the reference generator (the back-EMF reaches V_dc/sqrt(3) at 7.3 rad/s"
        " of flap)", "binv", bounds=_r(1e-3, 1e4),
    )
    binv_traj_accel_limit_rad_s2: float = _p(
        400.0, "rad/s²", "flap acceleration limit of the reference generator (the drive reaches 640 rad/s² at i_max)",
        "binv", bounds=_r(1e-3, 1e6),
    )
    binv_observer_bandwidth_rad_s: float = _p(
        90.0, "rad/s", "bandwidth of the load-torque observer (motor and flap together, from the two encoders and i_q)", "binv",
        bounds=_r(0, 1e4),
    )
    binv_observer_ramp: float = _p(
        1.0, "-", "1: the load observer models the load torque as a ramp (a quadruple pole), which follows a spring"
        " load with less lag; 0: as a constant (a triple pole)", "binv", bounds=_r(0, 1, integer=True),
    )
    binv_load_deadband_nm: float = _p(
        0.7, "N·m", "load-torque estimates (at the flap) within ± this are not fed forward, beyond it only the excess:"
        " the observer's noise at rest (while the reference holds still: binv_deadband_fade_rad_s)", "binv",
        bounds=_r(0, 1e4),
    )
    binv_side_threshold_nm: float = _p(
        0.004, "N·m", "hysteresis of the backlash inverse: the gear-torque demand (motor side) that must be passed the"
        " other way before the motor changes flank", "binv", bounds=_r(0, 100),
    )
    binv_side_lead_s: float = _p(
        0.004, "s", "how far ahead the gear-torque demand is predicted when choosing the flank", "binv",
        bounds=_r(0, 1),
    )
    binv_gap_bandwidth_rad_s: float = _p(
        800.0, "rad/s", "triple pole of the tracking differentiator on the flank offset (how fast the gap is"
        " crossed); at most 0.5·position_loop_hz", "binv", bounds=_r(1, 5e4),
    )
    binv_motor_bandwidth_rad_s: float = _p(
        100.0, "rad/s", "motor position loop: natural frequency with the gear in contact", "binv",
        bounds=_r(0, 1e5),
    )
    binv_motor_damping: float = _p(0.5, "-", "motor position loop: damping ratio", "binv", bounds=_r(0, 100))
    binv_observer_readout_rad_s: float = _p(
        300.0, "rad/s", "0: the load estimate is the ramp observer's disturbance state (6·(w/L)² high at a frequency w);"
        " > 0: that state plus the innovation's term in its acceleration, low-passed at this bandwidth", "binv",
        bounds=_r(0, 1e5),
    )
    binv_deadband_fade_rad_s: float = _p(
        0.05, "rad/s", "the reference's speed (its magnitude low-passed at binv_traj_bandwidth_rad_s) at which the load"
        " deadband has faded out: it holds while the reference holds still (0: always)", "binv", bounds=_r(0, 1e4),
    )
    binv_flap_kp: float = _p(
        0.8, "-", "flap position correction while the reference moves: the flap's error from the trajectory, times"
        " this and eta, added to the motor reference (faded in as the load deadband fades out; none while the"
        " reference holds still; 0: none)", "binv",
        bounds=_r(0, 10),
    )
    binv_speed_filter_hz: float = _p(
        800.0, "Hz", "while the reference holds still against a load, the motor speed in the position loop's damping"
        " term is low-passed once more at this frequency (the encoder's counts against a loaded flank; faded in"
        " from one to two load deadbands, out as the reference moves; 0: none)", "binv", bounds=_r(0, 1e5),
    )

    # ---- derived quantities, in SI, used by several layers
    @property
    def torque_constant_nm_per_a(self) -> float:
        return 1.5 * self.pole_pairs * self.flux_wb

    @property
    def v_max_v(self) -> float:
        return self.v_dc_v / math.sqrt(3.0)

    @property
    def position_decimation(self) -> int:
        return int(round(self.current_loop_hz / self.position_loop_hz))

    def with_overrides(self, overrides: dict[str, object]) -> Self:
        """A copy with ``overrides`` (name -> value or string) applied and checked."""
        known = {f.name: f for f in dataclasses.fields(self)}
        changes: dict[str, object] = {}
        for name, value in overrides.items():
            if name not in known:
                raise ParameterError(
                    f"unknown parameter '{name}'; valid names: {', '.join(sorted(known))}"
                )
            changes[name] = _coerce(known[name], value)
        new = dataclasses.replace(self, **changes)
        new.validate()
        return new

    @staticmethod
    def dsp_names() -> tuple[str, ...]:
        """The parameters the DSP holds (and the wire protocol carries), in declaration order."""
        return _DSP_NAMES

    def dsp_values(self) -> dict[str, float]:
        """The DSP's parameters as the wire carries them: floats, options as their integer code."""
        out = {}
        for f in dataclasses.fields(DspParams):
            value = getattr(self, f.name)
            out[f.name] = float(f.metadata["choices"].index(value)) if isinstance(value, str) else float(value)
        return out

    def with_dsp_values(self, values: dict[str, float]) -> Self:
        """A copy holding DSP values as received over the wire (option codes become their names)."""
        known = {f.name: f for f in dataclasses.fields(DspParams)}
        changes: dict[str, object] = {}
        for name, value in values.items():
            f = known.get(name)
            if f is None:
                raise ParameterError(f"'{name}' is not a DSP parameter; DSP parameters: {', '.join(self.dsp_names())}")
            choices = f.metadata.get("choices")
            if choices is not None:
                code = int(value)
                if code != value or not 0 <= code < len(choices):
                    raise ParameterError(f"parameter '{name}' expects a code 0..{len(choices) - 1}, but got {value!r}")
                changes[name] = choices[code]
            else:
                changes[name] = float(value)
        new = dataclasses.replace(self, **changes)
        new.validate()
        return new

    def dsp_view(self) -> Self:
        """What the DSP holds: every DSP parameter rounded to float32, the F28335's FPU precision.

        The simulation's controller reads these, its plant the exact values; a virtual DSP that
        received the same parameters over the wire holds bit-for-bit the same numbers.
        """
        return self.with_dsp_values({n: f32(v) for n, v in self.dsp_values().items()})

    def validate(self) -> None:
        """Every value within its declared range (and float32-representable where the DSP holds it)."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, str):
                continue
            bounds = f.metadata.get("bounds")
            if not math.isfinite(value):
                raise ParameterError(f"parameter '{f.name}' must be finite, but got {value!r}")
            if bounds is not None and not bounds.contains(value):
                raise ParameterError(
                    f"parameter '{f.name}' must be {bounds.describe(f.metadata['unit'])}, but got {value!r}"
                )
        ratio = self.current_loop_hz / self.position_loop_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ParameterError(
                f"position_loop_hz must divide current_loop_hz, but got {self.position_loop_hz!r}"
                f" for current_loop_hz {self.current_loop_hz!r}"
            )
        # the tracking differentiator's semi-implicit Euler step is stable for w·T < 0.52 (docs/PAPER.md)
        td_step = self.smc_td_bandwidth_rad_s / self.position_loop_hz
        if td_step > 0.5:
            raise ParameterError(
                f"smc_td_bandwidth_rad_s must be at most 0.5·position_loop_hz = {0.5 * self.position_loop_hz:g} rad/s,"
                f" but got {self.smc_td_bandwidth_rad_s!r}"
            )
        gap_step = self.binv_gap_bandwidth_rad_s / self.position_loop_hz  # the same kind of differentiator's bound
        if gap_step > 0.5:
            raise ParameterError(
                f"binv_gap_bandwidth_rad_s must be at most 0.5·position_loop_hz = {0.5 * self.position_loop_hz:g} rad/s,"
                f" but got {self.binv_gap_bandwidth_rad_s!r}"
            )

    @classmethod
    def bounds(cls, name: str) -> Range | None:
        """The declared range of a numeric parameter (None for an option, which has its choices)."""
        for f in dataclasses.fields(cls):
            if f.name == name:
                return f.metadata.get("bounds")
        raise ParameterError(f"unknown parameter '{name}'")

    @classmethod
    def describe(cls) -> list[tuple[str, object, str, str, str]]:
        """(name, default, unit, group, doc) for every parameter, for docs and ``--set`` help."""
        return [
            (f.name, f.default, f.metadata["unit"], f.metadata["group"], f.metadata["doc"])
            for f in dataclasses.fields(cls)
        ]


_DSP_NAMES = tuple(f.name for f in dataclasses.fields(DspParams))


def _coerce(f: dataclasses.Field, value: object) -> object:
    choices = f.metadata.get("choices")
    if choices is not None:
        text = str(value)
        if text not in choices:
            raise ParameterError(
                f"parameter '{f.name}' expects one of {', '.join(choices)}, but got '{text}'"
            )
        return text
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise ParameterError(f"parameter '{f.name}' expects a number, but got '{value}'") from err


def parse_assignments(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """Parse ``NAME=VALUE`` strings as given to ``--set``."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ParameterError(f"expected NAME=VALUE, but got '{item}'")
        out[name.strip()] = value.strip()
    return out
