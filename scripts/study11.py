"""Issue 11's study: does a controller deliver every claim of the paper on the simulated plant?

    python scripts/study11.py nominal              # the claims at nominal, each controller against both PIDs
    python scripts/study11.py phases [--draws N]   # the same over encoder zero phases drawn in [0, 1)
    python scripts/study11.py pareto               # BINV's chattering against its tracking error over two gains
    python scripts/study11.py mismatch             # BINV on the plant's ±20 % corners that its model is not told of
    python scripts/study11.py tune TABLE.parquet   # claims held by the trials of a `bench tune` table
    python scripts/study11.py mc TABLE.parquet     # pass rate per claim of a `bench sweep` Monte Carlo table
    python scripts/study11.py why TABLE.parquet    # which metric fails each claim, and the parameter that drives it

The eight cases are the profiles ``studies/profiles/claim_*.toml``: 1 rad and 0.1 rad steps, 0.3 rad and
0.1 rad sinusoids at 2 Hz, each with no load and against a 50 N·m/rad hinge spring, 2 s at 10 kHz. A claim
holds for a case when (comparisons with the PID on the same plant, the flap encoder's count as the
resolution of an angle):

- overshoot: below the PID's, or both within one count of the reference (a count is 0.0048 % of 1 rad);
- limit cycle: residual (half the peak-to-peak of the flap in the last 0.5 s) below 0.1 mrad and at most
  one gap crossing in the last 0.5 s;
- chattering: total variation of i_q* and the RMS of i_q above 500 Hz no worse than the PID's;
- tracking: RMS error and |phase lag| below both the PID's (velocity feed-forward) and the plain cascade's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.metrics import gap_crossings  # noqa: E402
from bench.simrun import run_profile  # noqa: E402
from profiles import model  # noqa: E402
from sim_backend.params import SimParams  # noqa: E402

RATE = 10000.0
TAIL_S = 0.5
CASES = [f"claim_{shape}_{load}" for load in ("none", "spring")
         for shape in ("step_1p0", "step_0p1", "sine_0p3", "sine_0p1")]
CLAIMS = ("overshoot", "limit_cycle", "chattering", "tracking")
FLAP_COUNT_RAD = 2.0 * math.pi / SimParams().enc_flap_counts
RESIDUAL_MAX_RAD = 1e-4
PID = ("pid", {})
PID_NO_FF = ("pid", {"pid_vel_ff": 0.0})
CANDIDATES = {
    "BINV (defaults)": ("binv", {}),
    "CNFTSMC, design scheme (paper's gains)": ("cnftsmc", {}),
    "CNFTSMC, design, blend": ("cnftsmc", {"smc_sigma1_accel": "blend"}),
}


def profile(case: str):
    return model.load(str(ROOT / "studies" / "profiles" / f"{case}.toml"))


def tail_crossings(result) -> int:
    """Gap crossings in the last TAIL_S, from the two encoders (as the metric gap_crossings_per_s counts them)."""
    t = result["t_s"]
    tail = t >= t[-1] - TAIL_S
    gap = result["theta_rad"][tail] - result.params.gear_ratio * result["theta_s_rad"][tail]
    return gap_crossings(gap, result.params.alpha_rad)


def measure(case: str, controller: str, overrides: dict) -> dict:
    out = run_profile(profile(case), SimParams().with_overrides(overrides), controller, RATE)
    row = out.metrics.as_dict()
    row["tail_gap_crossings"] = tail_crossings(out.result)
    return row


def _no_worse(x, ref, slack=0.0):
    return x is not None and ref is not None and x <= ref + slack


def case_claims(case: str, m: dict, pid: dict, pid_no_ff: dict) -> dict[str, bool | None]:
    """Each claim for one case: True, False, or None where it does not apply to the case."""
    out: dict[str, bool | None] = dict.fromkeys(CLAIMS)
    if "step" in case:
        amp = profile(case).reference.params["amplitude_rad"]
        count_pct = 100.0 * FLAP_COUNT_RAD / amp
        ov, ov_pid = m["overshoot_pct"], pid["overshoot_pct"]
        out["overshoot"] = ov is not None and (ov < ov_pid or max(ov, ov_pid) <= count_pct)
        out["limit_cycle"] = m["limit_cycle_rad"] < RESIDUAL_MAX_RAD and m["tail_gap_crossings"] <= 1
    else:
        out["tracking"] = all(m["rms_error_rad"] < b["rms_error_rad"]
                              and abs(m["phase_lag_deg"]) < abs(b["phase_lag_deg"]) for b in (pid, pid_no_ff))
    out["chattering"] = (_no_worse(m["chattering_a_per_s"], pid["chattering_a_per_s"])
                         and _no_worse(m["hf_current_rms_a"], pid["hf_current_rms_a"]))
    return out


def summarise(per_case: dict[str, dict]) -> dict[str, bool]:
    """A claim holds when it holds on every case where it applies."""
    return {c: all(v[c] for v in per_case.values() if v[c] is not None) for c in CLAIMS}


def evaluate(controller: str, overrides: dict, shared: dict | None = None) -> tuple[dict, dict]:
    """(per-case metrics, per-case claims) of one controller; ``shared`` overrides apply to the PIDs too."""
    shared = shared or {}
    rows, claims = {}, {}
    for case in CASES:
        m = measure(case, controller, {**shared, **overrides})
        pid = measure(case, PID[0], {**shared, **PID[1]})
        no_ff = measure(case, PID_NO_FF[0], {**shared, **PID_NO_FF[1]})
        rows[case] = {"m": m, "pid": pid, "pid_no_ff": no_ff}
        claims[case] = case_claims(case, m, pid, no_ff)
    return rows, claims


def fmt(v):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    return f"{v:.4g}"


COLS = ("overshoot_pct", "limit_cycle_rad", "tail_gap_crossings", "chattering_a_per_s", "hf_current_rms_a",
        "rms_error_rad", "phase_lag_deg")


def nominal() -> str:
    lines = []
    baseline_rows = None
    for label, (ctrl, over) in CANDIDATES.items():
        rows, claims = evaluate(ctrl, over)
        baseline_rows = baseline_rows or rows
        lines.append(f"{label}: " + ", ".join(f"{c} {fmt(v)}" for c, v in summarise(claims).items()))
        lines.append("")
        lines.append("| case | run | " + " | ".join(COLS) + " | claims held |")
        lines.append("|---" * (len(COLS) + 3) + "|")
        for case in CASES:
            held = ", ".join(c for c, v in claims[case].items() if v) or "–"
            failed = ", ".join(c for c, v in claims[case].items() if v is False)
            for who, key in ((label, "m"), ("PID", "pid"), ("PID, plain", "pid_no_ff")):
                if key != "m" and label != next(iter(CANDIDATES)):
                    continue  # the baselines once, under the first candidate
                m = rows[case][key]
                tail = f"{held}{'; fails ' + failed if failed else ''}" if key == "m" else ""
                lines.append(f"| {case} | {who} | " + " | ".join(fmt(m[c]) for c in COLS) + f" | {tail} |")
        lines.append("")
    return "\n".join(lines)


def phases(draws: int, seed: int = 11) -> str:
    """Every claim over encoder zero phases drawn uniform in [0, 1) (the same draws for every controller)."""
    rng = np.random.default_rng(seed)
    draw = [{"enc_flap_phase_counts": float(a), "enc_motor_phase_counts": float(b)} for a, b in rng.random((draws, 2))]
    lines = ["| controller | " + " | ".join(CLAIMS) + " |", "|---" * (len(CLAIMS) + 1) + "|"]
    for label, (ctrl, over) in CANDIDATES.items():
        held = dict.fromkeys(CLAIMS, 0)
        for shared in draw:
            for c, v in summarise(evaluate(ctrl, over, shared)[1]).items():
                held[c] += v
        lines.append(f"| {label} | " + " | ".join(f"{held[c]}/{draws}" for c in CLAIMS) + " |")
    return "\n".join(lines)


MISMATCH = ("k_t_nm_per_rad", "alpha_rad", "j_flap_kgm2", "j_motor_kgm2")


def measure_mismatched(case: str, controller: str, plant: dict) -> dict:
    """One case on a plant that differs from the model the DSP holds (which stays nominal)."""
    from bench.simrun import log_every_for, metrics_for, scenario_for
    from sim_backend.engine import Simulation

    prof = profile(case)
    hardware = SimParams().with_overrides(plant)
    sim = Simulation(hardware, controller, scenario_for(prof), log_every=log_every_for(hardware, RATE),
                     dsp_params=SimParams().dsp_view())
    result = sim.run(prof.duration_s)
    row = metrics_for(prof, result).as_dict()
    row["tail_gap_crossings"] = tail_crossings(result)
    return row


def mismatch(pct: float = 20.0) -> str:
    """Every claim on the 16 corners of k_T, alpha, J_s, J within ±pct % that the DSP is not told of."""
    import itertools

    lines = ["| k_T | alpha | J_s | J | " + " | ".join(CLAIMS) + " |", "|---" * (len(CLAIMS) + 4) + "|"]
    held = dict.fromkeys(CLAIMS, 0)
    corners = list(itertools.product((-pct, pct), repeat=len(MISMATCH)))
    nominal_no_ff = {case: measure(case, *PID_NO_FF) for case in CASES}
    for signs in corners:
        plant = {name: getattr(SimParams(), name) * (1 + s / 100) for name, s in zip(MISMATCH, signs)}
        claims = {case: case_claims(case, measure_mismatched(case, "binv", plant),
                                    measure_mismatched(case, "pid", plant), nominal_no_ff[case]) for case in CASES}
        summary = summarise(claims)
        for c in CLAIMS:
            held[c] += summary[c]
        lines.append("| " + " | ".join(f"{s:+g} %" for s in signs) + " | "
                     + " | ".join(fmt(summary[c]) for c in CLAIMS) + " |")
    lines.append("| **held** | | | | " + " | ".join(f"**{held[c]}/{len(corners)}**" for c in CLAIMS) + " |")
    return "\n".join(lines)


PARETO_GRID = {"binv_motor_bandwidth_rad_s": (60.0, 80.0, 100.0, 130.0, 160.0, 200.0),
               "binv_observer_bandwidth_rad_s": (45.0, 60.0, 90.0, 130.0, 200.0)}


def pareto() -> str:
    """Where the claims conflict: the worst ratio to the PID of chattering and of tracking error over a grid.

    A stiffer motor loop rejects the spring load's torque better (less tracking error) but passes more of
    the encoders' quantisation into i_q* (more chattering); the observer's bandwidth trades its lag against
    its noise. The front is the grid points no other point beats on both ratios.
    """
    import itertools

    points = []
    for wm, wo in itertools.product(*PARETO_GRID.values()):
        rows, claims = evaluate("binv", {"binv_motor_bandwidth_rad_s": wm, "binv_observer_bandwidth_rad_s": wo})
        chat = max(max(r["m"]["chattering_a_per_s"] / r["pid"]["chattering_a_per_s"],
                       r["m"]["hf_current_rms_a"] / r["pid"]["hf_current_rms_a"]) for r in rows.values())
        rms = max(r["m"]["rms_error_rad"] / r["pid"]["rms_error_rad"] for c, r in rows.items() if "sine" in c)
        residual = max(r["m"]["limit_cycle_rad"] for c, r in rows.items() if "step" in c)
        points.append((chat, rms, residual, wm, wo, summarise(claims)))
    front = [p for p in points if not any(q[0] <= p[0] and q[1] <= p[1] and q[:2] != p[:2] for q in points)]
    lines = ["| motor loop, rad/s | observer, rad/s | chattering / PID's (worst case) | RMS error / PID's (worst case)"
             " | largest residual, mrad | claims held | on the front |", "|---" * 7 + "|"]
    for chat, rms, residual, wm, wo, held in sorted(points, key=lambda p: (p[3], p[4])):
        names = ", ".join(c for c, v in held.items() if v) or "–"
        on = "**yes**" if any(f[3:5] == (wm, wo) for f in front) else ""
        lines.append(f"| {wm:g} | {wo:g} | {chat:.2f} | {rms:.2f} | {1e3 * residual:.3f} | {names} | {on} |")
    return "\n".join(lines)


def _table_rows(frame, extra: dict | None = None) -> dict:
    """Rows of a sweep or tune table as metric dicts, with the tail's gap crossings counted where they matter.

    The table holds gap_crossings_per_s over the whole run, not the last 0.5 s: a run with at most one
    crossing in all has at most one in its tail. A step with more in all (a 1 rad step crosses the gap
    once to brake and may cross it again on its way) is run again from the row's parameters, with this
    code, to count its tail's crossings: judged on the whole run's count, 40 of the 1 000 draws of the
    first Monte Carlo failed the limit-cycle claim with none in the tail and the residual within 0.1 mrad.
    ``extra``: parameters the table's rows do not name, as they were when it was written (a table from before a
    parameter existed: binv_observer_readout_rad_s = 0 for the first Monte Carlo).
    """
    out = []
    for rec in frame.to_dict("records"):
        m = {k[len("metric."):]: (None if v != v else v) for k, v in rec.items() if k.startswith("metric.")}
        m["tail_gap_crossings"] = round(m["gap_crossings_per_s"] * rec["sim_time_s"])
        if m["tail_gap_crossings"] > 1 and "step" in rec["profile"] and rec["profile"] in CASES:
            point = {**(extra or {}),
                     **{k[len("param."):]: v for k, v in rec.items() if k.startswith("param.") and v == v}}
            m["tail_gap_crossings"] = measure(rec["profile"], rec["controller"], point)["tail_gap_crossings"]
        out.append((rec, m))
    return out


def table_pass_rates(path: str, extra: dict | None = None) -> str:
    """Pass rate per claim of a `bench sweep` table of BINV and the PID on the same draws (studies/binv_mc.toml)."""
    import pandas as pd

    frame = pd.read_parquet(path)
    nominal_no_ff = {case: measure(case, *PID_NO_FF) for case in CASES}
    by_sample: dict = {}
    for rec, m in _table_rows(frame, extra):
        by_sample.setdefault(rec["sample"], {}).setdefault(rec["profile"], {})[rec["controller"]] = m
    held = dict.fromkeys(CLAIMS, 0)
    per_case = {case: dict.fromkeys(CLAIMS, 0) for case in CASES}
    every = 0
    by_sample = {k: v for k, v in by_sample.items()  # an interrupted table: only the draws run on every case
                 if all(len(v.get(case, {})) == 2 for case in CASES)}
    for sample, cases in by_sample.items():
        claims = {case: case_claims(case, cases[case]["binv"], cases[case]["pid"], nominal_no_ff[case])
                  for case in CASES}
        summary = summarise(claims)
        every += all(summary.values())
        for c in CLAIMS:
            held[c] += summary[c]
            for case in CASES:
                per_case[case][c] += bool(claims[case][c])
    n = len(by_sample)
    lines = [f"{n} draws ({len(frame)} runs); every claim at once: {every}/{n} ({100 * every / n:.1f} %)", "",
             "| case | " + " | ".join(CLAIMS) + " |", "|---" * (len(CLAIMS) + 1) + "|"]
    for case in CASES:
        lines.append(f"| {case} | " + " | ".join(
            f"{100 * per_case[case][c] / n:.1f} %" if claims[case][c] is not None else "–" for c in CLAIMS) + " |")
    lines.append("| **all cases** | " + " | ".join(f"**{100 * held[c] / n:.1f} %**" for c in CLAIMS) + " |")
    return "\n".join(lines)


# Per claim, what a failing case fails (the sub-metrics of case_claims), and the ratio whose sensitivity is asked
WHY = {
    "limit_cycle": lambda m, pid: {"residual >= 0.1 mrad": m["limit_cycle_rad"] >= RESIDUAL_MAX_RAD,
                                   "tail gap crossings > 1": m["tail_gap_crossings"] > 1},
    "chattering": lambda m, pid: {"i_q* variation": not _no_worse(m["chattering_a_per_s"], pid["chattering_a_per_s"]),
                                  "current above 500 Hz": not _no_worse(m["hf_current_rms_a"], pid["hf_current_rms_a"])},
    "tracking": lambda m, pid: {"RMS error": m["rms_error_rad"] >= pid["rms_error_rad"],
                                "|phase lag|": abs(m["phase_lag_deg"]) >= abs(pid["phase_lag_deg"])},
    "overshoot": lambda m, pid: {"overshoot": True},
}
RATIO = {"limit_cycle": lambda m, pid: m["limit_cycle_rad"] / RESIDUAL_MAX_RAD,
         "chattering": lambda m, pid: m["chattering_a_per_s"] / pid["chattering_a_per_s"],
         "tracking": lambda m, pid: m["rms_error_rad"] / pid["rms_error_rad"],
         "overshoot": lambda m, pid: (m["overshoot_pct"] or 0.0) / max(pid["overshoot_pct"] or 0.0, 1e-9)}


def why(path: str, worst: int = 2, extra: dict | None = None) -> str:
    """Which claim fails where, on what, driven by which drawn parameter (rank correlation), and the worst draws
    as `bench sim` lines (a Monte Carlo table of BINV and the PID on the same draws, studies/binv_mc.toml)."""
    import pandas as pd

    from bench.study.report import spearman

    frame = pd.read_parquet(path)
    nominal_no_ff = {case: measure(case, *PID_NO_FF) for case in CASES}
    by: dict = {}
    for rec, m in _table_rows(frame, extra):
        by.setdefault((rec["sample"], rec["profile"]), {})[rec["controller"]] = (rec, m)
    params = [c for c in frame.columns if c.startswith("param.")]
    lines = []
    for case in CASES:
        pts = [v for (smp, c), v in sorted(by.items()) if c == case and len(v) == 2]
        for claim in CLAIMS:
            judged = [(v, case_claims(case, v["binv"][1], v["pid"][1], nominal_no_ff[case])[claim]) for v in pts]
            if not judged or judged[0][1] is None:
                continue
            failed = [v for v, ok in judged if not ok]
            if not failed:
                continue
            parts: dict[str, int] = {}
            for v in failed:
                for what, bad in WHY[claim](v["binv"][1], v["pid"][1]).items():
                    parts[what] = parts.get(what, 0) + bool(bad)
            ratio = np.array([RATIO[claim](v["binv"][1], v["pid"][1]) for v, _ in judged], dtype=float)
            sens = {p[len("param."):]: spearman(np.array([v["binv"][0][p] for v, _ in judged], dtype=float), ratio)
                    for p in params}
            top = sorted(((abs(r), n, r) for n, r in sens.items() if r is not None), reverse=True)[:3]
            lines.append(f"{case}, {claim}: fails on {len(failed)}/{len(judged)} ("
                         + ", ".join(f"{w} {n}" for w, n in parts.items()) + "); ratio's rank correlation with "
                         + ", ".join(f"{n} {r:+.2f}" for _, n, r in top))
            for v in sorted(failed, key=lambda v: -RATIO[claim](v["binv"][1], v["pid"][1]))[:worst]:
                rec = v["binv"][0]
                sets = " ".join(f"--set {p[len('param.'):]}={rec[p]!r}" for p in params if rec[p] == rec[p])
                lines.append(f"    ratio {RATIO[claim](v['binv'][1], v['pid'][1]):.3g}: python -m bench sim"
                             f" studies/profiles/{case}.toml --controller binv --sample-rate-hz {RATE:g} {sets}")
    return "\n".join(lines)


def tune_table(path: str) -> str:
    """How many trials of a `bench tune` table (studies/tune_cnftsmc_claims.toml) hold each claim, against its baselines."""
    import pandas as pd

    frame = pd.read_parquet(path)
    base: dict = {}
    trials: dict = {}
    for rec, m in _table_rows(frame):
        if isinstance(rec.get("baseline"), str):
            base.setdefault(rec["baseline"], {})[rec["profile"]] = m
        else:
            trials.setdefault(rec["trial"], {})[rec["profile"]] = m
    held = dict.fromkeys(CLAIMS, 0)
    best = (-1, None, None)
    for trial, cases in trials.items():
        summary = summarise({case: case_claims(case, cases[case], base["pid"][case], base["pid_no_ff"][case])
                             for case in CASES if case in cases})
        for c in CLAIMS:
            held[c] += summary[c]
        if sum(summary.values()) > best[0]:
            best = (sum(summary.values()), trial, summary)
    n = len(trials)
    return (f"{n} trials; held by how many: " + ", ".join(f"{c} {held[c]}" for c in CLAIMS)
            + f"; the most claims at once: {best[0]} of {len(CLAIMS)} (trial {best[1]}: "
            + ", ".join(f"{c} {fmt(v)}" for c, v in best[2].items()) + ")")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["nominal", "phases", "pareto", "mismatch", "mc", "why", "tune"])
    ap.add_argument("table", nargs="?", help="the Parquet table (mc, tune)")
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="NAME=VALUE",
                    help="mc: a parameter the table's rows do not name, for the steps run again (see _table_rows)")
    args = ap.parse_args()
    if args.what in ("mc", "why", "tune") and not args.table:
        ap.error(f"{args.what} needs the table: python scripts/study11.py {args.what} TABLE.parquet")
    run = {"nominal": nominal, "phases": lambda: phases(args.draws), "pareto": pareto, "mismatch": mismatch, "mc": lambda: table_pass_rates(args.table, dict(a.split("=", 1) for a in args.extra)),
           "why": lambda: why(args.table, extra=dict(a.split("=", 1) for a in args.extra)),
           "tune": lambda: tune_table(args.table)}
    print(run[args.what]())


if __name__ == "__main__":
    main()
