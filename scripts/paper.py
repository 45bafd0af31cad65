"""Reproduce the paper's two experiments with both controllers: figures like Figs. 4-11 and metric tables.

    python scripts/paper.py [--out docs/figures]

Writes PNGs to --out and prints the markdown tables quoted in docs/PAPER.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.simrun import run_profile  # noqa: E402
from profiles import model  # noqa: E402
from sim_backend.params import SimParams  # noqa: E402

RATE = 10000.0  # every current-loop period: the paper's figures and tables at the DSP's own rate
STEP_COLS = ["rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_rad", "limit_cycle_rad"]
SINE_COLS = ["rms_error_rad", "max_error_rad", "gain", "phase_lag_deg"]
BOTH_COLS = ["peak_iq_a", "voltage_saturated_frac", "current_saturated_frac", "chattering_a_per_s",
             "hf_current_rms_a", "gap_crossings_per_s"]

VARIANTS = [  # (label, overrides) for the CNFTSMC derivative-scheme study
    ("model, paper theta*", {}),
    ("model, inverse theta*", {"smc_virtual_control": "inverse"}),
    ("command_filter", {"smc_derivatives": "command_filter"}),
    ("difference", {"smc_derivatives": "difference"}),
    ("model, measured i_q in sigma2-dot", {"smc_motor_accel_measured": 1.0}),
    ("model, no anti-windup (as printed)", {"smc_sw1_limit_rad_s2": 0.0, "smc_sw2_limit_rad_s2": 0.0}),
    ("model, 50 kHz loops, no backlash", {"alpha_rad": 0.0, "current_loop_hz": 50000.0, "position_loop_hz": 50000.0,
                                          "substeps": 2.0, "cur_kp_v_per_a": 220.0, "cur_ki_v_per_as": 54350.0}),
]


def fmt(v):
    return "–" if v is None else f"{v:.4g}"


def table(rows, cols):
    lines = ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for label, m in rows:
        lines.append(f"| {label} | " + " | ".join(fmt(m[c]) for c in cols) + " |")
    return "\n".join(lines)


def phase_plane(ax, r, title):
    e = r["theta_s_rad"] - r["theta_s_ref_rad"]
    de = r["omega_s_rad_s"] - r["theta_s_ref_rate_rad_s"]
    ax.plot(e, de, lw=0.6)
    ax.set(xlabel="e1 = θs − θs* [rad]", ylabel="e2 = ωs − θ̇s* [rad/s]", title=title)
    ax.grid(True, alpha=0.3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures")
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for prof_name in ("step", "sinusoid"):
        prof = model.load(prof_name)
        for ctrl in ("pid", "cnftsmc"):
            runs[prof_name, ctrl] = run_profile(prof, SimParams(), ctrl, RATE)

    # Figs. 4-5: phase trajectories of the step; Fig. 6-7: tracking and tracking error
    fig, axs = plt.subplots(1, 3, figsize=(16, 4.5))
    phase_plane(axs[0], runs["step", "pid"].result, "Fig. 4 analogue: phase trajectory, PID")
    r = runs["step", "pid"].result
    hold = r["t_s"] >= 0.5 * r["t_s"][-1]
    phase_plane(axs[1], {k: v[hold] for k, v in r.data.items()}, "PID, second half of the run (zoom): limit cycle")
    phase_plane(axs[2], runs["step", "cnftsmc"].result, "Fig. 5 analogue: phase trajectory, CNFTSMC")
    fig.tight_layout()
    fig.savefig(out / "fig4-5_phase_step.png", dpi=110)
    for prof_name, figno in (("step", "6-7"), ("sinusoid", "8-11")):
        fig, axs = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
        r0 = runs[prof_name, "pid"].result
        axs[0].plot(r0["t_s"], r0["theta_s_ref_rad"], "k--", lw=1, label="θs*")
        for ctrl in ("pid", "cnftsmc"):
            r = runs[prof_name, ctrl].result
            axs[0].plot(r["t_s"], r["theta_s_rad"], lw=1, label=f"θs, {ctrl}")
            axs[1].plot(r["t_s"], r["theta_s_rad"] - r["theta_s_ref_rad"], lw=1, label=ctrl)
        axs[0].set(ylabel="flap angle [rad]", title=f"Figs. {figno} analogue: {prof_name}, tracking")
        axs[1].set(xlabel="t [s]", ylabel="tracking error [rad]", title="tracking error")
        for ax in axs:
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best")
        fig.tight_layout()
        fig.savefig(out / f"fig{figno}_{prof_name}.png", dpi=110)
    plt.close("all")

    print("### Step (section 4.1)\n")
    print(table([(c, runs["step", c].metrics.as_dict()) for c in ("pid", "cnftsmc")], STEP_COLS + BOTH_COLS))
    print("\n### Sinusoid (section 4.2)\n")
    print(table([(c, runs["sinusoid", c].metrics.as_dict()) for c in ("pid", "cnftsmc")], SINE_COLS + BOTH_COLS))
    print("\n### CNFTSMC variants, step\n")
    rows = []
    for label, over in VARIANTS:
        rows.append((label, run_profile(model.load("step"), SimParams().with_overrides(over), "cnftsmc", RATE).metrics.as_dict()))
    print(table(rows, STEP_COLS + ["peak_iq_a", "voltage_saturated_frac"]))
    print("\n### Small step, 0.05 rad (no saturation), both controllers\n")
    small = model.from_dict({"name": "small", "duration_s": 2.0, "reference": {"kind": "step", "amplitude_rad": 0.05}})
    print(table([(c, run_profile(small, SimParams(), c, RATE).metrics.as_dict()) for c in ("pid", "cnftsmc")],
                STEP_COLS + ["voltage_saturated_frac"]))
    print("\n### Sinusoid within the envelope, 0.3 rad at 2 Hz\n")
    feasible = model.from_dict({"name": "feasible", "duration_s": 2.0,
                                "reference": {"kind": "sinusoid", "amplitude_rad": 0.3, "frequency_hz": 2.0}})
    print(table([(c, run_profile(feasible, SimParams(), c, RATE).metrics.as_dict()) for c in ("pid", "cnftsmc")],
                SINE_COLS + ["voltage_saturated_frac", "current_saturated_frac"]))


if __name__ == "__main__":
    main()
