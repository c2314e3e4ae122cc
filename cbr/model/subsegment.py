"""Exact kinestatics of one unloaded subsegment (paper Secs. 3-4.1, Eqs. 1, 12, 23-24).

Unknowns of the paper: x_a = (f_j, phi_j, m_j), j = 1, 2, 3, p (12 values).
Constraints: end-disk equilibrium c_s (Eq. 1), geometric compatibility c_c
(Eq. 12), primary length (Eq. 24).

How the solver treats them (see docs/model.md for the derivation):

* Without an external wrench every backbone is symmetric about the central
  plane (paper Fig. 9), so phi_j = -alpha/2 (tension) or pi - alpha/2
  (compression).  The solver works with the *signed* force F_j along the
  chord, which is smooth through F_j = 0, and the tip moments m_j: 8 unknowns.
* In those variables the 12 rows of Eqs. (1), (12), (24) reduce to 7
  independent ones: force balance along the chord, the out-of-plane moment
  condition sum_i sin(delta_i) F_i = 0 (the two out-of-plane rows of Eq. 1 are
  then proportional), the in-plane moment, three chord compatibilities and the
  primary length.  7 equations in 8 unknowns leave one free direction: the
  actuation redundancy, fixed by minimising Eq. (23).
* The minimisation is a null-space SQP of our own: Newton on the constraints
  plus a Newton step along the one-dimensional null space, whose curvature
  (constraint Hessian times multipliers) is taken by one directional
  difference of the analytic Jacobian.

:func:`full_constraints` evaluates the paper's full 13-row constraint vector
(Eq. 1 as a 6-vector, Eq. 12, Eq. 24) with the general Table 2 integrals,
independently of the symmetric form; every solution is checked against it.

The constraints themselves (both forms) are in :mod:`cbr.model._constraints`; this
module holds the solution and the solver, and offers the constraints under its name.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import ConvergenceError, FoldError, ParameterError
from cbr.model._constraints import Context, backbone_angles, full_constraints, reduced_constraints, scales
from cbr.model.params import Resolution, SubsegmentGeometry, check_alpha, check_finite, mode1

__all__ = [
    "SubsegmentSolution",
    "solve_subsegment",
    "full_constraints",
    "backbone_angles",
    "reduced_constraints",
    "CONSTRAINT_TOL",
]

#: Convergence tolerance on the scaled constraint residual (max norm).
CONSTRAINT_TOL = 1e-12
#: Tolerance on the scaled reduced gradient (optimality along the redundancy).
OPTIMALITY_TOL = 1e-9
#: Largest remaining Newton step (scaled variables, ~1e-8 N and 1e-10 N m) at convergence.
STEP_TOL = 1e-8
_MAX_ITER = 60
_FD_STEP = 1e-7
#: A warm start re-measures the constraint curvature after this many solves without.
_CURVATURE_MAX_AGE = 3
_DEBUG = False
#: Above this bending angle a cold solve walks up from a small angle in steps,
#: so that it stays on the branch connected to the straight configuration.
CONTINUATION_ABOVE_RAD = math.radians(40.0)
_CONTINUATION_STEP_RAD = math.radians(8.0)
_MIN_STEP_RAD = 2e-5


@dataclass(frozen=True)
class SubsegmentSolution:
    """Equilibrium of one subsegment.  SI units; vectors in backbone order 1, 2, 3, p.

    Frames: loads and points are in the subsegment frame SPS (x along the base
    normal, bending toward -y, z normal to the bending plane), see docs/conventions.md.
    """

    alpha_rad: float
    delta_rad: float
    force_signed_n: np.ndarray  #: (4,) tip force along the chord, > 0 tension
    m_nm: np.ndarray  #: (4,) tip moments, N m
    length_m: np.ndarray  #: (4,) backbone lengths L_s in this subsegment
    chord_m: np.ndarray  #: (4,) base-to-tip chord lengths
    geometry: SubsegmentGeometry
    iterations: int
    residual: float  #: max scaled residual of the solver's constraints
    curvature: tuple | None = None  #: solver state (null vector, curvature) reused by warm starts
    resolution: Resolution | None = None
    #: ((alpha, x), ...) of the solutions this one was warm-started from, newest
    #: first (at most two): the predictor of the next solve in a sweep
    predecessor: tuple | None = None

    @property
    def EI_nm2(self) -> np.ndarray:
        return self.geometry.EI

    @property
    def pitch_radius_m(self) -> float:
        return self.geometry.pitch_radius_m

    @property
    def full_residual(self) -> np.ndarray:
        """The paper's 13 constraint rows (Eqs. 1, 12, 24) at this solution, SI units.

        Evaluated with the general Table 2 integrals, independently of the
        symmetric form the solver uses.
        """
        return full_constraints(self.f_n, self.phi_rad, self.m_nm, self.alpha_rad, self.delta_rad, self.geometry)

    @property
    def f_n(self) -> np.ndarray:
        """Force magnitudes f_j >= 0 (Eq. 3)."""
        return np.abs(self.force_signed_n)

    @property
    def phi_rad(self) -> np.ndarray:
        """Force directions phi_j (Eq. 3): -alpha/2 in tension, pi - alpha/2 in compression.

        A zero force (the primary in mode 1) has phi = 0 by convention, as in Table 3.
        """
        F = self.force_signed_n
        phi = np.where(F >= 0.0, -0.5 * self.alpha_rad, math.pi - 0.5 * self.alpha_rad)
        return np.where(np.abs(F) < 1e-12, 0.0, phi)

    @property
    def turning(self) -> np.ndarray:
        """Backbones whose tangent angle is not monotone (theta' = 0 inside): m > 0."""
        return self.m_nm > 0.0

    @property
    def tip_position_sps_m(self) -> np.ndarray:
        """Primary tip G_p in SPS: (x, y, 0) (Table 5's T_px, T_py)."""
        c = self.chord_m[3]
        return np.array([c * math.cos(0.5 * self.alpha_rad), -c * math.sin(0.5 * self.alpha_rad), 0.0])

    def as_vector(self) -> np.ndarray:
        return np.concatenate([self.force_signed_n, self.m_nm])


# ---------------------------------------------------------------------------
# Solver
# ---------------------------------------------------------------------------

def _objective(F, res: Resolution):
    s = np.sign(F)
    e = np.abs(F) - res.f_user
    W = res.W
    g = float(e @ W @ e)
    grad = 2.0 * s * (W @ e)
    hess = 2.0 * (s[:, None] * W * s[None, :])
    return g, grad, hess


def circular_guess(alpha, delta, geom: SubsegmentGeometry, res: Resolution) -> np.ndarray:
    """Initial guess from the circular model: every backbone an arc (pure moment).

    Forces start from the straight-configuration minimiser of Eq. (23) on the
    branch with the secondaries pulled and the primary pushed (the paper's
    Table 4 branch): F = c (1, 1, 1, -3), c >= 0.
    """
    EI = geom.EI
    L = geom.length_m
    r = geom.pitch_radius_m
    di = backbone_angles(delta)
    Ls = np.concatenate([L - r * np.cos(di) * alpha, [L]])
    m = -EI * alpha / Ls
    v = np.array([1.0, 1.0, 1.0, -3.0])
    W, fu = res.W, res.f_user
    # minimise (c|v| - fu)^T W (c|v| - fu) over c >= 0
    av = np.abs(v)
    den = av @ W @ av
    c = max(0.0, float(av @ W @ fu) / den) if den > 0 else 0.0
    # a tension above m^2 / (4 EI sin^2(alpha/4)) has no real backbone (Q <= 0): stay at half of it
    u2 = math.sin(0.25 * alpha) ** 2
    c_max = float(np.min(m[:3] ** 2 / (4.0 * EI[:3] * u2))) if u2 > 0 else c
    c = min(c, 0.5 * c_max)
    return np.concatenate([c * v, m])


def _cold(alpha, delta, geom, res, max_iter=_MAX_ITER):
    """Solve from the circular model, with two fallbacks.

    1. the circular guess (forces from the straight-configuration minimiser);
    2. the same arcs with zero forces;
    3. a homotopy through mode 1 (primary force-free), whose solution warm-starts ``res``.
    """
    tries = [lambda: _newton_kkt(circular_guess(alpha, delta, geom, res), alpha, delta, geom, res, max_iter)]
    zero = circular_guess(alpha, delta, geom, mode1())
    tries.append(lambda: _newton_kkt(zero, alpha, delta, geom, res, max_iter))
    if res != mode1():
        def via_mode1():
            x1, _, _, _ = _newton_kkt(zero, alpha, delta, geom, mode1(), max_iter)
            return _newton_kkt(x1, alpha, delta, geom, res, max_iter)
        tries.append(via_mode1)
    err = None
    for attempt in tries:
        try:
            return attempt()
        except ConvergenceError as exc:
            err = exc
    raise err


@functools.lru_cache(maxsize=64)
def _static_scaling(geom: SubsegmentGeometry, res: Resolution):
    """Variable scales and the objective's scaled gradient/Hessian factors (per geometry and resolution)."""
    sF, sM = scales(geom)
    xs = np.array([sF] * 4 + [sM] * 4)
    gscale = max(1.0, float(np.abs(res.W).max()) * (sF + float(np.abs(res.f_user).max())) ** 2)
    # objective gradient and Hessian in scaled variables: 2 S W (|F| - f_user) sF / gscale
    W2 = 2.0 * res.W * (sF / gscale)
    H2 = 2.0 * res.W * (sF * sF / gscale)
    return sF, xs, res.f_user, W2, H2


class _Problem:
    """Scaled evaluation of the reduced problem; variables y = x / scale."""

    def __init__(self, alpha, delta, geom: SubsegmentGeometry, res: Resolution):
        self.alpha, self.delta, self.geom, self.res = alpha, delta, geom, res
        self.ctx = Context(alpha, delta, geom)
        self.sF, self.xs, self.fu, self.W2, self.H2 = _static_scaling(geom, res)

    def eval(self, y):
        """(c, Js, gy, Hy) at scaled point y; None when a backbone is not real there."""
        x = y * self.xs
        c, J, _, self.lengths, self.chords = self.ctx.constraints(x)
        if not math.isfinite(float(c.sum()) + float(J.sum())):
            return None
        F = x[:4]
        s = np.sign(F)
        e = np.abs(F) - self.fu
        gy = np.zeros(8)
        gy[:4] = s * (self.W2 @ e)
        Hy = np.zeros((8, 8))
        Hy[:4, :4] = self.H2 * (s[:, None] * s[None, :])
        return c, J * self.xs, gy, Hy


def _null_and_particular(Js, c, n_ref):
    """Null vector n of Js (7x8) and a p with Js p = -c, from one 8x8 solve.

    The system is closed with the row n_ref^T (a previous null vector), so
    n is normalised by n_ref . n = 1 and p is orthogonal to n_ref.
    """
    A = np.empty((8, 8))
    A[:7] = Js
    A[7] = n_ref
    rhs = np.zeros((8, 2))
    rhs[:7, 1] = -c
    rhs[7, 0] = 1.0
    sol = np.linalg.solve(A, rhs)
    n = sol[:, 0]
    n = n / math.sqrt(float(n @ n))
    return n, sol[:, 1]


def _first_null_vector(Js):
    Qm, _ = np.linalg.qr(Js.T, mode="complete")
    return Qm[:, 7]


def _newton_kkt(x0, alpha, delta, geom, res: Resolution, max_iter=_MAX_ITER, curvature=None):
    """Null-space SQP for min g(F) s.t. reduced constraints = 0.

    ``curvature`` (8,): the Lagrangian Hessian times the null vector from a
    previous nearby solve; when given, it is reused instead of being measured
    by a directional difference (a warm start then costs one evaluation per
    iteration).  Returns (x, iterations, residual, curvature).
    """
    prob = _Problem(alpha, delta, geom, res)
    y = np.asarray(x0, dtype=float) / prob.xs
    ev = prob.eval(y)
    if ev is None:
        raise ConvergenceError("initial guess outside the domain of real backbones", float("nan"), 0, alpha)
    ev_lengths = (prob.lengths, prob.chords)
    age = 0
    if curvature is not None:
        n_prev, Hn_cached, age = np.asarray(curvature[0], float), np.asarray(curvature[1], float), curvature[2]
        if age >= _CURVATURE_MAX_AGE:
            Hn_cached, age = None, 0
    else:
        n_prev, Hn_cached = None, None
    measured = False
    resid = np.inf
    resid_old = np.inf
    it = 0
    try:
        if n_prev is None:
            n_prev = _first_null_vector(ev[1])
        for it in range(1, max_iter + 1):
            c, Js, gy, Hy = ev
            resid = float(np.abs(c).max())
            n, py = _null_and_particular(Js, c, n_prev)
            n_prev = n
            grad_red = float(n @ gy)
            if _DEBUG:
                print(it, resid, grad_red)
            stalled = resid > 1e-2 * resid_old and resid > 1e-10
            resid_old = resid
            if Hn_cached is None or stalled:
                # multipliers: J^T lam = grad g (least squares through the normal equations)
                lam = np.linalg.solve(Js @ Js.T, Js @ gy)
                ev_eps = prob.eval(y + _FD_STEP * n)
                if ev_eps is None:
                    ev_eps = prob.eval(y - _FD_STEP * n)
                    sign = -1.0
                else:
                    sign = 1.0
                Hn = Hy @ n
                if ev_eps is not None:
                    Hn = Hn - sign * (ev_eps[1] - Js).T @ lam / _FD_STEP
                Hn_cached = Hn
                measured = True
            else:
                Hn = Hn_cached
            h = float(n @ Hn)
            if h <= 1e-12:
                h = max(abs(h), 1e-3)
            pz = -(grad_red + float(Hn @ py)) / h
            step = py + pz * n
            if resid < CONSTRAINT_TOL and abs(grad_red) < OPTIMALITY_TOL and np.abs(step).max() < STEP_TOL:
                return y * prob.xs, it, resid, (n, Hn_cached, 0 if measured else age + 1, ev_lengths)
            t = 1.0
            for _ in range(40):
                ev_new = prob.eval(y + t * step)
                if ev_new is not None and (
                    np.abs(ev_new[0]).max() <= max(2.0 * resid, 1e-8) or t < 1e-3
                ):
                    break
                t *= 0.5
            else:
                raise ConvergenceError("line search failed", resid, it, alpha)
            y = y + t * step
            ev = ev_new
            ev_lengths = (prob.lengths, prob.chords)
    except np.linalg.LinAlgError:
        raise ConvergenceError("singular constraint Jacobian", resid, it, alpha) from None
    raise ConvergenceError("subsegment solve did not converge", resid, max_iter, alpha)


def build_solution(x, alpha, delta, geom, iters, resid, curvature=None, resolution=None,
                    predecessor=None) -> SubsegmentSolution:
    """The :class:`SubsegmentSolution` of a solved x = (F_1..F_p, m_1..m_p) at (alpha, delta) (also for the
    segment solver of :mod:`cbr.model.segment`); lengths and chords from ``curvature``'s cache if it has them."""
    if curvature is not None and len(curvature) == 4:
        lengths, chords = curvature[3]
        curvature = curvature[:3]
    else:
        _, _, _, lengths, chords = reduced_constraints(x, alpha, delta, geom, deriv=False)
    return SubsegmentSolution(
        alpha_rad=float(alpha),
        delta_rad=float(delta),
        force_signed_n=np.array(x[:4], dtype=float),
        m_nm=np.array(x[4:], dtype=float),
        length_m=np.asarray(lengths, float),
        chord_m=np.asarray(chords, float),
        geometry=geom,
        iterations=iters,
        residual=resid,
        curvature=curvature,
        resolution=resolution,
        predecessor=predecessor,
    )


def solve_subsegment(
    alpha_rad: float,
    delta_rad: float = math.radians(15.0),
    geometry: SubsegmentGeometry | None = None,
    resolution: Resolution | None = None,
    warm_start: SubsegmentSolution | np.ndarray | None = None,
) -> SubsegmentSolution:
    """Solve the distal (or any unloaded) subsegment bent to ``alpha_rad`` in plane ``delta_rad``.

    ``resolution`` defaults to actuation mode 1.  ``warm_start`` is a previous
    solution (or its :meth:`SubsegmentSolution.as_vector`) at a nearby angle;
    without it the solve starts from the circular model, walking up in alpha
    from a small angle when ``alpha_rad`` is large, so that it follows the
    branch connected to the straight configuration.

    Raises :class:`~cbr.errors.FoldError` past the end of that branch and
    :class:`~cbr.errors.ConvergenceError` when a solve fails otherwise.
    """
    alpha = check_alpha(alpha_rad)
    delta = check_finite("delta_rad", delta_rad)
    geom = geometry or SubsegmentGeometry()
    res = resolution or mode1()
    if warm_start is not None:
        x0 = warm_start.as_vector() if isinstance(warm_start, SubsegmentSolution) else np.asarray(warm_start, float)
        if x0.shape != (8,) or not np.all(np.isfinite(x0)):
            raise ParameterError("warm_start", warm_start, "a SubsegmentSolution or 8 finite numbers")
        guess = x0
        curv0 = None
        pred = None
        if isinstance(warm_start, SubsegmentSolution):
            curv0 = warm_start.curvature
            same = (warm_start.delta_rad == delta and warm_start.geometry == geom
                    and warm_start.resolution == res)
            history = warm_start.predecessor if same and warm_start.predecessor else ()
            # sweep history: up to the two previous (alpha, x), newest first
            pred = ((warm_start.alpha_rad, x0),) + tuple(history[:1])
            guess = _extrapolate(alpha, ((warm_start.alpha_rad, x0),) + tuple(history[:2]), x0)
        try:
            x, it, r, curv = _newton_kkt(guess, alpha, delta, geom, res, curvature=curv0)
        except ConvergenceError:
            try:
                x, it, r, curv = _newton_kkt(x0, alpha, delta, geom, res, curvature=curv0)
            except ConvergenceError:
                x = None
        if x is not None:
            if _on_branch(x, res):
                return build_solution(x, alpha, delta, geom, it, r, curv, res, pred)
            a_ws = warm_start.alpha_rad if isinstance(warm_start, SubsegmentSolution) else None
            if a_ws is not None and a_ws < alpha:
                a_fold = _locate_fold(x0, a_ws, alpha, delta, geom, res, curv0)
                raise FoldError(a_fold, alpha, r, it)
    if alpha <= CONTINUATION_ABOVE_RAD:
        x, it, r, curv = _cold(alpha, delta, geom, res)
        if _on_branch(x, res):
            return build_solution(x, alpha, delta, geom, it, r, curv, res)
    return _continuation(alpha, delta, geom, res)


def objective_is_smooth(res: Resolution) -> bool:
    """Eq. (23) is smooth in the signed forces unless a weighted backbone has f_user != 0.

    (|F| - f_user)^2 has a kink at F = 0 when f_user != 0 (mode 2): where a
    backbone force changes sign the minimiser jumps to another local minimum.
    """
    weighted = np.any(res.W != 0.0, axis=0)
    return bool(np.all(res.f_user[weighted] == 0.0))


@functools.lru_cache(maxsize=64)
def _force_free_weights(res: Resolution) -> np.ndarray | None:
    """For a resolution that asks one combination w.F of the forces to vanish
    (f_user = 0 and rank(W) = 1, e.g. mode 1: the primary force-free), return w."""
    if np.any(res.f_user != 0.0):
        return None
    vals, vecs = np.linalg.eigh(res.W)
    if np.sum(vals > 1e-12 * vals.max()) != 1:
        return None
    return vecs[:, -1] * math.sqrt(vals[-1])


#: On a force-free branch the vanishing force combination stays below this (N).
FORCE_FREE_TOL = 1e-8


def _on_branch(x, res: Resolution) -> bool:
    """False when a force-free resolution's optimum no longer has the force free.

    Past the fold of the branch where w.F = 0 (mode 1: 77.58 deg for Table 1)
    the minimiser of (w.F)^2 moves to a point with w.F != 0 on another part of
    the equilibrium family; that is another branch, and is refused.
    """
    w = _force_free_weights(res)
    return w is None or abs(float(w @ x[:4])) / max(float(np.linalg.norm(w)), 1e-300) < FORCE_FREE_TOL


def _locate_fold(x_good, a_good, a_bad, delta, geom, res, curv):
    """Bisection in alpha between a solved angle and a failed one; returns the last good angle."""
    for _ in range(40):
        if abs(a_bad - a_good) < 1e-6:
            break
        a_mid = 0.5 * (a_good + a_bad)
        try:
            x, _, _, c2 = _newton_kkt(x_good, a_mid, delta, geom, res, max_iter=25, curvature=curv)
            ok = _on_branch(x, res)
        except ConvergenceError:
            ok = False
        if ok:
            x_good, a_good, curv = x, a_mid, c2
        else:
            a_bad = a_mid
    return a_good


def _extrapolate(alpha, points, fallback):
    """Polynomial predictor through up to three previous (alpha, x), newest first.

    Used only for steps in the direction of the sweep and no longer than twice
    the last step; otherwise the newest solution itself.
    """
    if len(points) < 2:
        return fallback
    a0 = points[0][0]
    da_last = a0 - points[1][0]
    da = alpha - a0
    if da_last == 0.0 or not (0.0 < da / da_last <= 2.0):
        return fallback
    if len(points) == 3:  # quadratic (Lagrange) through the three
        (a0, x0), (a1, x1), (a2, x2) = points
        if a1 != a2 and a0 != a2:
            l0 = (alpha - a1) * (alpha - a2) / ((a0 - a1) * (a0 - a2))
            l1 = (alpha - a0) * (alpha - a2) / ((a1 - a0) * (a1 - a2))
            l2 = (alpha - a0) * (alpha - a1) / ((a2 - a0) * (a2 - a1))
            return l0 * x0 + l1 * x1 + l2 * x2
    (a0, x0), (a1, x1) = points[:2]
    return x0 + (x0 - x1) * (da / da_last)  # secant


def _continuation(alpha, delta, geom, res) -> SubsegmentSolution:
    smooth = objective_is_smooth(res)
    a_cur = min(CONTINUATION_ABOVE_RAD, 0.25 * alpha)
    x, it_total, r, curv = _cold(a_cur, delta, geom, res)
    step = _CONTINUATION_STEP_RAD
    x_prev, a_prev = None, None
    while a_cur < alpha:
        a_next = min(alpha, a_cur + step)
        # secant predictor along alpha
        if x_prev is not None:
            guess = x + (x - x_prev) * (a_next - a_cur) / (a_cur - a_prev)
        else:
            guess = x
        try:
            x_new, it, r, curv = _newton_kkt(guess, a_next, delta, geom, res, max_iter=25)
            # a correction much larger than the predicted change means another branch
            predicted = max(float(np.abs(guess - x).max()), 1e-3 * float(np.abs(x).max()))
            jump = float(np.abs(x_new - guess).max()) / predicted
            if smooth and jump > 0.5 and step > 2 * _MIN_STEP_RAD:
                raise ConvergenceError("branch jump", r, it, a_next)
            if not _on_branch(x_new, res):
                raise ConvergenceError("left the force-free branch", r, it, a_next)
        except ConvergenceError as exc:
            step *= 0.5
            if step < _MIN_STEP_RAD:
                raise FoldError(a_cur, alpha, getattr(exc, "residual", float("nan")), it_total) from None
            continue
        it_total += it
        x_prev, a_prev = x, a_cur
        x, a_cur = x_new, a_next
        step = min(step * 1.5, _CONTINUATION_STEP_RAD)
    return build_solution(x, alpha, delta, geom, it_total, r, curv, res)
