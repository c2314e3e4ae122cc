"""The circular model of one segment (paper Eqs. 35-39) in closed form, singularity-free.

Every backbone of a segment is assumed to be a circular arc whose plane is
parallel to the bending plane (exact for the primary in actuation mode 1,
Sec. 4.1).  Frames and signs: docs/conventions.md (BDS at the base disk,
``x_1 = (cos delta, -sin delta, 0)`` the bending direction, ``theta_0 = pi/2``
straight, GCS at the end disk).

Parameterisation without the straight singularity
-------------------------------------------------
The paper's configuration ``psi = (theta_L, delta)`` loses ``delta`` at the
straight configuration.  The control parameterisation used here is the
**bending vector**

    b = (theta_x, theta_y) = theta (cos delta, sin delta),   theta = theta_0 - theta_L >= 0,

in rad.  In BDS the segment rotates about ``y_1 = (sin delta, cos delta, 0)``
by ``theta``; its rotation vector is ``theta y_1 = (theta_y, theta_x, 0)``.
Everything is an analytic function of ``b``:

    tip position  p = L (B theta_x, -B theta_y, A)                      (BDS, m)
    rotation      R = I + A [w]x + B [w]x^2,  w = (theta_y, theta_x, 0)  (BDS <- GCS)
    actuation     q_i = -kappa (x_i theta_x - y_i theta_y)               (Eqs. 36, 39)

with ``A = sin(theta)/theta``, ``B = (1 - cos theta)/theta^2`` and the
secondary ``i`` at ``(x_i, y_i) = r (cos sigma_i, sin sigma_i)`` in BDS
(``sigma_i = (i - 1) 2 pi / 3`` by default), so that
``x_i theta_x - y_i theta_y = theta r cos(delta + sigma_i) = theta Delta_i``
(Eq. 37).  ``A``, ``B`` and their ``theta^2``-derivatives are evaluated by
their Taylor series in ``theta^2`` for ``theta < THETA_SERIES_RAD``, so the
pose, ``q`` and both Jacobians are finite and smooth through straight.  ``q``
is *linear* in ``b``: ``J_q_b`` is a constant 3x2 matrix.

The tip twist is ``(v, omega)``: ``v`` the velocity of the end-disk centre and
``omega`` the angular velocity, both in BDS (the paper's Eq. 35 convention).
``omega = J_l(w) w_dot`` with the SO(3) left Jacobian
``J_l = I + B [w]x + C [w]x^2``, ``C = (theta - sin theta)/theta^3``.
``J_x_psi`` (Eq. 35) and ``J_q_psi`` follow by the chain rule
``d b / d psi = [[-cos delta, -theta_y], [-sin delta, theta_x]]``.

Calibration (Sec. 4.2, Eqs. 38-39)
----------------------------------
Eq. (39) is ``q_i = Delta_i ((kappa theta_L - theta_Lc) - theta_0)``
``= -Delta_i (kappa theta - o)``, ``o = (kappa - 1) theta_0 - theta_Lc``.
For the paper's fit (``kappa = 1.169``, ``theta_Lc = 15.21 deg``) ``o = 0``
exactly: ``0.169 * 90 deg = 15.21 deg``, the fit passes through the straight
configuration.  A non-zero ``o`` would make ``q`` at straight depend on the
undefined ``delta`` (a discontinuity), so :class:`Calibration` requires
``|o| <= CALIBRATION_OFFSET_TOL_RAD`` and the model uses ``q = kappa q_Eq36``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import ParameterError

__all__ = [
    "THETA_0",
    "THETA_SERIES_RAD",
    "CALIBRATION_OFFSET_TOL_RAD",
    "STANDARD_ANGULAR_POSITIONS_RAD",
    "Calibration",
    "PAPER_CALIBRATION",
    "bending_vector_from_psi",
    "psi_from_bending_vector",
    "arc_coefficients",
    "circular_q",
    "circular_tip_pose",
    "circular_kinematics",
    "circular_kinematics_psi",
    "circular_batch",
    "circular_backbone_curves",
]

#: Tangent angle of a straight segment (Nomenclature).
THETA_0 = 0.5 * math.pi
#: Below this bending angle the arc coefficients use their Taylor series in theta^2.
THETA_SERIES_RAD = 0.05
#: Largest straight-configuration offset (kappa - 1) theta_0 - theta_Lc accepted (rad);
#: 0.005 deg: half a unit of the last digit the paper prints for theta_Lc.
CALIBRATION_OFFSET_TOL_RAD = math.radians(0.005)
#: sigma_i = (i - 1) 2 pi / 3 (docs/conventions.md).
STANDARD_ANGULAR_POSITIONS_RAD = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)


@dataclass(frozen=True)
class Calibration:
    """Eq. (38)-(39) correction of the circular actuation: ``kappa`` (-) and ``theta_lc_rad``.

    ``Calibration()`` is the uncalibrated Eq. (36) (kappa = 1, theta_Lc = 0).
    """

    kappa: float = 1.0
    theta_lc_rad: float = 0.0

    def __post_init__(self):
        k = float(self.kappa)
        if not (math.isfinite(k) and 0.0 < k <= 10.0):
            raise ParameterError("kappa", self.kappa, "0 < kappa <= 10")
        t = float(self.theta_lc_rad)
        if not math.isfinite(t):
            raise ParameterError("theta_lc_rad", self.theta_lc_rad, "a finite angle")
        o = (k - 1.0) * THETA_0 - t
        if abs(o) > CALIBRATION_OFFSET_TOL_RAD:
            raise ParameterError(
                "theta_lc_rad", self.theta_lc_rad,
                f"(kappa - 1) * 90 deg = {math.degrees((k - 1.0) * THETA_0):.6g} deg within "
                f"{math.degrees(CALIBRATION_OFFSET_TOL_RAD):g} deg, so that Eq. (39) gives q = 0 at straight",
            )

    @property
    def straight_offset_rad(self) -> float:
        """o = (kappa - 1) theta_0 - theta_Lc; within CALIBRATION_OFFSET_TOL_RAD of 0."""
        return (self.kappa - 1.0) * THETA_0 - self.theta_lc_rad


#: The paper's fit for the 7.5 mm robot (Eq. 38): kappa = 1.169, theta_Lc = 15.21 deg.
PAPER_CALIBRATION = Calibration(1.169, math.radians(15.21))


def bending_vector_from_psi(theta_l_rad: float, delta_rad: float) -> tuple[float, float]:
    """(theta_x, theta_y) = (theta_0 - theta_L) (cos delta, sin delta), rad."""
    th = THETA_0 - theta_l_rad
    return th * math.cos(delta_rad), th * math.sin(delta_rad)


def psi_from_bending_vector(theta_x_rad: float, theta_y_rad: float) -> tuple[float, float]:
    """(theta_L, delta) in rad from the bending vector; delta = 0 at straight (undefined there)."""
    th = math.hypot(theta_x_rad, theta_y_rad)
    return THETA_0 - th, (math.atan2(theta_y_rad, theta_x_rad) if th > 0.0 else 0.0)


def arc_coefficients(t2: float) -> tuple[float, float, float, float, float]:
    """A, B, C and dA/d(t2), dB/d(t2) at t2 = theta^2 (plain floats).

    A = sin t / t, B = (1 - cos t)/t^2, C = (t - sin t)/t^3; Taylor series for
    t < THETA_SERIES_RAD (truncation error < 1e-20).
    """
    if t2 < THETA_SERIES_RAD * THETA_SERIES_RAD:
        A = 1.0 + t2 * (-1.0 / 6.0 + t2 * (1.0 / 120.0 + t2 * (-1.0 / 5040.0 + t2 * (1.0 / 362880.0))))
        B = 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 + t2 * (-1.0 / 40320.0 + t2 * (1.0 / 3628800.0))))
        C = 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 + t2 * (-1.0 / 362880.0 + t2 * (1.0 / 39916800.0))))
        dA = -1.0 / 6.0 + t2 * (1.0 / 60.0 + t2 * (-1.0 / 1680.0 + t2 * (1.0 / 90720.0 + t2 * (-5.0 / 39916800.0))))
        dB = -1.0 / 24.0 + t2 * (1.0 / 360.0 + t2 * (-1.0 / 13440.0
                                                     + t2 * (1.0 / 907200.0 + t2 * (-5.0 / 479001600.0))))
        return A, B, C, dA, dB
    t = math.sqrt(t2)
    s, c = math.sin(t), math.cos(t)
    A = s / t
    B = (1.0 - c) / t2
    C = (t - s) / (t2 * t)
    dA = (t * c - s) / (2.0 * t2 * t)
    dB = (t * s - 2.0 * (1.0 - c)) / (2.0 * t2 * t2)
    return A, B, C, dA, dB


def _positions(pitch_radius_m: float, angular_positions_rad) -> tuple[tuple[float, float], ...]:
    return tuple((pitch_radius_m * math.cos(a), pitch_radius_m * math.sin(a)) for a in angular_positions_rad)


def circular_q(
    theta_x_rad: float,
    theta_y_rad: float,
    pitch_radius_m: float,
    angular_positions_rad=STANDARD_ANGULAR_POSITIONS_RAD,
    kappa: float = 1.0,
) -> tuple[float, float, float]:
    """Actuation q_i = L_i - L (m), Eq. (36) (kappa = 1) or Eq. (39), for the secondaries."""
    return tuple(-kappa * (x * theta_x_rad - y * theta_y_rad)
                 for x, y in _positions(pitch_radius_m, angular_positions_rad))


def circular_tip_pose(theta_x_rad: float, theta_y_rad: float, length_m: float) -> np.ndarray:
    """(4, 4) BDS <- GCS transform of the end disk of a circular segment of primary length L."""
    u, v = theta_x_rad, theta_y_rad
    A, B, _, _, _ = arc_coefficients(u * u + v * v)
    T = np.eye(4)
    T[:3, :3] = (
        (1.0 - B * u * u, B * u * v, A * u),
        (B * u * v, 1.0 - B * v * v, -A * v),
        (-A * u, A * v, 1.0 - B * (u * u + v * v)),
    )
    T[:3, 3] = (length_m * B * u, -length_m * B * v, length_m * A)
    return T


def circular_kinematics(theta_x_rad: float, theta_y_rad: float, length_m: float, secondary_xy_m, kappa: float = 1.0):
    """Everything of one circular segment at bending vector b, in plain floats (fast path).

    ``secondary_xy_m``: ((x1, y1), (x2, y2), (x3, y3)) secondary positions in
    BDS, m.  Returns ``(q, J_q, p, R, J_x)``:

    * ``q`` (3-tuple, m) Eq. (36)/(39); ``J_q`` 3 rows ``(dq/dtheta_x, dq/dtheta_y)``, m/rad;
    * ``p`` (3-tuple, m) end-disk centre in BDS; ``R`` 3 row tuples, BDS <- GCS;
    * ``J_x`` 6 rows (v_x, v_y, v_z in m/rad, omega_x, omega_y, omega_z in rad/rad), 2 columns.
    """
    u, v = theta_x_rad, theta_y_rad
    uu, vv, uv = u * u, v * v, u * v
    t2 = uu + vv
    A, B, C, dA, dB = arc_coefficients(t2)
    L = length_m
    (x1, y1), (x2, y2), (x3, y3) = secondary_xy_m
    k = -kappa
    q = (k * (x1 * u - y1 * v), k * (x2 * u - y2 * v), k * (x3 * u - y3 * v))
    Jq = ((k * x1, -k * y1), (k * x2, -k * y2), (k * x3, -k * y3))
    Bu, Bv, Buv = B * u, B * v, B * uv
    p = (L * Bu, -L * Bv, L * A)
    R = ((1.0 - B * uu, Buv, A * u), (Buv, 1.0 - B * vv, -A * v), (-A * u, A * v, 1.0 - B * t2))
    w = 2.0 * L * dB * uv
    Cuv = C * uv
    Jx = (
        (L * (B + 2.0 * uu * dB), w),
        (-w, -L * (B + 2.0 * vv * dB)),
        (2.0 * L * u * dA, 2.0 * L * v * dA),
        (Cuv, 1.0 - C * uu),
        (1.0 - C * vv, Cuv),
        (Bv, -Bu),
    )
    return q, Jq, p, R, Jx


def circular_kinematics_psi(theta_l_rad: float, delta_rad: float, length_m: float, secondary_xy_m, kappa: float = 1.0):
    """As :func:`circular_kinematics` at psi = (theta_L, delta); Jacobian columns d/dtheta_L, d/ddelta.

    ``J_x`` is the paper's Eq. (35) (closed form, finite at straight where its
    delta column vanishes); ``J_q`` is ``J_q_psi``.
    """
    th = THETA_0 - theta_l_rad
    cd, sd = math.cos(delta_rad), math.sin(delta_rad)
    u, v = th * cd, th * sd
    q, Jq, p, R, Jx = circular_kinematics(u, v, length_m, secondary_xy_m, kappa)
    # d(u, v)/d(theta_L, delta) = [[-cd, -v], [-sd, u]]
    Jq_psi = tuple((-a * cd - b * sd, -a * v + b * u) for a, b in Jq)
    Jx_psi = tuple((-a * cd - b * sd, -a * v + b * u) for a, b in Jx)
    return q, Jq_psi, p, R, Jx_psi


def circular_batch(theta_x_rad, theta_y_rad, length_m: float, secondary_xy_m, kappa: float = 1.0):
    """Vectorised :func:`circular_kinematics` over N configurations (numpy).

    ``theta_x_rad``, ``theta_y_rad``: (N,).  Returns ``q`` (N, 3) m, ``J_q``
    (3, 2) m/rad (constant), ``p`` (N, 3) m, ``R`` (N, 3, 3), ``J_x`` (N, 6, 2).
    """
    u = np.asarray(theta_x_rad, dtype=float)
    v = np.asarray(theta_y_rad, dtype=float)
    xy = np.asarray(secondary_xy_m, dtype=float)
    uu, vv, uv = u * u, v * v, u * v
    t2 = uu + vv
    small = t2 < THETA_SERIES_RAD * THETA_SERIES_RAD
    t = np.sqrt(t2)
    ts = np.where(small, 1.0, t)  # keeps the closed forms finite where the series is used
    ts2 = ts * ts
    s, c = np.sin(ts), np.cos(ts)
    A = np.where(small, 1.0 + t2 * (-1.0 / 6.0 + t2 * (1.0 / 120.0 + t2 * (-1.0 / 5040.0 + t2 / 362880.0))), s / ts)
    B = np.where(small, 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 + t2 * (-1.0 / 40320.0 + t2 / 3628800.0))),
                 (1.0 - c) / ts2)
    C = np.where(small,
                 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 + t2 * (-1.0 / 362880.0 + t2 / 39916800.0))),
                 (ts - s) / (ts2 * ts))
    dA = np.where(small,
                  -1.0 / 6.0 + t2 * (1.0 / 60.0 + t2 * (-1.0 / 1680.0 + t2 * (1.0 / 90720.0 - t2 * 5.0 / 39916800.0))),
                  (ts * c - s) / (2.0 * ts2 * ts))
    dB = np.where(small,
                  -1.0 / 24.0 + t2 * (1.0 / 360.0 + t2 * (-1.0 / 13440.0
                                                          + t2 * (1.0 / 907200.0 - t2 * 5.0 / 479001600.0))),
                  (ts * s - 2.0 * (1.0 - c)) / (2.0 * ts2 * ts2))
    L = length_m
    Jq = -kappa * np.stack([xy[:, 0], -xy[:, 1]], axis=1)
    q = np.outer(u, Jq[:, 0]) + np.outer(v, Jq[:, 1])
    n = u.shape[0]
    p = np.empty((n, 3))
    p[:, 0] = L * B * u
    p[:, 1] = -L * B * v
    p[:, 2] = L * A
    R = np.empty((n, 3, 3))
    R[:, 0, 0] = 1.0 - B * uu
    R[:, 0, 1] = B * uv
    R[:, 0, 2] = A * u
    R[:, 1, 0] = R[:, 0, 1]
    R[:, 1, 1] = 1.0 - B * vv
    R[:, 1, 2] = -A * v
    R[:, 2, 0] = -A * u
    R[:, 2, 1] = A * v
    R[:, 2, 2] = 1.0 - B * t2
    Jx = np.empty((n, 6, 2))
    w = 2.0 * L * dB * uv
    Jx[:, 0, 0] = L * (B + 2.0 * uu * dB)
    Jx[:, 0, 1] = w
    Jx[:, 1, 0] = -w
    Jx[:, 1, 1] = -L * (B + 2.0 * vv * dB)
    Jx[:, 2, 0] = 2.0 * L * u * dA
    Jx[:, 2, 1] = 2.0 * L * v * dA
    Jx[:, 3, 0] = C * uv
    Jx[:, 3, 1] = 1.0 - C * uu
    Jx[:, 4, 0] = 1.0 - C * vv
    Jx[:, 4, 1] = C * uv
    Jx[:, 5, 0] = B * v
    Jx[:, 5, 1] = -B * u
    return q, Jq, p, R, Jx


def circular_backbone_curves(
    theta_x_rad: float,
    theta_y_rad: float,
    length_m: float,
    secondary_xy_m,
    points: int = 41,
) -> list[np.ndarray]:
    """Points of backbones 1, 2, 3, p in BDS, each (points, 3), base to tip, m.

    The primary is the arc of angle theta; a secondary at ``(x, y)`` in the
    disks is the primary point plus ``R(s) (x, y, 0)``, ``R(s)`` the disk
    rotation at arc parameter ``s`` (an arc of radius ``L/theta - Delta_i``).
    """
    if points < 2:
        raise ParameterError("points", points, "an integer >= 2")
    u, v = theta_x_rad, theta_y_rad
    out_p = np.empty((points, 3))
    rots = np.empty((points, 3, 3))
    for k, f in enumerate(np.linspace(0.0, 1.0, points)):
        T = circular_tip_pose(f * u, f * v, f * length_m)
        out_p[k] = T[:3, 3]
        rots[k] = T[:3, :3]
    curves = []
    for x, y in secondary_xy_m:
        curves.append(out_p + rots @ np.array([x, y, 0.0]))
    curves.append(out_p)
    return curves
