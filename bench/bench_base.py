"""Benchmark: whole-robot FK + Jacobian and one differential-IK step (rigid base + continuum).

Run:  python bench/bench_base.py [--repeats N]

Robots: the UR5 of example-robot-data (6-DoF base, needs the wheel) and the
shipped 4-DoF stage (cbr/robots/base/stage4.urdf), each carrying the two-segment
robot robots/two_segment_4p2mm.toml (circular model).  Prints medians over
``--repeats`` timed calls (each the mean of a batch, after a warm-up) and
their ratios to the budgets: FK + Jacobian <= 30 us (6-DoF base,
2 segments), one IK step <= 100 us.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cbr  # noqa: E402
from cbr.kinematics.base import cmeel_share_file, shipped_base_urdf  # noqa: E402
from cbr.kinematics.ik import DifferentialIK  # noqa: E402
from cbr.kinematics.wholebody import WholeBodyRobot  # noqa: E402

FK_BUDGET_US = 30.0
IK_BUDGET_US = 100.0
UR5 = "example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
ROOT = Path(__file__).resolve().parent.parent
SEED = 5


def median_us(fn, repeats: int, batch: int = 200) -> float:
    for _ in range(batch):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        samples.append((time.perf_counter() - t0) / batch * 1e6)
    return statistics.median(samples)


def bench(name: str, urdf: Path, frame: str, q_base: np.ndarray, repeats: int) -> None:
    desc = cbr.load_description(ROOT / "cbr" / "robots" / "two_segment_4p2mm.toml")
    robot = WholeBodyRobot.from_description(desc, urdf, frame, geometry=False)
    rng = np.random.default_rng(SEED)
    b = rng.uniform(-0.3, 0.3, (robot.n_segments, 2))
    t_fk = median_us(lambda: robot.tip_pose_and_jacobian(q_base, b), repeats)
    ik = DifferentialIK(robot)
    # teleoperation-like step: the target a little away from the tip (unconstrained)
    T = robot.transform_world_from_tip(q_base, b)
    target = T.copy()
    target[:3, 3] += (2e-5, -1e-5, 1e-5)
    t_ik = median_us(lambda: ik.step(q_base, b, target), repeats)
    ik.fast_path = False
    t_general = median_us(lambda: ik.step(q_base, b, target), repeats)
    ik.fast_path = True
    # a far target: the velocity limits scale the step
    far = T.copy()
    far[:3, 3] += (0.05, 0.02, -0.03)
    t_far = median_us(lambda: ik.step(q_base, b, far), repeats)
    # the 1 kHz slave's case: the kinematics of the step's start computed after the previous command
    ik.prefetch(q_base, b)
    t_pre = median_us(lambda: ik.step(q_base, b, target), repeats)
    t_prefetch = median_us(lambda: ik.prefetch(q_base, b), repeats)
    # at a base joint limit with the target beyond it: the active-set QP runs
    q_lim = q_base.copy()
    i = int(np.argmax(np.isfinite(robot.base.upper_position_limit_v)))
    q_lim[robot.base.q_index_of_v[i]] = robot.base.upper_position_limit_v[i]
    Tl = robot.transform_world_from_tip(q_lim, b)
    J = robot.jacobian(q_lim, b)
    beyond = Tl.copy()
    beyond[:3, 3] += 0.01 * J[:3, i] / max(np.linalg.norm(J[:3, i]), 1e-9)
    st = ik.step(q_lim, b, beyond)
    t_qp = median_us(lambda: ik.step(q_lim, b, beyond), repeats, batch=50)
    print(f"{name} ({robot.nv_base}-DoF base, {robot.n_segments} segments, nv = {robot.nv}):")
    print(f"  FK + Jacobian           median {t_fk:7.1f} us   "
          f"ratio to {FK_BUDGET_US:.0f} us budget {t_fk / FK_BUDGET_US:.2f}")
    print(f"  IK step (near target)   median {t_ik:7.1f} us   "
          f"ratio to {IK_BUDGET_US:.0f} us budget {t_ik / IK_BUDGET_US:.2f}")
    print(f"    general path forced   median {t_general:7.1f} us   fast path speed-up {t_general / t_ik:.2f}x")
    print(f"    after prefetch        median {t_pre:7.1f} us   (prefetch itself {t_prefetch:.1f} us)")
    print(f"  IK step (far, v-limit)  median {t_far:7.1f} us   ratio {t_far / IK_BUDGET_US:.2f}")
    print(f"  IK step (QP at limit)   median {t_qp:7.1f} us   ratio {t_qp / IK_BUDGET_US:.2f}  limited {st.limited}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=31)
    args = ap.parse_args()
    ur5 = cmeel_share_file(UR5)
    if ur5 is None:
        print(f"UR5 not found (<cmeel prefix>/share/{UR5}); pip install example-robot-data for the 6-DoF figures")
    else:
        bench("UR5", ur5, "tool0", np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4]), args.repeats)
    urdf, frame = shipped_base_urdf("stage4")
    bench("stage4", urdf, frame, np.array([0.01, -0.01, 0.05, 0.3]), args.repeats)


if __name__ == "__main__":
    main()
