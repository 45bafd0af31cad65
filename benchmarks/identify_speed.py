"""How long bench identify takes on a 10 s run of the identify profile, and what it recovers.

Records the identify profile once on the simulation backend with the simulated hardware set away from
the DSP's model (k_T -20 %, alpha 0.013 rad, J_s +15 %, B_s x2, current noise 0.02 A), then times the fit
of the default parameter set; prints the wall time, the simulations it took, and each estimate against
the truth, side by side with one re-simulation's cost.

    python benchmarks/identify_speed.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from click.testing import CliRunner

from bench.cli import cli
from bench.identify import identify
from bench.resim import setup, simulate
from bench.rundata import load_run
from sim_backend.params import SimParams

RIG = {"k_t_nm_per_rad": 128.0, "alpha_rad": 0.013, "j_flap_kgm2": 0.46, "b_flap_nms_per_rad": 0.24,
       "current_noise_a": 0.02}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    out = ap.parse_args().out or tempfile.mkdtemp()
    args = ["run", "identify", "--fast", "--output-dir", out, "--json"] + [f"--rig={k}={v}" for k, v in RIG.items()]
    result = CliRunner().invoke(cli, args)
    path = json.loads(result.output.strip().splitlines()[-1])["mcap"]
    run = load_run(path)
    s = setup(run)
    simulate(s)  # the kernel loaded once
    start = time.perf_counter()
    simulate(s)
    one = time.perf_counter() - start
    start = time.perf_counter()
    fit = identify([run])
    wall = time.perf_counter() - start
    print(f"log: {path}")
    print(f"one re-simulation of the 10 s run: {one:.3f} s; identify: {wall:.1f} s for {fit.evaluations} simulations"
          f" ({wall / max(fit.evaluations, 1):.3f} s each, {wall / one:.0f}x one re-simulation)")
    nominal = SimParams()
    print(f"{'parameter':22s} {'truth':>10s} {'estimate':>10s} {'error %':>8s} {'± 95 %':>9s}  status")
    for e in fit.estimates:
        truth = RIG.get(e.name, getattr(nominal, e.name))
        ci = "–" if e.ci95 is None else f"{e.ci95:.3g}"
        print(f"{e.name:22s} {truth:10.4g} {e.value:10.4g} {100 * (e.value - truth) / truth:8.2f} {ci:>9s}  {e.status}")


if __name__ == "__main__":
    main()
