"""Small rotation helpers in plain floats (fast enough for a 1 kHz Python loop).

Quaternions are ``(w, x, y, z)``, unit norm; rotation matrices are 3 row
tuples; rotation vectors are axis * angle (rad).
"""

from __future__ import annotations

import math
from typing import Sequence

__all__ = ["quat_from_matrix", "matrix_from_quat", "rotvec_from_matrix", "matrix_from_rotvec", "matmul3",
           "transpose3", "matvec3", "rotation_angle", "quat_multiply"]

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def matmul3(A: Sequence[Sequence[float]], B: Sequence[Sequence[float]]) -> Mat3:
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = A
    (b0, b1, b2), (b3, b4, b5), (b6, b7, b8) = B
    return ((a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8),
            (a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8),
            (a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8))


def transpose3(A: Sequence[Sequence[float]]) -> Mat3:
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = A
    return ((a0, a3, a6), (a1, a4, a7), (a2, a5, a8))


def matvec3(A: Sequence[Sequence[float]], v: Sequence[float]) -> tuple[float, float, float]:
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = A
    x, y, z = v
    return (a0 * x + a1 * y + a2 * z, a3 * x + a4 * y + a5 * z, a6 * x + a7 * y + a8 * z)


def matrix_from_quat(q: Sequence[float]) -> Mat3:
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def quat_from_matrix(R: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def rotvec_from_matrix(R: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """Rotation vector (log map) of R; robust near 0 and pi (via the quaternion)."""
    w, x, y, z = quat_from_matrix(R)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    a = 2.0 * math.atan2(s, w)
    return (a * x / s, a * y / s, a * z / s)


def matrix_from_rotvec(r: Sequence[float]) -> Mat3:
    x, y, z = r
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-12:
        return (matrix_from_quat((1.0, 0.5 * x, 0.5 * y, 0.5 * z)) if a > 0
                else ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    s = math.sin(0.5 * a) / a
    return matrix_from_quat((math.cos(0.5 * a), x * s, y * s, z * s))


def rotation_angle(R: Sequence[Sequence[float]]) -> float:
    """Angle of R (rad, in [0, pi])."""
    c = 0.5 * (R[0][0] + R[1][1] + R[2][2] - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))
