"""Rerun BINV on chosen draws of a Monte Carlo table with changed parameters, judged as `study11.py mc` judges.

    python scripts/study11_rerun.py TABLE.parquet --failing tracking [--cases CASE,...] [--set NAME=VALUE ...]
    python scripts/study11_rerun.py TABLE.parquet --ids studies/binv_round2/random40.txt --set binv_flap_kp=0.8
    python scripts/study11_rerun.py TABLE.parquet --first 200 --plant gear_damping_nms_per_rad=0.05

How issue 11's second round measured each candidate before a whole Monte Carlo (docs/PAPER.md): on the draws
that failed a claim and on draws that held it. ``--set`` changes BINV only, so the PID's rows of the table are
reused (its code and gains are the table's); ``--plant`` changes the simulated hardware for both controllers,
and the PID is run again. Prints the claims held over the chosen draws and cases.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import study11 as S


def _measure(job):
    case, controller, point = job
    return S.measure(case, controller, point)


def _assignments(items):
    return dict(item.split("=", 1) for item in items)


def _failing(rows, claim, cases, no_ff):
    """The draws of the table that fail ``claim`` on any of ``cases``, as study11's judging reads the table."""
    by: dict = {}
    for rec, m in rows:
        by.setdefault(rec["sample"], {}).setdefault(rec["profile"], {})[rec["controller"]] = m
    return sorted(s for s, c in by.items() if any(
        case in c and len(c[case]) == 2
        and S.case_claims(case, c[case]["binv"], c[case]["pid"], no_ff[case])[claim] is False for case in cases))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    pick = ap.add_mutually_exclusive_group(required=True)
    pick.add_argument("--failing", choices=S.CLAIMS, help="the draws that fail this claim on the chosen cases")
    pick.add_argument("--ids", help="a file of sample numbers, whitespace-separated")
    pick.add_argument("--first", type=int, help="samples 0 .. N-1")
    ap.add_argument("--cases", default=",".join(S.CASES), help="comma-separated claim cases (default: all eight)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE", help="BINV only")
    ap.add_argument("--plant", action="append", default=[], metavar="NAME=VALUE", help="both controllers")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    import pandas as pd

    cases = a.cases.split(",")
    unknown = [c for c in cases if c not in S.CASES]
    if unknown:
        ap.error(f"unknown case {unknown[0]!r}; the cases: {', '.join(S.CASES)}")
    rows = [(rec, m) for rec, m in S._table_rows(pd.read_parquet(a.table)) if rec["profile"] in cases]
    no_ff = {case: S.measure(case, *S.PID_NO_FF) for case in cases}
    if a.failing:
        ids = _failing(rows, a.failing, cases, no_ff)
    elif a.ids:
        ids = sorted(int(x) for x in Path(a.ids).read_text().split())
    else:
        ids = list(range(a.first))
    binv_set, plant = _assignments(a.sets), _assignments(a.plant)
    jobs, keys, pid = [], [], {}
    for rec, m in rows:
        if rec["sample"] not in ids:
            continue
        point = {k[len("param."):]: v for k, v in rec.items() if k.startswith("param.") and pd.notna(v)}
        key = (rec["sample"], rec["profile"])
        if rec["controller"] == "pid" and not plant:
            pid[key] = m
            continue
        extra = {**binv_set, **plant} if rec["controller"] == "binv" else plant
        jobs.append((rec["profile"], rec["controller"], {**point, **extra}))
        keys.append((*key, rec["controller"]))
    with ProcessPoolExecutor(a.workers) as pool:
        results = list(pool.map(_measure, jobs, chunksize=4))
    binv = {}
    for (sample, case, controller), m in zip(keys, results):
        (binv if controller == "binv" else pid)[(sample, case)] = m
    held, every = dict.fromkeys(S.CLAIMS, 0), 0
    for s in ids:
        summary = S.summarise({case: S.case_claims(case, binv[(s, case)], pid[(s, case)], no_ff[case]) for case in cases})
        every += all(summary.values())
        for c in S.CLAIMS:
            held[c] += summary[c]
    n = len(ids)
    print(f"{n} draws, {len(cases)} cases: every claim at once {every}/{n}; held: "
          + ", ".join(f"{c} {held[c]}" for c in S.CLAIMS))


if __name__ == "__main__":
    main()
