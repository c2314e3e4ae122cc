"""Segments of n subsegments (Eqs. 29-34), frames, tip pose and shapes."""

import math

import numpy as np
import pytest

from cbr import ParameterError, mode1, mode2
from cbr.model.params import SubsegmentGeometry
from cbr.model.segment import (
    THETA_0,
    SegmentGeometry,
    _solve_next,
    rotation_bds_from_sps,
    solve_segment,
    solve_segment_theta,
)
from cbr.model.subsegment import full_constraints, solve_subsegment

DEG = math.pi / 180.0


def test_equal_lengths_give_eq30_and_eqs31_33():
    g = SegmentGeometry.uniform(3, 20e-3)
    sol = solve_segment(20 * DEG, 70 * DEG, g, mode2(g.subsegment(1)))
    d = sol.subsegments[0]
    # Eq. 30 by the general Eq. 29 solver too, not only by copying
    again = _solve_next(d, g.subsegment(2))
    assert np.allclose(again.as_vector(), d.as_vector(), rtol=1e-10, atol=1e-13)
    assert again.alpha_rad == pytest.approx(d.alpha_rad, abs=1e-12)
    assert np.allclose(sol.backbone_lengths_m, 3 * d.length_m, rtol=0, atol=1e-15)  # Eq. 31
    assert sol.theta_l_rad == pytest.approx(THETA_0 - 3 * 20 * DEG, abs=1e-14)  # Eq. 32
    assert np.allclose(sol.q_m, 3 * d.length_m[:3] - 3 * g.subsegment_lengths_m[0], atol=1e-15)  # Eq. 33


def test_unequal_lengths_satisfy_spacer_disk_conditions():
    g = SegmentGeometry((20e-3, 30e-3, 25e-3))
    sol = solve_segment(20 * DEG, 40 * DEG, g, mode2(g.subsegment(1)))
    axial = [s.force_signed_n * math.cos(0.5 * s.alpha_rad) for s in sol.subsegments]
    for a in axial[1:]:
        assert np.allclose(a, axial[0], rtol=1e-12, atol=1e-12)  # sliding: axial force continuous
    for s in sol.subsegments:
        assert np.abs(s.full_residual).max() < 1e-10
        assert s.length_m[3] == pytest.approx(s.geometry.length_m, abs=1e-14)
    # Eq. 34: actuation force is the axial component in the proximal subsegment
    assert np.allclose(sol.tau_n, axial[-1][:3])


def test_theta_solve_reaches_total_angle():
    g = SegmentGeometry((20e-3, 30e-3, 25e-3))
    sol = solve_segment_theta(THETA_0 - 50 * DEG, 0.4, g, mode1())
    assert sol.alpha_rad.sum() == pytest.approx(50 * DEG, abs=1e-12)


def test_mode1_tip_pose_is_the_circular_arc():
    """Mode 1: the primary is an exact arc, so the tip is the arc's end (Eq. 35's model)."""
    L, a, d = 30e-3, 40 * DEG, 25 * DEG
    sol = solve_segment(a, d, SegmentGeometry.uniform(1, L), mode1())
    rho = L / a
    x1 = np.array([math.cos(d), -math.sin(d), 0.0])
    expected = rho * (1 - math.cos(a)) * x1 + np.array([0, 0, rho * math.sin(a)])
    assert np.allclose(sol.tip_position_m, expected, atol=1e-15)
    # orientation: rotation by the bend angle about y_1
    y1 = np.array([math.sin(d), math.cos(d), 0.0])
    R = sol.tip_rotation
    assert np.allclose(R @ y1, y1, atol=1e-15)
    assert R[:, 2] @ np.array([0, 0, 1.0]) == pytest.approx(math.cos(a), abs=1e-15)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-15)


def test_frames_agree_with_conventions():
    R = rotation_bds_from_sps(0.3)
    assert np.allclose(R @ R.T, np.eye(3))
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 0], [0, 0, 1])  # x_s along z_b
    straight = solve_segment(1e-6, 0.3, SegmentGeometry(), mode1())
    assert np.allclose(straight.tip_rotation, np.eye(3), atol=1e-6)


def test_backbone_curves_close_on_the_disks():
    g = SegmentGeometry((25e-3, 30e-3))
    sol = solve_segment(25 * DEG, 200 * DEG, g, mode2(g.subsegment(1)))
    curves = sol.backbone_curves(31)
    r = g.pitch_radius_m
    tip = sol.tip_position_m
    R = sol.tip_rotation
    for i in range(3):
        sigma = i * 2 * math.pi / 3
        base = np.array([r * math.cos(sigma), r * math.sin(sigma), 0.0])
        assert np.allclose(curves[i][0], base, atol=1e-15)
        # the secondary ends on the end disk at its hole: tip + R (hole in GCS)
        assert np.allclose(curves[i][-1], tip + R @ base, atol=1e-12)
    assert np.allclose(curves[3][-1], tip, atol=1e-15)
    # lengths along the sampled curves approach the model's backbone lengths
    for j in range(4):
        seglen = np.linalg.norm(np.diff(curves[j], axis=0), axis=1).sum()
        assert seglen == pytest.approx(sol.backbone_lengths_m[j], rel=2e-4)


def test_secondaries_are_not_arcs_in_mode1():
    sol = solve_segment(30 * DEG, 15 * DEG, SegmentGeometry(), mode1())
    exact = sol.backbone_curves(81)
    arcs = sol.backbone_curves(81, circular=True)
    assert np.abs(exact[3] - arcs[3]).max() < 1e-15  # the primary is an arc
    dev = [np.abs(exact[j] - arcs[j]).max() for j in range(3)]
    assert max(dev) > 1e-5  # tens of micrometres: visibly not arcs


def test_turning_point_configuration_is_consistent():
    """Scan for a backbone with m > 0 (theta' = 0 inside) and check its constraints."""
    g = SubsegmentGeometry()
    found = 0
    for a in (10, 20, 30, 40):
        for d in range(0, 360, 7):
            s = solve_subsegment(a * DEG, d * DEG, g, mode2(g))
            if s.turning.any():
                found += 1
                full = full_constraints(s.f_n, s.phi_rad, s.m_nm, s.alpha_rad, s.delta_rad, g)
                assert np.abs(full).max() < 1e-10
    assert found > 0


def test_bad_segment_geometry():
    with pytest.raises(ParameterError) as info:
        SegmentGeometry((20e-3, -1e-3))
    assert info.value.name == "subsegment_lengths_m[1]"
    with pytest.raises(ParameterError):
        SegmentGeometry(())
