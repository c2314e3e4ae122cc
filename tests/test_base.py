"""Rigid base (cbr.kinematics.base) and whole-robot model (cbr.kinematics.wholebody): loading, errors, FK, Jacobian."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import cbr
from cbr.errors import CbrError
from cbr.kinematics.base import (
    AttachFrameError,
    BaseModelError,
    RigidBase,
    UrdfLoadError,
    cmeel_share_file,
    load_base,
    shipped_base_urdf,
    transform_from_position_rpy,
)
from cbr.kinematics.wholebody import WholeBodyRobot

ROOT = Path(__file__).resolve().parent.parent
UR5_RELATIVE = "example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
#: Hand-computed FK vs Pinocchio (m, and rotation entries).
FK_TOL = 1e-12
#: Central-difference step (m or rad) and agreement of the Jacobian with the differences.
FD_STEP = 1e-6
FD_TOL = 1e-8
SEED = 20260505


def ur5_urdf() -> Path:
    """The UR5 URDF of example-robot-data; fails (never skips) when the wheel is missing."""
    p = cmeel_share_file(UR5_RELATIVE)
    if p is None:
        pytest.fail(f"the UR5 URDF <cmeel prefix>/share/{UR5_RELATIVE} is not installed: "
                    "pip install example-robot-data (part of the 'test' extra)")
    return p


def stage_robot(toml: str = "two_segment_4p2mm.toml", geometry: bool = False) -> WholeBodyRobot:
    urdf, frame = shipped_base_urdf("stage4")
    return WholeBodyRobot.from_description(cbr.load_description(ROOT / "cbr" / "robots" / toml), urdf, frame,
                                           geometry=geometry)


def ur5_robot(toml: str = "two_segment_4p2mm.toml") -> WholeBodyRobot:
    return WholeBodyRobot.from_description(cbr.load_description(ROOT / "cbr" / "robots" / toml), ur5_urdf(), "tool0",
                                           geometry=False)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def stage_mount_by_hand(q: np.ndarray) -> np.ndarray:
    """world <- cbr_mount of cbr/robots/base/stage4.urdf, from its joint origins (see the URDF's comment)."""
    x, y, s, phi = q
    T = np.eye(4)
    T[:3, :3] = rot_x(math.pi) @ rot_z(phi)
    T[:3, 3] = (x, y, 0.30 - s - 0.12)
    return T


def numeric_jacobian(robot: WholeBodyRobot, q: np.ndarray, b: np.ndarray, h: float = FD_STEP) -> np.ndarray:
    """Central differences of the tip pose in the tangent space: rows (v of the tip point, omega), world."""
    T0 = robot.transform_world_from_tip(q, b)
    J = np.zeros((6, robot.nv))
    for i in range(robot.nv):
        dv = np.zeros(robot.nv)
        dv[i] = h
        nb = robot.nv_base
        Tp = robot.transform_world_from_tip(pin.integrate(robot.model, q, dv[:nb]), b + dv[nb:].reshape(-1, 2))
        Tm = robot.transform_world_from_tip(pin.integrate(robot.model, q, -dv[:nb]), b - dv[nb:].reshape(-1, 2))
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2.0 * h)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2.0 * h) @ T0[:3, :3].T
        J[3:, i] = (W[2, 1], W[0, 2], W[1, 0])
    return J


# ------------------------------------------------------------------ loading and errors

def test_shipped_stage_loads_with_limits_and_visual_geometry():
    urdf, frame = shipped_base_urdf("stage4")
    base = load_base(urdf, frame)
    assert isinstance(base, RigidBase)
    assert (base.nq, base.nv) == (4, 4)
    assert base.joint_names_v == ("x_joint", "y_joint", "insertion_joint", "roll_joint")
    np.testing.assert_allclose(base.lower_position_limit_v, [-0.05, -0.05, 0.0, -math.pi])
    np.testing.assert_allclose(base.upper_position_limit_v, [0.05, 0.05, 0.10, math.pi])
    np.testing.assert_allclose(base.velocity_limit, [0.05, 0.05, 0.02, 2.0])
    assert isinstance(base.visual_model, pin.GeometryModel)
    assert base.visual_model.ngeoms == 6  # boxes and cylinders of the URDF
    assert isinstance(base.collision_model, pin.GeometryModel)


def test_ur5_loads_with_meshes_from_the_cmeel_prefix():
    base = load_base(ur5_urdf(), "tool0")
    assert (base.nq, base.nv) == (6, 6)
    assert base.visual_model.ngeoms >= 6
    assert all(g.meshPath for g in base.visual_model.geometryObjects)


def test_missing_attach_frame_names_it_and_lists_available_frames():
    urdf, _ = shipped_base_urdf("stage4")
    with pytest.raises(AttachFrameError) as ei:
        load_base(urdf, "tool_flange")
    e = ei.value
    assert isinstance(e, CbrError) and isinstance(e, BaseModelError)
    assert e.frame == "tool_flange" and "cbr_mount" in e.available_frames and "roll_link" in e.available_frames
    msg = str(e)
    assert "'tool_flange'" in msg and "stage4.urdf" in msg and "cbr_mount" in msg and "insertion_slide" in msg


def test_bad_urdf_names_it(tmp_path):
    bad = tmp_path / "broken_base.urdf"
    bad.write_text('<robot name="x"><link name="a"/><joint name="j" type="revolute">')
    with pytest.raises(UrdfLoadError) as ei:
        load_base(bad, "a")
    assert "broken_base.urdf" in str(ei.value) and ei.value.urdf_path == str(bad)
    assert isinstance(ei.value, CbrError) and "valid URDF" in ei.value.reason
    with pytest.raises(UrdfLoadError, match="no_such_base.urdf.*no such file"):
        load_base(tmp_path / "no_such_base.urdf", "a")


def test_missing_mesh_is_a_load_error_naming_the_urdf(tmp_path):
    u = tmp_path / "mesh_base.urdf"
    u.write_text('<robot name="m"><link name="a"><visual><geometry><mesh filename="package://nowhere/x.stl"/>'
                 '</geometry></visual></link></robot>')
    with pytest.raises(UrdfLoadError, match="mesh_base.urdf"):
        load_base(u, "a")
    assert load_base(u, "a", geometry=False).visual_model is None  # the kinematics alone still loads


def test_bad_mount_transform():
    urdf, frame = shipped_base_urdf("stage4")
    with pytest.raises(BaseModelError, match="not a rigid transform"):
        load_base(urdf, frame, transform_attach_from_bds=2.0 * np.eye(4), geometry=False)


# ------------------------------------------------------------------ forward kinematics

@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (0.01, -0.02, 0.03, 0.5), (-0.05, 0.05, 0.10, -3.0)])
def test_stage_fk_against_hand_computed_pose(q):
    robot = stage_robot()
    q = np.array(q)
    kin = robot.forward_kinematics(q, np.zeros((2, 2)))
    T_hand = stage_mount_by_hand(q)
    np.testing.assert_allclose(kin.transform_world_from_frame["cbr_mount"], T_hand, atol=FK_TOL)
    np.testing.assert_allclose(kin.transform_world_from_bds, T_hand, atol=FK_TOL)
    # straight continuum: the tip is L_total further along the mount's z axis (pointing down)
    L = sum(s.length_m for s in robot.continuum.segments)
    T_tip = T_hand @ np.block([[np.eye(3), np.array([[0.0], [0.0], [L]])], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(kin.transform_world_from_tip, T_tip, atol=FK_TOL)
    assert kin.transform_world_from_tip[2, 3] == pytest.approx(0.30 - q[2] - 0.12 - L, abs=FK_TOL)
    # intermediate frames: the x carriage only moves along x
    np.testing.assert_allclose(kin.transform_world_from_frame["x_carriage"][:3, 3], (q[0], 0.0, 0.30), atol=FK_TOL)


def test_bent_tip_is_the_continuum_pose_carried_by_the_mount():
    robot = stage_robot()
    rng = np.random.default_rng(SEED)
    for _ in range(5):
        q = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0, 0.1), rng.uniform(-3, 3)])
        b = rng.uniform(-0.8, 0.8, (2, 2))
        T_expected = stage_mount_by_hand(q) @ robot.continuum.tip_pose(b)
        np.testing.assert_allclose(robot.transform_world_from_tip(q, b), T_expected, atol=FK_TOL)
        kin = robot.forward_kinematics(q, b)
        assert len(kin.transform_world_from_segment) == 3
        np.testing.assert_allclose(kin.transform_world_from_tip, T_expected, atol=FK_TOL)
        np.testing.assert_allclose(kin.q_m, robot.continuum.q_m(b), atol=1e-15)


def test_description_base_pose_is_the_mount():
    urdf, frame = shipped_base_urdf("stage4")
    desc = cbr.load_description(ROOT / "cbr" / "robots" / "xu_simaan_7p5mm.toml")
    mount = transform_from_position_rpy((0.001, 0.002, 0.003), (0.1, -0.2, 0.3))
    base = load_base(urdf, frame, transform_attach_from_bds=mount, geometry=False)
    robot = WholeBodyRobot(base, desc.build())
    q = np.array([0.01, 0.0, 0.02, 0.4])
    b = np.array([[0.3, -0.1]])
    expected = stage_mount_by_hand(q) @ mount @ robot.continuum.tip_pose(b)
    np.testing.assert_allclose(robot.transform_world_from_tip(q, b), expected, atol=FK_TOL)
    np.testing.assert_allclose(numeric_jacobian(robot, q, b), robot.jacobian(q, b), atol=FD_TOL)


def test_backbone_curves_in_the_world_end_at_the_tip():
    robot = stage_robot()
    q, b = np.array([0.01, 0.02, 0.04, 1.0]), np.array([[0.5, 0.2], [-0.3, 0.6]])
    curves = robot.backbone_curves_world(q, b)
    np.testing.assert_allclose(curves[-1][3][-1], robot.transform_world_from_tip(q, b)[:3, 3], atol=1e-12)


# ------------------------------------------------------------------ Jacobian

@pytest.mark.parametrize("straight", [True, False])
def test_stage_jacobian_against_central_differences(straight):
    robot = stage_robot()
    rng = np.random.default_rng(SEED + int(straight))
    for _ in range(4):
        q = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0, 0.1), rng.uniform(-3, 3)])
        b = np.zeros((2, 2)) if straight else rng.uniform(-0.9, 0.9, (2, 2))
        np.testing.assert_allclose(robot.jacobian(q, b), numeric_jacobian(robot, q, b), atol=FD_TOL)


@pytest.mark.parametrize("straight", [True, False])
def test_ur5_jacobian_against_central_differences(straight):
    robot = ur5_robot()
    rng = np.random.default_rng(SEED + 7 + int(straight))
    for _ in range(4):
        q = rng.uniform(-3.0, 3.0, 6)
        b = np.zeros((2, 2)) if straight else rng.uniform(-0.9, 0.9, (2, 2))
        J = robot.jacobian(q, b)
        assert J.shape == (6, 10)
        np.testing.assert_allclose(J, numeric_jacobian(robot, q, b), atol=FD_TOL)


def test_one_straight_segment_among_bent_ones():
    robot = ur5_robot()
    q = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.4])
    b = np.array([[0.0, 0.0], [0.4, -0.7]])
    np.testing.assert_allclose(robot.jacobian(q, b), numeric_jacobian(robot, q, b), atol=FD_TOL)


def test_exact_model_continuum_composes_too():
    urdf, frame = shipped_base_urdf("stage4")
    robot = WholeBodyRobot.from_description(cbr.load_description(ROOT / "cbr" / "robots" / "xu_simaan_7p5mm.toml"),
                                            urdf, frame, model="exact", geometry=False)
    q, b = np.array([0.01, 0.0, 0.02, 0.4]), np.array([[0.3, -0.1]])
    circ = stage_robot("xu_simaan_7p5mm.toml")
    # mode 1 with one subsegment is exactly circular (docs/model.md): same pose, Jacobian to the FD accuracy
    np.testing.assert_allclose(robot.transform_world_from_tip(q, b), circ.transform_world_from_tip(q, b), atol=1e-9)
    np.testing.assert_allclose(robot.jacobian(q, b), circ.jacobian(q, b), atol=1e-6)


def test_fast_path_outputs_are_reused_and_copies_are_not():
    robot = stage_robot()
    q, b = np.array([0.0, 0.0, 0.05, 0.0]), np.zeros((2, 2))
    T1, J1 = robot.tip_pose_and_jacobian(q, b)
    J_copy = robot.jacobian(q, b)
    T2, J2 = robot.tip_pose_and_jacobian(q, np.full((2, 2), 0.3))
    assert T1 is T2 and J1 is J2
    assert not np.allclose(J_copy, J2)


def test_bad_configuration_is_a_parameter_error():
    robot = stage_robot()
    with pytest.raises(cbr.ParameterError, match="q_base"):
        robot.forward_kinematics(np.zeros(3), np.zeros((2, 2)))
    with pytest.raises(cbr.ParameterError, match="bending vectors"):
        robot.forward_kinematics(np.zeros(4), np.zeros(3))


def test_robot_description_names_its_base():
    """Every shipped robot names a base URDF and attach frame that load (the base comes from the description)."""
    import glob

    import cbr
    from cbr.kinematics.wholebody import WholeBodyRobot

    for path in sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "cbr", "robots", "*.toml"))):
        desc = cbr.load_description(path)
        assert desc.base_urdf is not None and desc.base_attach_frame == "cbr_mount", path
        robot = WholeBodyRobot.from_description(desc, geometry=False)
        T, J = robot.tip_pose_and_jacobian(np.zeros(robot.nq_base), np.zeros((robot.n_segments, 2)))
        assert np.all(np.isfinite(T)) and J.shape == (6, robot.nv_base + 2 * robot.n_segments)


def test_robot_description_base_errors_name_the_field(tmp_path):
    import cbr
    from cbr.description import RobotFileError

    src = open(os.path.join(os.path.dirname(__file__), "..", "cbr", "robots", "xu_simaan_7p5mm.toml")).read()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace('urdf = "base/stage4.urdf"', 'urdf = "nope.urdf"'))
    with pytest.raises(RobotFileError) as info:
        cbr.load_description(bad)
    assert any(p.path == "base.urdf" for p in info.value.problems)
    bad.write_text(src.replace('attach_frame = "cbr_mount"\n', ""))
    with pytest.raises(RobotFileError) as info:
        cbr.load_description(bad)
    assert any(p.path == "base.attach_frame" for p in info.value.problems)


def test_home_is_the_middle_of_every_joint_range():
    base = stage_robot().base
    q = base.home()
    lo, hi = base.lower_position_limit_v, base.upper_position_limit_v
    assert np.allclose(q, 0.5 * (lo + hi)) and not base.position_limit_violations(q)


def test_locked_base_keeps_the_attach_frame_where_the_joints_put_it():
    robot = stage_robot(geometry=True)
    rng = np.random.default_rng(SEED)
    lo, hi = robot.base.lower_position_limit_v, robot.base.upper_position_limit_v
    q = rng.uniform(lo, hi)
    locked = WholeBodyRobot(robot.base.locked(q), robot.continuum)
    assert locked.nq_base == 0 and locked.nv == 2 * robot.n_segments
    b = rng.uniform(-0.3, 0.3, size=(robot.n_segments, 2))
    T_free, J_free = (a.copy() for a in robot.tip_pose_and_jacobian(q, b))
    T_lock, J_lock = locked.tip_pose_and_jacobian(np.zeros(0), b)
    assert np.allclose(T_lock, T_free, atol=FK_TOL)
    assert np.allclose(J_lock, J_free[:, robot.nv_base:], atol=FK_TOL)  # the continuum's columns only
    assert locked.base.visual_model.ngeoms == robot.base.visual_model.ngeoms  # still drawable
    with pytest.raises(CbrError, match="q_base"):
        robot.base.locked(np.zeros(2))


def test_description_without_a_base_gets_the_fixed_base():
    from dataclasses import replace
    desc = replace(cbr.load_description(ROOT / "cbr" / "robots" / "xu_simaan_7p5mm.toml"),
                   base_urdf=None, base_attach_frame=None)
    robot = WholeBodyRobot.from_description(desc, geometry=False)
    assert robot.nq_base == 0
    b = np.array([[0.2, -0.1]])
    T, _ = robot.tip_pose_and_jacobian(np.zeros(0), b)
    assert np.allclose(T, robot.continuum.kinematics(b, jacobian=False).tip_pose, atol=FK_TOL)  # world = BDS
