"""The entry object cbr.Robot: whole-robot kinematics on both models, the forward problem, exact solves and loads.

Checked against independent computations: the Jacobian against central finite differences of the
tip pose, the forward problem against the actuation it was made from, the exact solution and the
loads against the layer below called directly.
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

import cbr
from cbr.model.circular import THETA_0
from cbr.model.segment import solve_segment_theta
from cbr.statics.estimation import wrench_from_bds
from cbr.statics.segment_loads import deflect_segment

#: Central differences of the tip pose in m and rad: the truncation error at this step is ~1e-10.
FD_STEP = 1e-6
FD_TOL = 1e-7


def _bend(theta_l_deg, delta_deg):
    return cbr.bending_vector_from_psi(math.radians(theta_l_deg), math.radians(delta_deg))


B1 = [_bend(60.0, 15.0)]
B2 = [_bend(55.0, 20.0), _bend(70.0, -40.0)]


def _twist_fd(robot, b, q_base, k_col):
    """Column k of the spatial Jacobian by central differences of ``tip_pose`` in the world."""
    nqb = robot.nq_base
    x = np.concatenate([q_base, np.ravel(b)])

    def pose(xx):
        return robot.tip_pose(xx[nqb:].reshape(-1, 2), xx[:nqb])

    e = np.zeros_like(x)
    e[k_col] = FD_STEP
    Tp, Tm = pose(x + e), pose(x - e)
    v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * FD_STEP)
    W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * FD_STEP) @ pose(x)[:3, :3].T
    w = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    return np.concatenate([v, w])


def test_a_shipped_name_and_its_file_give_the_same_robot():
    a = cbr.load_robot("xu-simaan-7.5mm")
    b = cbr.load_robot(cbr.shipped_robots()["xu-simaan-7.5mm"])
    assert a.name == b.name == "xu-simaan-7.5mm" and a.n_segments == 1 and a.nq_base == 4
    np.testing.assert_array_equal(a.tip_pose(B1), b.tip_pose(B1))
    assert cbr.load_robot().name == "xu-simaan-7.5mm"


@pytest.mark.parametrize("name,b", [("xu-simaan-7.5mm", B1), ("two-segment-4.2mm", B2)])
def test_jacobian_equals_finite_differences_of_the_tip_pose(name, b):
    robot = cbr.load_robot(name)
    q_base = robot.home_q_base + 0.01
    J = robot.jacobian(b, q_base)
    assert J.shape == (6, robot.nv)
    for k in range(robot.nv):
        np.testing.assert_allclose(J[:, k], _twist_fd(robot, b, q_base, k), atol=FD_TOL)


def test_the_exact_model_answers_the_same_calls():
    circ = cbr.load_robot("xu-simaan-7.5mm")
    exact = circ.with_model("exact")
    assert exact.model == "exact" and exact.name == circ.name
    sol = solve_segment_theta(math.radians(60.0), math.radians(15.0), exact.segments[0].geometry,
                              exact.segments[0].resolution)
    np.testing.assert_allclose(exact.q_m(B1)[0], sol.q_m, rtol=0, atol=1e-12)
    direct = exact.exact_solution(B1)
    np.testing.assert_allclose(direct.tip_position_m, sol.tip_position_m, atol=1e-14)
    # the tip in the world is the BDS pose times the segment's tip
    T = exact.kinematics(B1)
    tip = (T.transform_world_from_bds @ np.append(sol.tip_position_m, 1))[:3]
    np.testing.assert_allclose(exact.tip_pose(B1)[:3, 3], tip, atol=1e-12)


@pytest.mark.parametrize("name,b,model", [("xu-simaan-7.5mm", B1, "circular"), ("two-segment-4.2mm", B2, "circular"),
                                          ("xu-simaan-7.5mm", B1, "exact")])
def test_the_forward_problem_inverts_the_actuation(name, b, model):
    robot = cbr.load_robot(name, model)
    sol = robot.bending_from_actuation(robot.q_m(b))
    assert sol.consistent and sol.residual_m < 1e-12
    np.testing.assert_allclose(sol.bending_rad, b, atol=1e-10)
    np.testing.assert_allclose(robot.tip_pose_from_actuation(robot.q_m(b)), robot.tip_pose(b), atol=1e-12)
    if model == "circular":
        assert sol.iterations == 1


def test_a_common_mode_no_bend_reproduces_is_the_residual():
    robot = cbr.load_robot("xu-simaan-7.5mm")
    q = robot.q_m(B1) + 0.2e-3  # the same push on every secondary: no circular bend makes it
    sol = robot.bending_from_actuation(q)
    assert not sol.consistent and sol.residual_m == pytest.approx(0.2e-3, rel=1e-9)
    np.testing.assert_allclose(sol.bending_rad, B1, atol=1e-12)


def test_same_actuation_on_both_models_puts_the_tips_apart():
    """The exact model bends the calibrated circular model's q differently: the distance is a figure, here bounded."""
    circ = cbr.load_robot("xu-simaan-7.5mm")
    exact = circ.with_model("exact")
    q = circ.q_m(B1)
    d = np.linalg.norm(exact.tip_pose_from_actuation(q)[:3, 3] - circ.tip_pose(B1)[:3, 3])
    assert 1e-5 < d < 2e-3  # 0.47 mm here: the controller's kappa = 1.169 against the uncalibrated exact model


def test_deflect_and_restore_equal_the_statics_called_directly():
    robot = cbr.load_robot("xu-simaan-7.5mm")
    sol = robot.exact_solution(B1)
    x1 = np.array([math.cos(sol.delta_rad), -math.sin(sol.delta_rad), 0.0])  # the bending direction in the BDS
    force = -0.3 * x1  # in the bending plane
    loaded = robot.deflect(B1, force)
    wrench, out = wrench_from_bds(force, sol.delta_rad)
    assert np.abs(out).max() < 1e-15
    ref = deflect_segment(sol.backbone_lengths_m[:3], wrench, sol.geometry, sol)
    np.testing.assert_allclose(loaded.tip_position_m, ref.tip_position_m, atol=1e-13)
    np.testing.assert_allclose(loaded.backbone_lengths_m, sol.backbone_lengths_m, atol=1e-12)  # lengths held
    assert np.linalg.norm(loaded.tip_position_m - sol.tip_position_m) > 1e-5  # it did deflect
    restored = robot.restore(B1, force)
    assert float(restored.alpha_rad.sum()) == pytest.approx(THETA_0 - sol.theta_l_rad, abs=1e-10)


def test_bad_loads_get_one_clear_error():
    robot = cbr.load_robot("xu-simaan-7.5mm")
    with pytest.raises(cbr.ParameterError, match="bending plane"):
        robot.deflect(B1, [0.0, 0.0, 0.0], moment_bds_nm=[0.01, 0.0, 0.0])  # twists the end disk: not planar
    with pytest.raises(cbr.ParameterError, match="force_bds_n"):
        robot.deflect(B1, [float("nan"), 0.0, 0.0])
    with pytest.raises(cbr.ParameterError, match="one-segment"):
        cbr.load_robot("two-segment-4.2mm").deflect(B2, [0.0, 0.0, 0.1])
    with pytest.raises(cbr.ParameterError, match="q_m"):
        robot.bending_from_actuation([[0.0, 0.0]])
    with pytest.raises(cbr.ParameterError, match="model"):
        cbr.load_robot("xu-simaan-7.5mm", "spline")


def test_names_that_moved_still_resolve_with_a_deprecation_warning():
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        f = cbr.solve_subsegment
    from cbr.model.subsegment import solve_subsegment

    assert f is solve_subsegment and any(issubclass(x.category, DeprecationWarning) for x in w)
    with pytest.raises(AttributeError):
        cbr.no_such_name  # noqa: B018


def test_import_cbr_loads_no_pipeline_library():
    code = ("import sys, cbr, cbr.cli; bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('teleop', 'zenoh', 'meshcat', 'mcap', 'zmq', 'tornado')); print(bad)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)
