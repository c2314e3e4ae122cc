"""One loaded-subsegment problem: which rows, which unknowns, their targets and scales.

:class:`Problem` is what the solvers of :mod:`cbr.statics._newton` iterate on: the
active rows of :func:`cbr.statics._rows.evaluate` less their targets, in the free
unknowns, both scaled (:func:`cbr.statics._rows.scales`); with more unknowns than
rows, the objective of Eq. (23) that resolves the redundancy; and the prediction of
the turning-point flags along a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbr.model.params import Resolution, SubsegmentGeometry
from cbr.statics._equilibrium import PlanarWrench
from cbr.statics._rows import F_FLOOR, base_curvature, evaluate, scales

__all__ = ["Problem"]


@dataclass
class Problem:
    """Rows ``rows`` of one subsegment under ``wrench`` less ``targets``, in the unknowns ``cols``, scaled;
    ``residual`` also keeps the last evaluation (``last``) and the base curvatures (``base_curvature``)."""

    geom: SubsegmentGeometry
    turn_base: tuple
    wrench: PlanarWrench
    rows: tuple  #: active row indices
    cols: tuple  #: free column indices
    targets: np.ndarray  #: (len(rows),) SI values subtracted from the rows
    resolution: Resolution | None = None  #: objective of Eq. (23), or None (square problem)
    #: The last row and last column are a shot: the column (alpha) is moved until the row
    #: meets its target, the other rows and the optimality of Eq. (23) being taken at fixed
    #: column (the paper's position restoration, solved in one loop; see cbr.statics._newton).
    shoot: bool = False

    def __post_init__(self):
        rs, cs = scales(self.geom)
        self.rs = rs[list(self.rows)]
        self.cs = cs[list(self.cols)]
        self.ri = np.array(self.rows)
        self.ci = np.array(self.cols)

    def residual(self, u, jacobian=True):
        rows, J = evaluate(u, self.geom, self.turn_base, self.wrench, jacobian)
        self.last = (np.array(u, float), self.turn_base, rows)
        self.base_curvature = base_curvature(u, rows, J, self.geom) if J is not None else None
        c = (rows[self.ri] - self.targets) / self.rs
        if not np.all(np.isfinite(c)):
            return None, None
        if J is None:
            return c, None
        Js = J[np.ix_(self.ri, self.ci)] * self.cs[None, :] / self.rs[:, None]
        if not np.all(np.isfinite(Js)):
            return None, None
        return c, Js

    def predict_turn_base(self, du) -> tuple:
        """turn_base flags at u + du from the linearised base curvature (continuity through theta'(0) = 0)."""
        if self.base_curvature is None:
            return self.turn_base
        M0, dM0 = self.base_curvature
        pred = M0 + dM0 @ du
        tol = 1e-12 * max(float(np.abs(M0).max()), 1e-300)
        return tuple(bool(pred[j] > 0.0) if abs(pred[j]) > tol else bool(self.turn_base[j]) for j in range(4))

    def objective(self, u):
        """Eq. (23) on the force magnitudes: value, gradient and Hessian in the scaled free variables."""
        res = self.resolution
        gx, gy = u[0:4], u[4:8]
        f = np.maximum(np.hypot(gx, gy), F_FLOOR)
        e = f - res.f_user
        W = res.W
        We = W @ e
        val = float(e @ We)
        nx, ny = gx / f, gy / f
        grad = np.zeros(14)
        grad[0:4] = 2.0 * We * nx
        grad[4:8] = 2.0 * We * ny
        H = np.zeros((14, 14))
        D = np.zeros((4, 8))
        D[np.arange(4), np.arange(4)] = nx
        D[np.arange(4), 4 + np.arange(4)] = ny
        H[:8, :8] = 2.0 * D.T @ W @ D
        # curvature of |g|: (I - n n^T) / f per backbone
        for j in range(4):
            w = 2.0 * We[j] / f[j]
            H[j, j] += w * (1.0 - nx[j] * nx[j])
            H[4 + j, 4 + j] += w * (1.0 - ny[j] * ny[j])
            H[j, 4 + j] -= w * nx[j] * ny[j]
            H[4 + j, j] -= w * nx[j] * ny[j]
        ci = self.ci
        return val, grad[ci] * self.cs, H[np.ix_(ci, ci)] * np.outer(self.cs, self.cs)

