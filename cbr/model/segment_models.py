"""The segment object: one interface, two models (circular and exact elliptic).

A :class:`Segment` answers, for a configuration given either as the bending
vector ``b = (theta_x, theta_y)`` (rad, singularity-free, see
:mod:`cbr.model.circular`) or as ``psi = (theta_L, delta)`` (rad):

* ``q_m`` (3,) actuation of the secondaries (m, ``q_i = L_i - L``);
* the end-disk pose in the segment's base frame (BDS <- GCS, m);
* ``jacobian_x`` (6, 2): tip twist ``(v, omega)`` in BDS per unit rate of the
  two configuration coordinates (``J_x_b`` or the paper's ``J_x_psi``, Eq. 35);
* ``jacobian_q`` (3, 2): actuation rates (``J_q_b`` or ``J_q_psi``);
* sampled backbone curves (1, 2, 3, p) in BDS.

Models:

* :class:`CircularSegment`: Eqs. (35)-(39) in closed form, calibrated by
  ``kappa``/``theta_Lc`` (:class:`cbr.model.circular.Calibration`, used for ``q``
  only: the pose is the primary's arc).
* :class:`ExactSegment`: the elliptic-integral model (:mod:`cbr.model.segment`,
  ``solve_segment_theta``) under an actuation-redundancy resolution (default
  mode 1).  Its Jacobians are **central finite differences** in the bending
  vector with step ``EXACT_FD_STEP_RAD`` (four exact solves; the twist's
  angular part from ``dR R^T``); psi Jacobians follow by the chain rule.  The
  straight configuration (``theta = 0``) is answered without a solve
  (``q = 0``, straight pose).  The exact model needs the standard angular
  positions ``(0, 120, 240) deg`` and a total bend ``theta <= pi``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import ParameterError
from cbr.model.circular import (
    STANDARD_ANGULAR_POSITIONS_RAD,
    THETA_0,
    Calibration,
    circular_backbone_curves,
    circular_kinematics,
)
from cbr.model.params import Resolution, mode1
from cbr.model.segment import SegmentGeometry, homogeneous, solve_segment_theta

__all__ = [
    "EXACT_FD_STEP_RAD",
    "ANGULAR_POSITION_TOL_RAD",
    "SegmentKinematics",
    "Segment",
    "CircularSegment",
    "ExactSegment",
    "make_segment",
    "MODELS",
]

#: Central-difference step of the exact model's Jacobians (rad of bending vector).
EXACT_FD_STEP_RAD = 1e-5
#: Angular positions this close to (0, 120, 240) deg count as standard (exact model).
ANGULAR_POSITION_TOL_RAD = 1e-12
MODELS = ("circular", "exact")


@dataclass(frozen=True)
class SegmentKinematics:
    """Kinematics of one segment at one configuration; SI units, frame BDS of the segment.

    ``parameterisation`` is ``"bending_vector"`` (Jacobian columns
    d/dtheta_x, d/dtheta_y) or ``"psi"`` (d/dtheta_L, d/ddelta).
    """

    q_m: np.ndarray  # (3,)
    tip_position_m: np.ndarray  # (3,) BDS
    tip_rotation: np.ndarray  # (3, 3) BDS <- GCS
    jacobian_x: np.ndarray | None  # (6, 2): rows v (m/rad), omega (rad/rad), in BDS
    jacobian_q: np.ndarray | None  # (3, 2) m/rad
    parameterisation: str

    @property
    def tip_pose(self) -> np.ndarray:
        """(4, 4) homogeneous BDS <- GCS."""
        return homogeneous(self.tip_rotation, self.tip_position_m)


def _check_b(bending_vector_rad) -> tuple[float, float]:
    try:
        u, v = (float(x) for x in bending_vector_rad)
    except (TypeError, ValueError):
        raise ParameterError("bending_vector_rad", bending_vector_rad,
                             "two finite angles (theta_x, theta_y) in rad") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ParameterError("bending_vector_rad", bending_vector_rad, "two finite angles (theta_x, theta_y) in rad")
    return u, v


def _psi_to_b(theta_l_rad: float, delta_rad: float) -> tuple[float, float, np.ndarray]:
    tl, d = float(theta_l_rad), float(delta_rad)
    if not (math.isfinite(tl) and math.isfinite(d)):
        raise ParameterError("psi", (theta_l_rad, delta_rad), "finite angles (theta_L, delta) in rad")
    th = THETA_0 - tl
    if th < 0.0:
        raise ParameterError("theta_l_rad", theta_l_rad, "theta_L <= pi/2 (pi/2 is straight; bend toward x_1 by delta)")
    c, s = math.cos(d), math.sin(d)
    u, v = th * c, th * s
    # d(theta_x, theta_y)/d(theta_L, delta)
    M = np.array([[-c, -v], [-s, u]])
    return u, v, M


class Segment:
    """Common interface of the two segment models (see the module docstring)."""

    model: str = ""

    def __init__(self, geometry: SegmentGeometry, angular_positions_rad=STANDARD_ANGULAR_POSITIONS_RAD):
        if not isinstance(geometry, SegmentGeometry):
            raise ParameterError("geometry", geometry, "a cbr.model.segment.SegmentGeometry")
        ang = tuple(float(a) for a in angular_positions_rad)
        if len(ang) != 3 or not all(math.isfinite(a) for a in ang):
            raise ParameterError("angular_positions_rad", angular_positions_rad, "three finite angles (rad)")
        self.geometry = geometry
        self.angular_positions_rad = ang
        r = geometry.pitch_radius_m
        self.secondary_xy_m = tuple((r * math.cos(a), r * math.sin(a)) for a in ang)

    @property
    def length_m(self) -> float:
        """Primary length L (m)."""
        return self.geometry.length_m

    def _evaluate(self, u: float, v: float, jacobians: bool) -> SegmentKinematics:
        raise NotImplementedError

    def kinematics(self, bending_vector_rad, jacobians: bool = True) -> SegmentKinematics:
        """Kinematics at the bending vector (theta_x, theta_y), rad."""
        u, v = _check_b(bending_vector_rad)
        return self._evaluate(u, v, jacobians)

    def kinematics_psi(self, theta_l_rad: float, delta_rad: float, jacobians: bool = True) -> SegmentKinematics:
        """Kinematics at psi = (theta_L, delta), rad; Jacobian columns d/dtheta_L, d/ddelta."""
        u, v, M = _psi_to_b(theta_l_rad, delta_rad)
        k = self._evaluate(u, v, jacobians)
        if not jacobians:
            return SegmentKinematics(k.q_m, k.tip_position_m, k.tip_rotation, None, None, "psi")
        return SegmentKinematics(k.q_m, k.tip_position_m, k.tip_rotation, k.jacobian_x @ M, k.jacobian_q @ M, "psi")

    def q_m(self, bending_vector_rad) -> np.ndarray:
        """(3,) actuation, m."""
        return self.kinematics(bending_vector_rad, jacobians=False).q_m

    def tip_pose(self, bending_vector_rad) -> np.ndarray:
        """(4, 4) BDS <- GCS."""
        return self.kinematics(bending_vector_rad, jacobians=False).tip_pose

    def backbone_curves(self, bending_vector_rad, points_per_subsegment: int = 41) -> list[np.ndarray]:
        """Backbones 1, 2, 3, p in BDS, each (n (k - 1) + 1, 3), base to tip, m."""
        raise NotImplementedError


class CircularSegment(Segment):
    """The circular model, Eqs. (35)-(39); ``calibration`` scales q (Eq. 39)."""

    model = "circular"

    def __init__(self, geometry: SegmentGeometry, angular_positions_rad=STANDARD_ANGULAR_POSITIONS_RAD,
                 calibration: Calibration | None = None):
        super().__init__(geometry, angular_positions_rad)
        self.calibration = calibration or Calibration()

    def _evaluate(self, u, v, jacobians):
        q, Jq, p, R, Jx = circular_kinematics(u, v, self.length_m, self.secondary_xy_m, self.calibration.kappa)
        return SegmentKinematics(
            np.array(q), np.array(p), np.array(R),
            np.array(Jx) if jacobians else None, np.array(Jq) if jacobians else None, "bending_vector",
        )

    def backbone_curves(self, bending_vector_rad, points_per_subsegment: int = 41):
        u, v = _check_b(bending_vector_rad)
        pts = self.geometry.n * (points_per_subsegment - 1) + 1
        return circular_backbone_curves(u, v, self.length_m, self.secondary_xy_m, pts)


class ExactSegment(Segment):
    """The exact elliptic-integral model (cbr.model.segment) answering the same calls."""

    model = "exact"

    def __init__(self, geometry: SegmentGeometry, angular_positions_rad=STANDARD_ANGULAR_POSITIONS_RAD,
                 resolution: Resolution | None = None, fd_step_rad: float = EXACT_FD_STEP_RAD):
        super().__init__(geometry, angular_positions_rad)
        for a, s in zip(self.angular_positions_rad, STANDARD_ANGULAR_POSITIONS_RAD):
            if abs(math.remainder(a - s, 2.0 * math.pi)) > ANGULAR_POSITION_TOL_RAD:
                raise ParameterError("angular_positions_rad", angular_positions_rad,
                                     "(0, 120, 240) deg for the exact model (docs/conventions.md)")
        self.resolution = resolution or mode1()
        self.fd_step_rad = float(fd_step_rad)

    def _solve(self, u, v):
        th = math.hypot(u, v)
        if th == 0.0:
            return None
        if th > math.pi:
            raise ParameterError("bending_vector_rad", (u, v), "|b| = theta <= pi rad for the exact model")
        return solve_segment_theta(THETA_0 - th, math.atan2(v, u), self.geometry, self.resolution)

    def _pose(self, u, v):
        sol = self._solve(u, v)
        if sol is None:
            return np.zeros(3), np.array([0.0, 0.0, self.length_m]), np.eye(3)
        return sol.q_m, sol.tip_position_m, sol.tip_rotation

    def _evaluate(self, u, v, jacobians):
        q, p, R = self._pose(u, v)
        if not jacobians:
            return SegmentKinematics(q, p, R, None, None, "bending_vector")
        h = self.fd_step_rad
        Jx = np.empty((6, 2))
        Jq = np.empty((3, 2))
        for c, (du, dv) in enumerate(((h, 0.0), (0.0, h))):
            qp, pp, Rp = self._pose(u + du, v + dv)
            qm, pm, Rm = self._pose(u - du, v - dv)
            Jq[:, c] = (qp - qm) / (2.0 * h)
            Jx[:3, c] = (pp - pm) / (2.0 * h)
            W = (Rp - Rm) / (2.0 * h) @ R.T  # [omega]x
            Jx[3:, c] = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
        return SegmentKinematics(q, p, R, Jx, Jq, "bending_vector")

    def solution(self, bending_vector_rad):
        """The underlying :class:`cbr.model.segment.SegmentSolution` (None when straight)."""
        return self._solve(*_check_b(bending_vector_rad))

    def backbone_curves(self, bending_vector_rad, points_per_subsegment: int = 41):
        u, v = _check_b(bending_vector_rad)
        sol = self._solve(u, v)
        if sol is None:
            pts = self.geometry.n * (points_per_subsegment - 1) + 1
            return circular_backbone_curves(0.0, 0.0, self.length_m, self.secondary_xy_m, pts)
        return sol.backbone_curves(points_per_subsegment)


def make_segment(model: str, geometry: SegmentGeometry, angular_positions_rad=STANDARD_ANGULAR_POSITIONS_RAD,
                 calibration: Calibration | None = None, resolution: Resolution | None = None) -> Segment:
    """A segment of the named model ("circular" or "exact")."""
    if model == "circular":
        return CircularSegment(geometry, angular_positions_rad, calibration)
    if model == "exact":
        return ExactSegment(geometry, angular_positions_rad, resolution)
    raise ParameterError("model", model, "'circular' or 'exact'")

