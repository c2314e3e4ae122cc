"""The slave controller's semantics without transport: alignment, clutch, watchdog, limits, NaN."""

import dataclasses
import math

import numpy as np
import pytest

import teleop.messages as msg
from cbr.kinematics.ik import InfeasibleConfigurationError
from teleop.nodes.master import ScriptedDevice
from teleop.nodes.slave_controller import Flags, SlaveController, SlaveOptions, State, build_controller_robot

MS = 1_000_000


@pytest.fixture(scope="module")
def robot():
    return build_controller_robot("xu-simaan-7.5mm", False)[1]


def _sample(dev, i, t_s=None, present=True, clutch=False):
    d = dev.read(i * 1e-3 if t_s is None else t_s)
    return msg.MasterSample(i, i * MS, i * MS, d.position_m, d.quaternion, present, clutch)


def test_follows_after_alignment_and_tracks(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    errs = []
    for i in range(3000):
        s = _sample(dev, i)
        out = ctl.tick(i * MS, s, i * MS)
        if i > 1500:
            p, _ = ctl.pose(out.base_q, out.bending_rad)
            errs.append(math.dist(p, out.target_p))
    assert ctl.state == State.FOLLOWING and ctl.counters.alignments == 1
    assert max(errs) < 1e-5  # model tip follows the reachable target (one DLS step per tick)


def test_misaligned_never_follows(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle", orientation_offset_rad=math.radians(30))
    for i in range(500):
        out = ctl.tick(i * MS, _sample(dev, i), i * MS)
        assert out.state == State.ALIGNING and not out.moved
    assert out.q_m == [0.0, 0.0, 0.0]


def test_watchdog_holds_and_requires_realignment(robot):
    opts = SlaveOptions()
    ctl = SlaveController(robot, opts)
    dev = ScriptedDevice(robot, "circle")
    i = 0
    for i in range(1500):
        s = _sample(dev, i)
        ctl.tick(i * MS, s, i * MS)
    last_rx = i * MS
    q_last = list(ctl.q)
    hold_at = None
    for j in range(i + 1, i + 200):  # no fresh sample: the last one keeps its receive time
        out = ctl.tick(j * MS, s, last_rx)
        if out.state == State.HOLD and hold_at is None:
            hold_at = j * MS
        if hold_at is not None:
            assert out.q_m == ctl.q and not out.moved and out.flags & Flags.WATCHDOG
    assert hold_at is not None and hold_at - last_rx <= opts.watchdog_s * 1e9 + 1 * MS
    q_hold = list(ctl.q)
    assert np.allclose(q_hold, q_last, atol=1e-4)
    # master comes back misaligned: ALIGNING, no motion
    bad = ScriptedDevice(robot, "circle", orientation_offset_rad=math.radians(40))
    k0 = i + 200
    for k in range(k0, k0 + 300):
        out = ctl.tick(k * MS, _sample(bad, k), k * MS)
        assert out.state in (State.ALIGNING,) and out.q_m == q_hold
    # the device back at the pose where the robot stopped (aligned): re-registers (no jump) and follows
    k0 += 300
    out = ctl.tick(k0 * MS, _sample(dev, k0, t_s=i * 1e-3), k0 * MS)
    assert out.state == State.FOLLOWING and ctl.counters.alignments == 2 and ctl.counters.watchdog_trips == 1
    assert np.allclose(out.q_m, q_hold, atol=1e-5)


def test_clutch_holds_and_reregisters(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    for i in range(1200):
        ctl.tick(i * MS, _sample(dev, i), i * MS)
    q0 = list(ctl.q)
    for i in range(1200, 1700):  # the device moves while clutched
        out = ctl.tick(i * MS, _sample(dev, i, clutch=True), i * MS)
        assert out.state == State.CLUTCHED and out.q_m == q0
    p_before, _ = ctl.pose(ctl.q_base, ctl.b)
    # released far from the clutch-in orientation: must re-align first
    out = ctl.tick(1700 * MS, _sample(dev, 1700, t_s=1.9), 1700 * MS)
    assert out.state == State.ALIGNING and out.q_m == q0
    # released with the orientation held (as a dVRK master holds it): re-registered at the new device position
    out = ctl.tick(1701 * MS, _sample(dev, 1701, t_s=1.199), 1701 * MS)
    assert out.state == State.FOLLOWING
    assert math.dist(out.target_p, p_before) < 1e-12  # registered at the current tip: no jump
    assert ctl.counters.clutches == 1


def test_operator_absent_idles(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    for i in range(1100):
        ctl.tick(i * MS, _sample(dev, i), i * MS)
    out = ctl.tick(1100 * MS, _sample(dev, 1100, present=False), 1100 * MS)
    assert out.state == State.IDLE and not out.moved


@pytest.mark.parametrize("lock_base", [False, True])
def test_limits_hold_on_every_command(lock_base):
    robot = build_controller_robot("xu-simaan-7.5mm", False, lock_base=lock_base)[1]
    ctl = SlaveController(robot, SlaveOptions(scale=3.0))  # far beyond the workspace
    dev = ScriptedDevice(robot, "circle", amplitude_rad=math.radians(70))
    lim = robot.continuum.limits[0]
    base = robot.base
    lo, hi = base.lower_position_limit_v, base.upper_position_limit_v
    vmax = base.velocity_limit
    flags = 0
    prev_b = prev_qb = prev_vb = None
    for i in range(3000):
        out = ctl.tick(i * MS, _sample(dev, i), i * MS)
        flags |= out.flags
        assert all(-lim.pull_stroke_m - 1e-12 <= q <= lim.push_stroke_m + 1e-12 for q in out.q_m)
        assert math.hypot(*out.bending_rad) <= lim.max_bending_rad + 1e-12
        qb = np.array(out.base_q)
        assert np.all(qb >= lo - 1e-12) and np.all(qb <= hi + 1e-12)
        if prev_b is not None:
            assert math.dist(prev_b, out.bending_rad) <= ctl.opts.max_rate * 1e-3 + 1e-12
            vb = (qb - prev_qb) / 1e-3
            assert np.all(np.abs(vb) <= vmax + 1e-9)
            assert np.all(np.abs(vb - prev_vb) <= ctl.opts.max_joint_accel * 1e-3 + 1e-9)
            prev_vb = vb
        else:
            prev_vb = np.zeros(len(qb))
        prev_b, prev_qb = list(out.bending_rad), qb
    assert flags & Flags.VELOCITY and flags & (Flags.BENDING | Flags.STROKE)
    if lock_base:
        assert robot.nq_base == 0 and out.base_q == []
    else:
        assert np.any(np.abs(np.array(out.base_q) - base.home()) > 1e-3)  # the base took part


def test_nan_from_the_ik_never_reaches_q(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    for i in range(1100):
        ctl.tick(i * MS, _sample(dev, i), i * MS)
    q0, qb0 = list(ctl.q), list(ctl.q_base)
    real_step = ctl.ik.step

    def nan_step(*a, **k):
        s = real_step(*a, **k)
        return dataclasses.replace(s, b=np.full_like(s.b, math.nan), q_base=np.full_like(s.q_base, math.nan))

    ctl.ik.step = nan_step
    out = ctl.tick(1100 * MS, _sample(dev, 1100), 1100 * MS)
    assert out.q_m == q0 and out.base_q == qb0 and all(math.isfinite(v) for v in out.q_m)
    assert out.flags & Flags.NON_FINITE and ctl.counters.non_finite_commands == 1


def test_typed_ik_error_holds_and_is_reported(robot):
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    for i in range(1100):
        ctl.tick(i * MS, _sample(dev, i), i * MS)
    q0 = list(ctl.q)

    def failing(*a, **k):
        raise InfeasibleConfigurationError(["joint x: made up for the test"])

    ctl.ik.step = failing
    out = ctl.tick(1100 * MS, _sample(dev, 1100), 1100 * MS)
    assert out.q_m == q0 and out.flags & Flags.IK and not out.moved
    assert "made up for the test" in ctl.status_body()["ik_error"]
    ctl.ik.step = type(ctl.ik).step.__get__(ctl.ik)  # the IK recovers: following goes on
    out = ctl.tick(1101 * MS, _sample(dev, 1101), 1101 * MS)
    assert out.moved and not out.flags & Flags.IK and ctl.status_body()["ik_error"] == ""


def test_whole_robot_tracks_position_and_orientation(robot):
    """With the base in the loop the operator's pose is reachable: both errors stay small (the orientation
    does not drift into the weakly damped base-roll / bend direction)."""
    from teleop.geometry import matmul3, rotation_angle, transpose3
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    ea, ep = [], []
    for i in range(5000):
        j = (i // 2) * 2  # master samples at 500 Hz, ticks at 1 kHz
        out = ctl.tick(i * MS, _sample(dev, j), j * MS)
        if i > 1500:
            p, R = ctl.pose(out.base_q, out.bending_rad)
            ea.append(rotation_angle(matmul3(ctl.target_R, transpose3(R))))
            ep.append(math.dist(p, out.target_p))
    assert math.sqrt(np.mean(np.square(ea))) < math.radians(0.1)
    assert math.sqrt(np.mean(np.square(ep))) < 2e-5
