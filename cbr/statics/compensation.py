"""Online compensation of a tip wrench by shape restoration (paper Sec. 5, Eqs. 40-41).

One step: the commanded actuation ``q_cmd`` (3,) m -> the unloaded state it
commands (:class:`ActuationModel`) -> the lengths that restore that state's tip
orientation (Eq. 40, alpha and delta held) or tip position (Eq. 41 with both
coordinates, ``position-exact``) under the estimated wrench (SPS of the
commanded bending plane) -> the command ``q`` that realises those lengths.  Each
restoration is warm-started from the previous step's (a trajectory), with a
cold :func:`cbr.statics.loads.restore` as fallback.  Errors are typed
(:class:`CompensationError` carries the command and the wrench): the caller
keeps its last safe command.

The actuation model
-------------------
``q`` is the controller's command: its differential part (what the circular
model's ``q = kappa Jq b`` spans) divided by the calibration ``kappa`` is the
differential part of the true lengths, and the actuation unit resolves the
redundancy as mode 1 (primary force-free, as the plant's exact model does) for
the bend this gives; a commanded common mode adds to that:

    L_i = L + q_i / kappa + c(b),   c(b) = mean_i q_exact,i(b)   (mode 1),

with ``b`` the bend whose exact mode-1 ``q`` has the differential part of
``q / kappa``.  Unloaded and with a circular command (zero common mode) this is
the plant's exact robot; :meth:`ActuationModel.command` inverts it.  The
common mode matters under load: the inextensible model's forces and shape
depend on it (about 0.0035 deg of alpha per micrometre at 30 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import CbrError, ConvergenceError, ParameterError
from cbr.model.circular import STANDARD_ANGULAR_POSITIONS_RAD
from cbr.model.params import Resolution, SubsegmentGeometry, mode1
from cbr.model.subsegment import SubsegmentSolution, solve_subsegment
from cbr.statics._equilibrium import check_lengths
from cbr.statics._folds import retry_on_folds
from cbr.statics._newton import MAX_ANGLE_STEP_RAD, angle_step_rad, build, continuation, solve, wrap_angle_rad
from cbr.statics._problem import Problem
from cbr.statics._rows import C_A, C_D, R_COMP, R_EQ, R_LP, R_QD, R_TX, R_TY, base_curvature, evaluate, u_from_unloaded
from cbr.statics.loads import LoadedSubsegment, PlanarWrench

__all__ = ["ActuationModel", "Bend", "Compensator", "CompensationResult", "CompensationError", "COMPENSATION_TARGETS",
           "STRAIGHT_RAD", "LINEAR_REL", "rotate_plane", "RESTORE_TOL", "radial_gain_table"]

#: 'orientation' (Eq. 40) or 'position' (Eq. 41, both in-plane tip coordinates, loads.restore's position-exact).
COMPENSATION_TARGETS = ("orientation", "position")
#: Bends below this (rad) are straight: no bending plane, no loaded model.
STRAIGHT_RAD = 1e-4
_BEND_ITER = 30
#: A cold quasi-Newton starts at most this bent and moves at most this much per iteration (rad).
_FIRST_GUESS_MAX_RAD = math.radians(35.0)
_MAX_BEND_STEP_RAD = math.radians(10.0)
#: ActuationModel.lengths / command take the common mode from a nearby bend to second order when the
#: bend step is below this fraction of the bend (measured: < 15 nm for a 25 um step at 26 deg).
LINEAR_REL = 0.02
#: The quasi-Newton's inverse Jacobian is measured again when the bend moved this far (rad).
_JACOBIAN_REFRESH_RAD = math.radians(3.0)
_SIGMA = np.asarray(STANDARD_ANGULAR_POSITIONS_RAD)


#: Fixed-point iterations for the gain at a command's own bend (ActuationModel._command_of).
_GAIN_FIXED_POINT_ITER = 4


def radial_gain_table(geometry: SubsegmentGeometry | None = None, max_theta_rad: float = math.radians(60.0),
                      n_theta: int = 13, n_delta: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Mean radial gain of the exact robot under circular actuation: ``(thetas (n_theta,) rad, gains)``.

    ``gains[i]`` = the mean over delta of ``|b(theta_i, delta)| / theta_i``, ``b`` the exact mode-1 bend
    whose q has the differential part of the circular Eq. (36) actuation of bend ``theta_i`` along delta
    (:meth:`ActuationModel.bend` with kappa = 1); ``gains[0] = 1``.  The robot's symmetry (secondaries at
    0/120/240 deg, the gain even in delta with period 120 deg) lets ``n_delta`` directions in [0, 60) deg
    stand for the whole circle.  The simulated plant builds the same mean from its table
    (teleop.nodes.plant_model.ExactInverse.radial_gain_table).  One exact inverse per sample: ~0.5 s for the default.
    """
    g = geometry or SubsegmentGeometry()
    act = ActuationModel(g, 1.0, tol_rad=1e-8)
    thetas = np.linspace(0.0, float(max_theta_rad), int(n_theta))
    gains = np.ones_like(thetas)
    r = g.pitch_radius_m
    for i, th in enumerate(thetas[1:], start=1):
        acc = 0.0
        for k in range(int(n_delta)):
            d = k * (math.pi / 3.0) / n_delta
            q36 = -r * (np.cos(_SIGMA) * th * math.cos(d) - np.sin(_SIGMA) * th * math.sin(d))
            acc += act.bend(q36, key=f"gain{k}").alpha_rad
        gains[i] = acc / (n_delta * th)
    return thetas, gains


class CompensationError(CbrError):
    """A compensation step failed; hold the last safe command.

    ``q_cmd_m`` (3,), ``wrench``, ``target``, ``cause`` (the library error behind it).
    """

    def __init__(self, message: str, q_cmd_m, wrench: PlanarWrench | None, target: str, cause: Exception | None):
        self.q_cmd_m = tuple(float(v) for v in np.ravel(q_cmd_m))
        self.wrench, self.target, self.cause = wrench, target, cause
        q_mm = np.round(np.array(self.q_cmd_m) * 1e3, 6).tolist()
        super().__init__(f"{message} (target {target}, q_cmd = {q_mm} mm, "
                         f"wrench {wrench})" + (f": {cause}" if cause is not None else ""))


def _circ_inverse(q_own, r: float) -> tuple[float, float]:
    """Bending vector (theta_x, theta_y) of the circular model (kappa = 1) from q (3,); ignores the common mode."""
    tx = -2.0 / (3.0 * r) * float(np.sum(q_own * np.cos(_SIGMA)))
    ty = 2.0 / (3.0 * r) * float(np.sum(q_own * np.sin(_SIGMA)))
    return tx, ty


class ActuationModel:
    """Command q (3,) m <-> true secondary lengths (3,) m of one subsegment (module docstring).

    ``kappa``: the calibration dividing the differential command; the secondaries
    at the standard angular positions 0, 120, 240 deg; ``tol_rad``: the bend's quasi-Newton
    stops when its next correction is below this (the result is refined by it, see :meth:`bend`).

    ``radial_gain``: ``(thetas (n,) rad, gains (n,))``, the exact robot's mean radial gain under
    circular actuation (:func:`radial_gain_table`), or None (gain 1).  With it the command's
    differential part is divided by ``kappa * G(theta)``, ``theta`` the calibrated circular bend
    ``|c(q)| / kappa``: the exact robot's bend is then the calibrated one in the mean over delta, as
    the simulated plant's kinematics (teleop.nodes.plant, step 4) has it, to within the exact model's
    departure from homogeneity (its bend under actuation x / G against its bend under x, over G:
    ~0.5 % of the bend at 25 deg).
    """

    def __init__(self, geometry: SubsegmentGeometry | None = None, kappa: float = 1.0, tol_rad: float = 1e-4,
                 radial_gain=None):
        self.geometry = geometry or SubsegmentGeometry()
        self._gain = None
        if radial_gain is not None:
            th, g = (np.asarray(v, float) for v in radial_gain)
            if th.ndim != 1 or th.shape != g.shape or th.size < 2 or not np.all(np.isfinite(th)) \
                    or not np.all(np.isfinite(g)) or np.any(np.diff(th) <= 0) or np.any(g <= 0):
                raise ParameterError("radial_gain", radial_gain, "(thetas, gains): equal-length 1-D tables, thetas "
                                     "increasing (rad), gains finite > 0")
            self._gain = (th, g)
        t = float(tol_rad)
        if not (math.isfinite(t) and 0.0 < t <= 1e-2):
            raise ParameterError("tol_rad", tol_rad, "a bend tolerance in (0, 0.01] rad")
        self.tol_rad = t
        k = float(kappa)
        if not (math.isfinite(k) and 0.0 < k <= 10.0):
            raise ParameterError("kappa", kappa, "a calibration 0 < kappa <= 10")
        self.kappa = k
        self._res = mode1()
        self._warm: SubsegmentSolution | None = None
        self._cache: dict = {}  # per key: (q_own, bend, inverse Jacobian, bend where it was measured)

    def bend(self, q_own_m, warm: SubsegmentSolution | None = None, key: str = "") -> "Bend":
        """The unloaded mode-1 bend whose exact q has the differential part of ``q_own_m`` (3,) m.

        Quasi-Newton on the bend b (Broyden's update of the inverse Jacobian, kept between
        calls per ``key``, so that a caller's sequence of nearby commands predicts well).
        It stops once the next correction is below ``tol_rad`` and returns the solution of
        the last exact solve with the bend and the common mode refined by that correction
        (their error is then second order: about 1e-8 rad for a 1e-5 rad correction).
        Along a trajectory: one exact solve per call.
        """
        q = np.asarray(q_own_m, float)
        g = self.geometry
        r = g.pitch_radius_m
        c0 = np.array(_circ_inverse(q, r))
        if math.hypot(c0[0], c0[1]) < STRAIGHT_RAD:
            raise ParameterError("q_m", tuple(q), f"a bent configuration (bend >= {STRAIGHT_RAD:g} rad); the "
                                 "straight segment has no bending plane for the loaded model")
        warm = warm if warm is not None else self._warm
        cache = self._cache.get(key)
        if cache is not None:
            q_prev, b_prev, H, b_jac, gc, c_jac = cache
            b = b_prev + H @ np.array(_circ_inverse(q - q_prev, r))
        else:  # the circular inverse overestimates large bends (exact q exceeds it by mm at 50 deg)
            a0 = math.hypot(c0[0], c0[1])
            b, H, b_jac, gc, c_jac = c0 * min(1.0, _FIRST_GUESS_MAX_RAD / a0), np.eye(2), None, None, None
        H = H.copy()
        e_old = b_old = None
        sol = None
        for it in range(_BEND_ITER):
            a = math.hypot(b[0], b[1])
            if a < STRAIGHT_RAD:
                raise ParameterError("q_m", tuple(q), f"a bent configuration (bend >= {STRAIGHT_RAD:g} rad)")
            try:
                sol = solve_subsegment(a, math.atan2(b[1], b[0]), g, self._res, warm_start=warm)
            except ConvergenceError:
                if warm is None:
                    raise
                sol = solve_subsegment(a, math.atan2(b[1], b[0]), g, self._res)
            warm = sol
            e = np.array(_circ_inverse(q - (sol.length_m[:3] - g.length_m), r))
            if e_old is not None:
                s_, y = b - b_old, e - e_old
                yy = float(y @ y)
                if yy > 0.0:
                    H += np.outer(-s_ - H @ y, y) / yy
            if gc is None or b_jac is None or float(np.hypot(*(b - b_jac))) > _JACOBIAN_REFRESH_RAD:
                H, gc, c_jac = self._inverse_jacobian(b, sol)
                b_jac = b.copy()
            step = H @ e
            if math.hypot(step[0], step[1]) < self.tol_rad:
                break
            e_old, b_old = e, b
            n = math.hypot(step[0], step[1])
            b = b + (step if n <= _MAX_BEND_STEP_RAD else step * (_MAX_BEND_STEP_RAD / n))
        else:
            raise ConvergenceError("actuation model: the bend for this command did not converge",
                                   float(math.hypot(e[0], e[1])), _BEND_ITER, sol.alpha_rad if sol else None)
        if float(np.hypot(*(b - b_jac))) > _JACOBIAN_REFRESH_RAD / 3.0:  # measured during a long walk
            H, gc, c_jac = self._inverse_jacobian(b, sol)
            b_jac = b.copy()
        common = float(np.mean(sol.length_m[:3])) - g.length_m
        b_ref = b + step
        # the gradient measured at b_jac carried to b_ref with the power-law curvature
        gc_here = gc + _power_hessian(b_jac, c_jac, gc) @ (b_ref - b_jac)
        self._warm = sol
        self._cache[key] = (q.copy(), b_ref.copy(), H, b_jac, gc, c_jac)
        return Bend(sol, b_ref, common + float(gc_here @ step), q_own_m=q.copy(), inverse_jacobian=H.copy(),
                    common_gradient_m=gc_here)

    def _inverse_jacobian(self, b, sol) -> tuple[np.ndarray, np.ndarray, float]:
        """-(d e / d b)^-1 (2, 2), the gradient of the common mode d c / d b (2,) m/rad and c (m), by
        central differences (four exact solves; refreshed when the bend moved a few degrees)."""
        g = self.geometry
        J = np.zeros((2, 2))
        gc = np.zeros(2)
        h = 1e-6
        for k in range(2):
            cols, cm = [], []
            for sgn in (1.0, -1.0):
                bb = b.copy()
                bb[k] += sgn * h
                sk = solve_subsegment(math.hypot(bb[0], bb[1]), math.atan2(bb[1], bb[0]), g, self._res, warm_start=sol)
                cols.append(np.array(_circ_inverse(sk.length_m[:3] - g.length_m, g.pitch_radius_m)))
                cm.append(float(np.mean(sk.length_m[:3])))
            J[:, k] = (cols[0] - cols[1]) / (2 * h)  # d c(q_exact(b)) / d b; e = c(q) - c(q_exact(b))
            gc[k] = (cm[0] - cm[1]) / (2 * h)
            c_mean = 0.5 * (cm[0] + cm[1])
        return np.linalg.inv(J), gc, c_mean - g.length_m

    def _own(self, q: np.ndarray) -> np.ndarray:
        """The differential input of a command ``q`` (3,) m: q / (kappa G)."""
        q_own = q / self.kappa
        if self._gain is None:
            return q_own
        th = math.hypot(*_circ_inverse(q_own, self.geometry.pitch_radius_m))
        return q_own / float(np.interp(th, *self._gain))

    def _command_of(self, q_own: np.ndarray) -> np.ndarray:
        """The command whose differential input (:meth:`_own`) is ``q_own`` (3,) (common mode removed):
        kappa G q_own, G at the command's own calibrated bend (a fixed point: G changes slowly)."""
        if self._gain is None:
            return self.kappa * q_own
        th_own = math.hypot(*_circ_inverse(q_own, self.geometry.pitch_radius_m))
        g = 1.0
        for _ in range(_GAIN_FIXED_POINT_ITER):
            g = float(np.interp(g * th_own, *self._gain))
        return self.kappa * g * q_own

    def unloaded(self, q_m, warm: SubsegmentSolution | None = None) -> "Bend":
        """The unloaded state for the command ``q_m`` (3,) m: a :class:`Bend` with its true ``lengths_m``."""
        q = self._own(_check3("q_m", q_m))
        bd = self.bend(q, warm, "unloaded")
        return bd.with_lengths(self.geometry.length_m + q + bd.common_m)

    def _common_near(self, q_own: np.ndarray, near: "Bend | None") -> float | None:
        """The common mode c(b) for ``q_own`` from a nearby bend to second order (None if too far:
        the bend step above LINEAR_REL times the bend), the curvature from c = k theta^p.
        Measured error: below 15 nm for a 25 um differential step at 26 deg."""
        if near is None or near.inverse_jacobian is None:
            return None
        db = near.inverse_jacobian @ np.array(_circ_inverse(q_own - near.q_own_m, self.geometry.pitch_radius_m))
        if float(math.hypot(db[0], db[1])) > LINEAR_REL * near.alpha_rad:
            return None
        Hc = _power_hessian(near.bend_rad, near.common_m, near.common_gradient_m)
        return near.common_m + float(near.common_gradient_m @ db) + 0.5 * float(db @ Hc @ db)

    def lengths(self, q_m, near: "Bend | None" = None) -> np.ndarray:
        """True secondary lengths (3,) m for the command ``q_m`` (3,) m (linearised from ``near``,
        a :class:`Bend` of this model for a nearby command, when close enough)."""
        q = self._own(_check3("q_m", q_m))
        c = self._common_near(q, near)
        if c is None:
            c = self.bend(q, None, "lengths").common_m
        return self.geometry.length_m + q + c

    def command(self, lengths_m, warm: SubsegmentSolution | None = None, near: "Bend | None" = None) -> np.ndarray:
        """The command q (3,) m that realises the secondary lengths ``lengths_m`` (3,) m
        (linearised from ``near`` when close enough, as :meth:`lengths`)."""
        Ls = check_lengths(lengths_m)
        q_own = Ls - self.geometry.length_m
        c = self._common_near(q_own, near)
        if c is None:
            c = self.bend(q_own, warm, "command").common_m
        return self._command_of(q_own - c)


@dataclass(frozen=True)
class Bend:
    """An unloaded mode-1 state of the actuation model.

    ``solution``: the exact solve nearest to it (its bend differs from ``bend_rad`` by at most
    the model's ``tol_rad``); ``bend_rad`` (2,): the bending vector (theta_x, theta_y), refined;
    ``common_m``: the mean of the exact q at that bend; ``lengths_m`` (3,): the true lengths
    (set by :meth:`ActuationModel.unloaded`).
    """

    solution: SubsegmentSolution
    bend_rad: np.ndarray
    common_m: float
    lengths_m: np.ndarray | None = None
    q_own_m: np.ndarray | None = None  #: (3,) the differential input it was solved for (q / kappa)
    inverse_jacobian: np.ndarray | None = None  #: (2, 2) d bend / d (circular coordinates of q_own)
    common_gradient_m: np.ndarray | None = None  #: (2,) d common / d bend, m/rad

    @property
    def alpha_rad(self) -> float:
        return float(math.hypot(self.bend_rad[0], self.bend_rad[1]))

    @property
    def delta_rad(self) -> float:
        return float(math.atan2(self.bend_rad[1], self.bend_rad[0]))

    @property
    def tip_position_sps_m(self) -> np.ndarray:
        """(3,) the primary's tip in SPS: an arc of length L and angle alpha (mode 1 is exactly circular)."""
        a, L = self.alpha_rad, self.solution.length_m[3]
        return np.array([L * math.sin(a) / a, -L * (1.0 - math.cos(a)) / a, 0.0])

    def with_lengths(self, lengths_m) -> "Bend":
        return Bend(self.solution, self.bend_rad, self.common_m, np.asarray(lengths_m, float), self.q_own_m,
                    self.inverse_jacobian, self.common_gradient_m)


def _power_hessian(b, c: float, gc) -> np.ndarray:
    """(2, 2) Hessian of the common mode at bend b if c = k theta^p (mode 1: p about 4), with p from
    the gradient gc and the value c: (p c / theta^2) (I + (p - 2) b^ b^T)."""
    th2 = float(b @ b)
    p = float(gc @ b) / c if c != 0.0 else 2.0
    bh = b / math.sqrt(th2)
    return (p * c / th2) * (np.eye(2) + (p - 2.0) * np.outer(bh, bh))


def rotate_plane(w: PlanarWrench, delta_from: float, delta_to: float) -> PlanarWrench:
    """An in-plane wrench in SPS(delta_from) as the in-plane part in SPS(delta_to) (through BDS)."""
    d = delta_to - delta_from
    # SPS axes: x_s = z_b for every delta; y_s = -x_1(delta), z_s = -y_1(delta): a rotation of y_s, z_s about z_b
    fy_to = w.force_n[1] * math.cos(d)
    m_to = w.moment_nm * math.cos(d)
    return PlanarWrench((w.force_n[0], fy_to), m_to)


def _check3(name, v) -> np.ndarray:
    a = np.asarray(v, float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ParameterError(name, v, "3 finite values in m (secondaries 1, 2, 3)")
    return a


@dataclass
class _TargetProblem(Problem):
    """A restoration with alpha and delta free and held by target rows (so that a warm start is the
    previous solution itself, a valid point, whatever the new targets): the interface of
    :class:`cbr.statics._problem.Problem` with extra rows after ``rows``: ``sum_i L_i - sum_lengths_m``
    (if not None), ``alpha - alpha_rad`` (if not None) and ``delta - delta_rad``.
    """

    sum_lengths_m: float | None = None
    alpha_rad: float | None = None
    delta_rad: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        extra = ([self.geom.length_m] if self.sum_lengths_m is not None else []) + \
            ([1.0] if self.alpha_rad is not None else []) + [1.0]
        self.rs = np.append(self.rs, extra)

    def residual(self, u, jacobian=True):
        rows, J = evaluate(u, self.geom, self.turn_base, self.wrench, jacobian)
        self.last = (np.array(u, float), self.turn_base, rows)
        self.base_curvature = base_curvature(u, rows, J, self.geom) if J is not None else None
        extra, Jx = [], []
        if self.sum_lengths_m is not None:
            extra.append(rows[11] + rows[12] + rows[13] - self.sum_lengths_m)
            if J is not None:
                Jx.append(J[11] + J[12] + J[13])
        for col, value in ((C_A, self.alpha_rad), (C_D, self.delta_rad)):
            if value is None:
                continue
            extra.append(float(u[col]) - value)
            if J is not None:
                e = np.zeros(14)
                e[col] = 1.0
                Jx.append(e)
        c = np.append(rows[self.ri] - self.targets, extra) / self.rs
        if not np.all(np.isfinite(c)):
            return None, None
        if J is None:
            return c, None
        Jr = np.vstack([J[self.ri]] + Jx)
        Js = Jr[:, self.ci] * self.cs[None, :] / self.rs[:, None]
        if not np.all(np.isfinite(Js)):
            return None, None
        return c, Js


#: Warm restorations stop at this scaled residual (max norm): 3 nm in lengths (1e-5 deg of restored
#: alpha), 6e-8 N in forces.
RESTORE_TOL = 1e-7
_CHORD_BELOW = 1e-4


def _newton(prob: _TargetProblem, u0, tol: float = RESTORE_TOL, max_iter: int = 25):
    """Newton for a square :class:`_TargetProblem` from a valid point: chord iterations (the last
    Jacobian's inverse) below ``_CHORD_BELOW``, step halving where a backbone is not real, the
    turning-point flags predicted along each step.  Returns (u, iterations, residual, None)."""
    u = np.array(u0, float)
    c, Js = prob.residual(u)
    if c is None:
        raise ConvergenceError("restoration start outside the domain of real backbones", math.nan, 0, float(u[12]))
    resid, resid_prev, Jinv = float(np.abs(c).max()), math.inf, None
    for it in range(1, max_iter + 1):
        if resid < tol:
            return u, it, resid, None
        if Js is not None:
            try:
                Jinv = np.linalg.inv(Js)
            except np.linalg.LinAlgError:
                raise ConvergenceError("singular restoration Jacobian", resid, it, float(u[12])) from None
        step = -(Jinv @ c) * prob.cs
        chord = resid < _CHORD_BELOW and resid < 0.2 * resid_prev
        resid_prev = resid
        t = 1.0
        for _ in range(20):
            u_new = u + t * step
            bc, turn = prob.base_curvature, prob.turn_base
            prob.turn_base = prob.predict_turn_base(u_new - u)
            if chord:
                c_new, Js_new = prob.residual(u_new, False)
                if c_new is not None and float(np.abs(c_new).max()) < 0.5 * resid:
                    prob.base_curvature = bc
                    break
                chord = False
            c_new, Js_new = prob.residual(u_new)
            if c_new is None:  # a base fold?
                u_new, c_new, Js_new = retry_on_folds(prob, u, u_new, bc)
            if c_new is not None and float(np.abs(c_new).max()) <= max(2.0 * resid, 1e-8):
                break
            prob.base_curvature, prob.turn_base = bc, turn
            t *= 0.5
        else:
            raise ConvergenceError("restoration line search failed", resid, it, float(u[12]))
        u, c, Js = u_new, c_new, Js_new
        resid = float(np.abs(c).max())
    raise ConvergenceError("restoration did not converge", resid, max_iter, float(u[12]))


@dataclass(frozen=True)
class CompensationResult:
    """One compensation step.  SI units."""

    q_m: np.ndarray  #: (3,) corrected command
    delta_q_m: np.ndarray  #: (3,) q_m - q_cmd
    target: str
    unloaded: "Bend"  #: the state q_cmd commands without load (the restoration's target)
    restored: LoadedSubsegment  #: the equilibrium under the wrench with the restored lengths
    lengths_m: np.ndarray  #: (3,) restored secondary lengths
    warm: bool  #: the restoration was warm-started from the previous step

    @property
    def iterations(self) -> int:
        return self.restored.iterations


class Compensator:
    """Shape restoration of one subsegment, step by step along a trajectory.

    ``actuation``: the controller's :class:`ActuationModel` (its kappa); ``target``:
    'orientation' | 'position'.  The orientation target leaves one redundancy (the
    lengths' common mode, i.e. the pretension): by default the sum of the secondary
    lengths is held at the unloaded one (a square Newton solve, 2-3 iterations warm);
    ``resolution`` instead resolves it by Eq. (23) (the paper's way; a null-space SQP,
    slower).  The position target (both in-plane tip coordinates, alpha free) has none.
    ``tol``: the warm Newton's scaled residual tolerance (:data:`RESTORE_TOL`).
    """

    def __init__(self, actuation: ActuationModel, target: str = "orientation", resolution: Resolution | None = None,
                 tol: float = RESTORE_TOL):
        t = float(tol)
        if not (math.isfinite(t) and 0.0 < t <= 1e-4):
            raise ParameterError("tol", tol, "a scaled residual tolerance in (0, 1e-4]")
        self.tol = t
        if target not in COMPENSATION_TARGETS:
            raise ParameterError("target", target, " | ".join(COMPENSATION_TARGETS))
        self.actuation = actuation
        self.geometry = actuation.geometry
        self.target = target
        self.resolution = resolution
        self.prev: CompensationResult | None = None

    def reset(self) -> None:
        self.prev = None

    def _problem(self, bd: "Bend", wrench: PlanarWrench, turn):
        g = self.geometry
        rows = R_EQ + (R_QD,) + R_COMP + (R_LP,)
        cols = tuple(range(14))
        if self.target == "orientation":
            if self.resolution is None:
                return _TargetProblem(g, turn, wrench, rows, cols, np.zeros(len(rows)),
                                      sum_lengths_m=float(np.sum(bd.lengths_m)), alpha_rad=bd.alpha_rad,
                                      delta_rad=bd.delta_rad)
            return _TargetProblem(g, turn, wrench, rows, cols, np.zeros(len(rows)), self.resolution,
                                  alpha_rad=bd.alpha_rad, delta_rad=bd.delta_rad)
        rows = rows + (R_TX, R_TY)
        targets = np.zeros(len(rows))
        targets[-2:] = bd.tip_position_sps_m[:2]
        return _TargetProblem(g, turn, wrench, rows, cols, targets, delta_rad=bd.delta_rad)

    def _restore(self, bd: "Bend", wrench: PlanarWrench) -> tuple[LoadedSubsegment, bool]:
        """The restored equilibrium: from the previous step's (a valid point; the new targets are
        rows), else from the unloaded loads with the load applied at once or in growing fractions
        (:func:`cbr.statics._newton.continuation`)."""
        prev = self.prev
        err: Exception | None = None
        for warm in ((True, False) if prev is not None else (False,)):
            if warm:
                u0, turn = prev.restored.as_vector(), prev.restored.turn_base
                # the plane held at the command's delta: the previous one taken next to it (the unloaded
                # solve wraps delta into [-pi, pi); a 2 pi jump made the warm start useless)
                u0[C_D] = bd.delta_rad + wrap_angle_rad(u0[C_D] - bd.delta_rad)
            else:
                u0, turn = u_from_unloaded(bd.solution), tuple(bool(v) for v in bd.solution.turning)
            try:
                if warm:
                    prob = self._problem(bd, wrench, turn)
                    if self.target == "position" or self.resolution is None:
                        u, it, resid, lam = _newton(prob, u0, self.tol)
                    else:
                        u, it, resid, lam = solve(prob, u0)
                else:
                    prob, u, it, resid, lam = continuation(lambda sc: self._problem(bd, wrench.scaled(sc), turn),
                                                           u0, wrench)
                if angle_step_rad(u, u0) > MAX_ANGLE_STEP_RAD:
                    err = ConvergenceError("restoration jumped to another branch", resid, it, float(u[C_A]))
                    continue
                return build(prob, u, it, resid, lam), warm
            except ConvergenceError as exc:
                err = exc
        raise err

    def step(self, q_cmd_m, wrench: PlanarWrench, wrench_delta_rad: float | None = None,
             unloaded: "Bend | None" = None) -> CompensationResult:
        """Corrected command for ``q_cmd_m`` (3,) m under ``wrench``.

        ``wrench`` is in the SPS of the commanded bending plane, or, with ``wrench_delta_rad``,
        in the SPS of that plane (e.g. an estimate's): it is then carried into the commanded
        plane through BDS (the force's component normal to the commanded plane is dropped).
        ``unloaded``: :meth:`ActuationModel.unloaded` of ``q_cmd_m`` if the caller has it already.
        Raises CompensationError (any failure; ``cause`` says which), ParameterError for bad input.
        """
        q_cmd = _check3("q_cmd_m", q_cmd_m)
        if not isinstance(wrench, PlanarWrench):
            raise ParameterError("wrench", wrench, "a cbr.statics.loads.PlanarWrench")
        try:
            warm = self.prev.unloaded.solution if self.prev is not None else None
            bd = unloaded if unloaded is not None else self.actuation.unloaded(q_cmd, warm)
            if wrench_delta_rad is not None:
                wrench = rotate_plane(wrench, float(wrench_delta_rad), bd.delta_rad)
            restored, was_warm = self._restore(bd, wrench)
            Lr = restored.length_m[:3].copy()
            q = self.actuation.command(Lr, bd.solution, near=bd)
        except ParameterError:
            raise
        except CbrError as exc:
            raise CompensationError("compensation step failed", q_cmd, wrench, self.target, exc) from exc
        if not np.all(np.isfinite(q)):
            raise CompensationError("non-finite corrected command", q_cmd, wrench, self.target, None)
        res = CompensationResult(q, q - q_cmd, self.target, bd, restored, Lr, was_warm)
        self.prev = res
        return res
