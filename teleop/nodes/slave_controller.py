"""The slave's controller: the teleoperation state machine, its limits and the IK step, without transport.

:class:`SlaveController` is the pure logic of the slave node (:mod:`teleop.nodes.slave`, which does the
timing and the zenoh I/O): call :meth:`SlaveController.tick` at the loop rate with the latest master
sample and the receive times; it returns the command to publish (:class:`TickOutput`).

State machine (``State``)::

    IDLE ──operator present──> ALIGNING ──orientation error < tol, no clutch──> FOLLOWING
      ^                          ^   ^                                            │  │
      └──── operator absent ─────┘   └────────── clutch released ── CLUTCHED <────┘  │
    HOLD (watchdog / plant lost) ── fresh samples, operator present ──> ALIGNING <───┘ (fault)

* **follows only** in FOLLOWING: the operator is present and the device's
  orientation (through the registration ``R_reg``) was within
  ``align_tol_rad`` of the robot tip's when following started.
* **registration** on entering FOLLOWING (also after every clutch release):
  target ``p = p_tip0 + scale R_reg (p_dev - p_dev0)`` (motion scaling,
  incremental translation) and ``R = R_off R_reg R_dev`` with
  ``R_off = R_tip0 (R_reg R_dev0)^T`` (no orientation jump).
* **clutch** stops following (hold); release re-registers through ALIGNING.
* **watchdog**: no fresh master sample (by local receive time) for
  ``watchdog_s`` (50 ms) -> HOLD: nothing moves, the fault is counted and
  reported, and following resumes only through ALIGNING.  The same for the
  plant's state once it has been seen (``plant_watchdog_s``).
* **limits** on every command: bending-vector velocity and acceleration
  (per segment, norm), bending angle, actuation strokes (q is linear in b, so
  the step is scaled back exactly); base joints: velocity (URDF), acceleration
  (``max_joint_accel``) and position limits; and a final finiteness check: a
  non-finite command is never published (the last command is held).

The IK is :class:`cbr.kinematics.ik.DifferentialIK` on the whole robot
(:class:`cbr.kinematics.wholebody.WholeBodyRobot`: the description's rigid base, or the
shipped fixed base, carrying the calibrated circular model): one step per
tick toward the target pose in the **world** frame (the base URDF's root),
position first (orientation rows weighted by ``ROTATION_WEIGHT_M_PER_RAD``),
base motion ``BASE_WEIGHT`` times costlier than continuum motion.  A typed IK
error (:class:`cbr.CbrError`) holds the last command (flag ``ik``, reported
in the status).  ``--lock-base`` locks the base at its home
(:meth:`cbr.kinematics.base.RigidBase.home`, the middle of every joint range).  The
registration ``R_reg`` maps device axes to the world: by default the device
frame is the robot's BDS at home (turned by ``registration_rpy_rad``).  Per tick the IK takes its
fast path away from the limits (:meth:`cbr.kinematics.ik.DifferentialIK.step`); :meth:`SlaveController.prefetch`
computes the kinematics of the configuration the next tick starts from
(:meth:`cbr.kinematics.ik.DifferentialIK.prefetch`), for the node to call after the command is out.

:class:`SlaveOptions` holds the node's options as well (timing, compensation, duration): one object
configures the node and its controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

import cbr
import teleop.messages as msg
from cbr.kinematics.ik import LIMIT_MARGIN, DifferentialIK
from cbr.kinematics.wholebody import WholeBodyRobot
from cbr.robots import DEFAULT_ROBOT
from cbr.statics.estimation import DEFAULT_SIGMA_TAU_N
from teleop.geometry import (
    matmul3,
    matrix_from_quat,
    matvec3,
    quat_from_matrix,
    rotation_angle,
    transpose3,
)

__all__ = [
    "State",
    "Flags",
    "SlaveOptions",
    "SlaveController",
    "TickOutput",
    "Counters",
    "build_controller_robot",
    "SLAVE_RATE_HZ",
    "WATCHDOG_S",
    "PLANT_WATCHDOG_S",
    "ALIGN_TOL_RAD",
    "MOTION_SCALE",
    "MAX_BENDING_RATE",
    "MAX_BENDING_ACCEL",
    "MAX_JOINT_ACCEL",
    "BASE_WEIGHT",
]

SLAVE_RATE_HZ = 1000.0
WATCHDOG_S = 0.050
PLANT_WATCHDOG_S = 0.100
ALIGN_TOL_RAD = math.radians(10.0)
MOTION_SCALE = 0.2
#: Bending-vector rate and acceleration limits per segment (rad/s, rad/s^2).
MAX_BENDING_RATE = 2.0
MAX_BENDING_ACCEL = 40.0
#: Base joint acceleration limit (m/s^2 or rad/s^2, every joint); velocity limits are the URDF's.
MAX_JOINT_ACCEL = 2.0
#: Cost of base motion relative to continuum motion in the IK (cbr.kinematics.ik.DifferentialIK base_weight): the
#: continuum does what it can, the base the rest (1 mm of base motion costs as much as ~0.1 rad of bend).
BASE_WEIGHT = 1e4
#: DLS damping (m, cbr.kinematics.ik units) and the weight of orientation rows (m/rad: a 1 deg error counts as 0.35 mm).
#: With the base in the loop the pose is reachable; a weight of 0.002 let the orientation drift ~1 deg into
#: the weakly damped base-roll/bend direction while the position stayed exact (tested 0.002/0.02/0.1).
DLS_DAMPING = 1e-3
ROTATION_WEIGHT_M_PER_RAD = 0.02


class State(IntEnum):
    IDLE = 0
    ALIGNING = 1
    FOLLOWING = 2
    CLUTCHED = 3
    HOLD = 4


class Flags(IntEnum):
    VELOCITY = 1
    ACCELERATION = 2
    BENDING = 4
    STROKE = 8
    NON_FINITE = 16
    WATCHDOG = 32
    PLANT_LOST = 64
    JOINT = 128
    IK = 256


_FLAG_NAMES = tuple((int(f), f.name.lower()) for f in Flags)


@dataclass
class SlaveOptions:
    """The slave's options (SI units): the controller reads the rate, scale, tolerances, watchdogs, limits,
    base weight and registration; the node the robot file, the calibration and base choices, the loop's
    timing (``phase_lock``, ``master_hold``), the compensation and the duration."""

    robot_file: str = DEFAULT_ROBOT
    uncalibrated: bool = False
    rate_hz: float = SLAVE_RATE_HZ
    scale: float = MOTION_SCALE
    align_tol_rad: float = ALIGN_TOL_RAD
    watchdog_s: float = WATCHDOG_S
    plant_watchdog_s: float = PLANT_WATCHDOG_S
    max_rate: float = MAX_BENDING_RATE
    max_accel: float = MAX_BENDING_ACCEL
    max_joint_accel: float = MAX_JOINT_ACCEL
    base_weight: float = BASE_WEIGHT
    lock_base: bool = False
    compensate: str | None = None  # None | "orientation" | "position": tip-load compensation (the node's)
    load_cell_sigma_n: float = DEFAULT_SIGMA_TAU_N
    registration_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    phase_lock: bool = True
    master_hold: bool = True
    seconds: float | None = None


def _rpy_matrix(r: float, p: float, y: float):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr))


@dataclass
class TickOutput:
    q_m: list
    bending_rad: list
    state: State
    flags: int
    target_p: tuple
    target_quat: tuple
    moved: bool
    base_q: list = field(default_factory=list)


@dataclass
class Counters:
    watchdog_trips: int = 0
    plant_lost: int = 0
    alignments: int = 0
    clutches: int = 0
    non_finite_commands: int = 0
    limit_hits: dict = field(default_factory=lambda: {f.name.lower(): 0 for f in Flags})


class SlaveController:
    """The teleoperation logic, without transport (unit-testable): call :meth:`tick` at the loop rate.

    ``robot`` is the controller's whole robot (:class:`cbr.kinematics.wholebody.WholeBodyRobot`: the rigid base and
    the calibrated circular model); its IK is :class:`cbr.kinematics.ik.DifferentialIK` (one step per tick, every
    limit inside), after which the controller applies its own rate, acceleration and position limits
    (the published command obeys them whatever the IK returned).
    """

    def __init__(self, robot: WholeBodyRobot, opts: SlaveOptions):
        if not isinstance(robot, WholeBodyRobot):
            raise cbr.ParameterError("robot", robot,
                                     "a cbr.kinematics.wholebody.WholeBodyRobot (build_controller_robot)")
        self.robot, self.opts = robot, opts
        self.dt = 1.0 / opts.rate_hz
        self.ik = DifferentialIK(robot, orientation_weight=ROTATION_WEIGHT_M_PER_RAD, base_weight=opts.base_weight,
                                 damping=DLS_DAMPING, max_bending_rate_rad_s=opts.max_rate, dt=self.dt)
        cont = robot.continuum
        self.K = cont.n_segments
        self.C = cont.coupling_matrix()
        self.q_lo = np.concatenate([[-lim.pull_stroke_m] * 3 for lim in cont.limits])
        self.q_hi = np.concatenate([[lim.push_stroke_m] * 3 for lim in cont.limits])
        # clamped this far inside (cbr.kinematics.ik.LIMIT_MARGIN, as the IK does) so rounding never crosses a limit
        self.max_bend = [lim.max_bending_rad - LIMIT_MARGIN for lim in cont.limits]
        self._C_rows = self.C.tolist()
        self._q_lo, self._q_hi = (self.q_lo + LIMIT_MARGIN).tolist(), (self.q_hi - LIMIT_MARGIN).tolist()
        base = robot.base
        self.nb = robot.nq_base
        self._base_euclidean = base.euclidean
        self._qb_lo = [-math.inf] * self.nb
        self._qb_hi = [math.inf] * self.nb
        for iv, iq in enumerate(base.q_index_of_v):
            if iq >= 0:
                self._qb_lo[iq] = float(base.lower_position_limit_v[iv])
                self._qb_hi[iq] = float(base.upper_position_limit_v[iv])
        self._vb_max = [float(v) for v in self.ik.max_joint_velocity] if self._base_euclidean else []
        # farther than this from a position limit (m or rad) a joint at most at its velocity limit never
        # needs braking: the braking speed below is >= sqrt(2 a d) - 1.5 a dt >= v_max there
        a = opts.max_joint_accel
        self._vb_far = [(v + 1.5 * a * self.dt) ** 2 / (2.0 * a) for v in self._vb_max]
        self.q_base = [float(x) for x in base.home()]
        self.vb = [0.0] * robot.nv_base
        self.b = [0.0] * (2 * self.K)
        self.v = [0.0] * (2 * self.K)
        self.q = [0.0] * (3 * self.K)
        self.state = State.IDLE
        self.fault = ""
        self.ik_error = ""
        self.counters = Counters()
        # registration robot <- device: the device frame is the robot's BDS at home, turned by the user's rpy
        R_bds = robot.forward_kinematics(np.array(self.q_base), np.zeros((self.K, 2))).transform_world_from_bds[:3, :3]
        self.R_reg = matmul3(R_bds.tolist(), _rpy_matrix(*opts.registration_rpy_rad))
        self._reg = None  # (p_dev0, p_tip0, R_off)
        p, R = self._tip()
        self.target_p, self.target_R = p, R
        self.plant_seen = False

    # -- helpers
    def pose(self, q_base, b):
        """World tip pose ``(p (3,) m, R 3x3)`` as plain lists, at base joints ``q_base`` and bending ``b``
        (flat 2K)."""
        T, _ = self.robot.tip_pose_and_jacobian(np.asarray(q_base, dtype=float), np.asarray(b, dtype=float))
        return T[:3, 3].tolist(), T[:3, :3].tolist()

    def _tip(self):
        return self.pose(self.q_base, self.b)

    def _register(self, s: msg.MasterSample) -> None:
        p_tip, R_tip = self._tip()
        R_dev = matmul3(self.R_reg, matrix_from_quat(s.quaternion))
        # (device origin, tip origin, R_off R_reg with R_off = R_tip R_dev^T): target R = R_off R_reg R(quat)
        self._reg = (s.position_m, p_tip, matmul3(matmul3(R_tip, transpose3(R_dev)), self.R_reg))
        self.target_p, self.target_R = p_tip, R_tip

    def _aligned(self, s: msg.MasterSample) -> bool:
        _, R_tip = self._tip()
        R_dev = matmul3(self.R_reg, matrix_from_quat(s.quaternion))
        return rotation_angle(matmul3(R_dev, transpose3(R_tip))) <= self.opts.align_tol_rad

    def _target(self, s: msg.MasterSample):
        p_dev0, p_tip0, R_offreg = self._reg
        d = matvec3(self.R_reg, (s.position_m[0] - p_dev0[0], s.position_m[1] - p_dev0[1], s.position_m[2] - p_dev0[2]))
        k = self.opts.scale
        p = (p_tip0[0] + k * d[0], p_tip0[1] + k * d[1], p_tip0[2] + k * d[2])
        R = matmul3(R_offreg, matrix_from_quat(s.quaternion))
        return p, R

    def _hold(self, state: State, fault: str = "") -> None:
        self.state, self.fault = state, fault
        self.v = [0.0] * (2 * self.K)
        self.vb = [0.0] * len(self.vb)

    # -- the tick
    def tick(self, now_ns: int, sample: msg.MasterSample | None, sample_rx_ns: int,
             plant_rx_ns: int | None = None) -> TickOutput:
        o = self.opts
        flags = 0
        fresh = sample is not None and now_ns - sample_rx_ns <= o.watchdog_s * 1e9
        if plant_rx_ns is not None:
            self.plant_seen = True
        plant_ok = (not self.plant_seen) or (plant_rx_ns is not None
                                             and now_ns - plant_rx_ns <= o.plant_watchdog_s * 1e9)
        st = self.state
        if not fresh and st not in (State.IDLE, State.HOLD):
            self.counters.watchdog_trips += 1
            self._hold(State.HOLD, "watchdog: no fresh master sample")
        elif not plant_ok and st != State.HOLD:
            self.counters.plant_lost += 1
            self._hold(State.HOLD, "plant state lost")
        elif st == State.HOLD:
            if fresh and plant_ok and sample.operator_present:
                self.state, self.fault = State.ALIGNING, ""
        elif st == State.IDLE:
            if fresh and sample.operator_present:
                self.state = State.ALIGNING
        if self.state == State.HOLD:
            flags |= Flags.WATCHDOG if self.fault.startswith("watchdog") else Flags.PLANT_LOST
        st = self.state
        if st in (State.ALIGNING, State.FOLLOWING, State.CLUTCHED) and not sample.operator_present:
            self._hold(State.IDLE)
        elif st == State.ALIGNING:
            if not sample.clutch and self._aligned(sample):
                self._register(sample)
                self.counters.alignments += 1
                self.state = State.FOLLOWING
        elif st == State.FOLLOWING and sample.clutch:
            self.counters.clutches += 1
            self._hold(State.CLUTCHED)
        elif st == State.CLUTCHED and not sample.clutch:
            self.state = State.ALIGNING
        moved = False
        if self.state == State.FOLLOWING:
            self.target_p, self.target_R = self._target(sample)
            (r0, r1, r2), p = self.target_R, self.target_p
            T = np.array(((*r0, p[0]), (*r1, p[1]), (*r2, p[2]), (0.0, 0.0, 0.0, 1.0)))
            try:
                step = self.ik.step(np.array(self.q_base), np.array(self.b), T)
                qb_des, b_des = step.q_base.tolist(), step.b.ravel().tolist()
                self.ik_error = ""
            except cbr.CbrError as exc:  # a typed IK failure: hold the last safe command, count and report it
                qb_des, b_des = self.q_base, [math.nan] * (2 * self.K)
                self.ik_error = str(exc)
                flags |= Flags.IK
            b_new, v_new, f, q_new = self._limit(b_des)
            qb_new, vb_new, fb = self._limit_base(qb_des)
            flags |= f | fb
            if all(math.isfinite(x) for x in q_new) and all(math.isfinite(x) for x in b_new) \
                    and all(math.isfinite(x) for x in qb_new):
                self.b, self.v, self.q = b_new, v_new, q_new
                self.q_base, self.vb = qb_new, vb_new
                moved = True
            else:
                flags |= Flags.NON_FINITE
                self.counters.non_finite_commands += 1
                self.v = [0.0] * (2 * self.K)
                self.vb = [0.0] * len(self.vb)
        if flags:
            hits = self.counters.limit_hits
            for bit, name in _FLAG_NAMES:
                if flags & bit:
                    hits[name] += 1
        return TickOutput(self.q, self.b, self.state, flags, self.target_p, quat_from_matrix(self.target_R), moved,
                          self.q_base)

    def _limit(self, b_des):
        """Velocity, acceleration, bending and stroke limits; returns (b, v, flags, q = C b)."""
        o, dt = self.opts, self.dt
        flags = 0
        b_new, v_new = [], []
        for k in range(self.K):
            u0, w0 = self.b[2 * k], self.b[2 * k + 1]
            vu, vw = (b_des[2 * k] - u0) / dt, (b_des[2 * k + 1] - w0) / dt
            if not (math.isfinite(vu) and math.isfinite(vw)):
                vu, vw = math.nan, math.nan
            sp = math.hypot(vu, vw)
            if sp > o.max_rate:
                vu, vw = vu * o.max_rate / sp, vw * o.max_rate / sp
                flags |= Flags.VELOCITY
            au, aw = (vu - self.v[2 * k]) / dt, (vw - self.v[2 * k + 1]) / dt
            ac = math.hypot(au, aw)
            if ac > o.max_accel:
                vu = self.v[2 * k] + au * o.max_accel / ac * dt
                vw = self.v[2 * k + 1] + aw * o.max_accel / ac * dt
                flags |= Flags.ACCELERATION
            u, w = u0 + vu * dt, w0 + vw * dt
            th = math.hypot(u, w)
            if th > self.max_bend[k]:
                u, w = u * self.max_bend[k] / th, w * self.max_bend[k] / th
                flags |= Flags.BENDING
            b_new += [u, w]
        q_new = self._q_of(b_new)
        if any(q < lo or q > hi for q, lo, hi in zip(q_new, self._q_lo, self._q_hi)):
            flags |= Flags.STROKE
            s = 1.0
            for qn, q0, lo, hi in zip(q_new, self.q, self._q_lo, self._q_hi):
                dq = qn - q0
                if dq > 0.0:
                    s = min(s, (hi - q0) / dq)
                elif dq < 0.0:
                    s = min(s, (lo - q0) / dq)
            s = max(0.0, s)
            b_new = [b0 + s * (b1 - b0) for b0, b1 in zip(self.b, b_new)]
            q_new = self._q_of(b_new)
        v_new = [(b1 - b0) / dt for b0, b1 in zip(self.b, b_new)]
        return b_new, v_new, flags, q_new

    def _limit_base(self, qb_des):
        """Base joints: velocity (URDF) and acceleration (``max_joint_accel``) limits per joint, then the
        position limits; returns (q_base, v_base, flags).  A non-Euclidean base (continuous, floating
        joints) takes the IK's step as it is (the IK already enforces its velocity limits)."""
        if not self._base_euclidean:
            return list(qb_des), [0.0] * len(self.vb), 0
        o, dt = self.opts, self.dt
        flags = 0
        qb_new, vb_new = [], []
        for i, (x0, xd) in enumerate(zip(self.q_base, qb_des)):
            v = (xd - x0) / dt
            vmax = self._vb_max[i]
            if v > vmax or v < -vmax:
                v = vmax if v > 0 else -vmax
                flags |= Flags.VELOCITY
            a = (v - self.vb[i]) / dt
            if a > o.max_joint_accel or a < -o.max_joint_accel:
                v = self.vb[i] + (o.max_joint_accel if a > 0 else -o.max_joint_accel) * dt
                flags |= Flags.ACCELERATION
            # brake before a position limit: the fastest v = n a dt + r (0 <= r < a dt) from which slowing
            # by a dt per tick (v, v - a dt, ..., r, 0) stops within the room d, so the limit is reached
            # without exceeding the acceleration limit
            room = (self._qb_hi[i] - x0) if v > 0 else (x0 - self._qb_lo[i])
            if room < self._vb_far[i]:
                adt = o.max_joint_accel * dt
                d = max(room, 0.0)
                n = math.floor(math.sqrt(0.25 + 2.0 * d / (adt * dt)) - 0.5)
                v_brake = n * adt + max(0.0, d / ((n + 1) * dt) - 0.5 * n * adt)
                if abs(v) > v_brake:
                    v = math.copysign(v_brake, v)
                    flags |= Flags.JOINT
            x = x0 + v * dt
            if x < self._qb_lo[i] or x > self._qb_hi[i]:
                x = min(max(x, self._qb_lo[i]), self._qb_hi[i])
                flags |= Flags.JOINT
            qb_new.append(x)
            vb_new.append((x - x0) / dt)
        return qb_new, vb_new, flags

    def _q_of(self, b):
        """``q = C b`` in plain floats."""
        out = []
        for row in self._C_rows:
            v = 0.0
            for c, x in zip(row, b):
                v += c * x
            out.append(v)
        return out

    def compensated(self, dq) -> tuple[list, int]:
        """The 6K values of a compensated command: ``q + dq`` inside the strokes (flag ``STROKE`` when
        clamped), then the ``dq`` actually applied.  A ``dq`` of the wrong size or not finite applies as 0."""
        q_now = self.q
        if len(dq) != len(q_now) or not all(math.isfinite(d) for d in dq):
            dq = (0.0,) * len(q_now)
        flags = 0
        q_out = []
        for q, d, lo, hi in zip(q_now, dq, self._q_lo, self._q_hi):
            x = q + d
            if x < lo or x > hi:
                x = min(max(x, lo), hi)
                flags |= Flags.STROKE
            q_out.append(x)
        return q_out + [x - q for x, q in zip(q_out, q_now)], flags

    def prefetch(self) -> None:
        """While following: the IK's kinematics at the configuration the next tick starts from
        (:meth:`cbr.kinematics.ik.DifferentialIK.prefetch`), so that the tick after the next master sample skips it."""
        if self.state == State.FOLLOWING:
            self.ik.prefetch(np.array(self.q_base), np.array(self.b))

    def status_body(self) -> dict:
        c = self.counters
        return {"fault": self.fault, "bending_rad": list(self.b), "q_m": list(self.q), "base_q": list(self.q_base),
                "ik_error": self.ik_error,
                "counters": {"watchdog_trips": c.watchdog_trips, "plant_lost": c.plant_lost,
                             "alignments": c.alignments, "clutches": c.clutches,
                             "non_finite_commands": c.non_finite_commands, "limit_hits": dict(c.limit_hits)}}




def build_controller_robot(robot_file: str, uncalibrated: bool, lock_base: bool = False
                           ) -> tuple[cbr.description.RobotDescription, WholeBodyRobot]:
    """The controller's robot: the description (with kappa = 1, theta_Lc = 0 when ``uncalibrated``) and its
    whole robot on the calibrated circular model; ``lock_base`` locks the base at its home configuration
    (the continuum alone follows; base commands stay at home)."""
    desc = cbr.load_description(robot_file)
    if uncalibrated:
        desc = replace(desc, segments=tuple(replace(s, calibration=cbr.Calibration()) for s in desc.segments))
    robot = WholeBodyRobot.from_description(desc, geometry=False)
    if lock_base and robot.nq_base:
        robot = WholeBodyRobot(robot.base.locked(robot.base.home()), robot.continuum)
    return desc, robot

