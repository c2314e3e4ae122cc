"""Speed of the loaded subsegment solves (paper Sec. 5, Table 5 case).

Prints medians (ms) over --repeat runs, for one subsegment (Table 1, mode 2,
alpha = 30 deg, delta = 15 deg, f_e = (0, -0.5) N):
  * deflection from the unloaded solution (lengths held, alpha and delta free),
  * deflection warm-started from the previous load in a sweep (online use),
  * deflection from a cold start (circular-model angles, homotopy in the lengths),
  * restoration: orientation, position (paper's variant, shooting on alpha), position-exact,
  * the cost of one evaluation of the 16 rows with and without their Jacobian.
  * segments of n = 2 and 10 subsegments (f_e = (0, -0.2) N in the base frame).
Budget: deflection or restoration of one subsegment <= 5 ms; n = 10: <= 20 ms.

Run:  python bench/bench_loads.py [--repeat N]
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from timing import median_ms

import cbr
from cbr.model.params import SubsegmentGeometry
from cbr.model.subsegment import solve_subsegment
from cbr.statics import _rows, loads

BUDGET_MS = 5.0
BUDGET_N10_MS = 20.0




def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    g = SubsegmentGeometry()
    res = cbr.mode2(g)
    s0 = solve_subsegment(math.radians(30), math.radians(15), g, res)
    w = loads.PlanarWrench((0.0, -0.5))
    L = s0.length_m[:3]
    d = loads.deflect(L, w, g, start=s0)
    w2 = loads.PlanarWrench((0.0, -0.51))
    u = _rows.u_from_unloaded(s0)
    turn = tuple(bool(v) for v in s0.turning)
    rows = [
        ("evaluate rows + Jacobian", lambda: _rows.evaluate(u, g, turn, w, True), None),
        ("evaluate rows only", lambda: _rows.evaluate(u, g, turn, w, False), None),
        ("deflect from unloaded", lambda: loads.deflect(L, w, g, start=s0), BUDGET_MS),
        ("deflect, warm (load +2 %)", lambda: loads.deflect(L, w2, g, start=d), BUDGET_MS),
        ("deflect, cold start", lambda: loads.deflect(L, w, g), None),
    ]
    for t in loads.TARGETS:
        rows.append((f"restore {t}", lambda t=t: loads.restore(s0.alpha_rad, s0.delta_rad, w, g, res, t, unloaded=s0),
                     BUDGET_MS))
    from cbr.model.segment import SegmentGeometry, solve_segment
    from cbr.statics import segment_loads as LS

    for n in (2, 10):
        G = SegmentGeometry.uniform(n, 30e-3 / n)
        S = solve_segment(math.radians(30 / n), math.radians(15), G, res)
        wn = loads.PlanarWrench((0.0, -0.2))
        budget = BUDGET_N10_MS if n == 10 else None
        rows.append((f"n = {n}: deflect", lambda G=G, S=S, wn=wn: LS.deflect_segment(
            S.backbone_lengths_m[:3], wn, G, S, "base"), budget))
        rows.append((f"n = {n}: restore orientation", lambda S=S, wn=wn: LS.restore_segment(
            S, wn, "orientation", res, "base"), budget))
    print(f"{'case':<30}{'median ms':>12}{'budget':>10}{'ratio':>8}")
    for name, fun, budget in rows:
        rep = max(3, args.repeat // 5) if ("cold" in name or "n = " in name) else args.repeat
        ms = median_ms(fun, rep)
        b = f"{budget:.0f}" if budget else "-"
        ratio = f"{ms / budget:.2f}" if budget else "-"
        print(f"{name:<30}{ms:>12.2f}{b:>10}{ratio:>8}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
