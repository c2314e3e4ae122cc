"""External tip wrench on one subsegment: deflection and shape restoration (paper Sec. 5).

Frames, signs and units: docs/conventions.md.  Everything is in the subsegment
frame SPS of the (single, distal = proximal) subsegment: x along the base
disk's normal, the robot bends toward -y, z normal to the bending plane.

:func:`deflect`: secondary lengths held, wrench given -> equilibrium (alpha and
delta free); :func:`solve_delta_fixed`: the same with the bending plane held;
:func:`restore`: the secondary lengths that restore the unloaded tip orientation
or position under a wrench (Eqs. 40-41).  Each returns a :class:`LoadedSubsegment`.

Unknowns (14, "u"): the disk's force on each backbone tip in Cartesian SPS
components (g_x,j, g_y,j), j = 1, 2, 3, p (smooth through f_j = 0, unlike
the paper's (f_j, phi_j)), the tip moments m_j, the bending angle alpha and
the bending-plane angle delta.  The 16 rows (force and moment balance
of the end disk, the out-of-plane condition Q_delta, compatibility, lengths, the
primary tip), their analytic Jacobian and the out-of-plane condition's derivation:
:mod:`cbr.statics._rows`; the iteration (Newton, null-space SQP, load homotopy):
:mod:`cbr.statics._newton`.
"""

from __future__ import annotations

import math

import numpy as np

from cbr.errors import ConvergenceError, ParameterError
from cbr.model.params import BETA, Resolution, SubsegmentGeometry, check_finite, mode2
from cbr.model.subsegment import SubsegmentSolution, solve_subsegment
from cbr.statics import _newton
from cbr.statics._equilibrium import (
    BUCKLING_MARGIN,
    BucklingError,
    LoadedSubsegment,
    LoadLimitError,
    PlanarWrench,
    buckling_limit_n,
    check_lengths,
    elastic_energy_j,
)
from cbr.statics._newton import KINK_TOL, LOADED_TOL, MAX_ANGLE_STEP_RAD, angle_step_rad, wrap_angle_rad
from cbr.statics._problem import Problem
from cbr.statics._rows import C_A, C_D, R_COMP, R_EQ, R_LP, R_LS, R_QD, R_TX, R_TY, evaluate, u_from_unloaded

__all__ = [
    "PlanarWrench",
    "LoadedSubsegment",
    "LoadLimitError",
    "BucklingError",
    "deflect",
    "restore",
    "solve_delta_fixed",
    "elastic_energy_j",
    "buckling_limit_n",
    "TARGETS",
    "LOADED_TOL",
    "KINK_TOL",
    "wrap_angle_rad",
    "angle_step_rad",
    "BUCKLING_MARGIN",
    "SAME_LENGTH_M",
    "WARM_LENGTH_M",
]

#: Restoration targets: Eq. (40); Eq. (41) as the paper solves it (T_py only); Eq. (41) exactly.
TARGETS = ("orientation", "position", "position-exact")


def _circular_inverse(L, geom: SubsegmentGeometry):
    """(alpha, delta) of the circular model (Eq. 36: L_i = L - r alpha cos delta_i) from 3 lengths."""
    q = L - geom.length_m
    sig = BETA * np.arange(3)
    ac = -2.0 / (3.0 * geom.pitch_radius_m) * float(np.sum(q * np.cos(sig)))
    as_ = 2.0 / (3.0 * geom.pitch_radius_m) * float(np.sum(q * np.sin(sig)))
    return math.hypot(ac, as_), math.atan2(as_, ac)


#: Start lengths this close to the requested ones need no homotopy in the lengths (m).
SAME_LENGTH_M = 1e-6
#: A loaded start this close in every length (m) is first tried with lengths and load changed at once.
WARM_LENGTH_M = 100e-6
#: Below this circular-model bending angle the lengths are taken as a straight segment (rad).
_STRAIGHT_RAD = 1e-6


def deflect(lengths_m, wrench: PlanarWrench | None = None, geometry: SubsegmentGeometry | None = None,
            start: SubsegmentSolution | LoadedSubsegment | None = None) -> LoadedSubsegment:
    """Forward kinestatics of one subsegment: secondary lengths (3,) m and a wrench -> equilibrium.

    alpha and delta are unknowns (14 equations, 14 unknowns, Newton with the
    analytic Jacobian).  ``start``: a nearby solution (default: the unloaded
    mode-1 solution at the circular model's (alpha, delta) for these lengths).
    The load is applied at once, or in growing fractions when that fails.

    Raises LoadLimitError (no equilibrium near the unloaded one), BucklingError,
    ParameterError.
    """
    L = check_lengths(lengths_m)
    geom = geometry or SubsegmentGeometry()
    wrench = wrench or PlanarWrench()
    if start is None:
        a0, d0 = _circular_inverse(L, geom)
        if a0 < _STRAIGHT_RAD:
            raise ParameterError("lengths_m", tuple(L),
                                 "lengths of a bent subsegment (the straight one has no bending plane)")
        start = solve_subsegment(min(a0, math.radians(170.0)), d0, geom)
    if isinstance(start, SubsegmentSolution):
        u0 = u_from_unloaded(start)
        turn = tuple(bool(v) for v in start.turning)
    else:
        u0 = start.as_vector()
        turn = start.turn_base
    rows = R_EQ + (R_QD,) + R_COMP + (R_LP,) + R_LS
    targets = np.zeros(14)
    targets[11:14] = L
    start_wrench = PlanarWrench() if isinstance(start, SubsegmentSolution) else start.wrench
    L_start = start.length_m[:3] if isinstance(start, SubsegmentSolution) else \
        evaluate(u0, geom, turn, start_wrench, jacobian=False)[0][11:14]
    if isinstance(start, LoadedSubsegment) and np.abs(L_start - L).max() <= WARM_LENGTH_M:
        # a warm start along a trajectory: new lengths and new load in one Newton solve (the homotopies
        # below when it fails or lands on another branch)
        prob = Problem(geom, turn, wrench, rows, tuple(range(14)), targets)
        try:
            u, it, resid, lam = _newton.solve(prob, u0)
            if angle_step_rad(u, u0) <= MAX_ANGLE_STEP_RAD:
                return _newton.build(prob, u, it, resid)
        except ConvergenceError:
            pass
        turn = start.turn_base
    if np.abs(L_start - L).max() > SAME_LENGTH_M:
        # the equilibrium with these lengths under the start's load first: a homotopy in the lengths
        def make_l(s):
            t = targets.copy()
            t[11:14] = L_start + s * (L - L_start)
            return Problem(geom, turn, start_wrench, rows, tuple(range(14)), t)

        def fail_l(s_done, exc):
            return ConvergenceError(f"forward kinematics: lengths followed up to {100 * s_done:.3g} % of the way "
                                    f"from the start to {tuple(L)} m", getattr(exc, "residual", float("nan")),
                                    getattr(exc, "iterations", 0), exc.alpha_rad)

        prob_l, u0 = _newton.homotopy(make_l, u0, fail_l)[:2]
        turn = prob_l.turn_base

    def make(s):
        w = start_wrench.scaled(1.0 - s)
        w = PlanarWrench((w.force_n[0] + s * wrench.force_n[0], w.force_n[1] + s * wrench.force_n[1]),
                         w.moment_nm + s * wrench.moment_nm)
        return Problem(geom, turn, w, rows, tuple(range(14)), targets)

    if start_wrench == wrench:
        prob = make(1.0)
        u, it, resid, lam = _newton.solve(prob, u0)
    else:
        prob, u, it, resid, lam = _newton.continuation(make, u0, wrench)
    return _newton.build(prob, u, it, resid)


def solve_delta_fixed(lengths_m, delta_rad: float, wrench: PlanarWrench, geometry: SubsegmentGeometry | None = None,
                      start: SubsegmentSolution | LoadedSubsegment | None = None) -> LoadedSubsegment:
    """Like :func:`deflect` with the bending plane held at ``delta_rad`` (the Q_delta row dropped).

    The result's ``q_delta_nm`` is the generalised force conjugate to delta that
    holding it requires; used by the energy check and to show what holding delta does.
    """
    L = check_lengths(lengths_m)
    geom = geometry or SubsegmentGeometry()
    if start is None:
        start = deflect(L, PlanarWrench(), geom)
    u0 = start.as_vector() if isinstance(start, LoadedSubsegment) else u_from_unloaded(start)
    u0[C_D] = check_finite("delta_rad", delta_rad)
    turn = start.turn_base if isinstance(start, LoadedSubsegment) else tuple(bool(v) for v in start.turning)
    rows = R_EQ + R_COMP + (R_LP,) + R_LS
    targets = np.zeros(13)
    targets[10:13] = L

    def make(s):
        return Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets)

    prob, u, it, resid, lam = _newton.continuation(make, u0, wrench)
    return _newton.build(prob, u, it, resid)


def _restore_at_alpha(alpha, unloaded: SubsegmentSolution, u_start, wrench, geom, res, turn):
    """Eq. (23) with alpha and delta held: 12 unknowns, 11 rows, one redundancy."""
    rows = R_EQ + (R_QD,) + R_COMP + (R_LP,)
    targets = np.zeros(len(rows))
    u0 = np.array(u_start, float)
    if u0[C_A] != alpha:  # moments scale with the bending angle (circular model)
        u0[8:12] *= alpha / u0[C_A]
        u0[C_A] = alpha

    def make(s):
        return Problem(geom, turn, wrench.scaled(s), rows, tuple(range(12)), targets, res)

    try:
        return _newton.continuation(make, u0, wrench)
    except ConvergenceError:
        if u_start[C_A] == alpha:
            raise
    # start again from the unloaded solution at this angle
    s_a = solve_subsegment(alpha, unloaded.delta_rad, geom, res, warm_start=unloaded)
    return _newton.continuation(make, u_from_unloaded(s_a), wrench)


def restore(alpha_rad: float, delta_rad: float, wrench: PlanarWrench, geometry: SubsegmentGeometry | None = None,
            resolution: Resolution | None = None, target: str = "orientation",
            unloaded: SubsegmentSolution | None = None) -> LoadedSubsegment:
    """Secondary lengths that restore the unloaded tip orientation or position under ``wrench``.

    The unloaded state is ``solve_subsegment(alpha_rad, delta_rad, geometry, resolution)``
    (``resolution`` defaults to mode 2, as in the paper's Table 5); the restored
    equilibrium keeps delta (Q_delta = 0 is then a condition on the loads).

    ``target``:

    * ``"orientation"`` (Eq. 40): alpha held; Eq. (23) resolves the one redundancy.
    * ``"position"`` (Eq. 41 as the paper solves it): for each trial alpha the
      loads solve Eq. (23) with alpha held; alpha is shot until T_py is the
      unloaded one (T_px is then not restored).
    * ``"position-exact"``: both tip coordinates restored with alpha free; the
      loads are fully decided (no redundancy left for Eq. 23).

    The restored lengths are the result's ``length_m``.  The solve starts from
    the unloaded solution's loads, which keeps mode 2 on the paper's branch
    (primary pushed).
    """
    if target not in TARGETS:
        raise ParameterError("target", target, " | ".join(TARGETS))
    geom = geometry or SubsegmentGeometry()
    res = resolution or mode2(geom)
    s0 = unloaded or solve_subsegment(alpha_rad, delta_rad, geom, res)
    u0 = u_from_unloaded(s0)
    turn = tuple(bool(v) for v in s0.turning)
    if target == "orientation":
        prob, u, it, resid, lam = _restore_at_alpha(s0.alpha_rad, s0, u0, wrench, geom, res, turn)
        return _newton.build(prob, u, it, resid, lam)
    tip0 = s0.tip_position_sps_m
    if target == "position-exact":
        rows = R_EQ + (R_QD,) + R_COMP + (R_LP,) + (R_TX, R_TY)
        targets = np.zeros(len(rows))
        targets[-2:] = tip0[:2]

        def make(s):
            return Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets)

        prob, u, it, resid, lam = _newton.continuation(make, u0, wrench)
        return _newton.build(prob, u, it, resid)
    # the paper's Eq. (41): alpha shot until T_py is restored, the loads from Eq. (23) at that alpha
    rows = R_EQ + (R_QD,) + R_COMP + (R_LP,) + (R_TY,)
    targets = np.zeros(len(rows))
    targets[-1] = tip0[1]

    def make(s):
        return Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets, res, shoot=True)

    prob, u, it, resid, lam = _newton.continuation(make, u0, wrench)
    return _newton.build(prob, u, it, resid, lam)
