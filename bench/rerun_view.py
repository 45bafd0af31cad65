"""What the live view shows for one run, decided before the first sample: the panels, the limits
and targets drawn on them, and the scales of the two x-y plots (phase plane, backlash loop).

Rerun's 2D view draws x and y to one scale; the backlash loop spans a radian in θs and a few
milliradians in θ/η − θs. Each x-y plot therefore shows its y quantity in a power-of-ten unit
(``10 mrad``, ``10 rad/s``) chosen from the profile and the drive so that the expected trajectory
fills a panel about as tall as it is wide. Nothing here imports Rerun: :mod:`bench.rerun_layout`
turns a :class:`ViewPlan` into a blueprint.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from drivers.dsp_params import DspParams
from profiles import traces
from profiles.model import Profile

from .metrics import SETTLING_BAND

ASPECT = 0.6  # the x-y panels' height over width in the default layout at 1600x1000
TRAVEL_SHOWN = 0.5  # the travel limit is drawn when the reference reaches this fraction of it


@dataclass(frozen=True)
class RunInfo:
    """Who and what a run is: what the verdict panel names and what the limits are drawn from."""

    profile: Profile
    controller: str
    gear_ratio: float
    alpha_rad: float  # half backlash width at the motor side
    v_max_v: float
    flap_speed_max_rad_s: float  # no-load flap speed of the drive: v_max / back-EMF constant / gear ratio
    travel_rad: float  # the bench's soft limits
    current_a: float
    load_torque_nm: float
    changed: dict[str, tuple[object, object]] = field(default_factory=dict)  # parameter -> (value, default)
    operator: str = ""
    unit: str = ""  # the unit under test as declared (bench run --unit serial=... part_number=...)
    device: str = ""  # the EMA as it identified itself (serial number, hardware, firmware)
    backend: str = ""
    source: str = ""  # "live" or the replayed file


@dataclass(frozen=True)
class Line:
    """A constant drawn across a plot: a limit or a target."""

    name: str  # with its value and unit, as the legend shows it
    value: float
    kind: str  # "limit" (red), "target" (green), "soft" (the abort limit, dark red)


@dataclass(frozen=True)
class Axis:
    name: str  # the quantity, e.g. "θ/η − θs"
    base_unit: str  # "rad", "rad/s"
    factor: float  # displayed value = value / factor

    @property
    def label(self) -> str:
        return f"{self.name}, {unit_label(self.factor, self.base_unit)}"


@dataclass(frozen=True)
class XYPlot:
    x: Axis
    y: Axis
    x_lines: tuple[Line, ...]  # vertical lines at these x (in SI)
    y_lines: tuple[Line, ...]
    x_range: tuple[float, float]  # expected extent (SI), for the lines' length
    y_range: tuple[float, float]


@dataclass(frozen=True)
class ViewPlan:
    info: RunInfo
    has_load: bool
    flap_lines: tuple[Line, ...]
    error_lines: tuple[Line, ...]
    current_lines: tuple[Line, ...]
    voltage_lines: tuple[Line, ...]
    load_lines: tuple[Line, ...]
    phase: XYPlot
    loop: XYPlot

    @property
    def step(self) -> dict | None:
        """Step target, amplitude and start when the profile is a step (the overshoot and settling marks)."""
        ref = self.info.profile.reference
        if ref.kind != "step":
            return None
        p = ref.params
        y0 = p.get("offset_rad", 0.0)
        return {"y0": y0, "target": y0 + p["amplitude_rad"], "amplitude": p["amplitude_rad"], "start_s": p.get("start_s", 0.0)}


def unit_label(factor: float, base: str) -> str:
    """``factor`` (a power of ten) times ``base`` as a unit: 1e-2, rad -> '10 mrad'."""
    k = int(round(math.log10(factor)))
    for prefix_k, prefix in ((6, "M"), (3, "k"), (0, ""), (-3, "m"), (-6, "µ"), (-9, "n")):
        if k >= prefix_k:
            mult = 10 ** (k - prefix_k)
            return f"{prefix}{base}" if mult == 1 else f"{mult} {prefix}{base}"
    return f"1e{k} {base}"


def decade_for(span_y: float, span_x: float, aspect: float = ASPECT) -> float:
    """The power of ten that makes ``span_y``/factor closest to ``aspect`` × ``span_x`` (log scale)."""
    if not (span_y > 0 and span_x > 0):
        return 1.0
    return 10.0 ** round(math.log10(span_y / (aspect * span_x)))


def engineering(span: float) -> float:
    """The power of a thousand that puts ``span`` between 1 and 1000 of its unit (rad or mrad)."""
    return 10.0 ** (3 * math.floor(math.log10(span) / 3)) if span > 0 else 1.0


def reference_range(profile: Profile, points: int = 2001) -> tuple[float, float, float]:
    """Min and max of θs* over the run and the largest |dθs*/dt| (0 for steps)."""
    kind, params = profile.reference_code()
    t = np.linspace(0.0, profile.duration_s, points)
    trace = traces.reference_trace(kind, params.astype(float), t)
    rate = 0.0 if profile.reference.kind in ("step", "multistep") else float(np.max(np.abs(trace[:, 1])))
    start = profile.reference.params.get("offset_rad", 0.0)  # where the flap starts (a step at t = 0 hides it)
    return min(float(trace[:, 0].min()), start), max(float(trace[:, 0].max()), start), rate


def plan(info: RunInfo) -> ViewPlan:
    prof = info.profile
    limits = prof.limits
    lo, hi, ref_rate = reference_range(prof)
    flap, error = [], []
    step = prof.reference.kind == "step"
    if step:
        p = prof.reference.params
        y0 = p.get("offset_rad", 0.0)
        amp = p["amplitude_rad"]
        target = y0 + amp
        band = SETTLING_BAND * abs(amp)
        flap += [Line(f"settling band ±{SETTLING_BAND:.0%} ({target - band:.4g} to {target + band:.4g} rad)",
                      target + band, "target"), Line("", target - band, "target")]
        if "overshoot_pct" in limits and limits["overshoot_pct"].max is not None:
            os_max = limits["overshoot_pct"].max
            flap.append(Line(f"overshoot limit {os_max:g} % ({target + amp * os_max / 100:.4g} rad)",
                             target + amp * os_max / 100, "limit"))
        error += [Line(f"settling band ±{band:.3g} rad", band, "target"), Line("", -band, "target")]
    for metric in ("max_error_rad", "steady_state_error_rad"):
        lim = limits.get(metric)
        if lim is not None and lim.max is not None and not step:
            error += [Line(f"{metric} limit ±{lim.max:g} rad", lim.max, "limit"), Line("", -lim.max, "limit")]
    # the travel limit on each side the reference goes to, when the motion comes within half of it:
    # further off it would only shrink the motion (the verdict panel lists the soft limits in any case)
    if hi >= TRAVEL_SHOWN * info.travel_rad:
        flap.append(Line(f"travel limit +{info.travel_rad:g} rad (abort)", info.travel_rad, "soft"))
    if lo <= -TRAVEL_SHOWN * info.travel_rad:
        flap.append(Line(f"travel limit −{info.travel_rad:g} rad (abort)", -info.travel_rad, "soft"))
    current = []
    if "peak_iq_a" in limits and limits["peak_iq_a"].max is not None:
        m = limits["peak_iq_a"].max
        current += [Line(f"peak i_q limit ±{m:g} A", m, "limit"), Line("", -m, "limit")]
    current += [Line(f"i_q soft limit ±{info.current_a:g} A (abort)", info.current_a, "soft"), Line("", -info.current_a, "soft")]
    voltage = [Line(f"voltage limit ±{info.v_max_v:.4g} V (V_dc/√3)", info.v_max_v, "soft"), Line("", -info.v_max_v, "soft")]
    load = []  # the load's soft limit (200 N·m) is far off any profile's load: listed in the verdict panel
    return ViewPlan(info, prof.load.kind != "none", tuple(flap), tuple(error), tuple(current), tuple(voltage),
                    tuple(load), _phase_plot(info, lo, hi, ref_rate, error), _loop_plot(info, lo, hi))


def _phase_plot(info: RunInfo, lo: float, hi: float, ref_rate: float, error_lines: list[Line]) -> XYPlot:
    prof = info.profile
    kind = prof.reference.kind
    if kind == "step":
        amp = prof.reference.params["amplitude_rad"]
        e_range = (min(0.0, amp) - 0.1 * abs(amp), max(0.0, amp) + 0.1 * abs(amp))
        rate = min(abs(amp) / 0.1, info.flap_speed_max_rad_s)  # a step taking about 0.1 s, at most the drive's speed
    elif kind == "multistep":
        size = prof.reference.params["amplitude_rad"] / 3.0  # the staircase climbs in thirds
        e_range = (-1.2 * size, 1.2 * size)
        rate = min(size / 0.05, info.flap_speed_max_rad_s)
    else:  # tracking: the error is a small fraction of the motion
        e_max = max([abs(l.value) for l in error_lines] or [0.05 * max(abs(hi - lo), 1e-3)])
        e_range = (-2 * e_max, 2 * e_max)
        rate = max(ref_rate * 0.2, 10 * e_max)
    span_x = e_range[1] - e_range[0]
    x = Axis("e", "rad", engineering(span_x))
    y = Axis("ė", "rad/s", decade_for(2 * rate, span_x / x.factor))
    x_lines = tuple(l for l in error_lines if l.kind == "target")
    return XYPlot(x, y, x_lines, (), e_range, (-rate, rate))


def _loop_plot(info: RunInfo, lo: float, hi: float) -> XYPlot:
    gap = info.alpha_rad / info.gear_ratio  # the half gap seen at the flap
    span_x = max(hi - lo, 1e-3)
    x = Axis("θs", "rad", engineering(span_x))
    y = Axis("δ", "rad", decade_for(4 * gap, span_x / x.factor))
    y_lines = (Line(f"half gap ±α/η = ±{gap * 1e3:.3g} mrad", gap, "target"), Line("", -gap, "target"))
    margin = 0.05 * span_x
    return XYPlot(x, y, (), y_lines, (lo - margin, hi + margin), (-2 * gap, 2 * gap))


def run_info(profile: Profile, controller: str, params, limits, **more) -> RunInfo:
    """A run's :class:`RunInfo` from its profile, its parameters (a ``DspParams``, or in simulation a
    ``SimParams``) and the bench's limits."""
    values = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    p = params.dsp_view()  # the numbers as the DSP holds them: live and replay draw the same lines
    return RunInfo(profile, controller, p.gear_ratio, p.alpha_rad, p.v_max_v,
                   p.v_max_v / (p.pole_pairs * p.flux_wb) / p.gear_ratio,
                   limits.travel_rad, limits.current_a, limits.load_torque_nm, changed_parameters(values, type(params)()),
                   **more)


def describe_unit(unit: dict[str, str]) -> str:
    """``bench run --unit`` fields as one line: 'serial SN-0042, part_number EMA-3'."""
    return ", ".join(f"{k} {v}" for k, v in unit.items())


def changed_parameters(values: dict[str, object],
                       defaults: DspParams | None = None) -> dict[str, tuple[object, object]]:
    """Name -> (value, default) of the parameters whose value differs from its default in ``defaults``
    (the DSP's by default; compared in float32 for numbers: the DSP holds its parameters so)."""
    defaults = DspParams() if defaults is None else defaults
    out = {}
    for f in dataclasses.fields(defaults):
        if f.name not in values:
            continue
        value, default = values[f.name], getattr(defaults, f.name)
        choices = f.metadata.get("choices")
        if choices is not None and isinstance(value, float):  # a code as read back from the DSP
            value = choices[int(value)] if 0 <= int(value) < len(choices) else value
        if isinstance(default, str) or isinstance(value, str):
            if value != default:
                out[f.name] = (value, default)
        elif _f32(float(value)) != _f32(float(default)):
            out[f.name] = (value, default)
    return out


def _f32(v: float) -> bytes:
    return struct.pack("<f", v)
