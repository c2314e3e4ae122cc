"""A small dense convex QP by a primal active-set method, for the IK step's limits.

``min 1/2 y'Hy + g'y  subject to  A y <= c`` with ``H`` positive definite and
``c >= 0`` (so ``y = 0`` is feasible): every iterate stays feasible, at most
``QP_MAX_ITERATIONS`` working-set changes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["active_set_qp", "QP_MAX_ITERATIONS", "QP_TOLERANCE"]

#: Most working-set changes of the active-set QP in one step.
QP_MAX_ITERATIONS = 50
#: Step-length / multiplier tolerance of the active-set QP (scaled variables).
QP_TOLERANCE = 1e-14


def active_set_qp(H: np.ndarray, g: np.ndarray, A: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """min 1/2 y'Hy + g'y s.t. A y <= c (H > 0, c >= 0 so y = 0 is feasible). Returns (y, working set)."""
    n = H.shape[0]
    y = np.zeros(n)
    W: list[int] = []
    for _ in range(QP_MAX_ITERATIONS):
        k = len(W)
        if k:
            Aw = A[W]
            KKT = np.zeros((n + k, n + k))
            KKT[:n, :n] = H
            KKT[:n, n:] = Aw.T
            KKT[n:, :n] = Aw
            rhs = np.concatenate([-g, c[W]])
            try:
                sol = np.linalg.solve(KKT, rhs)
            except np.linalg.LinAlgError:
                sol = np.linalg.lstsq(KKT, rhs, rcond=None)[0]
            y_eq, mu = sol[:n], sol[n:]
        else:
            y_eq, mu = np.linalg.solve(H, -g), np.empty(0)
        p = y_eq - y
        if np.max(np.abs(p), initial=0.0) <= QP_TOLERANCE * (1.0 + np.max(np.abs(y), initial=0.0)):
            if k == 0 or mu.min() >= -QP_TOLERANCE:
                return y, W
            W.pop(int(np.argmin(mu)))
            continue
        Ap = A @ p
        slack = c - A @ y
        alpha, block = 1.0, -1
        for i in np.nonzero(Ap > QP_TOLERANCE)[0]:
            if i in W:
                continue
            t = max(slack[i], 0.0) / Ap[i]
            if t < alpha:
                alpha, block = t, int(i)
        y = y + alpha * p
        if block >= 0:
            W.append(block)
    return y, W  # feasible (every iterate is), possibly not optimal after QP_MAX_ITERATIONS
