"""Differential inverse kinematics of the whole robot (rigid base + continuum) for teleoperation.

One :meth:`DifferentialIK.step` maps a desired tip pose and/or twist (world
frame, :mod:`cbr.kinematics.wholebody`) to the velocities ``(q_dot_base, b_dot)``,
integrates them over ``dt`` and returns the new configuration.  It never
leaves the limits: after every step the base joints are inside their URDF
position limits, every secondary's actuation ``q`` inside its stroke, every
segment's bend ``|b_k|`` inside its bending limit, and every velocity inside
its limit (base: URDF ``velocity`` or ``max_joint_velocity``; bending vector
components: ``max_bending_rate_rad_s``).

The problem solved per step (a small convex QP)
-----------------------------------------------
Task error ``e = (p_target - p_tip, log3(R_target R_tip^T))`` (m, rad; world),
its exact rate ``-J_task x_dot`` with ``J_task = (J_v; Jlog3 J_w)`` so the
fixed points are the stationary points of the weighted error (Gauss-Newton;
``Jlog3 = I`` at zero orientation error).  Requested displacement over the
step ``dx = gain * e + twist * dt``.  With task weights
``S = diag(w_p, w_p, w_p, w_o, w_o, w_o)`` and motion weights
``W = diag(base_weight (nv_base), continuum_weight (2K))``, in scaled variables
``y = W^(1/2) dx_joint``::

    minimise  |S J_task W^(-1/2) y - S dx|^2 + lambda^2 |y|^2
    subject to  joint position limits, stroke limits (linear in b: q = C b),
                bending limits (linearised at the current b), velocity limits.

Units: ``position_weight`` dimensionless, ``orientation_weight`` in m/rad (a
1 rad orientation error counts as that many metres), so the weighted error
and the singular values of the weighted Jacobian are in metres (per unit
joint displacement); ``damping`` and ``singular_value_threshold`` are in
those units.  ``base_weight`` and ``continuum_weight`` are the relative costs
of moving the base and the continuum (dimensionless; with redundancy the
costlier part moves less).

Solution: the unconstrained damped least squares (from one SVD of the
weighted Jacobian) is scaled uniformly until every velocity is within its
limit (the tip keeps its direction); if it then violates a position, stroke
or bending limit, a primal active-set QP (at most ``QP_MAX_ITERATIONS``
working-set changes) finds the constrained solution.  A final exact check
(bending is a disk, not a half-plane) projects or backtracks along the
step, so limits hold exactly; limits are enforced with an inward margin
``LIMIT_MARGIN`` (1e-12 m or rad).  The projection onto the bending disk
moves a bending component by at most ``(rate dt)^2 / theta_max``; the
bending-rate box is tightened by that much (0.15 % at 1 kHz, 2 rad/s,
75 deg) so the rate limit holds after the projection too.

Fast path: with a circular continuum and a Euclidean base (every base joint
bounded and 1-DoF), a step from a configuration where no limit is within
reach of one step (every base joint more than its ``velocity * dt`` from its
limits, every stroke more than its reach ``|C| * rate * dt``, every bend more
than ``sqrt(2) rate dt`` inside) is the scaled damped least squares alone:
:meth:`DifferentialIK.step` then computes it with few array operations and
the kinematics composed in plain floats (equal to the general path to
rounding, tested; ``python bench/bench_base.py`` gives the times), and can
reuse the kinematics
:meth:`DifferentialIK.prefetch` computed for that configuration.
``fast_path = False`` forces the general path; ``fast_steps`` counts.

Singularities: ``manipulability`` is the smallest singular value
``sigma_min`` of the weighted task Jacobian.  Below
``singular_value_threshold`` the damping grows smoothly,
``lambda^2 = damping^2 + (1 - (sigma_min/threshold)^2) max_damping^2``
(``near_singular = True``): motion along the singular direction slows down
(its gain ``sigma/(sigma^2 + lambda^2)`` stays bounded by ``1/(2 lambda)``) and
never jumps; the velocity limits bound every step in any case.

:class:`DifferentialIK` is one concept (a step, its fast path, the constrained
step and the iteration over steps share the limits and the weights it sets
up), so it stays whole here; the generic QP is in :mod:`cbr.kinematics._qp`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dsyev as _dsyev

from cbr.errors import CbrError, ParameterError
from cbr.kinematics._qp import QP_MAX_ITERATIONS, QP_TOLERANCE, active_set_qp
from cbr.kinematics.wholebody import WholeBodyRobot

__all__ = [
    "IKStep",
    "IKResult",
    "DifferentialIK",
    "InfeasibleConfigurationError",
    "LIMIT_MARGIN",
    "QP_MAX_ITERATIONS",
    "QP_TOLERANCE",
    "STALL_STEP",
    "MIN_STEP_SCALE",
    "STALL_WINDOW",
    "STALL_DECREASE_M",
]

#: Limits are enforced this far inside (m for strokes, rad for bending), so rounding never crosses them.
LIMIT_MARGIN = 1e-12
#: :meth:`DifferentialIK.solve` stops (not converged) when a step moves every coordinate less than this (m or rad).
STALL_STEP = 1e-14
#: :meth:`DifferentialIK.solve` stops (not converged) when its line search shortens a step below this fraction.
MIN_STEP_SCALE = 1e-6
#: :meth:`DifferentialIK.solve` stops (not converged) when the weighted error fell by less than
#: ``STALL_DECREASE_M`` over the last ``STALL_WINDOW`` accepted steps: a stationary point reached along a
#: curved limit (the bending disk), where steps slide back and forth along it with vanishing gains.
STALL_WINDOW = 50
STALL_DECREASE_M = 1e-10
#: Bisection iterations of the final backtracking (exact limit check), used only in rare corner cases.
BACKTRACK_ITERATIONS = 40


class InfeasibleConfigurationError(CbrError, ValueError):
    """The configuration given to a step already violates limits; ``violations`` lists them."""

    def __init__(self, violations: list[str]):
        self.violations = tuple(violations)
        super().__init__("configuration outside the limits: " + "; ".join(self.violations))


@dataclass(frozen=True)
class IKStep:
    """Result of one step.  ``q_base`` (nq,), ``b`` (K, 2) rad: the new configuration; velocities in the
    tangent space (``q_dot_base`` (nv,) m/s or rad/s, ``b_dot`` (K, 2) rad/s).  Errors (m, rad) are those
    of the configuration given to the step (before it); ``manipulability`` is the smallest singular value
    of the weighted task Jacobian (m); ``limited`` says which limits shaped the step: ``joint`` (base
    position), ``actuation`` (stroke), ``bending``, ``velocity``."""

    q_base: np.ndarray
    b: np.ndarray
    q_dot_base: np.ndarray
    b_dot: np.ndarray
    error_position_m: float
    error_orientation_rad: float
    manipulability: float
    limited: dict[str, bool]
    near_singular: bool
    error_weighted_m: float = 0.0  # |S e| before the step


@dataclass(frozen=True)
class IKResult:
    """Result of :meth:`DifferentialIK.solve`: the final configuration and its errors, and every step."""

    q_base: np.ndarray
    b: np.ndarray
    converged: bool
    iterations: int
    error_position_m: float
    error_orientation_rad: float
    error_weighted_m: float
    steps: list[IKStep] = field(default_factory=list)
    rejected_steps: int = 0  # steps retried shorter by the line search of solve()


def _positive(name: str, v, unit: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ParameterError(name, v, f"a number > 0 {unit}") from None
    if not (x > 0.0 and math.isfinite(x)):
        raise ParameterError(name, v, f"a finite number > 0 {unit}")
    return x


class DifferentialIK:
    """Damped-least-squares / QP differential IK of a :class:`cbr.kinematics.wholebody.WholeBodyRobot`
    (module docstring)."""

    def __init__(self, robot: WholeBodyRobot, *, position_weight: float = 1.0, orientation_weight: float = 0.1,
                 base_weight: float = 1.0, continuum_weight: float = 1.0, damping: float = 1e-3,
                 max_joint_velocity=None, max_bending_rate_rad_s: float = 2.0, dt: float = 1e-3,
                 gain: float = 1.0, singular_value_threshold: float = 1e-3, max_damping: float = 1e-2):
        if not isinstance(robot, WholeBodyRobot):
            raise ParameterError("robot", robot, "a cbr.kinematics.wholebody.WholeBodyRobot")
        self.robot = robot
        self.dt = _positive("dt", dt, "s")
        self.damping = _positive("damping", damping, "m")
        self.max_damping = _positive("max_damping", max_damping, "m")
        self.singular_value_threshold = _positive("singular_value_threshold", singular_value_threshold, "m")
        self.gain = _positive("gain", gain, "(fraction of the pose error corrected per step)")
        if self.gain > 1.0:
            raise ParameterError("gain", gain, "0 < gain <= 1 (fraction of the pose error corrected per step)")
        wp = _positive("position_weight", position_weight, "(dimensionless)")
        wo = _positive("orientation_weight", orientation_weight, "m/rad")
        wb = _positive("base_weight", base_weight, "(dimensionless)")
        wc = _positive("continuum_weight", continuum_weight, "(dimensionless)")
        self.max_bending_rate_rad_s = _positive("max_bending_rate_rad_s", max_bending_rate_rad_s, "rad/s")
        base = robot.base
        nvb, K = robot.nv_base, robot.n_segments
        self.nv_base, self.n_segments, self.nv = nvb, K, robot.nv
        if max_joint_velocity is None:
            vb = base.velocity_limit.copy()
        else:
            vb = np.broadcast_to(np.asarray(max_joint_velocity, dtype=float), (nvb,)).copy()
            if not np.all((vb > 0) & np.isfinite(vb)):
                raise ParameterError("max_joint_velocity", max_joint_velocity,
                                     f"{nvb} finite velocities > 0 (m/s or rad/s)")
        self.max_joint_velocity = vb
        # bending components: the box is tightened by (rate dt)^2 / theta_max, the most the projection onto the
        # bending disk can move a component (see step), so that the projected step still respects the rate
        step_b = self.max_bending_rate_rad_s * self.dt
        theta_max = np.repeat([l.max_bending_rad for l in robot.continuum.limits], 2)
        self._vmax_dt = np.concatenate([vb * self.dt, step_b * (1.0 - step_b / theta_max)])
        if not np.all(self._vmax_dt[nvb:] > 0.0):
            raise ParameterError("max_bending_rate_rad_s * dt", step_b, "less than the smallest bending limit (rad)")
        self._row_w = np.array([wp, wp, wp, wo, wo, wo])
        self._winv = np.concatenate([np.full(nvb, 1.0 / math.sqrt(wb)), np.full(2 * K, 1.0 / math.sqrt(wc))])
        self._lo_pos = base.lower_position_limit_v
        self._hi_pos = base.upper_position_limit_v
        self._qidx = base.q_index_of_v
        self._bounded = self._qidx >= 0
        self._bounded_q = self._qidx[self._bounded]
        cont = robot.continuum
        self._circular = cont.all_circular
        self._C = cont.coupling_matrix() if self._circular else None
        lim = cont.limits
        self._pull = np.repeat([l.pull_stroke_m for l in lim], 3)
        self._push = np.repeat([l.push_stroke_m for l in lim], 3)
        self._theta_max = np.array([l.max_bending_rad for l in lim])
        # precomputed for step()
        self._lo_b = self._lo_pos[self._bounded].copy()
        self._hi_b = self._hi_pos[self._bounded].copy()
        self._push_in = self._push - LIMIT_MARGIN
        self._pull_in = self._pull - LIMIT_MARGIN
        self._theta_max_in = self._theta_max - LIMIT_MARGIN
        self._step_b = math.sqrt(2.0) * self.max_bending_rate_rad_s * self.dt
        self._reach = np.abs(self._C) @ self._vmax_dt[nvb:] if self._circular else None
        self._wmat = self._row_w[:, None] * self._winv[None, :]
        self._lam0_2 = self.damping ** 2
        self._lam_max_2 = self.max_damping ** 2
        # every base coordinate is a bounded 1-DoF joint, q and v in the same order (no fancy indexing)
        self._all_bounded = bool(base.euclidean and np.array_equal(self._qidx, np.arange(nvb)))
        self._dx = np.empty(6)
        self._jt = np.empty((6, self.nv))
        #: Take :meth:`_step_fast` when it applies (results equal to the general path; False forces the latter).
        self.fast_path = True
        #: Steps taken by the fast path (the rest went the general way).
        self.fast_steps = 0
        self._prefetched = None  # (q_base list, b list, (p, R, J)) from prefetch()
        self._inv_vmax_dt = (1.0 / self._vmax_dt).tolist()
        self._neg_vmax_dt = -self._vmax_dt
        self._fast_ok = bool(self._circular and self._all_bounded)
        if self._fast_ok:
            vb_dt = self._vmax_dt[:nvb]
            # a step cannot reach a limit when (plain floats) lo + vmax dt < q < hi - vmax dt for every base
            # joint, -(pull - margin) + reach < C b < (push - margin) - reach for every stroke, and
            # |b_k| < theta_max - margin - sqrt(2) rate dt for every bend
            self._fast_q = list(zip((self._lo_b + vb_dt).tolist(), (self._hi_b - vb_dt).tolist()))
            self._fast_C = [(row, -dn, up) for row, dn, up in zip(
                self._C.tolist(), (self._pull_in - self._reach).tolist(), (self._push_in - self._reach).tolist())]
            self._fast_th = (self._theta_max_in - self._step_b).tolist()
            self._fast_lim = {"joint": False, "actuation": False, "bending": False, "velocity": False}

    # ------------------------------------------------------------------ limits

    def _stroke(self, b_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actuation q (3K,) and dq/db (3K, 2K) at b."""
        if self._circular:
            return self._C @ b_flat, self._C
        kin = self.robot.continuum.kinematics(b_flat.reshape(-1, 2))
        return kin.q_m.reshape(-1), kin.jacobian_q

    def violations(self, q_base: np.ndarray, b: np.ndarray) -> list[str]:
        """Every limit the configuration violates (empty: feasible); velocities are not part of it."""
        out = self.robot.base.position_limit_violations(np.asarray(q_base, dtype=float))
        bf = np.asarray(b, dtype=float).reshape(-1)
        out += [str(v) for v in self.robot.continuum.limit_violations(bf.reshape(-1, 2))]
        return out

    def _feasible_continuum(self, b_flat: np.ndarray) -> tuple[bool, bool, bool]:
        """(feasible, stroke ok, bending ok) at b, exact."""
        q, _ = self._stroke(b_flat)
        ok_q = bool(np.all(q >= -self._pull) and np.all(q <= self._push))
        th = np.hypot(b_flat[0::2], b_flat[1::2])
        ok_b = bool(np.all(th <= self._theta_max))
        return ok_q and ok_b, ok_q, ok_b

    # ------------------------------------------------------------------ step

    def step(self, q_base: np.ndarray, b: np.ndarray, target_pose_world: np.ndarray | None = None,
             target_twist_world: np.ndarray | None = None, step_scale: float = 1.0) -> IKStep:
        """One IK step from ``(q_base (nq,), b (K, 2))`` toward ``target_pose_world`` (4, 4, world <- tip)
        and/or along ``target_twist_world`` (6,: v of the tip point m/s, omega rad/s, world axes).

        With both, the twist is feed-forward and the pose error feedback.  ``step_scale`` in (0, 1]
        shortens the limited step (a line search; the shortened step is feasible too).  Raises
        :class:`InfeasibleConfigurationError` if the given configuration violates limits.
        """
        if target_pose_world is None and target_twist_world is None:
            raise ParameterError("target", None, "a target_pose_world (4, 4) and/or a target_twist_world (6,)")
        robot, dt, nvb = self.robot, self.dt, self.nv_base
        q = np.asarray(q_base, dtype=float)
        bf = np.asarray(b, dtype=float).reshape(-1)
        if q.shape != (robot.nq_base,) or bf.shape != (2 * self.n_segments,):
            raise ParameterError("configuration", (q_base, b),
                                 f"q_base ({robot.nq_base},) and b ({self.n_segments}, 2)")
        if self._fast_ok and self.fast_path and target_twist_world is None and step_scale == 1.0:
            out = self._step_fast(q, bf, target_pose_world)
            if out is not None:
                return out
        # the start must be feasible (then y = 0 is a feasible step)
        qb = q if self._all_bounded else q[self._bounded_q]
        pos_lo = self._lo_b - qb  # room to the base position limits, (n_bounded,) <= 0 <= pos_hi
        pos_hi = self._hi_b - qb
        qm, Jq = self._stroke(bf)
        up = self._push_in - qm  # room to the stroke limits (with the margin)
        dn = qm + self._pull_in
        bl = bf.tolist()
        th = np.array([math.hypot(bl[i], bl[i + 1]) for i in range(0, len(bl), 2)])
        if pos_lo.max(initial=-1.0) > 0.0 or pos_hi.min(initial=1.0) < 0.0 \
                or min(up.min(), dn.min()) < -LIMIT_MARGIN or (th > self._theta_max).any():
            raise InfeasibleConfigurationError(self.violations(q, bf))

        T, J = robot.tip_pose_and_jacobian(q, bf)
        dx = self._dx
        if target_pose_world is not None:
            Td = np.asarray(target_pose_world, dtype=float)
            e_p = Td[:3, 3] - T[:3, 3]
            E = Td[:3, :3] @ T[:3, :3].T
            e_o = pin.log3(E)
            Jt = self._jt
            Jt[:3] = J[:3]
            np.matmul(pin.Jlog3(E), J[3:], out=Jt[3:])
            dx[:3] = e_p
            dx[3:] = e_o
            err_p, err_o = math.sqrt(e_p @ e_p), math.sqrt(e_o @ e_o)
            if self.gain != 1.0:
                dx *= self.gain
            if target_twist_world is not None:
                dx += np.asarray(target_twist_world, dtype=float) * dt
        else:
            Jt = J
            dx[:] = np.asarray(target_twist_world, dtype=float) * dt
            err_p = err_o = 0.0
        rw, winv = self._row_w, self._winv
        err_w = math.hypot(rw[0] * err_p, rw[3] * err_o)
        Jw = Jt * self._wmat  # S J W^(-1/2), (6, nv)
        ew = rw * dx
        y, smin, near, lam2 = self._dls(Jw, ew)
        d = y * winv  # displacement over the step (tangent space, m or rad)

        # velocity limits: uniform scaling keeps the direction
        vmax_dt = self._vmax_dt
        ratio = max(abs(x) * r for x, r in zip(d.tolist(), self._inv_vmax_dt))
        lim_vel = ratio > 1.0
        if lim_vel:
            d *= 1.0 / ratio
            np.minimum(np.maximum(d, self._neg_vmax_dt, out=d), vmax_dt, out=d)  # rounding only
        # general rows on the continuum part: stroke and (linearised) bending, only those reachable in a step
        reach = self._reach if self._circular else np.abs(Jq) @ vmax_dt[nvb:]
        rows, rhs, kinds = [], [], []
        near_up, near_dn = reach >= up, reach >= dn
        if near_up.any() or near_dn.any():
            for i in np.nonzero(near_up | near_dn)[0]:
                if near_up[i]:
                    rows.append(Jq[i])
                    rhs.append(max(up[i], 0.0))
                    kinds.append("actuation")
                if near_dn[i]:
                    rows.append(-Jq[i])
                    rhs.append(max(dn[i], 0.0))
                    kinds.append("actuation")
        room = self._theta_max_in - th
        if (room <= self._step_b).any():
            for k in np.nonzero((room <= self._step_b) & (th > 0.0))[0]:
                row = np.zeros(2 * self.n_segments)
                row[2 * k:2 * k + 2] = bf[2 * k:2 * k + 2] / th[k]
                rows.append(row)
                rhs.append(max(room[k], 0.0))
                kinds.append("bending")
        bdv = self._bounded
        db = d[:nvb] if self._all_bounded else d[:nvb][bdv]
        feasible = bool((db >= pos_lo).all() and (db <= pos_hi).all())
        if feasible and rows:
            feasible = bool((np.array(rows) @ d[nvb:] <= np.array(rhs)).all())
        lim_joint = lim_act = lim_bend = False
        if not feasible:
            lim_vel = False
            lim_joint, lim_act, lim_bend, lim_vel, d = self._constrained(Jw, ew, lam2, pos_lo, pos_hi, rows, rhs, kinds)
        if step_scale != 1.0:
            d = d * step_scale
        # integrate, then the exact check
        q_new = robot.base.integrate(q, d[:nvb])
        qn = q_new if self._all_bounded else q_new[self._bounded_q]
        if (qn < self._lo_b).any() or (qn > self._hi_b).any():  # rounding only
            q_new[self._bounded_q] = np.clip(qn, self._lo_b, self._hi_b)
        b_new = bf + d[nvb:]
        # no stroke or bending row was within reach of a step: the (linear, circular) limits cannot be crossed
        ok, ok_q, ok_b = (True, True, True) if (not rows and self._circular) else self._feasible_continuum(b_new)
        if not ok:
            if not ok_b:  # project radially onto the bending disk (an O(dt^2) correction)
                lim_bend = True
                bp = b_new.copy()
                thn = np.hypot(bp[0::2], bp[1::2])
                for k in np.nonzero(thn > self._theta_max)[0]:
                    bp[2 * k:2 * k + 2] *= self._theta_max_in[k] / thn[k]
                if self._feasible_continuum(bp)[0]:
                    b_new = bp
                    ok = True
            if not ok:  # backtrack along the step (the start is feasible; the feasible set is convex)
                lim_act = lim_act or not ok_q
                s_lo, s_hi = 0.0, 1.0
                for _ in range(BACKTRACK_ITERATIONS):
                    s_mid = 0.5 * (s_lo + s_hi)
                    if self._feasible_continuum(bf + s_mid * d[nvb:])[0]:
                        s_lo = s_mid
                    else:
                        s_hi = s_mid
                d = d * s_lo
                b_new = bf + d[nvb:]
                q_new = robot.base.integrate(q, d[:nvb])
                q_new[self._bounded_q] = np.clip(q_new[self._bounded_q], self._lo_b, self._hi_b)
        inv_dt = 1.0 / dt
        return IKStep(q_new, b_new.reshape(-1, 2), d[:nvb] * inv_dt, (b_new - bf).reshape(-1, 2) * inv_dt,
                      err_p, err_o, smin,
                      {"joint": lim_joint, "actuation": lim_act, "bending": lim_bend, "velocity": lim_vel},
                      bool(near), err_w)

    def _dls(self, Jw: np.ndarray, ew: np.ndarray) -> tuple[np.ndarray, float, bool, float]:
        """Damped least squares ``y = Jw^T (Jw Jw^T + lambda^2 I)^(-1) ew`` from the eigen-decomposition
        ``Jw Jw^T = Q diag(sigma^2) Q^T`` (6, 6), with the damping of the module docstring; returns
        ``(y (nv,), sigma_min m, near_singular, lambda^2)``."""
        w2, Qm, info = _dsyev(Jw @ Jw.T)
        smin = math.sqrt(max(float(w2[0]), 0.0)) if self.nv >= 6 else 0.0
        lam2 = self._lam0_2
        near = smin < self.singular_value_threshold
        if near:
            r = smin / self.singular_value_threshold
            lam2 += (1.0 - r * r) * self._lam_max_2
        return Jw.T @ (Qm @ ((Qm.T @ ew) / (np.maximum(w2, 0.0) + lam2))), smin, near, lam2

    def prefetch(self, q_base: np.ndarray, b: np.ndarray) -> None:
        """Compute the tip pose and Jacobian at ``(q_base (nq,), b (K, 2))`` now, for the next :meth:`step`
        from exactly that configuration (a real-time loop calls it after sending its command, so that the
        step that follows the next input skips the kinematics).  A step from any other configuration
        ignores it; only the fast path uses it (circular continuum, Euclidean base)."""
        if not self._fast_ok:
            return
        q = np.asarray(q_base, dtype=float)
        bl = np.asarray(b, dtype=float).reshape(-1).tolist()
        if q.shape != (self.robot.nq_base,) or len(bl) != 2 * self.n_segments:
            raise ParameterError("configuration", (q_base, b),
                                 f"q_base ({self.robot.nq_base},) and b ({self.n_segments}, 2)")
        kin = self.robot.tip_pose_and_jacobian_lists(q, [(bl[2 * k], bl[2 * k + 1]) for k in range(self.n_segments)])
        self._prefetched = (q.tolist(), bl, kin)

    def _step_fast(self, q: np.ndarray, bf: np.ndarray, target_pose_world) -> IKStep | None:
        """:meth:`step` toward a pose when no limit is within reach of one step (circular continuum,
        Euclidean base): the damped least squares scaled to the velocity limits is then the whole answer
        (no QP, no exact check), computed with as few array operations as possible (the 1 kHz slave
        runs one per tick).  Returns None when a limit is within reach: the general path decides.
        The results equal the general path's to rounding (tested)."""
        ql = q.tolist()
        for x, (lo, hi) in zip(ql, self._fast_q):
            if not lo < x < hi:
                return None
        bl = bf.tolist()
        for row, lo, hi in self._fast_C:
            s = 0.0
            for c, x in zip(row, bl):
                s += c * x
            if not lo < s < hi:
                return None
        for k, tmax in enumerate(self._fast_th):
            if not math.hypot(bl[2 * k], bl[2 * k + 1]) < tmax:
                return None
        Td = np.asarray(target_pose_world, dtype=float)
        if Td.shape != (4, 4):
            raise ParameterError("target_pose_world", target_pose_world, "a (4, 4) homogeneous transform (m)")
        pre = self._prefetched
        if pre is not None and pre[0] == ql and pre[1] == bl:
            p, R, J = pre[2]
        else:
            p, R, J = self.robot.tip_pose_and_jacobian_lists(
                q, [(bl[2 * k], bl[2 * k + 1]) for k in range(self.n_segments)])
        (d00, d01, d02, tx), (d10, d11, d12, ty), (d20, d21, d22, tz), _ = Td.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        E = np.array((  # R_target R_tip^T
            (d00 * r00 + d01 * r01 + d02 * r02, d00 * r10 + d01 * r11 + d02 * r12, d00 * r20 + d01 * r21 + d02 * r22),
            (d10 * r00 + d11 * r01 + d12 * r02, d10 * r10 + d11 * r11 + d12 * r12, d10 * r20 + d11 * r21 + d12 * r22),
            (d20 * r00 + d21 * r01 + d22 * r02, d20 * r10 + d21 * r11 + d22 * r12, d20 * r20 + d21 * r21 + d22 * r22)))
        ex, ey, ez = tx - p[0], ty - p[1], tz - p[2]
        e_o = pin.log3(E)
        ox, oy, oz = e_o.tolist()
        Jw = J * self._wmat  # S J_task W^(-1/2): the orientation rows share one weight, so Jlog3 applies after
        Jw[3:] = pin.Jlog3(E) @ Jw[3:]
        err_p, err_o = math.sqrt(ex * ex + ey * ey + ez * ez), math.sqrt(ox * ox + oy * oy + oz * oz)
        g = self.gain
        rw = self._row_w
        nvb = self.nv_base
        wp, wo = rw[0] * g, rw[3] * g
        ew = np.array((wp * ex, wp * ey, wp * ez, wo * ox, wo * oy, wo * oz))
        y, smin, near, _ = self._dls(Jw, ew)
        d = y * self._winv
        ratio = max(abs(x) * r for x, r in zip(d.tolist(), self._inv_vmax_dt))
        lim_vel = ratio > 1.0
        if lim_vel:
            d *= 1.0 / ratio
            np.minimum(np.maximum(d, self._neg_vmax_dt, out=d), self._vmax_dt, out=d)  # rounding only
        self.fast_steps += 1
        q_new = q + d[:nvb]
        b_new = bf + d[nvb:]
        inv_dt = 1.0 / self.dt
        lim = dict(self._fast_lim)
        lim["velocity"] = lim_vel
        return IKStep(q_new, b_new.reshape(-1, 2), d[:nvb] * inv_dt, (b_new - bf).reshape(-1, 2) * inv_dt,
                      err_p, err_o, smin, lim, bool(near), math.hypot(rw[0] * err_p, rw[3] * err_o))

    def _constrained(self, Jw, ew, lam2, pos_lo, pos_hi, rows, rhs, kinds):
        """The QP of the module docstring with every bound; returns the limit flags and the displacement d."""
        n, nvb, winv, vmax_dt = self.nv, self.nv_base, self._winv, self._vmax_dt
        lo, hi = -vmax_dt.copy(), vmax_dt.copy()
        plo = np.full(nvb, -np.inf)
        phi = np.full(nvb, np.inf)
        plo[self._bounded], phi[self._bounded] = pos_lo, pos_hi
        np.maximum(lo[:nvb], plo, out=lo[:nvb])
        np.minimum(hi[:nvb], phi, out=hi[:nvb])
        H = Jw.T @ Jw
        H[np.diag_indices(n)] += lam2
        g = -(Jw.T @ ew)  # the full request: the QP finds the best step inside every bound
        eye_w = np.diag(winv)  # rows in y: d = winv * y
        A_parts, c_parts = [eye_w, -eye_w], [np.maximum(hi, 0.0), np.maximum(-lo, 0.0)]
        if rows:
            Gy = np.zeros((len(rows), n))
            Gy[:, nvb:] = np.array(rows) * winv[nvb:]
            A_parts.append(Gy)
            c_parts.append(np.array(rhs))
        y, wset = active_set_qp(H, g, np.vstack(A_parts), np.concatenate(c_parts))
        d = y * winv
        np.clip(d, lo, hi, out=d)  # rounding only
        lim_joint = lim_act = lim_bend = lim_vel = False
        for w in wset:
            if w < 2 * n:  # a bound on d[i]: the tighter of the velocity and the position limit
                i = w % n
                if i < nvb and (phi[i] if w < n else -plo[i]) < vmax_dt[i]:
                    lim_joint = True
                else:
                    lim_vel = True
            elif kinds[w - 2 * n] == "actuation":
                lim_act = True
            else:
                lim_bend = True
        return lim_joint, lim_act, lim_bend, lim_vel, d

    # ------------------------------------------------------------------ solve

    def pose_error(self, q_base: np.ndarray, b: np.ndarray,
                   target_pose_world: np.ndarray) -> tuple[float, float, float]:
        """(position error m, orientation error rad, weighted error m) of a configuration."""
        T = self.robot.transform_world_from_tip(q_base, b)
        Td = np.asarray(target_pose_world, dtype=float)
        e_p = Td[:3, 3] - T[:3, 3]
        e_o = pin.log3(Td[:3, :3] @ T[:3, :3].T)
        ep, eo = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_o))
        return ep, eo, math.hypot(self._row_w[0] * ep, self._row_w[3] * eo)

    def solve(self, target_pose: np.ndarray, q_base0: np.ndarray, b0: np.ndarray, max_iter: int = 10000,
              tol: float = 1e-9, tol_orientation_rad: float | None = None, keep_steps: bool = True) -> IKResult:
        """Iterate :meth:`step` toward ``target_pose`` (4, 4, world) from ``(q_base0, b0)``.

        Converged when the position error <= ``tol`` (m) and the orientation
        error <= ``tol_orientation_rad`` (default ``tol``, rad).  A step that
        would not decrease the weighted error is rejected and retried
        shorter (``step_scale`` halved; doubled again after an accepted step,
        up to 1), so the weighted error decreases strictly over the accepted
        steps; ``rejected_steps`` counts the retries (0 when the plain steps
        decrease the error by themselves).  Stops, not converged, at a
        stationary point (the closest feasible configuration of an unreachable
        target): when the step scale falls below ``MIN_STEP_SCALE``, a step
        moves every coordinate less than ``STALL_STEP``, or the weighted error
        fell by less than ``STALL_DECREASE_M`` over the last ``STALL_WINDOW``
        accepted steps; or after ``max_iter`` steps.  ``steps`` holds every accepted step when ``keep_steps``.
        """
        tol_o = tol if tol_orientation_rad is None else tol_orientation_rad
        q = np.array(q_base0, dtype=float)
        b = np.array(b0, dtype=float).reshape(self.n_segments, 2)
        steps: list[IKStep] = []
        converged = False
        rejected = 0
        scale = 1.0
        ep, eo, ew = self.pose_error(q, b, target_pose)
        history = [ew]  # weighted error after each accepted step
        it = 0
        while it < max_iter:
            if ep <= tol and eo <= tol_o:
                converged = True
                break
            it += 1
            st = self.step(q, b, target_pose, step_scale=scale)
            ep_n, eo_n, ew_n = self.pose_error(st.q_base, st.b, target_pose)
            if not ew_n < ew:
                rejected += 1
                scale *= 0.5
                if scale < MIN_STEP_SCALE:
                    break
                continue
            if keep_steps:
                steps.append(st)
            moved = max(float(np.max(np.abs(st.q_dot_base), initial=0.0)), float(np.max(np.abs(st.b_dot)))) * self.dt
            q, b, ep, eo, ew = st.q_base, st.b, ep_n, eo_n, ew_n
            scale = min(1.0, 2.0 * scale)
            history.append(ew)
            if moved < STALL_STEP:
                break
            if len(history) > STALL_WINDOW and history[-1 - STALL_WINDOW] - ew < STALL_DECREASE_M \
                    and not (ep <= tol and eo <= tol_o):
                break
        return IKResult(q, b, converged, it, ep, eo, ew, steps, rejected)
