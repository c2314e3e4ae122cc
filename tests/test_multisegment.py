"""Multi-segment robots (cbr.model.multisegment): coupling, chained pose, spatial Jacobian, limits."""

import math

import numpy as np
import pytest

from cbr.errors import ParameterError
from cbr.model.circular import PAPER_CALIBRATION
from cbr.model.multisegment import LimitError, MultiSegmentRobot, SegmentLimits
from cbr.model.segment import SegmentGeometry
from cbr.model.segment_models import CircularSegment, ExactSegment

LENGTH_TOL_M = 1e-12  # agreement of lengths (m)
FD_STEP = 1e-6
JAC_TOL = 1e-8
P = 21  # points per segment piece


def _three_segment(calibrated=False):
    cal = PAPER_CALIBRATION if calibrated else None
    return MultiSegmentRobot([
        CircularSegment(SegmentGeometry.uniform(1, 30e-3, pitch_radius_m=3e-3), calibration=cal),
        CircularSegment(SegmentGeometry.uniform(2, 12e-3, pitch_radius_m=2e-3),
                        angular_positions_rad=(math.radians(60), math.radians(180), math.radians(300)),
                        calibration=cal),
        CircularSegment(SegmentGeometry.uniform(1, 20e-3, pitch_radius_m=1.2e-3),
                        angular_positions_rad=(0.3, 2.0, 4.5), calibration=cal),
    ])


def _configs():
    rng = np.random.default_rng(1994)
    out = [rng.uniform(-1.2, 1.2, (3, 2)) for _ in range(4)]
    near = rng.uniform(-1.2, 1.2, (3, 2))
    near[1] = rng.uniform(-1e-6, 1e-6, 2)  # a segment within 1e-6 rad of straight
    out.append(near)
    out.append(np.zeros((3, 2)))
    return out


def _arc_length(Q):
    a, m, b = Q[0], Q[len(Q) // 2], Q[-1]
    ab, am = b - a, m - a
    x = math.atan2(np.linalg.norm(np.cross(ab, am)), ab @ am)
    return 2 * np.linalg.norm(am) * (x / math.sin(x) if x > 0 else 1.0)


def _circle_residual(Q):
    """Max distance of the sampled points from the circle through first, middle and last point."""
    a, m, b = Q[0], Q[len(Q) // 2], Q[-1]
    u, w = m - a, b - a
    n = np.cross(u, w)
    if np.linalg.norm(n) < 1e-14:
        return np.abs(np.cross(Q - a, w / np.linalg.norm(w))).max()
    c = a + (np.cross(n, u) * (w @ w) + np.cross(w, n) * (u @ u)) / (2 * n @ n)
    rad = np.linalg.norm(a - c)
    return max(np.abs(np.linalg.norm(Q - c, axis=1) - rad).max(), abs((Q - c) @ n / np.linalg.norm(n)).max())


@pytest.mark.parametrize("cfg", _configs()[:5])
def test_coupling_equals_backbone_lengths_measured_on_the_chained_arcs(cfg):
    rob = _three_segment()
    q = rob.q_m(cfg)
    curves = rob.backbone_curves(cfg, P)
    poses = rob.kinematics(cfg, jacobian=False).segment_poses
    for k, seg in enumerate(rob.segments):
        L_primary = sum(s.length_m for s in rob.segments[: k + 1])
        for i, (x, y) in enumerate(seg.secondary_xy_m):
            c = curves[k][i]
            total = 0.0
            for j in range(k + 1):
                start = j * (P - 1)
                piece = c[start:] if j == k else c[start:start + P]
                # the piece starts and ends in the holes at (x, y) of segment j's disks
                np.testing.assert_allclose(piece[0], poses[j][:3, :3] @ (x, y, 0) + poses[j][:3, 3], atol=1e-15)
                np.testing.assert_allclose(piece[-1], poses[j + 1][:3, :3] @ (x, y, 0) + poses[j + 1][:3, 3],
                                           atol=1e-15)
                if np.linalg.norm(cfg[j]) > 1e-3:  # the circumcentre is ill-conditioned near straight
                    assert _circle_residual(piece) < 1e-14
                total += _arc_length(piece)
            assert abs((total - L_primary) - q[k, i]) <= LENGTH_TOL_M


def test_calibration_scales_only_the_own_segment_term():
    b = _configs()[0]
    plain, cal = _three_segment(), _three_segment(calibrated=True)
    C0, C1 = plain.coupling_matrix(), cal.coupling_matrix()
    for k in range(3):
        rows = slice(3 * k, 3 * k + 3)
        np.testing.assert_allclose(C1[rows, 2 * k:2 * k + 2], 1.169 * C0[rows, 2 * k:2 * k + 2], rtol=1e-15)
        np.testing.assert_array_equal(C1[rows, : 2 * k], C0[rows, : 2 * k])
    np.testing.assert_allclose(cal.q_m(b).ravel(), C1 @ b.ravel(), atol=1e-17)


def _fd_jacobian(rob, b):
    x = b.ravel()
    R0 = rob.tip_pose(x)[:3, :3]
    J = np.zeros((6, x.size))
    for c in range(x.size):
        d = np.zeros(x.size)
        d[c] = FD_STEP
        Tp, Tm = rob.tip_pose(x + d), rob.tip_pose(x - d)
        J[:3, c] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * FD_STEP)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * FD_STEP) @ R0.T
        J[3:, c] = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    return J


@pytest.mark.parametrize("cfg", _configs())
def test_spatial_jacobian_matches_central_differences(cfg):
    rob = _three_segment()
    kin = rob.kinematics(cfg)
    np.testing.assert_allclose(kin.jacobian, _fd_jacobian(rob, cfg), rtol=0, atol=JAC_TOL)
    p, R, J = rob.tip_pose_and_jacobian_fast(cfg)
    np.testing.assert_allclose(p, kin.tip_pose[:3, 3], atol=1e-16)
    np.testing.assert_allclose(R, kin.tip_pose[:3, :3], atol=1e-15)
    np.testing.assert_allclose(J, kin.jacobian, atol=1e-15)


def test_segment_base_is_previous_end_disk():
    rob = _three_segment()
    b = _configs()[1]
    kin = rob.kinematics(b, jacobian=False)
    T = np.eye(4)
    for k, s in enumerate(rob.segments):
        np.testing.assert_allclose(kin.segment_poses[k], T, atol=1e-15)
        T = T @ s.tip_pose(b[k])
    np.testing.assert_allclose(kin.tip_pose, T, atol=1e-15)


def test_exact_robot_matches_circular_robot_pose_in_mode_1():
    gs = [SegmentGeometry.uniform(1, 30e-3), SegmentGeometry.uniform(1, 20e-3, pitch_radius_m=2e-3)]
    circ = MultiSegmentRobot([CircularSegment(g) for g in gs])
    exact = MultiSegmentRobot([ExactSegment(g) for g in gs])
    b = np.array([[0.4, -0.2], [0.0, 0.6]])
    ke, kc = exact.kinematics(b), circ.kinematics(b)
    np.testing.assert_allclose(ke.tip_pose, kc.tip_pose, atol=1e-9)
    np.testing.assert_allclose(ke.jacobian, kc.jacobian, atol=1e-7)
    # pass-through terms identical, own-segment terms from the exact model
    np.testing.assert_allclose(ke.q_m[1] - exact.segments[1].q_m(b[1]), kc.q_m[1] - circ.segments[1].q_m(b[1]),
                               atol=1e-16)
    with pytest.raises(ParameterError):
        exact.coupling_matrix()


def test_limits_report_every_violation():
    rob = MultiSegmentRobot(
        [CircularSegment(SegmentGeometry.uniform(1, 30e-3)), CircularSegment(SegmentGeometry.uniform(1, 20e-3))],
        [SegmentLimits(2e-3, 2e-3, math.radians(60)), SegmentLimits(1e-3, 5e-3, math.radians(90))],
    )
    ok = np.array([[0.2, 0.0], [0.05, 0.0]])
    assert rob.limit_violations(ok) == []
    bad = np.array([[math.radians(70), 0.0], [0.0, 0.0]])  # 70 deg: q_1 = -3.67 mm, and the pass-through
    v = rob.limit_violations(bad)
    kinds = {(x.segment, x.what) for x in v}
    assert (0, "bending") in kinds and (0, "q[0]") in kinds and (1, "q[0]") in kinds
    with pytest.raises(LimitError) as e:
        rob.check_limits(bad)
    assert len(e.value.violations) == len(v)
    with pytest.raises(ParameterError):
        SegmentLimits(-1.0, 1.0)


def test_bad_config_shape():
    with pytest.raises(ParameterError):
        _three_segment().kinematics(np.zeros(4))
