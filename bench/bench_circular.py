"""Benchmark of the circular model: prints medians and ratios to the targets.

    python bench/bench_circular.py

* one segment, psi -> q and both Jacobians, plain floats (target <= 10 us per call);
* one segment, bending vector -> q, pose and both Jacobians (plain floats);
* a vectorised numpy batch (target >= 1e6 configurations/s);
* a 3-segment robot, tip pose + 6x6 spatial Jacobian, plain floats (target <= 30 us);
* for reference: the numpy-array segment object and the numpy 3-segment path.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from cbr.model.circular import PAPER_CALIBRATION, circular_batch, circular_kinematics, circular_kinematics_psi
from cbr.model.multisegment import MultiSegmentRobot
from cbr.model.segment import SegmentGeometry
from cbr.model.segment_models import CircularSegment

REPEATS = 7


def _median_us(fn, number: int) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return statistics.median(times) * 1e6


def main() -> None:
    rng = np.random.default_rng(0)
    seg = CircularSegment(SegmentGeometry.uniform(1), calibration=PAPER_CALIBRATION)
    xy, L, kap = seg.secondary_xy_m, seg.length_m, seg.calibration.kappa
    tl, d = math.radians(60.0), math.radians(15.0)
    u, v = 0.5, -0.2

    rows = []
    t = _median_us(lambda: circular_kinematics_psi(tl, d, L, xy, kap), 20000)
    rows.append(("segment psi -> q, J_q_psi, pose, J_x_psi (plain floats)", f"{t:.2f} us",
                 f"target 10 us: {t / 10:.2f}x"))
    t = _median_us(lambda: circular_kinematics(u, v, L, xy, kap), 20000)
    rows.append(("segment b -> q, J_q, pose, J_x (plain floats)", f"{t:.2f} us", f"target 10 us: {t / 10:.2f}x"))
    t = _median_us(lambda: seg.kinematics_psi(tl, d), 5000)
    rows.append(("segment object kinematics_psi (numpy arrays out)", f"{t:.2f} us", "reference"))

    n = 100_000
    bu, bv = rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n)
    t = _median_us(lambda: circular_batch(bu, bv, L, xy, kap), 3) * 1e-6
    rate = n / t
    rows.append((f"numpy batch of {n} (q, J_q, pose, J_x)", f"{rate / 1e6:.2f} M configs/s",
                 f"target 1 M/s: {rate / 1e6:.2f}x"))

    rob = MultiSegmentRobot([
        CircularSegment(SegmentGeometry.uniform(1, 30e-3)),
        CircularSegment(SegmentGeometry.uniform(1, 25e-3, pitch_radius_m=2e-3)),
        CircularSegment(SegmentGeometry.uniform(1, 20e-3, pitch_radius_m=1.5e-3)),
    ])
    cfg = [[0.3, -0.5], [0.2, 0.1], [0.7, 0.9]]
    t = _median_us(lambda: rob.tip_pose_and_jacobian_fast(cfg), 5000)
    rows.append(("3-segment tip pose + spatial Jacobian (plain floats)", f"{t:.2f} us", f"target 30 us: {t / 30:.2f}x"))
    t = _median_us(lambda: rob.kinematics(cfg), 1000)
    rows.append(("3-segment kinematics (numpy, with q)", f"{t:.2f} us", "reference"))

    w = max(len(r[0]) for r in rows)
    print(f"median of {REPEATS} runs (python {__import__('sys').version.split()[0]}, numpy {np.__version__})")
    for name, val, ratio in rows:
        print(f"{name:<{w}}  {val:>16}  {ratio}")


if __name__ == "__main__":
    main()
