"""Reproduce the paper's experiments with both controllers: figures like Figs. 4-11 and the tables of docs/PAPER.md.

    python scripts/paper.py [--out docs/figures]

Writes PNGs to --out and prints every markdown table quoted in docs/PAPER.md: the paper's two
experiments, the small-amplitude ones, the ablation of the CNFTSMC's derivative scheme, the tracking
differentiator's bandwidth, the sensitivity to small perturbations and the convergence over time.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.metrics import gap_crossings  # noqa: E402
from bench.simrun import metrics_for, run_profile, scenario_for  # noqa: E402
from profiles import model  # noqa: E402
from sim_backend.engine import Simulation  # noqa: E402
from sim_backend.params import SimParams  # noqa: E402

RATE = 10000.0  # every current-loop period: the paper's figures and tables at the DSP's own rate
TAIL_S = 0.5  # the limit cycle is measured over the last 0.5 s of a run
STEP_COLS = ["rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad"]
CYCLE_COLS = ["cycle_amplitude_rad", "cycle_frequency_hz", "tail_gap_crossings_per_s"]
SINE_COLS = ["rms_error_rad", "max_error_rad", "gain", "phase_lag_deg"]
EFFORT_COLS = ["peak_iq_a", "voltage_saturated_frac", "chattering_a_per_s", "hf_current_rms_a"]

# The controllers compared. The PID's velocity feed-forward acts only where the reference moves, so on
# a step "PID" and "PID, plain cascade" are the same loop; "PID + position I" is the textbook PID whose
# integrator around load-side feedback hunts across the gap.
BASELINES = {
    "PID (ours: cascade + velocity feed-forward)": ("pid", {}),
    "PID, plain cascade (no feed-forward)": ("pid", {"pid_vel_ff": 0.0}),
    "PID + position I (400 s⁻²)": ("pid", {"pid_pos_ki_per_s2": 400.0}),
    "CNFTSMC, paper's gains": ("cnftsmc", {}),
}
STEP_RUNS = ["PID (ours: cascade + velocity feed-forward)", "PID + position I (400 s⁻²)", "CNFTSMC, paper's gains"]
SINE_RUNS = ["PID (ours: cascade + velocity feed-forward)", "PID, plain cascade (no feed-forward)", "CNFTSMC, paper's gains"]

# One change at a time from the default ('design'), then the old schemes whole.
ABLATION = [
    ("design (default)", {}),
    ("sigma1-dot: model flap acceleration", {"smc_sigma1_accel": "model"}),
    ("sigma1-dot: differenced flap acceleration", {"smc_sigma1_accel": "difference"}),
    ("theta*'': model flap acceleration", {"smc_ref_accel": "model"}),
    ("theta*'': differenced flap acceleration", {"smc_ref_accel": "difference"}),
    ("theta*', theta*'': chain rule instead of the TD", {"smc_derivatives": "model", "smc_sigma1_accel": "design",
                                                         "smc_ref_accel": "design"}),
    ("theta*', theta*'': command filter instead of the TD", {"smc_derivatives": "command_filter",
                                                              "smc_sigma1_accel": "design"}),
    ("theta*', theta*'': differences instead of the TD", {"smc_derivatives": "difference",
                                                           "smc_sigma1_accel": "design"}),
    ("theta* = eta·theta_s + T_f^-1(T*) (inverse)", {"smc_virtual_control": "inverse"}),
    ("sigma2-dot from the sampled i_q", {"smc_motor_accel_measured": 1.0}),
    ("no anti-windup (as printed)", {"smc_sw1_limit_rad_s2": 0.0, "smc_sw2_limit_rad_s2": 0.0}),
    ("old default: 'model' whole", {"smc_derivatives": "model"}),
    ("old 'command_filter' whole", {"smc_derivatives": "command_filter"}),
    ("old 'difference' whole", {"smc_derivatives": "difference"}),
]
TD_BANDWIDTHS = [250.0, 500.0, 1000.0, 2000.0]
# Encoder zero phases: the first draw is the default (0.5, rounding), the others uniform in [0, 1).
PHASE_DRAWS = 12
ENCODER_SCHEMES = [
    ("design (default)", {}),
    ("design, sigma1-dot from the 'blend' acceleration (5 Hz)", {"smc_sigma1_accel": "blend"}),
    ("design, blend, inverse theta*", {"smc_sigma1_accel": "blend", "smc_virtual_control": "inverse"}),
]
# What the CNFTSMC's residual motion is made of: one cause removed at a time (3 s runs).
RESIDUAL = [
    ("design (default)", {}),
    ("no backlash (alpha = 0)", {"alpha_rad": 0.0}),
    ("no sgn terms (K1 = K2 = 0)", {"smc_big_k1": 0.0, "smc_big_k2": 0.0}),
    ("finer encoders (flap 2^20, motor 2^18 counts)", {"enc_flap_counts": 2.0**20, "enc_motor_counts": 2.0**18}),
    ("position loop at 10 kHz", {"position_loop_hz": 10000.0}),
]


def step_profile(amplitude_rad: float, duration_s: float = 2.0):
    return model.from_dict({"name": f"step {amplitude_rad:g} rad", "duration_s": duration_s,
                            "reference": {"kind": "step", "amplitude_rad": amplitude_rad}})


def sine_profile(amplitude_rad: float, frequency_hz: float = 2.0):
    return model.from_dict({"name": f"sinusoid {amplitude_rad:g} rad", "duration_s": 2.0,
                            "reference": {"kind": "sinusoid", "amplitude_rad": amplitude_rad,
                                          "frequency_hz": frequency_hz}})


def limit_cycle(result) -> dict[str, float]:
    """The residual motion over the last TAIL_S: flap amplitude, the gap's dominant frequency, gap crossings/s."""
    t = result["t_s"]
    tail = t >= t[-1] - TAIL_S
    p = result.params
    gap = result["theta_rad"][tail] - p.gear_ratio * result["theta_s_rad"][tail]
    spectrum = np.abs(np.fft.rfft(gap - gap.mean()))
    freqs = np.fft.rfftfreq(gap.size, 1.0 / result.sample_rate_hz)
    return {
        "cycle_amplitude_rad": float(np.ptp(result["theta_s_rad"][tail]) / 2.0),
        "cycle_frequency_hz": float(freqs[1:][np.argmax(spectrum[1:])]),
        "tail_gap_crossings_per_s": gap_crossings(gap, p.alpha_rad) / TAIL_S,
    }


def run(profile, controller: str, overrides: dict | None = None) -> tuple[dict, object]:
    out = run_profile(profile, SimParams().with_overrides(overrides or {}), controller, RATE)
    row = out.metrics.as_dict()
    row.update(limit_cycle(out.result))
    return row, out.result


def fmt(v):
    return "–" if v is None else f"{v:.4g}"


def table(rows, cols):
    lines = ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for label, m in rows:
        lines.append(f"| {label} | " + " | ".join(fmt(m[c]) for c in cols) + " |")
    return "\n".join(lines)


def compare(profile, labels, cols):
    return table([(label, run(profile, *BASELINES[label])[0]) for label in labels], cols)


def phase_plane(ax, r, title):
    e = r["theta_s_rad"] - r["theta_s_ref_rad"]
    de = r["omega_s_rad_s"] - r["theta_s_ref_rate_rad_s"]
    ax.plot(e, de, lw=0.6)
    ax.set(xlabel="e1 = θs − θs* [rad]", ylabel="e2 = ωs − θ̇s* [rad/s]", title=title)
    ax.grid(True, alpha=0.3)


def second_half(r):
    hold = r["t_s"] >= 0.5 * r["t_s"][-1]
    return {k: v[hold] for k, v in r.data.items()}


def figures(out: Path) -> None:
    step, sine = model.load("step"), model.load("sinusoid")
    res = {(p.name, c): run(p, *BASELINES[label])[1] for p in (step, sine)
           for c, label in (("pid", STEP_RUNS[0]), ("cnftsmc", STEP_RUNS[2]))}
    fig, axs = plt.subplots(2, 2, figsize=(13, 9))
    phase_plane(axs[0, 0], res["step", "pid"], "Fig. 4 analogue: phase trajectory, PID")
    phase_plane(axs[0, 1], res["step", "cnftsmc"], "Fig. 5 analogue: phase trajectory, CNFTSMC")
    phase_plane(axs[1, 0], second_half(res["step", "pid"]), "PID, second half (zoom): the limit cycle")
    phase_plane(axs[1, 1], second_half(res["step", "cnftsmc"]), "CNFTSMC, second half (zoom): the limit cycle")
    fig.tight_layout()
    fig.savefig(out / "fig4-5_phase_step.png", dpi=100)
    for prof_name, figno in (("step", "6-7"), ("sinusoid", "8-11")):
        fig, axs = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
        r0 = res[prof_name, "pid"]
        axs[0].plot(r0["t_s"], r0["theta_s_ref_rad"], "k--", lw=1, label="θs*")
        for ctrl in ("pid", "cnftsmc"):
            r = res[prof_name, ctrl]
            axs[0].plot(r["t_s"], r["theta_s_rad"], lw=1, label=f"θs, {ctrl}")
            axs[1].plot(r["t_s"], r["theta_s_rad"] - r["theta_s_ref_rad"], lw=1, label=ctrl)
        axs[0].set(ylabel="flap angle [rad]", title=f"Figs. {figno} analogue: {prof_name}, tracking")
        axs[1].set(xlabel="t [s]", ylabel="tracking error [rad]", title="tracking error")
        for ax in axs:
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best")
        fig.tight_layout()
        fig.savefig(out / f"fig{figno}_{prof_name}.png", dpi=100)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for label, over in ABLATION[:1] + [ABLATION[1], ABLATION[3], ABLATION[11]]:
        r = run(step, "cnftsmc", over)[1]
        ax.plot(r["t_s"], r["theta_s_rad"], lw=1, label=label)
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="θs [rad]", title="CNFTSMC, 1 rad step: the design scheme and three ablations")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(out / "ablation_step.png", dpi=100)
    plt.close("all")


def encoder_phases() -> str:
    """The design scheme's settled step across encoder zero phases (a real encoder's zero is anywhere in a count)."""
    rng = np.random.default_rng(1)
    phases = [(0.5, 0.5)] + [tuple(rng.uniform(0.0, 1.0, 2)) for _ in range(PHASE_DRAWS - 1)]
    rows = []
    for label, over in ENCODER_SCHEMES:
        runs = [run(model.load("step"), "cnftsmc", {**over, "enc_motor_phase_counts": pm, "enc_flap_phase_counts": ps})[0]
                for pm, ps in phases]
        ss = np.array([r["steady_state_error_rad"] for r in runs])
        rise = np.array([np.nan if r["rise_time_s"] is None else r["rise_time_s"] for r in runs])
        over_pct = np.array([r["overshoot_pct"] for r in runs])
        rows.append((label, {"steady_state_error_min_rad": float(ss.min()), "steady_state_error_max_rad": float(ss.max()),
                             "runs_within_5_mrad": float(np.sum(np.abs(ss) < 5e-3)),
                             "rise_time_max_s": None if np.isnan(rise).any() else float(rise.max()),
                             "never_rose": float(np.isnan(rise).sum()), "overshoot_max_pct": float(over_pct.max())}))
    return table(rows, ["steady_state_error_min_rad", "steady_state_error_max_rad", "runs_within_5_mrad", "never_rose",
                        "rise_time_max_s", "overshoot_max_pct"])


def sensitivity() -> str:
    """How far small perturbations move the CNFTSMC's trajectory, and its settled metrics."""
    prof = model.load("step")
    base_params = SimParams()

    def outcome(params, dsp_params=None):
        sim = Simulation(params, "cnftsmc", scenario_for(prof), log_every=1, dsp_params=dsp_params)
        result = sim.run(prof.duration_s)
        row = metrics_for(prof, result).as_dict()
        row.update(limit_cycle(result))
        return row, result["theta_s_true_rad"]

    base, base_traj = outcome(base_params)
    cases = [
        ("float64 DSP parameters (not float32)", base_params, base_params),
        ("half the integration step", base_params.with_overrides({"substeps": 10.0}), None),
        ("k1 × (1 + 1e-7)", base_params.with_overrides({"smc_k1": 120.0 * (1 + 1e-7)}), None),
        ("current noise 0.02 A", base_params.with_overrides({"current_noise_a": 0.02}), None),
    ]
    rows = [("nominal", {**base, "max_trajectory_change_rad": 0.0})]
    for label, params, dsp in cases:
        row, traj = outcome(params, dsp)
        row["max_trajectory_change_rad"] = float(np.max(np.abs(traj - base_traj)))
        rows.append((label, row))
    return table(rows, ["max_trajectory_change_rad", "rise_time_s", "overshoot_pct", "steady_state_error_rad",
                        "cycle_amplitude_rad"])


def convergence() -> str:
    """Does the error keep shrinking (finite-time convergence) or stay at a residual set?"""
    rows = []
    for label in STEP_RUNS:
        ctrl, over = BASELINES[label]
        r = run(step_profile(1.0, 8.0), ctrl, over)[1]
        t, e = r["t_s"], r["theta_s_rad"] - 1.0
        row = {}
        for end in (1.0, 2.0, 4.0, 8.0):
            window = (t > end - TAIL_S) & (t <= end)
            row[f"max_abs_error_to_{end:g}s_rad"] = float(np.max(np.abs(e[window])))
        rows.append((label, row))
    return table(rows, [f"max_abs_error_to_{end:g}s_rad" for end in (1.0, 2.0, 4.0, 8.0)])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures")
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)
    figures(out)
    print("### Step, 1 rad (section 4.1)\n")
    print(compare(model.load("step"), STEP_RUNS, STEP_COLS + CYCLE_COLS + EFFORT_COLS))
    print("\n### Sinusoid, 1 rad at 2 Hz (section 4.2, beyond the voltage envelope)\n")
    print(compare(model.load("sinusoid"), SINE_RUNS, SINE_COLS + EFFORT_COLS))
    for amp in (0.1, 0.05):
        print(f"\n### Small step, {amp:g} rad (no saturation)\n")
        print(compare(step_profile(amp), STEP_RUNS, STEP_COLS + CYCLE_COLS + ["peak_iq_a", "chattering_a_per_s"]))
    for amp in (0.3, 0.1):
        print(f"\n### Sinusoid within the envelope, {amp:g} rad at 2 Hz\n")
        print(compare(sine_profile(amp), SINE_RUNS, SINE_COLS + ["tail_gap_crossings_per_s"] + EFFORT_COLS))
    print("\n### Ablation: the CNFTSMC's derivative scheme, 1 rad step, one change at a time\n")
    step = model.load("step")
    print(table([(label, run(step, "cnftsmc", over)[0]) for label, over in ABLATION],
                STEP_COLS + CYCLE_COLS + ["peak_iq_a", "voltage_saturated_frac"]))
    print("\n### The tracking differentiator's bandwidth (triple pole), 1 rad step\n")
    print(table([(f"{w:g} rad/s", run(step, "cnftsmc", {"smc_td_bandwidth_rad_s": w})[0]) for w in TD_BANDWIDTHS],
                STEP_COLS + CYCLE_COLS))
    print("\n### What the residual is made of, 1 rad step held for 3 s\n")
    held = step_profile(1.0, 3.0)
    print(table([(label, run(held, "cnftsmc", over)[0]) for label, over in RESIDUAL],
                ["steady_state_error_rad"] + CYCLE_COLS + ["chattering_a_per_s"]))
    print(f"\n### Encoder zero phases, 1 rad step, {PHASE_DRAWS} draws\n")
    print(encoder_phases())
    print("\n### Sensitivity of the CNFTSMC (design scheme), 1 rad step\n")
    print(sensitivity())
    print("\n### Convergence over time, 1 rad step held for 8 s (largest |e1| in the 0.5 s before each time)\n")
    print(convergence())
    import study11  # issue 11's claims, each controller against both PIDs (its other tables: scripts/study11.py)

    print("\n### The study that matters (issue 11): every claim on the eight cases, nominal plant\n")
    print(study11.nominal())


if __name__ == "__main__":
    main()
