"""The segment object (cbr.model.segment_models): one interface, circular and exact models."""

import math

import numpy as np
import pytest

from cbr.errors import ParameterError
from cbr.model.circular import PAPER_CALIBRATION, bending_vector_from_psi
from cbr.model.params import mode2
from cbr.model.segment import SegmentGeometry
from cbr.model.segment_models import CircularSegment, ExactSegment, make_segment

POSE_AGREEMENT_M = 1e-9  # circular vs exact pose (m): the mode 1 primary is an exact arc
ROT_AGREEMENT = 1e-9
CONFIGS_DEG = [(60.0, 15.0), (30.0, -100.0), (80.0, 200.0), (89.9, 45.0)]


@pytest.fixture(scope="module")
def models():
    g1 = SegmentGeometry.uniform(1)
    # equal subsegments (Eq. 30): every subsegment bends alike, the primary is one arc; with
    # unequal lengths the mode-1 primary is piecewise circular with different curvatures
    g3 = SegmentGeometry((25e-3, 25e-3, 25e-3))
    return {"n1": (CircularSegment(g1), ExactSegment(g1)), "n3": (CircularSegment(g3), ExactSegment(g3))}


@pytest.mark.parametrize("name", ["n1", "n3"])
@pytest.mark.parametrize("tl,d", CONFIGS_DEG)
def test_mode1_exact_and_circular_tip_poses_agree(models, name, tl, d):
    circ, exact = models[name]
    kc = circ.kinematics_psi(math.radians(tl), math.radians(d), jacobians=False)
    ke = exact.kinematics_psi(math.radians(tl), math.radians(d), jacobians=False)
    assert np.abs(kc.tip_position_m - ke.tip_position_m).max() <= POSE_AGREEMENT_M
    assert np.abs(kc.tip_rotation - ke.tip_rotation).max() <= ROT_AGREEMENT


def test_mode1_twist_jacobians_agree(models):
    circ, exact = models["n1"]
    b = bending_vector_from_psi(math.radians(50), math.radians(-20))
    np.testing.assert_allclose(exact.kinematics(b).jacobian_x, circ.kinematics(b).jacobian_x, rtol=0, atol=1e-8)


def test_exact_q_agrees_with_circular_to_first_order_at_straight(models):
    """The circular q is the exact q's linearisation at straight: J_q agree there, q differ at O(theta^2)."""
    circ, exact = models["n1"]
    Je = exact.kinematics((0.0, 0.0)).jacobian_q
    Jc = circ.kinematics((0.0, 0.0)).jacobian_q
    np.testing.assert_allclose(Je, Jc, rtol=0, atol=1e-6 * np.abs(Jc).max())
    d1 = np.abs(exact.q_m((0.1, 0.05)) - circ.q_m((0.1, 0.05))).max()
    d2 = np.abs(exact.q_m((0.2, 0.1)) - circ.q_m((0.2, 0.1))).max()
    assert 0 < d1 and 7 < d2 / d1 < 10  # the circular q's error grows as theta^3


def test_psi_and_bending_vector_calls_agree(models):
    for seg in models["n1"]:
        b = bending_vector_from_psi(math.radians(40), math.radians(70))
        kb = seg.kinematics(b)
        kp = seg.kinematics_psi(math.radians(40), math.radians(70))
        np.testing.assert_allclose(kb.q_m, kp.q_m, atol=1e-15)
        np.testing.assert_allclose(kb.tip_pose, kp.tip_pose, atol=1e-15)
        th = math.radians(50)
        M = np.array([[-math.cos(math.radians(70)), -b[1]], [-math.sin(math.radians(70)), b[0]]])
        np.testing.assert_allclose(kp.jacobian_q, kb.jacobian_q @ M, atol=1e-15)
        assert kp.parameterisation == "psi" and th > 0


def test_exact_straight_configuration(models):
    _, exact = models["n3"]
    k = exact.kinematics((0.0, 0.0))
    np.testing.assert_array_equal(k.q_m, np.zeros(3))
    np.testing.assert_allclose(k.tip_pose[:3, 3], (0, 0, 75e-3))
    assert np.all(np.isfinite(k.jacobian_x)) and np.all(np.isfinite(k.jacobian_q))


def test_exact_jacobian_is_continuous_through_straight(models):
    _, exact = models["n1"]
    J0 = exact.kinematics((0.0, 0.0)).jacobian_x
    J1 = exact.kinematics((3e-7, -2e-7)).jacobian_x
    np.testing.assert_allclose(J0, J1, rtol=0, atol=1e-6)


def test_calibration_scales_circular_q_only():
    g = SegmentGeometry.uniform(1)
    plain, cal = CircularSegment(g), CircularSegment(g, calibration=PAPER_CALIBRATION)
    b = (0.4, -0.3)
    np.testing.assert_allclose(cal.q_m(b), 1.169 * plain.q_m(b), rtol=1e-15)
    np.testing.assert_allclose(cal.tip_pose(b), plain.tip_pose(b), atol=0)


def test_mode2_exact_tip_retracts_slightly():
    """Mode 2 is not an exact arc (Fig. 8: ~0.03 mm retraction of a 30 deg subsegment)."""
    g = SegmentGeometry.uniform(1)
    e2 = ExactSegment(g, resolution=mode2(g.subsegment(1)))
    c = CircularSegment(g)
    b = bending_vector_from_psi(math.radians(60), math.radians(15))
    gap = np.linalg.norm(e2.tip_pose(b)[:3, 3] - c.tip_pose(b)[:3, 3])
    assert 1e-6 < gap < 1e-4


def test_model_errors():
    g = SegmentGeometry.uniform(1)
    with pytest.raises(ParameterError):
        ExactSegment(g, angular_positions_rad=(0.0, 2.0, 4.0))
    with pytest.raises(ParameterError):
        make_segment("spline", g)
    with pytest.raises(ParameterError):
        CircularSegment(g).kinematics((math.nan, 0.0))
    with pytest.raises(ParameterError):
        CircularSegment(g).kinematics_psi(math.pi, 0.0)  # theta_L > pi/2: negative bend
    with pytest.raises(ParameterError):
        ExactSegment(g).kinematics((4.0, 0.0), jacobians=False)


@pytest.mark.parametrize("model", ["circular", "exact"])
def test_backbone_curves_end_at_the_tip(model):
    g = SegmentGeometry((15e-3, 15e-3))
    seg = make_segment(model, g)
    b = bending_vector_from_psi(math.radians(50), math.radians(10))
    curves = seg.backbone_curves(b, 21)
    T = seg.tip_pose(b)
    assert len(curves) == 4 and all(c.shape == (41, 3) for c in curves)
    np.testing.assert_allclose(curves[3][-1], T[:3, 3], atol=1e-12)
    for i, (x, y) in enumerate(seg.secondary_xy_m):
        np.testing.assert_allclose(curves[i][-1], T[:3, 3] + T[:3, :3] @ (x, y, 0.0), atol=1e-9)
        np.testing.assert_allclose(curves[i][0], (x, y, 0.0), atol=1e-12)
