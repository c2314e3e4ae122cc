"""Speed of the exact subsegment solve (cbr.model.subsegment.solve_subsegment).

Prints medians (ms) and ratios:
  * cold solve from the circular-model guess (Table 1, modes 1 and 2),
  * warm-started solves along a sweep of alpha in 0.1 deg steps,
  * scipy SLSQP on the same reduced problem with finite-difference Jacobians
    and with our analytic Jacobians, from the same guess (measured in this run),
  * the paper's reported 95-120 ms (MATLAB SQP, 2.4 GHz laptop),
  * start-up of `cbr solve --json`.

Run:  python bench/bench_subsegment.py [--repeat N]
"""

from __future__ import annotations

import argparse
import math
import shutil
import statistics
import subprocess
import sys
import time

import numpy as np
from scipy.optimize import minimize
from timing import median_ms

from cbr import mode1, mode2
from cbr.model._constraints import scales
from cbr.model.params import SubsegmentGeometry
from cbr.model.subsegment import _objective, circular_guess, reduced_constraints, solve_subsegment

DEG = math.pi / 180.0




def slsqp(alpha, delta, geom, res, analytic: bool):
    sF, sM = scales(geom)
    xs = np.array([sF] * 4 + [sM] * 4)
    y0 = circular_guess(alpha, delta, geom, res) / xs
    gs = max(1.0, float(np.abs(res.W).max()) * (sF + 5.0) ** 2)

    def f(y):
        return _objective(y[:4] * sF, res)[0] / gs

    def fgrad(y):
        g = np.zeros(8)
        g[:4] = _objective(y[:4] * sF, res)[1] * sF / gs
        return g

    def c(y):
        return reduced_constraints(y * xs, alpha, delta, geom, deriv=False)[0]

    def cjac(y):
        return reduced_constraints(y * xs, alpha, delta, geom)[1] * xs

    cons = {"type": "eq", "fun": c}
    if analytic:
        cons["jac"] = cjac
    out = minimize(f, y0, jac=fgrad if analytic else None, constraints=[cons], method="SLSQP",
                   options={"ftol": 1e-14, "maxiter": 200})
    return out.x * xs, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args(argv)
    g = SubsegmentGeometry()
    a, d = 30 * DEG, 15 * DEG
    print("exact subsegment solve, Table 1 geometry, alpha = 30 deg, delta = 15 deg")
    print(f"{'case':<52}{'median ms':>10}")
    rows = {}
    for name, res in (("mode 1", mode1()), ("mode 2", mode2(g))):
        sol = solve_subsegment(a, d, g, res)
        rows[f"cold {name}"] = median_ms(lambda: solve_subsegment(a, d, g, res), args.repeat)
        # warm sweep 0.1 deg steps from 20 to 40 deg
        sweep = np.arange(20.0, 40.0, 0.1) * DEG
        prev = solve_subsegment(sweep[0] - 0.1 * DEG, d, g, res)
        per = []
        for al in sweep:
            t0 = time.perf_counter()
            prev = solve_subsegment(al, d, g, res, warm_start=prev)
            per.append(time.perf_counter() - t0)
        rows[f"warm {name} (0.1 deg sweep, 20-40 deg)"] = 1e3 * statistics.median(per)
        rep = max(5, args.repeat // 20)
        x_fd, out = slsqp(a, d, g, res, analytic=False)
        rows[f"scipy SLSQP, finite-difference Jacobians, {name}"] = median_ms(lambda: slsqp(a, d, g, res, False), rep)
        rows[f"scipy SLSQP, analytic Jacobians, {name}"] = median_ms(lambda: slsqp(a, d, g, res, True), rep)
        err = np.abs(x_fd[:4] - sol.force_signed_n).max()
        rows[f"  (SLSQP-FD force error vs ours, N: {err:.1e}, success={out.success})"] = float("nan")
    for k, v in rows.items():
        print(f"{k:<52}{v:>10.3f}" if math.isfinite(v) else k)
    print()
    for name in ("mode 1", "mode 2"):
        cold = rows[f"cold {name}"]
        fd = rows[f"scipy SLSQP, finite-difference Jacobians, {name}"]
        print(f"{name}: SLSQP-FD / ours cold = {fd / cold:.1f}x; paper 95-120 ms / ours cold = "
              f"{95 / cold:.0f}-{120 / cold:.0f}x")
    exe = shutil.which("cbr")
    if exe:
        t = []
        for _ in range(5):
            t0 = time.perf_counter()
            subprocess.run([exe, "solve", "--json"], capture_output=True, check=True)
            t.append(time.perf_counter() - t0)
        print(f"`cbr solve --json` wall time, median of 5: {1e3 * statistics.median(t):.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
