"""External tip wrench on a segment of n subsegments (paper Sec. 5, Eqs. 40-42).

Subsegments are numbered as in the paper, t = 1 distal ... n proximal.  The
unknowns are, per subsegment, the Cartesian tip forces g_j^(t) and moments
m_j^(t) in its own frame SPS^(t) and its bending angle alpha^(t) (13 each),
and the common bending-plane angle delta: U has 13 n + 1 entries, block t at
13 (t - 1), delta last.

Rows, all with analytic partials:

* per subsegment (in SPS^(t)): Eq. (12) compatibility (6) and primary length (1),
  from :func:`cbr.statics._rows.evaluate`;
* per subsegment, equilibrium of the free body distal of the disk at its tip
  (the paper's Eq. 2 rewritten for the free body): force x, y and moment z
  about G_p^(t) of its backbones' tip loads balance the external wrench, the
  force carried into SPS^(t) with the current alphas and its moment arm
  G_p^(t) G_p^(1) built from the distal subsegments' primary chords;
* per spacer disk (t >= 2): the secondaries slide, so their force along the
  disk's normal is continuous: g_i^(t) . (cos alpha^(t), -sin alpha^(t)) = g_x,i^(t-1);
* one out-of-plane condition: sum_t Q_delta^(t) = 0 (virtual work of a
  rotation of the bending plane at fixed lengths; the length shifts between
  subsegments do no work because of the sliding condition);
* the target: Eq. (42) total secondary lengths (deflection), Eq. (40) total
  bend (orientation restoration) or Eq. (41) tip position (position restoration).

The paper shoots on alpha^(1) and solves the subsegments one after the other;
here the same equations are solved together by one Newton / null-space SQP
(:func:`cbr.statics._newton.solve`), warm-started from the unloaded segment, which
carries the wrench into every subsegment frame consistently at each iterate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import ConvergenceError, ParameterError
from cbr.model.params import Resolution, mode2
from cbr.model.segment import BackboneTotals, SegmentGeometry, SegmentSolution, rotation_bds_from_sps
from cbr.statics._equilibrium import PlanarWrench, check_lengths
from cbr.statics._newton import build, continuation, homotopy, solve
from cbr.statics._problem import Problem
from cbr.statics._rows import base_curvature_batch, evaluate_batch, scales, u_from_unloaded
from cbr.statics.loads import SAME_LENGTH_M

__all__ = ["LoadedSegment", "deflect_segment", "deflect_segment_delta_held", "restore_segment", "potential_energy_j",
           "unloaded_tip_base_m", "SEGMENT_TARGETS", "WRENCH_FRAMES"]

SEGMENT_TARGETS = ("orientation", "position-exact")
#: "base": the proximal SPS^(n), fixed in the BDS; "subsegment": SPS^(1) of the distal subsegment.
WRENCH_FRAMES = ("base", "subsegment")


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _drz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[-s, -c], [c, -s]])


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


@dataclass(frozen=True)
class LoadedSegment(BackboneTotals):
    """Equilibrium of a loaded segment.  ``subsegments[t-1]`` is subsegment t (SPS^(t) quantities)."""

    geometry: SegmentGeometry
    subsegments: tuple  #: LoadedSubsegment per subsegment, distal first
    wrench: PlanarWrench
    wrench_frame: str
    iterations: int
    residual: float

    @property
    def tip_position_base_m(self) -> np.ndarray:
        """G_p^(1) in the proximal SPS^(n) (x along z_b, y along -x_1), (2,)."""
        return _tip(self.subsegments)

    @property
    def tip_position_m(self) -> np.ndarray:
        """G_p^(1) in BDS (3,)."""
        p = self.tip_position_base_m
        return rotation_bds_from_sps(self.delta_rad) @ np.array([p[0], p[1], 0.0])


def potential_energy_j(sol: "LoadedSegment") -> float:
    """Elastic energy of every backbone minus the work of the dead wrench (force at G_p^(1),
    moment turning with the end disk by -sum alpha), J."""
    U = sum(s.elastic_energy_j for s in sol.subsegments)
    f = np.array(sol.wrench.force_n)
    if sol.wrench_frame == "subsegment":
        f = _rz(-float(sol.alpha_rad[1:].sum())) @ f
    return float(U - f @ sol.tip_position_base_m + sol.wrench.moment_nm * sol.alpha_rad.sum())


def deflect_segment_delta_held(lengths_m, delta_rad: float, wrench: PlanarWrench, start: "LoadedSegment"):
    """Eq. (42) with delta held and the Q_delta row dropped; returns (LoadedSegment, sum Q_delta).

    For the energy check of the out-of-plane condition."""
    geom = start.geometry
    U0, turn = _u_loaded(start)
    L = check_lengths(lengths_m)
    prob = _SegmentProblem(geom, turn, wrench, start.wrench_frame, "lengths", L, False, None, float(delta_rad),
                           drop_q_delta=True)
    U, it, resid, _ = solve(prob, U0)
    prob.residual(U, jacobian=False)
    return _result(prob, U, it, resid), prob.q_delta


def _tip(subs) -> np.ndarray:
    n = len(subs)
    A = 0.0
    p = np.zeros(2)
    for t in range(n, 0, -1):
        s = subs[t - 1]
        p = p + _rz(-A) @ s.chord_sps_m[3]
        A += s.alpha_rad
    return p


class _SegmentProblem:
    """The rows above for given active row groups; the interface of :class:`cbr.statics._problem.Problem`."""

    shoot = False  #: no shooting row (the paper's position variant is for one subsegment)

    def __init__(self, geom: SegmentGeometry, turn_base, wrench: PlanarWrench, frame: str, target: str,
                 target_value, free_delta: bool, resolution: Resolution | None = None, delta_fixed=None,
                 drop_q_delta: bool = False):
        self.geom, self.n = geom, geom.n
        self.sub_geom = [geom.subsegment(t) for t in range(1, geom.n + 1)]
        self._sub_lengths = np.array([g.length_m for g in self.sub_geom])
        self.turn_base = tuple(tuple(bool(v) for v in tb) for tb in turn_base)
        self.wrench, self.frame, self.target = wrench, frame, target
        self.target_value = np.atleast_1d(np.asarray(target_value, float))
        self.resolution = resolution
        self.free_delta = free_delta
        self.delta_fixed = delta_fixed
        self.drop_q_delta = drop_q_delta
        n = self.n
        N = 13 * n + 1
        self.ci = np.arange(N) if free_delta else np.arange(N - 1)
        rs_loc, cs_loc = scales(self.sub_geom[0])
        self.cs = np.concatenate([np.tile(cs_loc[:13], n), [1.0]])[self.ci]
        self.angle_cols = tuple(13 * t + 12 for t in range(n)) + ((N - 1,) if free_delta else ())
        sF, sM, Lsub = rs_loc[0], rs_loc[2], self.sub_geom[0].length_m
        rs = []
        for t in range(n):
            rs += [sF, sF, sM] + [Lsub] * 7
        rs += [sF] * (3 * (n - 1)) + ([] if drop_q_delta else [sM])
        Ltot = geom.length_m
        rs += {"lengths": [Ltot] * 3, "orientation": [1.0], "position-exact": [Ltot, Ltot]}[target]
        self.rs = np.array(rs)
        self.base_curvature = None

    # -- full evaluation -------------------------------------------------------
    def evaluate(self, U, jacobian=True):
        n = self.n
        N = 13 * n + 1
        delta = float(U[-1])
        zero = PlanarWrench()
        blocks = np.empty((n, 14))
        blocks[:, :13] = np.reshape(U[:13 * n], (n, 13))
        blocks[:, 13] = delta
        # every subsegment's rows in one batch (the same tubes and pitch radius; their own lengths)
        R_all, J_all = evaluate_batch(blocks, self._sub_lengths, self.sub_geom[0], self.turn_base, zero, jacobian)
        self._batch = (blocks, R_all, J_all)  # for residual()'s base curvatures
        loc_rows = list(R_all)
        loc_J = list(J_all) if jacobian else [None] * n
        alphas = np.array([U[13 * t + 12] for t in range(n)])
        A = np.array([alphas[t + 1:].sum() for t in range(n)])  # SPS^(t) = Rz(-A_t) SPS^(n)
        # external force in base coordinates and its partials in the alphas
        f_in = np.array(self.wrench.force_n)
        if self.frame == "subsegment":
            fb = _rz(-A[0]) @ f_in
            dfb = np.zeros((2, n))
            for k in range(1, n):
                dfb[:, k] = -_drz(-A[0]) @ f_in
        else:
            fb = f_in
            dfb = np.zeros((2, n))
        me = self.wrench.moment_nm
        rows = []
        Jr = [] if jacobian else None

        def col(t, j):
            return 13 * t + j

        # chord of each primary in base coordinates
        Cb = [_rz(-A[t]) @ loc_rows[t][14:16] for t in range(n)]
        alpha_cols = 13 * np.arange(n) + 12
        lever_d = np.zeros(N)  # partials of the lever-arm moment of cut t, accumulated over s < t
        lever = 0.0  # lever-arm moment of cut t: sum over s < t of cross(Cb[s], fb)
        dfb_any = bool(np.any(dfb))
        for t in range(n):
            r = loc_rows[t]
            fet = _rz(A[t]) @ fb
            rows += [r[0] + fet[0], r[1] + fet[1], r[2] + me + lever]
            rows += list(r[4:11])
            if jacobian:
                J = loc_J[t]
                blk = np.zeros((10, N))
                blk[:, 13 * t:13 * t + 13] = J[[0, 1, 2, 4, 5, 6, 7, 8, 9, 10], :13]
                blk[:, N - 1] = J[[0, 1, 2, 4, 5, 6, 7, 8, 9, 10], 13]
                # external force in SPS^(t): d/d alpha_k via A_t (k > t) and via fb
                if dfb_any:
                    d = _rz(A[t]) @ dfb  # (2, n)
                    blk[0, alpha_cols] += d[0]
                    blk[1, alpha_cols] += d[1]
                if t + 1 < n:
                    d = _drz(A[t]) @ fb
                    blk[0, alpha_cols[t + 1:]] += d[0]
                    blk[1, alpha_cols[t + 1:]] += d[1]
                # lever arm: sum over s < t of d cross(Cb[s], fb)
                blk[2] += lever_d
                dC = _rz(-A[t]) @ loc_J[t][14:16]  # (2, 14) partials of Cb[t] in block t and delta
                d_row = fb[1] * dC[0] - fb[0] * dC[1]
                lever_d[13 * t:13 * t + 13] += d_row[:13]
                lever_d[N - 1] += d_row[13]
                if t + 1 < n:  # A_t depends on alpha_k, k > t
                    lever_d[alpha_cols[t + 1:]] += _cross(-_drz(-A[t]) @ loc_rows[t][14:16], fb)
                if dfb_any:
                    lever_d[alpha_cols] += Cb[t][0] * dfb[1] - Cb[t][1] * dfb[0]
                Jr.append(blk)
            lever += _cross(Cb[t], fb)
        for t in range(1, n):  # sliding at the disk between t and t-1 (0-based t is the proximal one)
            a = float(U[13 * t + 12])
            ca, sa = math.cos(a), math.sin(a)
            for i in range(3):
                gx, gy = U[13 * t + i], U[13 * t + 4 + i]
                rows.append(gx * ca - gy * sa - U[13 * (t - 1) + i])
                if jacobian:
                    row = np.zeros(N)
                    row[13 * t + i] = ca
                    row[13 * t + 4 + i] = -sa
                    row[13 * t + 12] = -gx * sa - gy * ca
                    row[13 * (t - 1) + i] = -1.0
                    Jr.append(row[None, :])
        self.q_delta = float(sum(loc_rows[t][3] for t in range(n)))
        if not self.drop_q_delta:
            rows.append(self.q_delta)
        if jacobian and not self.drop_q_delta:
            row = np.zeros(N)
            for t in range(n):
                row[13 * t:13 * t + 13] += loc_J[t][3, :13]
                row[N - 1] += loc_J[t][3, 13]
            Jr.append(row[None, :])
        if self.target == "lengths":
            for i in range(3):
                rows.append(sum(loc_rows[t][11 + i] for t in range(n)) - self.target_value[i])
                if jacobian:
                    row = np.zeros(N)
                    for t in range(n):
                        row[13 * t:13 * t + 13] += loc_J[t][11 + i, :13]
                        row[N - 1] += loc_J[t][11 + i, 13]
                    Jr.append(row[None, :])
        elif self.target == "orientation":
            rows.append(alphas.sum() - self.target_value[0])
            if jacobian:
                row = np.zeros(N)
                row[[col(t, 12) for t in range(n)]] = 1.0
                Jr.append(row[None, :])
        else:  # position-exact: G_p^(1) in base coordinates
            p = sum(Cb, np.zeros(2))
            rows += [p[0] - self.target_value[0], p[1] - self.target_value[1]]
            if jacobian:
                blk = np.zeros((2, N))
                for s in range(n):
                    dC = _rz(-A[s]) @ loc_J[s][14:16]
                    blk[:, 13 * s:13 * s + 13] += dC[:, :13]
                    blk[:, N - 1] += dC[:, 13]
                    for k in range(s + 1, n):
                        blk[:, col(k, 12)] += -_drz(-A[s]) @ loc_rows[s][14:16]
                Jr.append(blk)
        rows = np.array(rows)
        J = np.vstack(Jr) if jacobian else None
        return rows, J, loc_rows, loc_J

    # -- the interface used by cbr.statics._newton.solve ----------------------------------
    def full_vector(self, u):
        return u

    def residual(self, U, jacobian=True):
        U = np.asarray(U, float)
        if not self.free_delta:
            U = U.copy()
            U[-1] = self.delta_fixed
        rows, J, loc_rows, loc_J = self.evaluate(U, jacobian)
        self.last = (U.copy(), self.turn_base, loc_rows)
        blocks, R_all, J_all = self._batch
        if jacobian and bool(np.all(np.isfinite(R_all))):
            M0, dM0 = base_curvature_batch(blocks, R_all, J_all, self.sub_geom[0])
            self.base_curvature = list(zip(M0, dM0))
        else:
            self.base_curvature = None
        c = rows / self.rs
        if not np.all(np.isfinite(c)):
            return None, None
        if J is None:
            return c, None
        Js = J[:, self.ci] * self.cs[None, :] / self.rs[:, None]
        if not np.all(np.isfinite(Js)):
            return None, None
        return c, Js

    def predict_turn_base(self, du):
        if self.base_curvature is None:
            return self.turn_base
        out = []
        for t, (M0, dM0) in enumerate(self.base_curvature):
            d = np.concatenate([du[13 * t:13 * t + 13], [du[-1]]])
            pred = M0 + dM0 @ d
            tol = 1e-12 * max(float(np.abs(M0).max()), 1e-300)
            out.append(tuple(bool(pred[j] > 0.0) if abs(pred[j]) > tol else self.turn_base[t][j] for j in range(4)))
        return tuple(out)

    def objective(self, U):
        """Eq. (23) on the distal subsegment's force magnitudes (as the unloaded segment solver)."""
        p1 = Problem(self.sub_geom[0], self.turn_base[0], self.wrench, (0,), tuple(range(12)), np.zeros(1),
                         self.resolution)
        u = np.concatenate([U[:13], [U[-1]]])
        val, g12, H12 = p1.objective(u)
        N = len(self.ci)
        g = np.zeros(N)
        H = np.zeros((N, N))
        g[:12] = g12
        H[:12, :12] = H12
        return val, g, H


def _u_segment(sol: SegmentSolution) -> tuple[np.ndarray, tuple]:
    blocks = [u_from_unloaded(s)[:13] for s in sol.subsegments]
    U = np.concatenate(blocks + [[sol.delta_rad]])
    turn = tuple(tuple(bool(v) for v in s.turning) for s in sol.subsegments)
    return U, turn


def _u_loaded(sol: LoadedSegment) -> tuple[np.ndarray, tuple]:
    blocks = [s.as_vector()[:13] for s in sol.subsegments]
    return np.concatenate(blocks + [[sol.delta_rad]]), tuple(s.turn_base for s in sol.subsegments)


def _result(prob: _SegmentProblem, U, it, resid) -> LoadedSegment:
    U = np.array(U, float)
    if not prob.free_delta:
        U[-1] = prob.delta_fixed
    subs = []
    # each subsegment's share of the wrench is not a separate load; store the external wrench for reference
    for t in range(prob.n):
        sp = Problem(prob.sub_geom[t], prob.turn_base[t], PlanarWrench(), (0,), tuple(range(14)), np.zeros(1))
        u = np.concatenate([U[13 * t:13 * t + 13], [U[-1]]])
        last = getattr(prob, "last", None)
        if last is not None and last[1] == prob.turn_base and np.array_equal(last[0], U):
            sp.last = (u, prob.turn_base[t], last[2][t])
        s = build(sp, u, it, resid)
        subs.append(s)
    return LoadedSegment(prob.geom, tuple(subs), prob.wrench, prob.frame, it, resid)


def _check(frame):
    if frame not in WRENCH_FRAMES:
        raise ParameterError("wrench_frame", frame, " | ".join(WRENCH_FRAMES))


def _solve_with_homotopy(make, U0, wrench):
    if wrench.is_zero:
        prob = make(1.0)
        U, it, resid, _ = solve(prob, U0)
        return prob, U, it, resid
    prob, U, it, resid, _ = continuation(make, U0, wrench)
    return prob, U, it, resid


def deflect_segment(lengths_m, wrench: PlanarWrench, geometry: SegmentGeometry, start: SegmentSolution | LoadedSegment,
                    wrench_frame: str = "base") -> LoadedSegment:
    """Eq. (42): total secondary lengths (3,) held under ``wrench``; every alpha^(t) and delta free.

    ``start``: the unloaded segment (or a loaded one) near the answer.
    """
    _check(wrench_frame)
    L = check_lengths(lengths_m)
    U0, turn = _u_loaded(start) if isinstance(start, LoadedSegment) else _u_segment(start)
    L_start = start.backbone_lengths_m[:3]
    if np.abs(L_start - L).max() > SAME_LENGTH_M:
        def make_l(s):
            return _SegmentProblem(geometry, turn, PlanarWrench(), wrench_frame, "lengths",
                                   L_start + s * (L - L_start), True)

        def fail(s_done, exc):
            return ConvergenceError(f"segment forward kinematics: lengths followed up to {100 * s_done:.3g} %",
                                    getattr(exc, "residual", float("nan")), getattr(exc, "iterations", 0),
                                    exc.alpha_rad)

        if isinstance(start, LoadedSegment) and not start.wrench.is_zero:
            raise ParameterError("start", "loaded", "an unloaded start when the lengths change")
        prob_l, U0 = homotopy(make_l, U0, fail)[:2]
        turn = prob_l.turn_base

    def make(s):
        return _SegmentProblem(geometry, turn, wrench.scaled(s), wrench_frame, "lengths", L, True)

    prob, U, it, resid = _solve_with_homotopy(make, U0, wrench)
    return _result(prob, U, it, resid)


def restore_segment(unloaded: SegmentSolution, wrench: PlanarWrench, target: str = "orientation",
                    resolution: Resolution | None = None, wrench_frame: str = "base") -> LoadedSegment:
    """Eq. (40) (``orientation``: total bend kept, Eq. 23 on the distal loads resolves the
    redundancy) or Eq. (41) (``position-exact``: G_p^(1) kept in the base frame, square);
    delta held at the unloaded value.  The restored lengths are ``backbone_lengths_m``."""
    _check(wrench_frame)
    if target not in SEGMENT_TARGETS:
        raise ParameterError("target", target, " | ".join(SEGMENT_TARGETS) + " (for n >= 2 subsegments)")
    geom = unloaded.geometry
    res = resolution or mode2(geom.subsegment(1))
    U0, turn = _u_segment(unloaded)
    if target == "orientation":
        value = [float(unloaded.alpha_rad.sum())]
    else:
        value = unloaded_tip_base_m(unloaded)

    def make(s):
        return _SegmentProblem(geom, turn, wrench.scaled(s), wrench_frame, target, value, False,
                               res if target == "orientation" else None, unloaded.delta_rad)

    prob, U, it, resid = _solve_with_homotopy(make, U0, wrench)
    return _result(prob, U, it, resid)


@dataclass(frozen=True)
class _ChordView:
    alpha_rad: float
    chord_sps_m: np.ndarray


def _as_loaded_like(sol: SegmentSolution):
    return [_ChordView(s.alpha_rad, np.array([[0, 0]] * 3 + [list(s.tip_position_sps_m[:2])], float))
            for s in sol.subsegments]


def unloaded_tip_base_m(sol: SegmentSolution) -> np.ndarray:
    """G_p^(1) of an unloaded segment in the proximal SPS^(n) (2,), m: what
    :attr:`LoadedSegment.tip_position_base_m` is for a loaded one."""
    return _tip(_as_loaded_like(sol))
