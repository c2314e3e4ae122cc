"""Circular model (cbr.model.circular): closed forms, series through straight, Eqs. 35-39."""

import math
from decimal import Decimal, localcontext

import numpy as np
import pytest

from cbr.errors import ParameterError
from cbr.model.circular import (
    CALIBRATION_OFFSET_TOL_RAD,
    PAPER_CALIBRATION,
    STANDARD_ANGULAR_POSITIONS_RAD,
    THETA_SERIES_RAD,
    Calibration,
    arc_coefficients,
    bending_vector_from_psi,
    circular_backbone_curves,
    circular_batch,
    circular_kinematics,
    circular_kinematics_psi,
    circular_q,
    psi_from_bending_vector,
)
from cbr.model.segment import rotation_bds_from_sps

L = 30e-3
R_PITCH = 3e-3
XY = tuple((R_PITCH * math.cos(a), R_PITCH * math.sin(a)) for a in STANDARD_ANGULAR_POSITIONS_RAD)
FD_STEP = 1e-6
JAC_TOL = 1e-8  # central differences with step 1e-6: truncation ~1e-12, rounding ~1e-10
POSE_TOL_M = 1e-15


def _vee(W):
    return 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def _fd_twist(fun, x, h=FD_STEP):
    """Central differences of a pose function fun(x) -> (p, R): (6, len(x)) twist Jacobian."""
    x = np.asarray(x, float)
    _, R0 = fun(x)
    J = np.zeros((6, x.size))
    for c in range(x.size):
        d = np.zeros(x.size)
        d[c] = h
        pp, Rp = fun(x + d)
        pm, Rm = fun(x - d)
        J[:3, c] = (pp - pm) / (2 * h)
        J[3:, c] = _vee((Rp - Rm) / (2 * h) @ R0.T)
    return J


def _pose_b(b):
    _, _, p, R, _ = circular_kinematics(b[0], b[1], L, XY)
    return np.array(p), np.array(R)


def _q_b(b):
    return np.array(circular_kinematics(b[0], b[1], L, XY)[0])


def _configs():
    rng = np.random.default_rng(20100104)
    out = [np.zeros(2), np.array([1e-7, -3e-7]), np.array([0.0, 5e-7]), np.array([-8e-7, 0.0]),
           np.array([THETA_SERIES_RAD * 0.999, 0.0]), np.array([0.0, -THETA_SERIES_RAD * 1.001])]
    for _ in range(8):
        th = rng.uniform(0, math.pi)
        d = rng.uniform(-math.pi, math.pi)
        out.append(th * np.array([math.cos(d), math.sin(d)]))
    for _ in range(4):  # within 1e-6 rad of straight
        out.append(rng.uniform(-1e-6, 1e-6, 2))
    return out


@pytest.mark.parametrize("b", _configs(), ids=lambda b: f"{b[0]:.2e},{b[1]:.2e}")
def test_bending_vector_jacobians_match_central_differences(b):
    _, Jq, _, _, Jx = circular_kinematics(b[0], b[1], L, XY)
    np.testing.assert_allclose(np.array(Jx), _fd_twist(_pose_b, b), rtol=0, atol=JAC_TOL)
    Jq_fd = np.stack([(_q_b(b + d) - _q_b(b - d)) / (2 * FD_STEP) for d in np.eye(2) * FD_STEP], axis=1)
    np.testing.assert_allclose(np.array(Jq), Jq_fd, rtol=0, atol=JAC_TOL)


def _eq35(theta_l, delta, Lp):
    """The paper's Eq. (35), transcribed literally (singular at straight)."""
    e = theta_l - math.pi / 2
    sd, cd, s, c = math.sin(delta), math.cos(delta), math.sin(theta_l), math.cos(theta_l)
    g = (e * c - s + 1) / e**2
    return np.array([
        [Lp * cd * g, -Lp * sd * (s - 1) / e],
        [-Lp * sd * g, -Lp * cd * (s - 1) / e],
        [Lp * (e * s + c) / e**2, 0.0],
        [-sd, cd * c],
        [-cd, -sd * c],
        [0.0, -1 + s],
    ])


@pytest.mark.parametrize("theta_l_deg,delta_deg", [(60, 15), (15, 0), (80, -170), (-30, 95), (45, 250)])
def test_psi_jacobian_is_eq35(theta_l_deg, delta_deg):
    tl, d = math.radians(theta_l_deg), math.radians(delta_deg)
    _, _, _, _, Jx = circular_kinematics_psi(tl, d, L, XY)
    np.testing.assert_allclose(np.array(Jx), _eq35(tl, d, L), rtol=0, atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 5e-7, 1e-3, 0.4, 2.0])
def test_psi_jacobians_match_central_differences(theta):
    d = 0.7
    x = np.array([math.pi / 2 - theta, d])

    def pose(xx):
        _, _, p, R, _ = circular_kinematics_psi(xx[0], xx[1], L, XY)
        return np.array(p), np.array(R)

    _, Jq, _, _, Jx = circular_kinematics_psi(x[0], x[1], L, XY)
    np.testing.assert_allclose(np.array(Jx), _fd_twist(pose, x), rtol=0, atol=JAC_TOL)
    qf = lambda xx: np.array(circular_kinematics_psi(xx[0], xx[1], L, XY)[0])  # noqa: E731
    Jq_fd = np.stack([(qf(x + e) - qf(x - e)) / (2 * FD_STEP) for e in np.eye(2) * FD_STEP], axis=1)
    np.testing.assert_allclose(np.array(Jq), Jq_fd, rtol=0, atol=JAC_TOL)


def test_pose_is_the_arc_of_the_conventions():
    """Tip on the arc of radius L/theta in the bending plane; R = R_bs Rz(-theta) R_bs^T."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        th, d = rng.uniform(0.01, math.pi), rng.uniform(-math.pi, math.pi)
        u, v = bending_vector_from_psi(math.pi / 2 - th, d)
        _, _, p, R, _ = circular_kinematics(u, v, L, XY)
        rho = L / th
        x1 = np.array([math.cos(d), -math.sin(d), 0.0])
        p_ref = rho * (1 - math.cos(th)) * x1 + rho * math.sin(th) * np.array([0, 0, 1.0])
        Rbs = rotation_bds_from_sps(d)
        Rz = np.array([[math.cos(-th), -math.sin(-th), 0], [math.sin(-th), math.cos(-th), 0], [0, 0, 1]])
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-16)
        np.testing.assert_allclose(R, Rbs @ Rz @ Rbs.T, rtol=0, atol=1e-15)


def test_straight_limit_is_continuous_from_every_direction():
    k0 = circular_kinematics(0.0, 0.0, L, XY)
    np.testing.assert_allclose(k0[2], (0, 0, L), atol=0)
    np.testing.assert_allclose(k0[3], np.eye(3), atol=0)
    eps = 1e-7
    for a in np.linspace(0, 2 * math.pi, 9):
        k = circular_kinematics(eps * math.cos(a), eps * math.sin(a), L, XY)
        for x, x0, scale in zip(k, k0, (R_PITCH, R_PITCH, L, 1.0, 1.0)):
            assert np.abs(np.array(x) - np.array(x0)).max() <= 2 * eps * scale


def test_series_and_closed_form_agree_at_the_switch():
    lo = arc_coefficients((THETA_SERIES_RAD * (1 - 1e-9)) ** 2)
    hi = arc_coefficients((THETA_SERIES_RAD * (1 + 1e-9)) ** 2)
    np.testing.assert_allclose(lo, hi, rtol=1e-10, atol=0)
    # the series against the closed forms in 50-digit decimal arithmetic at theta = 0.03
    with localcontext() as ctx:
        ctx.prec = 50
        t = Decimal("0.03")
        sin_t = sum((-1) ** k * t ** (2 * k + 1) / Decimal(math.factorial(2 * k + 1)) for k in range(30))
        cos_t = sum((-1) ** k * t ** (2 * k) / Decimal(math.factorial(2 * k)) for k in range(30))
        ref = [sin_t / t, (1 - cos_t) / t**2, (t - sin_t) / t**3,
               (t * cos_t - sin_t) / (2 * t**3), (t * sin_t - 2 * (1 - cos_t)) / (2 * t**4)]
    np.testing.assert_allclose(arc_coefficients(0.03**2), [float(x) for x in ref], rtol=1e-15)


def test_q_is_eq36_and_eq39():
    rng = np.random.default_rng(36)
    for _ in range(10):
        tl, d = rng.uniform(-math.pi / 2, math.pi / 2), rng.uniform(-math.pi, math.pi)
        u, v = bending_vector_from_psi(tl, d)
        delta_i = [d + s for s in STANDARD_ANGULAR_POSITIONS_RAD]
        eq36 = [R_PITCH * math.cos(di) * (tl - math.pi / 2) for di in delta_i]
        np.testing.assert_allclose(circular_q(u, v, R_PITCH), eq36, rtol=0, atol=1e-17)
        k, tlc = 1.169, math.radians(15.21)
        eq39 = [R_PITCH * math.cos(di) * ((k * tl - tlc) - math.pi / 2) for di in delta_i]
        q = circular_q(u, v, R_PITCH, kappa=PAPER_CALIBRATION.kappa)
        np.testing.assert_allclose(q, eq39, rtol=0, atol=1e-15)


def test_pulled_backbone_is_on_the_inside_of_the_bend():
    q = circular_q(0.5, 0.0, R_PITCH)  # bend toward x_1 = x_b, backbone 1 sits there
    assert q[0] < 0 < q[1] and q[1] == pytest.approx(q[2])


def test_calibration_rejects_an_offset_at_straight():
    assert abs(PAPER_CALIBRATION.straight_offset_rad) < 1e-15
    with pytest.raises(ParameterError) as e:
        Calibration(1.169, math.radians(15.21) + 2 * CALIBRATION_OFFSET_TOL_RAD)
    assert e.value.name == "theta_lc_rad"
    with pytest.raises(ParameterError):
        Calibration(0.0, 0.0)


def test_psi_round_trip():
    tl, d = psi_from_bending_vector(*bending_vector_from_psi(0.3, -2.0))
    assert tl == pytest.approx(0.3) and d == pytest.approx(-2.0)
    assert psi_from_bending_vector(0.0, 0.0) == (math.pi / 2, 0.0)


def test_batch_equals_scalar():
    rng = np.random.default_rng(3)
    u = np.concatenate([rng.uniform(-2, 2, 50), rng.uniform(-1e-3, 1e-3, 20), [0.0]])
    v = np.concatenate([rng.uniform(-2, 2, 50), rng.uniform(-1e-3, 1e-3, 20), [0.0]])
    q, Jq, p, R, Jx = circular_batch(u, v, L, XY, kappa=1.169)
    for k in range(u.size):
        qs, Jqs, ps, Rs, Jxs = circular_kinematics(u[k], v[k], L, XY, kappa=1.169)
        np.testing.assert_allclose(q[k], qs, rtol=0, atol=1e-17)
        np.testing.assert_allclose(Jq, Jqs, rtol=0, atol=1e-17)
        np.testing.assert_allclose(p[k], ps, rtol=0, atol=1e-17)
        np.testing.assert_allclose(R[k], Rs, rtol=0, atol=1e-15)
        np.testing.assert_allclose(Jx[k], Jxs, rtol=0, atol=1e-15)


def _arc_length(P):
    """Length of a circular arc from its first, middle and last sampled points (exact for a circle)."""
    a, m, b = P[0], P[len(P) // 2], P[-1]
    ab, am = b - a, m - a
    x = math.atan2(np.linalg.norm(np.cross(ab, am)), ab @ am)  # inscribed angle = central angle / 4
    h = np.linalg.norm(am)
    return 2 * h * (x / math.sin(x) if x > 0 else 1.0)


def test_backbone_curves_are_offset_arcs_of_length_L_plus_q():
    u, v = bending_vector_from_psi(math.radians(20), math.radians(35))
    curves = circular_backbone_curves(u, v, L, XY, 41)
    q = circular_q(u, v, R_PITCH)
    _, _, p, R, _ = circular_kinematics(u, v, L, XY)
    for i in range(3):
        assert _arc_length(curves[i]) - L == pytest.approx(q[i], abs=1e-14)
        np.testing.assert_allclose(curves[i][-1], np.array(p) + np.array(R) @ (*XY[i], 0.0), atol=1e-16)
    assert _arc_length(curves[3]) == pytest.approx(L, abs=1e-15)
