"""Differential IK (cbr.kinematics.ik): convergence, limits on every step, closest feasible configuration,
singularities."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import minimize
from test_base import ROOT, SEED, stage_robot, ur5_robot

import cbr
from cbr.errors import ParameterError
from cbr.kinematics.base import load_base
from cbr.kinematics.ik import DifferentialIK, IKStep, InfeasibleConfigurationError
from cbr.kinematics.wholebody import WholeBodyRobot

#: Acceptance: final errors of reachable targets.
CONVERGED_POSITION_M = 1e-9
CONVERGED_ORIENTATION_RAD = 1e-9
#: The IK's stationary point of an unreachable target may be worse than an independent optimiser's by this much (m^2).
CLOSEST_COST_TOL = 1e-10
#: The UR5's unreachable target ends sliding along the bending disk (linear convergence): the stall criterion
#: (cbr.kinematics.ik.STALL_DECREASE_M) stops it this close to the optimum (m^2 of weighted squared error;
#: measured 7e-9, i.e. 5 nm of weighted error at 0.67 m).
UR5_CLOSEST_COST_TOL = 2e-8
#: Step of the tests' IK (s): larger than the 1 kHz default so that targets are reached in a few hundred steps.
TEST_DT = 0.01


def feasible_random(robot: WholeBodyRobot, ik: DifferentialIK, rng, shrink: float = 0.8):
    """A random configuration strictly inside every limit."""
    base = robot.base
    for _ in range(1000):
        lo = np.where(np.isfinite(base.lower_position_limit_v), base.lower_position_limit_v, -math.pi)
        hi = np.where(np.isfinite(base.upper_position_limit_v), base.upper_position_limit_v, math.pi)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        q = mid + shrink * half * rng.uniform(-1, 1, base.nv)
        b = rng.uniform(-0.9, 0.9, (robot.n_segments, 2))
        if not ik.violations(q, b):
            return q, b
    raise AssertionError("no feasible random configuration")


def assert_within_limits(ik: DifferentialIK, steps: list[IKStep]):
    robot = ik.robot
    for k, st in enumerate(steps):
        assert not ik.violations(st.q_base, st.b), f"step {k}: {ik.violations(st.q_base, st.b)}"
        assert np.all(np.abs(st.q_dot_base) <= ik.max_joint_velocity * (1 + 1e-12)), f"step {k}: joint velocity"
        assert np.all(np.abs(st.b_dot) <= ik.max_bending_rate_rad_s * (1 + 1e-12)), f"step {k}: bending rate"
        qm = robot.continuum.q_m(st.b)
        for s, lim in enumerate(robot.continuum.limits):
            assert np.all(qm[s] >= -lim.pull_stroke_m) and np.all(qm[s] <= lim.push_stroke_m)
            assert math.hypot(*st.b[s]) <= lim.max_bending_rad


def assert_converged(ik, res):
    ew = [s.error_weighted_m for s in res.steps] + [res.error_weighted_m]
    assert res.converged, (res.iterations, res.error_position_m, res.error_orientation_rad)
    assert res.rejected_steps == 0  # every plain step decreased the error: the line search of solve() never acted
    assert res.error_position_m <= CONVERGED_POSITION_M and res.error_orientation_rad <= CONVERGED_ORIENTATION_RAD
    assert all(b < a for a, b in zip(ew, ew[1:])), "the weighted error must decrease strictly on every step"
    assert_within_limits(ik, res.steps)


def weighted_cost(ik: DifferentialIK, x: np.ndarray, target: np.ndarray) -> float:
    nq = ik.robot.nq_base
    _, _, ew = ik.pose_error(x[:nq], x[nq:].reshape(-1, 2), target)
    return ew * ew


def slsqp_closest(ik: DifferentialIK, target: np.ndarray, x0: np.ndarray) -> tuple[float, np.ndarray]:
    """An independent optimiser: the weighted squared pose error over the feasible set (Euclidean bases)."""
    robot = ik.robot
    nq = robot.nq_base
    base = robot.base
    C = robot.continuum.coupling_matrix()
    pull = np.repeat([l.pull_stroke_m for l in robot.continuum.limits], 3)
    push = np.repeat([l.push_stroke_m for l in robot.continuum.limits], 3)
    tmax = np.array([l.max_bending_rad for l in robot.continuum.limits])
    bounds = [(lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
              for lo, hi in zip(base.lower_position_limit_v, base.upper_position_limit_v)]
    bounds += [(None, None)] * (2 * robot.n_segments)
    cons = [{"type": "ineq", "fun": lambda x: push - C @ x[nq:]},
            {"type": "ineq", "fun": lambda x: C @ x[nq:] + pull},
            {"type": "ineq", "fun": lambda x: tmax ** 2 - x[nq::2] ** 2 - x[nq + 1::2] ** 2}]
    r = minimize(lambda x: weighted_cost(ik, x, target), x0, method="SLSQP", bounds=bounds, constraints=cons,
                 options={"ftol": 1e-16, "maxiter": 500})
    return float(r.fun), r.x


# ------------------------------------------------------------------ reachable targets

@pytest.mark.parametrize("which", ["stage", "ur5"])
def test_reachable_targets_converge(which):
    robot = stage_robot() if which == "stage" else ur5_robot()
    ik = DifferentialIK(robot, dt=TEST_DT)
    rng = np.random.default_rng(SEED)
    iterations = []
    for _ in range(4):
        q_t, b_t = feasible_random(robot, ik, rng)
        target = robot.transform_world_from_tip(q_t, b_t)
        q0 = q_t + rng.uniform(-0.02, 0.02, robot.nv_base) * (1 if which == "stage" else 10)
        q0 = np.clip(q0, robot.base.lower_position_limit_v, robot.base.upper_position_limit_v)
        b0 = np.clip(b_t + rng.uniform(-0.3, 0.3, b_t.shape), -0.9, 0.9)
        res = ik.solve(target, q0, b0, max_iter=3000)
        assert_converged(ik, res)
        iterations.append(res.iterations)
    assert max(iterations) < 3000


def test_default_1khz_step_converges_and_respects_velocities():
    robot = stage_robot("xu_simaan_7p5mm.toml")
    ik = DifferentialIK(robot)  # dt = 1 ms
    q_t, b_t = np.array([0.01, -0.02, 0.06, 0.5]), np.array([[0.4, -0.3]])
    target = robot.transform_world_from_tip(q_t, b_t)
    res = ik.solve(target, np.array([0.0, 0.0, 0.05, 0.0]), np.zeros((1, 2)), max_iter=5000)
    assert_converged(ik, res)
    assert any(s.limited["velocity"] for s in res.steps)
    np.testing.assert_allclose(res.q_base, q_t, atol=1e-8)  # 6 DoF: the configuration is unique here


def test_weights_move_the_cheaper_part():
    """Redundant robot (8 DoF): a costly base leaves the motion to the continuum, and vice versa."""
    robot = stage_robot()
    q0, b0 = np.array([0.0, 0.0, 0.05, 0.0]), np.array([[0.2, 0.1], [-0.1, 0.2]])
    T = robot.transform_world_from_tip(q0, b0)
    target = T.copy()
    target[:3, 3] += (0.002, -0.001, 0.0)
    moved = {}
    for name, wb, wc in (("base", 1e4, 1.0), ("continuum", 1.0, 1e4)):
        ik = DifferentialIK(robot, dt=TEST_DT, base_weight=wb, continuum_weight=wc)
        res = ik.solve(target, q0, b0, max_iter=3000)
        assert_converged(ik, res)
        moved[name] = (np.linalg.norm(res.q_base - q0), np.linalg.norm(res.b - b0))  # m, rad
    # the continuum alone cannot translate its tip at constant orientation: the base does most of it either way,
    # but a costly base moves less and hands part of the motion to the continuum
    assert moved["base"][0] < moved["continuum"][0]
    assert moved["continuum"][1] < 1e-3 * moved["base"][1]


def test_twist_following_moves_the_tip_along_the_twist():
    robot = ur5_robot()
    ik = DifferentialIK(robot)
    q, b = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4]), np.array([[0.2, 0.1], [-0.1, 0.2]])
    twist = np.array([0.01, -0.02, 0.005, 0.0, 0.1, 0.0])  # m/s, rad/s
    T0 = robot.transform_world_from_tip(q, b)
    for _ in range(50):
        st = ik.step(q, b, target_twist_world=twist)
        q, b = st.q_base, st.b
    T1 = robot.transform_world_from_tip(q, b)
    # open-loop integration of the twist: first-order drift only (5e-3 rad turned, 1e-6 rad allowed)
    np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], twist[:3] * 50 * ik.dt, rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(pin.log3(T1[:3, :3] @ T0[:3, :3].T), twist[3:] * 50 * ik.dt, rtol=1e-3, atol=1e-6)


# ------------------------------------------------------------------ unreachable targets

def test_unreachable_stage_target_stops_at_the_closest_feasible_configuration():
    robot = stage_robot("xu_simaan_7p5mm.toml")
    ik = DifferentialIK(robot, dt=TEST_DT)
    q0, b0 = np.array([0.0, 0.0, 0.05, 0.0]), np.zeros((1, 2))
    target = robot.transform_world_from_tip(np.array([0.01, -0.02, 0.06, 0.5]), np.array([[0.4, -0.3]]))
    target[0, 3] = 0.2  # 150 mm beyond the x travel
    res = ik.solve(target, q0, b0, max_iter=5000)
    assert not res.converged and res.iterations < 5000  # it stopped: a stationary point
    assert_within_limits(ik, res.steps)
    assert res.q_base[0] == pytest.approx(0.05, abs=1e-12)  # x at its limit
    assert res.steps[-1].limited["joint"]
    x_ik = np.concatenate([res.q_base, res.b.ravel()])
    cost_ik = weighted_cost(ik, x_ik, target)
    for x0 in (np.concatenate([q0, b0.ravel()]), x_ik):
        cost_ref, _ = slsqp_closest(ik, target, x0)
        assert cost_ik <= cost_ref + CLOSEST_COST_TOL


FIXED_MOUNT = """<robot name="fixed"><link name="world"/><joint name="m" type="fixed"><parent link="world"/>
  <child link="mount"/><origin xyz="0 0 0.1" rpy="3.141592653589793 0 0"/></joint><link name="mount"/></robot>"""


def test_unreachable_stroke_and_bending_limits_hold(tmp_path):
    """Fixed base (a URDF without joints): the continuum alone, a target 30 mm sideways; strokes and bending
    saturate."""
    u = tmp_path / "fixed.urdf"
    u.write_text(FIXED_MOUNT)
    robot = WholeBodyRobot(load_base(u, "mount", geometry=False),
                           cbr.load_description(ROOT / "cbr" / "robots" / "two_segment_4p2mm.toml").build())
    assert robot.nv == 4
    ik = DifferentialIK(robot, dt=TEST_DT)
    q0, b0 = np.zeros(0), np.zeros((2, 2))
    target = robot.transform_world_from_tip(q0, b0)
    target[:3, 3] += (0.03, 0.0, -0.01)
    target[:3, :3] = target[:3, :3] @ pin.exp3(np.array([0.0, 2.5, 0.0]))  # 143 deg: beyond 2 x 90 deg of bending
    res = ik.solve(target, q0, b0, max_iter=4000)
    assert not res.converged and res.iterations < 4000
    assert_within_limits(ik, res.steps)
    assert any(s.limited["actuation"] or s.limited["bending"] for s in res.steps)
    # the closest configuration: no independent optimiser start finds a smaller weighted error
    C = robot.continuum.coupling_matrix()
    lim = robot.continuum.limits
    pull = np.repeat([l.pull_stroke_m for l in lim], 3)
    push = np.repeat([l.push_stroke_m for l in lim], 3)
    tmax = np.array([l.max_bending_rad for l in lim])
    cons = [{"type": "ineq", "fun": lambda x: push - C @ x}, {"type": "ineq", "fun": lambda x: C @ x + pull},
            {"type": "ineq", "fun": lambda x: tmax ** 2 - x[0::2] ** 2 - x[1::2] ** 2}]
    cost_ik = weighted_cost(ik, res.b.ravel(), target)
    for x0 in (b0.ravel() + 1e-3, res.b.ravel()):
        r = minimize(lambda x: weighted_cost(ik, x, target), x0, method="SLSQP", constraints=cons,
                     options={"ftol": 1e-16, "maxiter": 500})
        assert cost_ik <= r.fun + CLOSEST_COST_TOL


def test_unreachable_ur5_target_stays_within_limits():
    robot = ur5_robot()
    ik = DifferentialIK(robot, dt=TEST_DT)
    q0, b0 = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4]), np.array([[0.2, 0.1], [-0.1, 0.2]])
    target = robot.transform_world_from_tip(q0, b0)
    target[:3, 3] = (1.5, 0.5, 0.6)  # the UR5 reaches about 0.85 m
    res = ik.solve(target, q0, b0, max_iter=20000)
    assert not res.converged and res.iterations < 20000  # it stopped (the stall criterion)
    assert_within_limits(ik, res.steps)
    ew = [s.error_weighted_m for s in res.steps] + [res.error_weighted_m]
    assert all(b < a for a, b in zip(ew, ew[1:]))  # never moves away from the target
    assert ew[-1] < ew[0] - 0.3  # it stretched toward it
    assert 0.0 < res.error_position_m < 1.2
    # where it stopped: the closest feasible configuration, to within what sliding along the curved
    # bending limit gains in STALL_WINDOW steps (an independent SLSQP from there finds no better one)
    x_ik = np.concatenate([res.q_base, res.b.ravel()])
    cost_ik = weighted_cost(ik, x_ik, target)
    cost_ref, _ = slsqp_closest(ik, target, x_ik)
    assert cost_ik <= cost_ref + UR5_CLOSEST_COST_TOL, (cost_ik, cost_ref)


# ------------------------------------------------------------------ limits on a single step

def test_step_at_a_joint_limit_slides_along_it():
    robot = stage_robot()
    ik = DifferentialIK(robot, dt=TEST_DT)
    q = np.array([0.05, 0.0, 0.05, 0.0])  # x at its upper limit
    b = np.zeros((2, 2))
    target = robot.transform_world_from_tip(q, b)
    target[:3, 3] += (0.01, 0.01, 0.0)  # beyond in x, free in y
    st = ik.step(q, b, target)
    assert st.limited["joint"]
    assert st.q_base[0] == 0.05 and st.q_base[1] > 0.0
    assert not ik.violations(st.q_base, st.b)


def test_infeasible_start_is_rejected_with_the_violations():
    robot = stage_robot()
    ik = DifferentialIK(robot)
    with pytest.raises(InfeasibleConfigurationError, match="x_joint"):
        ik.step(np.array([0.06, 0.0, 0.05, 0.0]), np.zeros((2, 2)), np.eye(4))
    with pytest.raises(InfeasibleConfigurationError, match="bending"):
        ik.step(np.array([0.0, 0.0, 0.05, 0.0]), np.array([[2.0, 0.0], [0.0, 0.0]]), np.eye(4))


def test_bad_arguments():
    robot = stage_robot()
    with pytest.raises(ParameterError, match="dt"):
        DifferentialIK(robot, dt=0.0)
    with pytest.raises(ParameterError, match="orientation_weight"):
        DifferentialIK(robot, orientation_weight=-1.0)
    with pytest.raises(ParameterError, match="target"):
        DifferentialIK(robot).step(np.zeros(4), np.zeros((2, 2)))


# ------------------------------------------------------------------ singularities

XYZ_STAGE = """<robot name="xyz">
  <link name="base"/>
  <joint name="x" type="prismatic"><parent link="base"/><child link="l1"/><axis xyz="1 0 0"/>
    <limit lower="-0.1" upper="0.1" velocity="0.05" effort="1"/></joint><link name="l1"/>
  <joint name="y" type="prismatic"><parent link="l1"/><child link="l2"/><axis xyz="0 1 0"/>
    <limit lower="-0.1" upper="0.1" velocity="0.05" effort="1"/></joint><link name="l2"/>
  <joint name="z" type="prismatic"><parent link="l2"/><child link="tool"/><axis xyz="0 0 1"/>
    <limit lower="-0.1" upper="0.1" velocity="0.05" effort="1"/></joint><link name="tool"/>
</robot>"""


def test_near_singular_damping_grows_and_the_motion_never_jumps(tmp_path):
    """x-y-z stage (no roll) + two segments: straight, the tip cannot rotate about z (rank 5)."""
    u = tmp_path / "xyz.urdf"
    u.write_text(XYZ_STAGE)
    desc = cbr.load_description(ROOT / "cbr" / "robots" / "two_segment_4p2mm.toml")
    robot = WholeBodyRobot(load_base(u, "tool", geometry=False), desc.build())
    ik = DifferentialIK(robot, dt=TEST_DT, singular_value_threshold=1e-2)
    q, b = np.zeros(3), np.array([[1e-3, 0.0], [0.0, 0.0]])  # almost straight
    target = robot.transform_world_from_tip(q, b)
    target[:3, :3] = target[:3, :3] @ pin.exp3(np.array([0.0, 0.0, 0.3]))  # twist about the tip axis
    steps = []
    for _ in range(400):
        st = ik.step(q, b, target)
        steps.append(st)
        q, b = st.q_base, st.b
    assert steps[0].near_singular and steps[0].manipulability < 1e-4
    v = np.array([np.concatenate([s.q_dot_base, s.b_dot.ravel()]) for s in steps])
    assert np.all(np.isfinite(v))
    # slows down: without the growing damping the first step runs into the velocity limits, with it not
    undamped = DifferentialIK(robot, dt=TEST_DT, singular_value_threshold=1e-12)
    st_u = undamped.step(np.zeros(3), np.array([[1e-3, 0.0], [0.0, 0.0]]), target)
    assert st_u.limited["velocity"] and not st_u.near_singular and not steps[0].limited["velocity"]
    v_u = np.linalg.norm(np.concatenate([st_u.q_dot_base, st_u.b_dot.ravel()]))
    assert np.linalg.norm(v[0]) < 0.5 * v_u
    # never jumps: while no position/stroke/bending limit engages, the speed builds up over several steps as the
    # manipulability grows (each change below half of the undamped solver's jump from rest)
    free = next(i for i, s in enumerate(steps) if s.limited["joint"] or s.limited["actuation"] or s.limited["bending"])
    assert free > 50
    dv = np.linalg.norm(np.diff(v[:free], axis=0), axis=1)
    assert dv.max() <= 0.5 * v_u
    assert_within_limits(ik, steps)
    # the segments bend in opposite ways to twist the tip: the manipulability grows, the error goes down
    assert steps[-1].manipulability > 100 * steps[0].manipulability
    assert steps[-1].error_orientation_rad < 0.8 * steps[0].error_orientation_rad


def test_manipulability_is_the_weighted_jacobians_smallest_singular_value():
    robot = ur5_robot()
    ik = DifferentialIK(robot, orientation_weight=0.1)
    q, b = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4]), np.array([[0.2, 0.1], [-0.1, 0.2]])
    T = robot.transform_world_from_tip(q, b)
    st = ik.step(q, b, T)  # zero error: the task Jacobian is the geometric one
    J = robot.jacobian(q, b) * np.array([1, 1, 1, 0.1, 0.1, 0.1])[:, None]
    assert st.manipulability == pytest.approx(np.linalg.svd(J, compute_uv=False)[5], rel=1e-6)
    assert st.error_position_m == pytest.approx(0.0, abs=1e-15) and not st.near_singular
    np.testing.assert_allclose(st.q_base, q, atol=1e-15)


# ------------------------------------------------------------------ the fast path

#: The fast path (cbr.kinematics.ik.DifferentialIK._step_fast) and the general one compute the same step in a different
#: order of floating-point operations: they agree to rounding (configurations m or rad; the velocities are
#: the displacement over dt, so 1/dt times that; the manipulability m).
FAST_PATH_TOL = 1e-13


def _random_target(robot, q, b, rng, dp_m: float, da_rad: float) -> np.ndarray:
    T = robot.transform_world_from_tip(q, b)
    T[:3, 3] += rng.normal(0.0, dp_m, 3)
    T[:3, :3] = T[:3, :3] @ pin.exp3(rng.normal(0.0, da_rad, 3))
    return T


def _assert_same_step(a: IKStep, g: IKStep, dt: float = 1e-3):
    for name, tol in (("q_base", FAST_PATH_TOL), ("b", FAST_PATH_TOL), ("q_dot_base", FAST_PATH_TOL / dt),
                      ("b_dot", FAST_PATH_TOL / dt)):
        np.testing.assert_allclose(getattr(a, name), getattr(g, name), rtol=0, atol=tol, err_msg=name)
    assert a.limited == g.limited and a.near_singular == g.near_singular
    for name in ("error_position_m", "error_orientation_rad", "error_weighted_m"):
        assert getattr(a, name) == pytest.approx(getattr(g, name), rel=1e-12, abs=1e-15), name
    # the smallest singular value comes from an eigenvalue of Jw Jw^T: rounding of the largest one (~1e-16 of it)
    assert a.manipulability == pytest.approx(g.manipulability, abs=100 * FAST_PATH_TOL)


@pytest.mark.parametrize("which", ["stage", "ur5", "stage-one-segment"])
def test_fast_path_equals_the_general_path(which):
    """Away from every limit the fast path takes the step, and it is the general path's step: small and
    large pose errors (velocity-limited or not), straight (near-singular) and bent configurations."""
    robot = {"stage": stage_robot, "ur5": ur5_robot,
             "stage-one-segment": lambda: stage_robot("xu_simaan_7p5mm.toml")}[which]()
    ik = DifferentialIK(robot, orientation_weight=0.02, base_weight=1e4, dt=1e-3)
    rng = np.random.default_rng(SEED)
    taken = 0
    for i in range(200):
        q, b = feasible_random(robot, ik, rng, shrink=0.5)
        if i % 10 == 0:
            b = np.zeros_like(b)  # straight: the weighted Jacobian is near singular
        T = _random_target(robot, q, b, rng, dp_m=10.0 ** rng.uniform(-6, -2), da_rad=10.0 ** rng.uniform(-5, -1))
        before = ik.fast_steps
        ik.fast_path = True
        a = ik.step(q, b, T)
        taken += ik.fast_steps - before
        ik.fast_path = False
        g = ik.step(q, b, T)
        _assert_same_step(a, g)
    assert taken >= 150, f"the fast path took only {taken} of 200 steps away from the limits"


def test_fast_path_gives_way_near_a_limit():
    """Within one step of a stroke, bending or joint limit the general path decides (the fast one declines)."""
    robot = stage_robot()
    ik = DifferentialIK(robot, orientation_weight=0.02, dt=1e-3)
    rng = np.random.default_rng(SEED)
    q, b = feasible_random(robot, ik, rng, shrink=0.5)
    lim = robot.continuum.limits[0]
    near_bend = b.copy()
    near_bend[0] = [lim.max_bending_rad - 1e-4, 0.0]
    near_joint = q.copy()
    near_joint[0] = robot.base.upper_position_limit_v[0] - 1e-7
    for qq, bb in ((q, near_bend), (near_joint, b)):
        assert not ik.violations(qq, bb)  # a valid start, within one step of the limit
        before = ik.fast_steps
        T = _random_target(robot, qq, bb, rng, 1e-3, 1e-2)
        st = ik.step(qq, bb, T)
        assert ik.fast_steps == before
        assert not ik.violations(st.q_base, st.b)


def test_prefetch_is_used_only_at_its_own_configuration():
    robot = stage_robot()
    ik = DifferentialIK(robot, orientation_weight=0.02, dt=1e-3)
    rng = np.random.default_rng(SEED)
    q, b = feasible_random(robot, ik, rng, shrink=0.5)
    q2, b2 = feasible_random(robot, ik, rng, shrink=0.5)
    T = _random_target(robot, q, b, rng, 1e-3, 1e-2)
    plain = ik.step(q, b, T)
    ik.prefetch(q, b)
    _assert_same_step(ik.step(q, b, T), plain)
    ik.prefetch(q2, b2)  # a stale prefetch (another configuration) must not be used
    _assert_same_step(ik.step(q, b, T), plain)
    b_moved = b.copy()
    b_moved[0, 0] += 1e-15 if b_moved[0, 0] == 0 else b_moved[0, 0] * 4e-16
    ik.prefetch(q, b_moved)
    ik.fast_path = False
    ref = ik.step(q, b, T)
    ik.fast_path = True
    _assert_same_step(ik.step(q, b, T), ref)
    with pytest.raises(ParameterError):
        ik.prefetch(q[:2], b)
