"""The slave controller: dVRK-style teleoperation semantics at 1 kHz on the calibrated circular model.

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
frame is the robot's BDS at home (turned by ``registration_rpy_rad``).
Commands: ``q`` every tick, base joints every tick (a base without joints:
an empty command at 100 Hz).

Latency: master samples arrive at 500 Hz, ticks run at 1 kHz.  A sample
waiting for the next tick would add up to 1 ms, so the loop **phase-locks**
its tick grid to the arrivals: each new sample's wait ``w`` moves the grid by
``-clip(PHASE_GAIN (w - PHASE_TARGET_NS), +-PHASE_MAX_SLEW_NS)``; the period
stays 1 ms on average (same monotonic clock; the phase error is circular,
and only ticks that started on time adjust it), single periods change by at
most the slew.  A sample still late (arrival jitter) would wait a whole
extra tick, so a tick whose sample is due (one master period after the last
arrival, estimated from the master's ``t_sample_ns``) may wait up to
``MASTER_HOLD_NS`` past its deadline for it (``RateLoop.wait(hold)``; the
period error counts it; ``--no-master-hold``).

Timing (``teleop.clock.realtime_setup`` / ``loop_thread_setup``): the loop
thread runs SCHED_FIFO on a CPU of its own, the node's other threads (zenoh's)
on the other CPUs.  No Python runs outside the loop thread: master samples and
plant states wait in zenoh ring buffers; the loop drains the master's on every
turn of its spin (``SLAVE_SPIN_MARGIN_NS`` before each deadline, wider than the
phase lock's target, so a sample is stamped within microseconds of arriving)
and the states after each tick's command is out.  A callback thread would take
the GIL in the middle of the spin and make the tick start late, and the spin
then needs a syscall per turn to let it run (measured wake-up lateness p99: 74-96
us with the callback, 25-33 us with the syscall alone, 2-3 us with neither).  Per tick the IK
takes its fast path away from the limits (:meth:`cbr.kinematics.ik.DifferentialIK.step`),
and the kinematics of the configuration the next tick starts from are computed
after the command is out (:meth:`cbr.kinematics.ik.DifferentialIK.prefetch`).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

import cbr
import teleop.messages as msg
from cbr.kinematics.ik import LIMIT_MARGIN, DifferentialIK
from cbr.kinematics.wholebody import WholeBodyRobot
from cbr.robots import DEFAULT_ROBOT
from cbr.statics.estimation import DEFAULT_SIGMA_TAU_N
from teleop.clock import Histogram, RateLoop, StopFlag, loop_thread_setup, restore_thread_scheduling, thread_scheduling
from teleop.errors import DecodeError
from teleop.geometry import (
    matmul3,
    matrix_from_quat,
    matvec3,
    quat_from_matrix,
    rotation_angle,
    transpose3,
)
from teleop.transport import (
    INBOX_CAPACITY,
    TOPIC_BASE_CMD,
    TOPIC_LOAD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    Node,
    key_prefix,
    open_session,
)

__all__ = [
    "State",
    "Flags",
    "SlaveOptions",
    "SlaveController",
    "TickOutput",
    "run_slave",
    "add_slave_args",
    "options_from_args",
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
STATUS_PERIOD_TICKS = 50  # 20 Hz
#: --compensate: a correction older than this (s), or computed for a command farther than this from the
#: current one (m, any secondary), is not applied.  Along the default circle under 0.5 N the correction
#: (10-20 um) changes by about 2.7 % of the command's change: a correction lags its command by ~0.1 mm
#: (40 ms), costing ~3 um, and only a stalled compensator lets the drift approach 1 mm (~0.4 s of the
#: circle), where the stale correction's error grows towards its own size.  A 0.15 mm limit (~60 ms of the
#: circle) left 40 % of a recorded session's commands uncorrected whenever the compensator lagged.
COMPENSATION_MAX_AGE_S = 0.5
COMPENSATION_MAX_DRIFT_M = 1.0e-3
#: --compensate works on commands bent at least this much (rad); straighter ones get no correction.
COMPENSATION_MIN_BEND_RAD = math.radians(3.0)
BASE_PERIOD_TICKS = 10  # a base without joints: an empty base command at 100 Hz (else every tick)
PHASE_TARGET_NS = 55_000
#: The loop spins (polling the master inbox) this long before each deadline: wider than PHASE_TARGET_NS plus
#: the arrival jitter, so that a sample is stamped when it arrives (the CPU is the loop's own).
SLAVE_SPIN_MARGIN_NS = 120_000
PHASE_GAIN = 0.1
PHASE_MAX_SLEW_NS = 10_000
#: Adjust the phase only on ticks that started on time (a late tick says nothing about the arrivals).
PHASE_ON_TIME_NS = 30_000
#: A tick whose master sample is due (one master period after the last one, give or take half a
#: tick) waits up to this long past its deadline for it: a sample a little late then makes this tick
#: instead of the next one (+1 ms).  Counted in the period error (bounded by this).
MASTER_HOLD_NS = 80_000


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
    compensate: str | None = None  # None | "orientation" | "position" (issue 10)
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
            raise cbr.ParameterError("robot", robot, "a cbr.kinematics.wholebody.WholeBodyRobot (build_controller_robot)")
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
                self._qb_lo[iq], self._qb_hi[iq] = float(base.lower_position_limit_v[iv]), float(base.upper_position_limit_v[iv])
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
        """World tip pose ``(p (3,) m, R 3x3)`` as plain lists, at base joints ``q_base`` and bending ``b`` (flat 2K)."""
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
        plant_ok = (not self.plant_seen) or (plant_rx_ns is not None and now_ns - plant_rx_ns <= o.plant_watchdog_s * 1e9)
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
        from dataclasses import replace
        desc = replace(desc, segments=tuple(replace(s, calibration=cbr.Calibration()) for s in desc.segments))
    robot = WholeBodyRobot.from_description(desc, geometry=False)
    if lock_base and robot.nq_base:
        robot = WholeBodyRobot(robot.base.locked(robot.base.home()), robot.continuum)
    return desc, robot


class _Latest:
    """The latest decoded master sample and its receive time (drained by the loop thread)."""

    def __init__(self):
        self.sample = None
        self.rx_ns = 0
        self.count = 0
        self.period_ns = 0.0  # the master's sample period, estimated from its t_sample_ns stamps


def run_slave(config, prefix: str | None, opts: SlaveOptions, stop: StopFlag) -> dict:
    """Run the slave node until ``stop`` (or ``opts.seconds``); returns the final status body."""
    desc, robot = build_controller_robot(opts.robot_file, opts.uncalibrated, opts.lock_base)
    prefix = prefix or key_prefix(desc.name)
    ctl = SlaveController(robot, opts)
    node = Node(open_session(config), prefix, "slave")
    invalid = {"master": msg.InvalidCounter(), "state": msg.InvalidCounter(), "load": msg.InvalidCounter()}
    master, plant = _Latest(), _Latest()
    comp = _start_compensator(desc, opts) if opts.compensate else None
    if comp is not None:
        from teleop.nodes.compensator import CommandLead
        lead = CommandLead()  # the compensator works on the command the correction will meet

    def poll_master() -> None:
        """Drain the master inbox, from the loop's own thread (called on every turn of the spin): no
        callback thread takes the GIL while the loop waits for it.  The receive time is the drain's,
        within a few us of the arrival inside the spin window (SLAVE_SPIN_MARGIN_NS, wider than the
        phase lock's target wait)."""
        payloads = masters.drain()
        if not payloads:
            return
        t_rx = time.monotonic_ns()
        for payload in payloads:
            try:
                s = msg.decode_master(payload)
            except DecodeError as e:
                invalid["master"].add(e)
                continue
            prev = master.sample
            master.sample, master.rx_ns = s, t_rx
            master.count += 1
            if prev is not None and 0 < s.seq - prev.seq <= 4 and s.t_sample_ns > prev.t_sample_ns:
                dt = (s.t_sample_ns - prev.t_sample_ns) / (s.seq - prev.seq)
                master.period_ns = dt if master.period_ns == 0 else master.period_ns + 0.05 * (dt - master.period_ns)

    def take_states(t_rx: int) -> None:
        """Decode every plant state waiting in the ring (after the tick's command is out): the plant
        watchdog (100 ms) needs only the receive time to within a tick.  With compensation, the latest
        load message goes to the compensator with the uncompensated command."""
        for payload in states.drain():
            try:
                s = msg.decode_state(payload)
            except DecodeError as e:
                invalid["state"].add(e)
                continue
            plant.sample, plant.rx_ns = s, t_rx
            plant.count += 1
        if comp is not None:
            latest = None
            for payload in loads.drain():
                try:
                    latest = msg.decode_load(payload)
                except DecodeError as e:
                    invalid["load"].add(e)
            # only while following and bent: near straight the load is poorly observable (cbr.statics.estimation)
            if latest is not None and len(latest.tau_measured_n) == 3 and ctl.state == State.FOLLOWING \
                    and math.hypot(ctl.b[0], ctl.b[1]) >= COMPENSATION_MIN_BEND_RAD:
                comp.submit(lead.predict(ctl.q, t_rx * 1e-9), latest.q_of_tau_m, latest.tau_measured_n)

    for t in (TOPIC_Q_CMD, TOPIC_BASE_CMD):
        node.declare(t)
    # the periodic status may be dropped (a blocking publisher would let a slow subscriber, e.g. a viewer,
    # stall the node's whole pipeline, commands included); the final one waits (Node.publish_reliable)
    node.declare(TOPIC_STATUS)
    masters = node.inbox(TOPIC_MASTER, INBOX_CAPACITY)
    states = node.inbox(TOPIC_STATE, INBOX_CAPACITY)
    loads = node.inbox(TOPIC_LOAD, 64) if comp is not None else None
    saved_sched = thread_scheduling()
    rt = loop_thread_setup(realtime=True)
    loop = RateLoop(int(round(1e9 / opts.rate_hz)), spin_margin_ns=SLAVE_SPIN_MARGIN_NS)
    seq = {"q": 0, "base": 0, "status": 0}
    last_mseq = -1
    end_ns = None if opts.seconds is None else time.monotonic_ns() + int(opts.seconds * 1e9)
    period = loop.period_ns
    # where a fresh master sample's latency goes: transport (its receive time - its send stamp), the wait
    # for the tick (tick start - receive), the tick until the command's send stamp
    lat = {"transport": Histogram(), "wait": Histogram(), "tick": Histogram()}
    loop.extra_stats = lambda: {"latency_breakdown_us": {k: h.summary() for k, h in lat.items()}, "realtime": rt}
    held_for = {"count": -1}

    def hold(deadline: int, now: int) -> bool:
        """Keep the tick waiting (bounded by MASTER_HOLD_NS) while the master's next sample is due."""
        if not opts.master_hold or now - deadline >= MASTER_HOLD_NS:
            return False
        if held_for["count"] < 0:  # first poll of this tick: is a sample due?
            mp, last = master.period_ns, master.sample
            if mp == 0 or last is None or last.seq != last_mseq:
                return False  # no estimate yet, or a fresh sample is already here
            since = deadline - master.rx_ns
            if not (mp - period // 2 <= since < mp + MASTER_HOLD_NS):
                return False
            held_for["count"] = master.count
        return master.count == held_for["count"]

    try:
        while not stop.is_set():
            held_for["count"] = -1
            now = loop.wait(hold, poll_master)
            if end_ns is not None and now >= end_ns:
                break
            s, rx = master.sample, master.rx_ns
            prx = plant.rx_ns if plant.count else None
            if opts.phase_lock and s is not None and s.seq != last_mseq and loop.late_ns < PHASE_ON_TIME_NS:
                wait = now - rx
                if 0 <= wait < period:
                    e = wait - PHASE_TARGET_NS  # circular phase error in (-T/2, T/2]: no drift under random arrivals
                    if e > period // 2:
                        e -= period
                    shift = -PHASE_GAIN * e
                    loop.shift_ns(int(max(-PHASE_MAX_SLEW_NS, min(PHASE_MAX_SLEW_NS, shift))))
            out = ctl.tick(now, s, rx, prx)
            mseq, mt = (s.seq, s.t_send_ns) if s is not None else (0, 0)
            t_cmd = time.monotonic_ns()
            if s is not None and s.seq != last_mseq and out.state == State.FOLLOWING:
                lat["transport"].add_ns(max(0, rx - mt))
                lat["wait"].add_ns(max(0, now - rx))
                lat["tick"].add_ns(t_cmd - now)
            last_mseq = s.seq if s is not None else -1
            values, flags = out.q_m, out.flags
            if comp is not None:
                # a correction is right only near the command it was computed for: one computed for a command
                # farther than COMPENSATION_MAX_DRIFT_M, or older than COMPENSATION_MAX_AGE_S (the compensator
                # stopped, or fails, e.g. straight), is dropped rather than held
                dq, age, q_for = comp.correction_for()
                lead.applied(q_for, now * 1e-9)
                if age > COMPENSATION_MAX_AGE_S or \
                        max(abs(a - b) for a, b in zip(ctl.q, q_for)) > COMPENSATION_MAX_DRIFT_M:
                    dq = (0.0,) * len(ctl.q)
                values, f = _compensated(ctl, dq)
                flags |= f
            node.publish(TOPIC_Q_CMD, msg.encode_command(seq["q"], t_cmd, mseq, mt, int(out.state),
                                                         flags, out.target_p, out.target_quat, values))
            seq["q"] += 1
            loop.done()  # compute: tick start -> the actuation command out (the latency-critical work)
            if ctl.nb or loop.ticks % BASE_PERIOD_TICKS == 0:
                node.publish(TOPIC_BASE_CMD, msg.encode_command(seq["base"], time.monotonic_ns(), mseq, mt,
                                                                int(out.state), out.flags, out.target_p,
                                                                out.target_quat, out.base_q))
                seq["base"] += 1
            take_states(now)
            if loop.ticks % STATUS_PERIOD_TICKS == 0:
                node.publish(TOPIC_STATUS, _status(ctl, loop, invalid, node, seq["status"], final=False, comp=comp))
                seq["status"] += 1
            ctl.prefetch()  # the next tick's kinematics, off the latency path
            loop.finished()  # work: everything this tick did
        body = _status_body(ctl, loop, invalid, node, final=True, comp=comp)
        node.publish_reliable(TOPIC_STATUS, msg.encode_status(seq["status"], time.monotonic_ns(), ctl.state.name.lower(),
                                                              body))
        time.sleep(0.05)  # let the final status leave before the session closes
        body["published"] = dict(node.published)  # the returned counts include the final status itself
        return body
    finally:
        restore_thread_scheduling(saved_sched)
        node.close()
        if comp is not None:
            comp.stop()


def _start_compensator(desc, opts: SlaveOptions):
    """Online wrench estimation + shape restoration (:class:`teleop.nodes.compensator.CompensatorProcess`, 100 Hz in
    a process of its own: it would share the GIL with the loop in a thread).  One segment of one subsegment."""
    from teleop.nodes.compensator import CompensatorProcess
    from teleop.nodes.tip_load import one_subsegment_geometry
    g = one_subsegment_geometry(desc, "--compensate", plant=False)
    cp = CompensatorProcess(g, desc.segments[0].calibration.kappa, opts.compensate, max(opts.load_cell_sigma_n, 1e-4))
    return cp.start()


def _finite_or_none(v: float) -> float | None:
    """The status is strict JSON: no NaN (not measured yet is null)."""
    return v if math.isfinite(v) else None


def _compensated(ctl: SlaveController, dq) -> tuple[list, int]:
    """``q + dq`` inside the strokes, then ``dq`` actually applied: the 6K values of a compensated command."""
    if not all(math.isfinite(d) for d in dq) or len(dq) != len(ctl.q):
        dq = (0.0,) * len(ctl.q)
    flags = 0
    q_out = []
    for q, d, lo, hi in zip(ctl.q, dq, ctl._q_lo, ctl._q_hi):
        x = q + d
        if x < lo or x > hi:
            x = min(max(x, lo), hi)
            flags |= Flags.STROKE
        q_out.append(x)
    return q_out + [x - q for x, q in zip(q_out, ctl.q)], flags


def _status_body(ctl: SlaveController, loop: RateLoop, invalid, node: Node, final: bool, comp=None) -> dict:
    body = ctl.status_body()
    if comp is not None:
        steps, errors, refused = comp.counts()
        f, std = comp.estimate_force()
        step_ms = comp.step_ms()
        body["compensation"] = {"target": ctl.opts.compensate, "steps": steps, "errors": errors, "refused": refused,
                                "step_ms_p50": {"compute": _finite_or_none(step_ms[0]), "wall": _finite_or_none(step_ms[1])},
                                "correction_m": list(comp.correction()), "force_estimate_bds_n": list(f),
                                "force_std_n": list(std),
                                "uncompensated_deflection_bds_m": list(comp.predicted_deflection())}
    body["loop"] = loop.stats() if (final or loop.ticks % (10 * STATUS_PERIOD_TICKS) == 0) else {
        "ticks": loop.ticks, "rate_hz": loop.rate_hz()}
    body["invalid"] = {k: dict(v.by_reason) for k, v in invalid.items()}
    body["published"] = dict(node.published)
    body["final"] = final
    return body


def _status(ctl, loop, invalid, node, seq, final, comp=None) -> bytes:
    return msg.encode_status(seq, time.monotonic_ns(), ctl.state.name.lower(),
                             _status_body(ctl, loop, invalid, node, final, comp))


def add_slave_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE", help="robot description (TOML)")
    p.add_argument("--uncalibrated", action="store_true", help="controller with kappa = 1, theta_Lc = 0 (Eq. 36)")
    p.add_argument("--rate-hz", type=float, default=SLAVE_RATE_HZ)
    p.add_argument("--scale", type=float, default=MOTION_SCALE, help="motion scaling master -> robot")
    p.add_argument("--lock-base", action="store_true", help="hold the rigid base at home; the continuum alone follows")
    p.add_argument("--base-weight", type=float, default=BASE_WEIGHT,
                   help="IK cost of base motion relative to continuum motion (> 0)")
    p.add_argument("--align-tol-deg", type=float, default=math.degrees(ALIGN_TOL_RAD))
    p.add_argument("--watchdog-ms", type=float, default=WATCHDOG_S * 1e3)
    p.add_argument("--registration-rpy-deg", default="0,0,0", help="R_reg (robot <- device) as roll,pitch,yaw")
    p.add_argument("--no-phase-lock", action="store_true", help="do not lock the tick phase to master arrivals")
    p.add_argument("--no-master-hold", action="store_true",
                   help="never wait past a deadline (up to %d us) for a master sample that is due" % (MASTER_HOLD_NS // 1000))
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--compensate", choices=("orientation", "position"), default=None,
                   help="estimate the tip load from the plant's actuation forces and restore the tip's orientation "
                        "or position online (100 Hz, one-segment robots)")
    p.add_argument("--load-cell-sigma-n", type=float, default=DEFAULT_SIGMA_TAU_N,
                   help="the estimator's actuation-force noise, N")


def options_from_args(a: argparse.Namespace) -> SlaveOptions:
    from teleop.errors import ConfigError
    try:
        rpy = tuple(math.radians(float(x)) for x in a.registration_rpy_deg.split(","))
    except ValueError:
        raise ConfigError(f"--registration-rpy-deg {a.registration_rpy_deg!r}: expected three numbers") from None
    if len(rpy) != 3:
        raise ConfigError(f"--registration-rpy-deg {a.registration_rpy_deg!r}: expected three numbers")
    if not (0 < a.rate_hz <= 10_000):
        raise ConfigError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 10000")
    if not (0 < a.scale <= 10):
        raise ConfigError(f"--scale {a.scale}: expected 0 < scale <= 10")
    if not (0 < a.load_cell_sigma_n <= 10):
        raise ConfigError(f"--load-cell-sigma-n {a.load_cell_sigma_n}: expected 0 < sigma <= 10")
    if not (0 < a.base_weight <= 1e12):
        raise ConfigError(f"--base-weight {a.base_weight}: expected 0 < weight <= 1e12")
    if not (0 < a.watchdog_ms <= 10_000):
        raise ConfigError(f"--watchdog-ms {a.watchdog_ms}: expected 0 < t <= 10000")
    return SlaveOptions(robot_file=a.robot, uncalibrated=a.uncalibrated, rate_hz=a.rate_hz, scale=a.scale,
                        align_tol_rad=math.radians(a.align_tol_deg), watchdog_s=a.watchdog_ms * 1e-3,
                        registration_rpy_rad=rpy, phase_lock=not a.no_phase_lock,
                        master_hold=not a.no_master_hold, seconds=a.seconds, base_weight=a.base_weight,
                        lock_base=a.lock_base, compensate=a.compensate, load_cell_sigma_n=a.load_cell_sigma_n)
