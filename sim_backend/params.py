"""The simulation's parameter set: what the DSP holds (drivers/dsp_params.py) and the simulated hardware's own.

The hardware's parameters (the encoders' resolution and zero phase, current noise, the gear's contact
damping and friction, the plant's integration step) are no DSP's business and never go on the wire;
every name is overridable as the DSP's are (``--set substeps=10``). The numeric kernel receives all
values as a flat NamedTuple built by :func:`SimParams.kernel_tuple`, so there is one list of names.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass

from drivers.bounds import Range, closed as _r
from drivers.dsp_params import (  # noqa: F401  (the DSP's model, re-exported for the simulation's users)
    ACCEL_SOURCES, DERIVATIVE_SCHEMES, VIRTUAL_CONTROLS, DspParams, param as _p, parse_assignments,
)

from .errors import ParameterError

RK4_STABLE = 2.5  # |λ·h| the plant's RK4 step may reach: its stability region ends at 2.78 (real axis)


@dataclass(frozen=True)
class SimParams(DspParams):
    """The DSP's parameters (inherited, first) and the simulated hardware's (below)."""

    # --- the plant beyond the paper's model
    gear_damping_nms_per_rad: float = _p(
        0.0, "N·m·s/rad", "contact damping of the gear mesh (not in the paper; 0 = the paper's eq. (3))", "plant",
        bounds=_r(0, 1000),
    )
    friction_coulomb_nm: float = _p(
        0.0, "N·m", "Coulomb friction of motor and gear at the motor shaft (not in the paper; 0 = none);"
        " bench identify can fit it", "plant", bounds=_r(0, 100),
    )
    friction_smoothing_rad_s: float = _p(
        1.0, "rad/s", "motor speed over which the Coulomb friction reaches 76 % (tanh smoothing at rest)", "plant",
        bounds=_r(1e-3, 1e4),
    )
    # --- sensors as the DSP sees them: resolution, zero phase, noise
    enc_motor_counts: float = _p(
        16384.0, "counts/rev", "motor encoder: 4096 lines x4 on the DSP's eQEP", "sensors",
        bounds=_r(4, 2**31, integer=True),
    )
    enc_flap_counts: float = _p(
        131072.0, "counts/rev", "flap encoder: 17-bit absolute", "sensors",
        bounds=_r(4, 2**31, integer=True),
    )
    enc_motor_phase_counts: float = _p(
        0.5, "counts", "where the motor encoder's zero sits within a count: reading = floor(angle/lsb + phase)·lsb"
        " (0.5: rounding, an unbiased reading; a real encoder's zero is anywhere in [0, 1))", "sensors",
        bounds=_r(0, 1),
    )
    enc_flap_phase_counts: float = _p(
        0.5, "counts", "where the flap encoder's zero sits within a count: reading = floor(angle/lsb + phase)·lsb"
        " (0.5: rounding, an unbiased reading; a real encoder's zero is anywhere in [0, 1))", "sensors",
        bounds=_r(0, 1),
    )
    current_lsb_a: float = _p(
        0.01, "A", "current ADC resolution (12 bit over ±20 A)", "sensors",
        bounds=_r(1e-6, 10),
    )
    current_noise_a: float = _p(
        0.0, "A", "standard deviation of white noise on the sampled currents", "sensors",
        bounds=_r(0, 100),
    )
    noise_seed: float = _p(
        1.0, "-", "seed of the sensor-noise generator (runs are deterministic)", "sensors",
        bounds=_r(0, 2**32 - 1, integer=True),
    )
    # --- the integration step
    substeps: float = _p(
        5.0, "-", "plant RK4 steps per current-loop period where the gear changes contact (20 µs at 10 kHz);"
        " elsewhere the step is 2.5 times longer (sim_backend/plant.py)", "timing",
        bounds=_r(1, 100, integer=True),
    )

    @property
    def plant_step_s(self) -> float:
        return 1.0 / (self.current_loop_hz * self.substeps)

    def validate(self) -> None:
        """The DSP's checks, and a plant the fixed integration step can integrate."""
        super().validate()
        self._check_integration_step()

    def plant_rates_per_s(self) -> tuple[float, float]:
        """Bounds on |λ| of the plant's linear part: (the gear mesh in contact, the winding's R/L), 1/s."""
        inv = 1.0 / self.j_motor_kgm2 + self.gear_ratio**2 / self.j_flap_kgm2  # 1/inertia of the gear mode
        mechanical = (math.sqrt(self.k_t_nm_per_rad * inv) + self.gear_damping_nms_per_rad * inv
                      + self.b_motor_nms_per_rad / self.j_motor_kgm2 + self.b_flap_nms_per_rad / self.j_flap_kgm2)
        return mechanical, self.r_ohm / self.l_h

    def _check_integration_step(self) -> None:
        """Refuse a plant the fixed RK4 step cannot integrate: it would blow up to inf and NaN.

        Each value may be within its range and the combination still too stiff (k_T = 1e7 N·m/rad at
        20 µs): the largest eigenvalue of the plant's linear part times the step must stay inside
        RK4's stability region (|λh| < 2.78 on the real axis, 2.83 on the imaginary), with a margin.
        """
        mechanical, electrical = self.plant_rates_per_s()
        for what, rate in (("the gear mesh (k_t, damping, inertias)", mechanical), ("the winding (R/L)", electrical)):
            if rate * self.plant_step_s > RK4_STABLE:
                raise ParameterError(
                    f"the plant step {self.plant_step_s * 1e6:.3g} µs is too long for {what}:"
                    f" |λ|·h = {rate * self.plant_step_s:.3g} > {RK4_STABLE} (RK4 would diverge); it needs"
                    f" current_loop_hz × substeps >= {math.ceil(rate / RK4_STABLE):.3g} steps/s (at most 1e+07)"
                )

    def kernel_tuple(self) -> "KernelParams":
        """The flat numeric tuple the compiled kernel reads; string options become integer codes."""
        values = []
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, str):
                value = float(f.metadata["choices"].index(value))
            values.append(float(value))
        return KernelParams(*values)


# The kernel's view: one float per field, same names and order as SimParams.
KernelParams = collections.namedtuple(
    "KernelParams", [f.name for f in dataclasses.fields(SimParams)], module=__name__
)

__all__ = ["ACCEL_SOURCES", "DERIVATIVE_SCHEMES", "VIRTUAL_CONTROLS", "DspParams", "KernelParams", "ParameterError",
           "RK4_STABLE", "Range", "SimParams", "parse_assignments"]
