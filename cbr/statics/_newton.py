"""The loaded solves' iteration: Newton or null-space SQP, the load homotopy, the result.

:func:`solve` solves a :class:`cbr.statics._problem.Problem` (or a problem with its
interface, as the n-subsegment one of :mod:`cbr.statics.segment_loads`) from a nearby
point: Newton when it is square, a null-space SQP for Eq. (23) with redundancies,
optionally with a shot (alpha moved until a last row meets its target).
:func:`homotopy` and :func:`continuation` follow a family of problems from a known
solution in growing fractions, refusing angle jumps (another branch).  :func:`build`
turns a solved problem into a :class:`cbr.statics.loads.LoadedSubsegment`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack as _lapack
from scipy.linalg import solve_triangular as _solve_tri

from cbr.errors import ConvergenceError
from cbr.statics._equilibrium import LoadedSubsegment, LoadLimitError, PlanarWrench, check_buckling
from cbr.statics._folds import on_base_fold, retry_on_folds
from cbr.statics._problem import Problem
from cbr.statics._rows import C_A, C_D, backbone_chords, evaluate

__all__ = [
    "solve",
    "build",
    "homotopy",
    "continuation",
    "wrap_angle_rad",
    "angle_step_rad",
    "LOADED_TOL",
    "ROUNDING_TOL",
    "KINK_TOL",
    "KINK_MOMENT_FRACTION",
    "OPTIMALITY_TOL",
    "LU_SPLIT_FROM",
    "CHORD_BELOW",
    "MAX_ANGLE_STEP_RAD",
]

#: Convergence tolerance on the scaled residual (max norm) of every loaded solve.
LOADED_TOL = 1e-12
#: A solve whose residual stops decreasing below this (ill-conditioned Jacobian) is converged.
ROUNDING_TOL = 1e-10
#: A solve that stalls with a backbone's end-disk moment ~0, or its base curvature ~0, is converged once
#: its scaled residual is below this (1e-6 of the row scales: 30 nm in a 30 mm length, 1e-6 of EI / L^2
#: in a force).  With |m| below ~1e-7 of the other moments the turning angle of the Table 2 integrals
#: meets alpha, and rows and partials lose their digits to cancellation (NaN from ~1e-8); with the base
#: curvature ~0 the solution sits on a fold, where the rows go as the square root of the distance to
#: it.  Newton stalls at 1e-8..1e-6 there though the shape is smooth (both tested against the ODE).
KINK_TOL = 1e-6
#: "~0": below this fraction of the subsegment's largest end-disk moment.
KINK_MOMENT_FRACTION = 1e-4
#: Tolerance on the reduced gradient of Eq. (23) relative to its full gradient (restoration).
OPTIMALITY_TOL = 1e-11
_MAX_ITER = 50
#: A solve whose residual has not dropped tenfold in this many iterations has failed.
_STALL_ITER = 10
_FD_STEP = 1e-7
_MIN_LOAD_STEP = 1.0 / 1024.0

#: From this many unknowns on, the SQP splits its Jacobian by an LU factorisation instead of a complete QR
#: (the n-subsegment problems: 131 unknowns at n = 10, where one QR costs ~1 ms and the LU ~0.2 ms).
LU_SPLIT_FROM = 40


class _Split:
    """The SQP's split of the scaled Jacobian Js (rows, cols), rows < cols: an orthonormal null-space basis
    ``Z`` (cols, cols - rows), the minimum-norm step ``p`` with Js p = -c, and multipliers ``lam`` with
    Js^T lam = g on the row space (least squares by QR; by LU the square part, equal at a KKT point).

    Small problems use the complete QR of Js^T (Table 5's path); large ones partial-pivoting
    LU of Js^T, P Js^T = L U: the null space is P^T [-L1^-T l2^T; I] (orthonormalised), a particular step
    P^T [L1^-T U^-T (-c); 0] less its null-space part."""

    def __init__(self, Js: np.ndarray):
        nrow, ncol = Js.shape
        self.nrow = nrow
        self.lu = ncol >= LU_SPLIT_FROM
        if not self.lu:
            Q, R = np.linalg.qr(Js.T, mode="complete")
            self.Y, self.Z, self.R1 = Q[:, :nrow], Q[:, nrow:], R[:nrow]
            return
        lu, piv, info = _lapack.dgetrf(Js.T)
        if info > 0:
            raise np.linalg.LinAlgError("singular Jacobian")
        perm = np.arange(ncol)
        for i, j in enumerate(piv):  # LAPACK's row interchanges, in order
            perm[i], perm[j] = perm[j], perm[i]
        self.perm = perm
        self.L1 = np.tril(lu[:nrow], -1) + np.eye(nrow)
        self.l2 = lu[nrow:]  # (d, nrow)
        self.U = np.triu(lu[:nrow])
        Zp = np.vstack([-_solve_tri(self.L1, self.l2.T, trans="T", lower=True, unit_diagonal=True),
                        np.eye(ncol - nrow)])
        Z = np.empty_like(Zp)
        Z[perm] = Zp
        self.Z = np.linalg.qr(Z)[0]

    def step(self, c: np.ndarray) -> np.ndarray:
        """The minimum-norm p with Js p = -c."""
        if not self.lu:
            return -self.Y @ np.linalg.solve(self.R1.T, c)
        v = _solve_tri(self.U, -c, trans="T")
        y = np.zeros(len(self.perm))
        y[:self.nrow] = _solve_tri(self.L1, v, trans="T", lower=True, unit_diagonal=True)
        p = np.empty_like(y)
        p[self.perm] = y
        return p - self.Z @ (self.Z.T @ p)

    def multipliers(self, g: np.ndarray) -> np.ndarray:
        if not self.lu:
            return np.linalg.solve(self.R1, self.Y.T @ g)
        gp = g[self.perm][:self.nrow]
        return _solve_tri(self.U, _solve_tri(self.L1, gp, lower=True, unit_diagonal=True))


#: The constraint curvature of the SQP is measured by differences every this many iterations.
_CURVATURE_EVERY = 3
#: Below this scaled residual the iterations reuse the last Jacobian (chord Newton):
#: each then costs an evaluation without partials, about a third of one with them.
CHORD_BELOW = 1e-5


class _Shot:
    """The border of a shooting problem (``Problem.shoot``) for the null-space SQP.

    Unknowns (u, a), rows c(u, a) = 0 and t(u, a) = 0, with u optimal for Eq. (23) at fixed a:
    Z^T grad f = 0, Z the null space of dc/du.  One Newton step on this square system
    is the SQP step at fixed a, du0 = p0 + Z h0, plus a times the change of that step with a,
    dua = pa + Z ha (dc/du pa = -dc/da; ha from the reduced Hessian and the mixed curvature
    Ha = -(d/da dc/du)^T lam, one difference of the analytic Jacobian along a); the t row then
    decides da.  Its fixed point is the paper's shooting on alpha (T_py) with an Eq. (23)
    solve at every trial alpha, converged at the cost of one solve."""

    def __init__(self, prob: Problem):
        self.prob = prob
        self.Ha = None

    def border(self, c, Js):
        """(inner residual, inner Jacobian); keeps the shot row, column and corner."""
        self.ct, self.gt, self.tat, self.Ja = float(c[-1]), Js[-1, :-1], float(Js[-1, -1]), Js[:-1, -1]
        return c[:-1], Js[:-1, :-1]

    def measure(self, u, J_in, lam) -> None:
        du = np.zeros_like(u)
        du[self.prob.ci[-1]] = _FD_STEP * self.prob.cs[-1]
        _, Js_eps = self.prob.residual(u + du)
        if Js_eps is not None:
            self.Ha = -(Js_eps[:-1, :-1] - J_in).T @ lam / _FD_STEP
        elif self.Ha is None:
            self.Ha = np.zeros(J_in.shape[1])

    def step(self, split: "_Split", step0, V, w, HZ) -> np.ndarray:
        pa = split.step(self.Ja)
        Z = split.Z
        ha = -V @ ((V.T @ (HZ.T @ pa + Z.T @ self.Ha)) / w)
        dua = pa + Z @ ha
        da = -(self.ct + self.gt @ step0) / (self.gt @ dua + self.tat)
        return np.concatenate([step0 + da * dua, [da]])


def solve(prob: Problem, u0, max_iter: int = _MAX_ITER):
    """Solve prob from u0; returns (u, iterations, residual, multipliers or None). Raises ConvergenceError.

    Square problems: Newton.  With d = unknowns - rows > 0 redundancies: a
    null-space SQP for min Eq. (23) (Newton on the rows plus a Newton step in the
    d-dimensional null space, the constraint curvature lambda^T c'' Z measured by
    d directional differences of the analytic Jacobian).  Near the solution the
    last Jacobian and curvature are reused (chord iterations).
    """
    u = np.array(u0, float)
    ci, cs = prob.ci, prob.cs
    shot = _Shot(prob) if prob.shoot else None
    c, Js = prob.residual(u)
    if c is None:
        raise ConvergenceError("initial point outside the domain of real backbones", float("nan"), 0, float(u[12]))
    nrow, ncol = Js.shape
    d = ncol - nrow
    resid = float(np.abs(c).max())
    resid_prev = np.inf
    lam = None
    fresh = True  # Js (and the curvature) belong to the current point
    history = [resid]
    HZ_old = Z_old = None
    for it in range(1, max_iter + 1):
        if d > 0 and not fresh and resid < LOADED_TOL:
            # optimality is judged in the null space of the current Jacobian, not a reused one
            c, Js = prob.residual(u)
            fresh = True
        try:
            if d == 0:
                step = np.linalg.solve(Js, -c)
                opt = 0.0
            else:
                c_in, J_in = (c, Js) if shot is None else shot.border(c, Js)
                if fresh:
                    split = _Split(J_in)
                    Z = split.Z
                p = split.step(c_in)
                _, gyv, Hg = prob.objective(u)
                if shot is not None:  # the shot column does not enter Eq. (23)
                    gyv, Hg = gyv[:-1], Hg[:-1, :-1]
                lam = split.multipliers(gyv)
                if fresh and HZ_old is not None and (it % _CURVATURE_EVERY != 1 or resid < LOADED_TOL):
                    # reuse the measured curvature, carried into the new null basis
                    HZ = HZ_old @ (Z_old.T @ Z)
                    Hr = Z.T @ HZ
                    Hr = 0.5 * (Hr + Hr.T)
                    w, V = np.linalg.eigh(Hr)
                    w = np.maximum(np.abs(w), 1e-8)
                    HZ_old, Z_old = HZ, Z
                elif fresh:
                    HZ = Hg @ Z
                    for col in range(d):
                        du = np.zeros_like(u)
                        du[ci[:len(Z)]] = _FD_STEP * Z[:, col] * cs[:len(Z)]
                        _, Js_eps = prob.residual(u + du)
                        if Js_eps is None:
                            _, Js_eps = prob.residual(u - du)
                            sgn = -1.0
                        else:
                            sgn = 1.0
                        if Js_eps is not None:
                            J_eps = Js_eps if shot is None else Js_eps[:-1, :-1]
                            HZ[:, col] -= sgn * (J_eps - J_in).T @ lam / _FD_STEP
                    if shot is not None:
                        shot.measure(u, J_in, lam)
                    Hr = Z.T @ HZ
                    Hr = 0.5 * (Hr + Hr.T)
                    w, V = np.linalg.eigh(Hr)
                    w = np.maximum(np.abs(w), 1e-8)
                    HZ_old, Z_old = HZ, Z
                rg = Z.T @ gyv
                opt = float(np.abs(rg).max()) / max(1.0, float(np.abs(gyv).max()))
                h = -V @ ((V.T @ (rg + HZ.T @ p)) / w)
                step = p + Z @ h
                if shot is not None:
                    step = shot.step(split, step, V, w, HZ)
        except np.linalg.LinAlgError:
            raise ConvergenceError("singular Jacobian of the loaded problem", resid, it, float(u[12])) from None
        if opt < OPTIMALITY_TOL and (
            resid < LOADED_TOL
            or (resid < ROUNDING_TOL and it > 3 and resid >= 0.5 * resid_prev)  # stalled at rounding level
        ):
            return u, it, resid, lam
        chord = resid < CHORD_BELOW and resid < 0.2 * resid_prev
        resid_prev = resid
        t = 1.0
        turn_now = prob.turn_base
        bc_now = prob.base_curvature
        for _ in range(30):
            u_new = u.copy()
            u_new[ci] += t * step * cs
            prob.base_curvature = bc_now
            prob.turn_base = prob.predict_turn_base(u_new - u) if bc_now is not None else turn_now
            if chord:
                c_new, _ = prob.residual(u_new, jacobian=False)
                if c_new is not None and float(np.abs(c_new).max()) < 0.2 * resid:
                    Js_new = Js
                    prob.base_curvature = bc_now
                    break
                chord = False
            c_new, Js_new = prob.residual(u_new)
            if c_new is None:  # out of the domain by a fold? the step bent back onto it
                u_new, c_new, Js_new = retry_on_folds(prob, u, u_new, bc_now)
            if c_new is not None and (float(np.abs(c_new).max()) <= max(2.0 * resid, 1e-8) or t < 1e-3):
                break
            t *= 0.5
        else:
            raise ConvergenceError("line search failed in the loaded problem", resid, it, float(u[12]))
        fresh = not chord
        u, c, Js = u_new, c_new, Js_new
        resid = float(np.abs(c).max())
        history.append(resid)
        if it > _STALL_ITER and resid > ROUNDING_TOL and resid > 0.1 * history[-_STALL_ITER - 1]:
            if resid < KINK_TOL and opt < OPTIMALITY_TOL and (
                    _tip_moment_vanishes(u) or on_base_fold(prob.base_curvature)):
                return u, it, resid, lam
            raise ConvergenceError("loaded subsegment solve stalled", resid, it, float(u[12]))
    raise ConvergenceError("loaded subsegment solve did not converge", resid, max_iter, float(u[12]))


def _tip_moment_vanishes(u) -> bool:
    """Whether a backbone's end-disk moment is ~0 (below KINK_MOMENT_FRACTION of the largest) in u: the
    unknowns of one subsegment (14,) or of a segment's n blocks of 13 plus delta (13 n + 1,).  See KINK_TOL."""
    u = np.asarray(u, float)
    m = u[8:12] if u.size == 14 else u[:-1].reshape(-1, 13)[:, 8:12]
    m = np.abs(m).reshape(-1, 4)
    return bool(np.any(m < KINK_MOMENT_FRACTION * np.maximum(m.max(axis=1, keepdims=True), 1e-300)))


def build(prob: Problem, u, it, resid, lam=None) -> LoadedSubsegment:
    """The equilibrium a solve of ``prob`` ended at (``u`` after ``it`` iterations, residual ``resid``,
    multipliers ``lam``); BucklingError when a backbone is compressed past its limit."""
    last = getattr(prob, "last", None)
    if last is not None and last[1] == prob.turn_base and np.array_equal(last[0], u):
        rows = last[2]  # the solver's last evaluation was at the solution
    else:
        rows, _ = evaluate(u, prob.geom, prob.turn_base, prob.wrench, jacobian=False)
    alpha, delta = float(u[12]), float(u[13])
    chords = backbone_chords(u, rows, prob.geom)
    lengths = np.concatenate([rows[11:14], [rows[10] + prob.geom.length_m]])
    sol = LoadedSubsegment(
        alpha_rad=alpha, delta_rad=delta,
        force_sps_n=np.stack([u[0:4], u[4:8]], axis=1).copy(), m_nm=u[8:12].copy(),
        length_m=lengths, chord_sps_m=chords, wrench=prob.wrench, geometry=prob.geom,
        turn_base=tuple(bool(v) for v in prob.turn_base), iterations=it, residual=resid,
        q_delta_nm=float(rows[3]), multiplier=lam)
    check_buckling(sol)
    return sol


#: A continuation step may change any bending or plane angle by at most this (rad);
#: a larger change is a jump to another branch (snap-through) and the step is refused.
MAX_ANGLE_STEP_RAD = math.radians(3.0)


def wrap_angle_rad(a):
    """An angle (float or array, rad) in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def angle_step_rad(u_new, u_old, cols=(C_A, C_D)) -> float:
    """The largest change of the angles ``cols`` between two unknown vectors, each taken modulo 2 pi
    (a bending plane may come back wrapped: delta and delta - 2 pi are one plane)."""
    d = np.asarray(u_new, float)[list(cols)] - np.asarray(u_old, float)[list(cols)]
    return float(np.abs(wrap_angle_rad(d)).max())


def homotopy(make_problem, u0, fail):
    """Solve make_problem(s) for s = 1 from u0 (the solution at s = 0): s = 1 at once, else in
    growing fractions, refusing steps whose angles jump.  ``fail(s_done, exc)`` builds the error
    raised when the steps become too small.  Returns (prob, u, iterations, residual, multipliers)."""
    s_done, u, it_total = 0.0, np.array(u0, float), 0
    step = 1.0
    turn = None
    while True:
        s_next = min(1.0, s_done + step)
        prob = make_problem(s_next)
        if turn is not None:
            prob.turn_base = turn  # carried along: a turning point may have passed a base
        try:
            u_new, it, resid, lam = solve(prob, u)
            jump = angle_step_rad(u_new, u, getattr(prob, "angle_cols", (C_A, C_D)))
            if jump > MAX_ANGLE_STEP_RAD:
                raise ConvergenceError(f"angle jump of {jump:.3g} rad (another branch)", resid, it, float(u_new[12]))
        except ConvergenceError as exc:
            step *= 0.5
            if step < _MIN_LOAD_STEP:
                raise fail(s_done, exc) from None
            continue
        it_total += it
        s_done, u, turn = s_next, u_new, prob.turn_base
        if s_done >= 1.0:
            return prob, u, it_total, resid, lam
        step = min(2.0 * step, 1.0 - s_done)


def continuation(make_problem, u0, wrench: PlanarWrench):
    """:func:`homotopy` in the load fraction; LoadLimitError when it stalls."""
    def fail(s_done, exc):
        return LoadLimitError(wrench.force_n, wrench.moment_nm, s_done, getattr(exc, "residual", float("nan")),
                              getattr(exc, "iterations", 0), exc.alpha_rad)
    if wrench.is_zero:
        prob = make_problem(1.0)
        return (prob,) + solve(prob, u0)
    return homotopy(make_problem, u0, fail)
