"""Base folds: a backbone's turning point passing its base, in the loaded solves' line searches.

Where a backbone's base curvature goes through zero its rows go as the square root
of the distance to that fold, and Newton's straight step leaves the domain of real
backbones.  :func:`fold_candidates` moves such a trial point back onto the domain
(a second-order correction, :func:`_onto_folds`), :func:`retry_on_folds` tries the
candidates in a line search, :func:`on_base_fold` says whether an iterate sits on a fold.
"""

from __future__ import annotations

import math

import numpy as np

from cbr.statics._problem import Problem
from cbr.statics._rows import C_A

__all__ = ["retry_on_folds", "fold_candidates", "on_base_fold"]

#: A backbone whose base curvature is below this fraction of the subsegment's largest is near a fold
#: (its turning point near the base): its steps get a second-order correction (see _onto_folds).
_FOLD_CURVATURE_FRACTION = 0.2
#: ... and on it below this fraction.
_ON_FOLD_FRACTION = 1e-4


def retry_on_folds(prob: Problem, u, u_new, base_curvature, residual=None):
    """A line search's trial ``u_new`` left the domain: the first of :func:`fold_candidates` that is
    real, as ``(u_f, c, J)`` of ``residual`` (default ``prob.residual``) with ``prob.turn_base`` set to
    its flags, else ``(u_new, None, None)``."""
    residual = residual or prob.residual
    for u_f, prob.turn_base in fold_candidates(prob, u, u_new, base_curvature):
        c, J = residual(u_f)
        if c is not None:
            return u_f, c, J
    return u_new, None, None


def fold_candidates(prob: Problem, u, u_new, base_curvature) -> list:
    """For a Newton trial point ``u_new`` (from ``u``, where the base curvatures and their partials were
    ``base_curvature``) that left the domain of real backbones: points moved back onto it for the
    backbones near a base fold, with their flags, as a list of ``(u_new, turn_base)`` to try in order
    (empty when no backbone is near a fold): the predicted side of each fold, then, for a backbone on
    its fold, the other side too (a turning point cannot move into a backbone that is not inflectional).
    The solvers' line searches (cbr.statics._newton, cbr.statics.estimation, cbr.statics.compensation) try
    them before halving the step (:func:`retry_on_folds`); see :func:`_onto_folds`."""
    folds = _near_folds(prob, base_curvature)
    if not folds:
        return []
    M0, dM0 = base_curvature
    on_fold = _ON_FOLD_FRACTION * float(np.abs(M0).max())
    on = tuple(j for j in folds if abs(M0[j]) <= on_fold)
    # not those the step takes away from their fold (the domain was left elsewhere then)
    folds = tuple(j for j in folds if j in on or (M0[j] + dM0[j] @ (u_new - u)) * M0[j] < M0[j] * M0[j])
    out = []
    for flip in ((), on) if on else ((),):
        if folds:
            u2, flags = _onto_folds(prob, u, u_new, base_curvature, folds, flip)
            out.append((u2, tuple(flags.get(k, v) for k, v in enumerate(prob.turn_base))))
    return out


def _near_folds(prob, base_curvature) -> tuple:
    """Backbones of a one-subsegment problem whose base curvature is below _FOLD_CURVATURE_FRACTION of
    the largest: near the fold where their turning point passes the base (see :func:`_onto_folds`)."""
    if base_curvature is None or not isinstance(prob, Problem):
        return ()
    M0 = np.abs(np.asarray(base_curvature[0], float))
    if not np.all(np.isfinite(M0)):
        return ()
    return tuple(int(j) for j in np.flatnonzero(M0 <= _FOLD_CURVATURE_FRACTION * float(M0.max())))


def _onto_folds(prob: Problem, u, u_new, base_curvature, folds, flip=()) -> tuple:
    """A second-order correction of the step u -> u_new for backbones near a base fold.

    A backbone's base curvature is M0 = +-sqrt(P(u)) with the smooth
    P = m^2 + 2 EI (g_x (cos alpha - 1) - g_y sin alpha) (= 2 EI D(0), cbr.model.elliptic): the rows carry
    sqrt(P), so Newton's straight step, linear in M0, lands where P < 0 (no real backbone) as M0 goes
    through zero, and the line search then creeps towards the fold.  The step predicts the new M0
    linearly (w); the point is moved along grad P (Gauss-Newton, in the scaled free unknowns) until
    P(u_new) = w^2, and the flag follows the sign of w (of -w for the backbones in ``flip``).
    Returns (u_new, {backbone: flag})."""
    M0, dM0 = base_curvature
    w = {j: float(M0[j] + dM0[j] @ (u_new - u)) * (-1.0 if j in flip else 1.0) for j in folds}
    EI = prob.geom.EI
    ci, cs = prob.ci, prob.cs
    u_new = np.array(u_new, float)
    for _ in range(2):
        gx, gy, m, a = u_new[0:4], u_new[4:8], u_new[8:12], float(u_new[C_A])
        ca, sa = math.cos(a), math.sin(a)
        G = np.zeros((len(folds), 14))
        r = np.zeros(len(folds))
        for k, j in enumerate(folds):
            P = m[j] * m[j] + 2.0 * EI[j] * (gx[j] * (ca - 1.0) - gy[j] * sa)
            r[k] = w[j] * w[j] - P
            G[k, j] = 2.0 * EI[j] * (ca - 1.0)
            G[k, 4 + j] = -2.0 * EI[j] * sa
            G[k, 8 + j] = 2.0 * m[j]
            G[k, C_A] = 2.0 * EI[j] * (-gx[j] * sa - gy[j] * ca)
        Gs = G[:, ci] * cs[None, :]
        try:
            lam = np.linalg.solve(Gs @ Gs.T, r)
        except np.linalg.LinAlgError:
            break
        u_new[ci] += (Gs.T @ lam) * cs
    return u_new, {j: w[j] > 0.0 for j in folds}


def on_base_fold(base_curvature) -> bool:
    """Whether a backbone's base curvature is ~0 (below _ON_FOLD_FRACTION of the largest): the iterate on
    a fold, where the rows go as sqrt of the distance to it and Newton stalls (see KINK_TOL)."""
    if base_curvature is None:
        return False
    M0 = np.abs(np.asarray(base_curvature[0], float)).ravel()
    return bool(np.all(np.isfinite(M0)) and M0.min() <= _ON_FOLD_FRACTION * M0.max())

