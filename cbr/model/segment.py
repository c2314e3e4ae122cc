"""A segment of n subsegments (paper Eqs. 29-34), its frames, pose and backbone shapes.

Subsegments are numbered as in the paper: t = 1 is the distal one (at the end
disk), t = n the proximal one (at the base disk).  Lists indexed by subsegment
are in that order.

The distal subsegment is solved by the redundancy resolution (Eqs. 23-24).
Each further subsegment t >= 2 is then solved from Eq. (29): the secondaries
slide through the spacer disk between t and t-1, so each backbone's force
component along the disk normal is continuous,

    F_j^(t) cos(alpha^(t)/2) = F_j^(t-1) cos(alpha^(t-1)/2),

(F signed along the subsegment's chord); the disk's lateral force balance
then holds identically, and the in-plane moment balance, the three chord
compatibilities and the primary length fix (m^(t), alpha^(t)): a square
5x5 system solved by Newton.  With equal subsegment lengths its solution is
that of the distal subsegment (Eq. 30).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cbr.errors import ConvergenceError, ParameterError
from cbr.model.elliptic import legendre
from cbr.model.params import Resolution, SubsegmentGeometry, Tube, check_alpha, check_finite
from cbr.model.subsegment import (
    CONSTRAINT_TOL,
    SubsegmentSolution,
    backbone_angles,
    build_solution,
    reduced_constraints,
    solve_subsegment,
)

__all__ = ["SegmentGeometry", "SegmentSolution", "solve_segment", "solve_segment_theta", "rotation_bds_from_sps",
           "subsegment_backbone_points", "homogeneous", "BackboneTotals", "THETA_0"]

#: Tangent angle of a straight segment (Nomenclature: theta_0 = pi/2).
THETA_0 = 0.5 * math.pi


@dataclass(frozen=True)
class SegmentGeometry:
    """n subsegments sharing pitch radius and tubes; lengths in paper order (t = 1 distal first)."""

    subsegment_lengths_m: tuple[float, ...] = (30e-3,)
    pitch_radius_m: float = 3e-3
    tubes: tuple[Tube, Tube, Tube, Tube] = field(default_factory=lambda: SubsegmentGeometry().tubes)

    def __post_init__(self):
        if len(self.subsegment_lengths_m) < 1:
            raise ParameterError("subsegment_lengths_m", self.subsegment_lengths_m, "at least one length")
        for i, v in enumerate(self.subsegment_lengths_m):
            x = check_finite(f"subsegment_lengths_m[{i}]", v, "a length > 0 m")
            if x <= 0:
                raise ParameterError(f"subsegment_lengths_m[{i}]", v, "a length > 0 m")
        # validates radius and tubes
        SubsegmentGeometry(self.subsegment_lengths_m[0], self.pitch_radius_m, self.tubes)

    @property
    def n(self) -> int:
        return len(self.subsegment_lengths_m)

    @property
    def length_m(self) -> float:
        """Primary backbone length L."""
        return float(sum(self.subsegment_lengths_m))

    def subsegment(self, t: int) -> SubsegmentGeometry:
        """Geometry of subsegment t (1-based, paper numbering)."""
        return SubsegmentGeometry(self.subsegment_lengths_m[t - 1], self.pitch_radius_m, self.tubes)

    @classmethod
    def uniform(cls, n: int = 1, subsegment_length_m: float = 30e-3, **kwargs) -> "SegmentGeometry":
        g = SubsegmentGeometry.uniform(subsegment_length_m, **kwargs)
        return cls((subsegment_length_m,) * n, g.pitch_radius_m, g.tubes)


def homogeneous(rotation: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) position."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = position_m
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_bds_from_sps(delta: float) -> np.ndarray:
    """Columns: the SPS axes of the proximal subsegment in BDS.

    x_s = z_b (base normal), y_s = -x_1, z_s = -y_1, with the bending-plane
    axes x_1 = (cos d, -sin d, 0), y_1 = (sin d, cos d, 0).
    """
    c, s = math.cos(delta), math.sin(delta)
    return np.array([[0.0, -c, -s], [0.0, s, -c], [1.0, 0.0, 0.0]])


class BackboneTotals:
    """Eqs. (31) and (33) for any result with ``subsegments`` carrying ``length_m`` (4,), ``alpha_rad``
    and ``delta_rad`` (an unloaded or a loaded segment)."""

    @property
    def delta_rad(self) -> float:
        return self.subsegments[0].delta_rad

    @property
    def alpha_rad(self) -> np.ndarray:
        """(n,) bending angle of every subsegment, t = 1 first."""
        return np.array([s.alpha_rad for s in self.subsegments])

    @property
    def backbone_lengths_m(self) -> np.ndarray:
        """(4,) L_1, L_2, L_3, L (Eq. 31 and Nomenclature)."""
        return np.sum([s.length_m for s in self.subsegments], axis=0)

    @property
    def q_m(self) -> np.ndarray:
        """(3,) actuation q_i = L_i - L (Eq. 33); negative: the backbone is pulled in."""
        Lb = self.backbone_lengths_m
        return Lb[:3] - Lb[3]


@dataclass(frozen=True)
class SegmentSolution(BackboneTotals):
    """Equilibrium of a segment.  SI units, frames in docs/conventions.md.

    ``subsegments[t-1]`` is subsegment t (t = 1 distal).
    """

    geometry: SegmentGeometry
    subsegments: tuple[SubsegmentSolution, ...]

    @property
    def theta_l_rad(self) -> float:
        """Tip tangent angle theta_L = theta_0 - sum alpha (Eq. 32); pi/2 is straight."""
        return THETA_0 - float(self.alpha_rad.sum())

    @property
    def tau_n(self) -> np.ndarray:
        """(3,) actuation forces tau_i = f_i^(n) . x_s^(n) (Eq. 34); > 0: the actuator pulls."""
        s = self.subsegments[-1]
        return s.force_signed_n[:3] * math.cos(0.5 * s.alpha_rad)

    def _frames(self):
        """Yield (R, p) of every subsegment's SPS frame in BDS, proximal (t = n) first."""
        R = rotation_bds_from_sps(self.delta_rad)
        p = np.zeros(3)
        out = []
        for s in reversed(self.subsegments):
            out.append((s, R.copy(), p.copy()))
            p = p + R @ s.tip_position_sps_m
            R = R @ _rot_z(-s.alpha_rad)
        return out, R, p

    @property
    def tip_position_m(self) -> np.ndarray:
        """(3,) centre of the end disk (primary tip) in BDS."""
        return self._frames()[2]

    @property
    def tip_rotation(self) -> np.ndarray:
        """(3, 3) orientation of the end disk (gripper frame GCS: x to backbone 1, z normal) in BDS."""
        R_bs = rotation_bds_from_sps(self.delta_rad)
        return R_bs @ _rot_z(-float(self.alpha_rad.sum())) @ R_bs.T

    @property
    def tip_pose(self) -> np.ndarray:
        """(4, 4) homogeneous transform BDS <- GCS."""
        return homogeneous(self.tip_rotation, self.tip_position_m)

    def backbone_curves(self, points_per_subsegment: int = 41, circular: bool = False) -> list[np.ndarray]:
        """Points along backbones 1, 2, 3, p in BDS, each (n*(k-1)+1, 3), base to tip.

        Points come from the elliptic integrals at intermediate angles (no ODE).
        ``circular=True`` gives, for comparison, circular arcs through the same
        end points with the same end tangents (the circular-arc assumption).
        """
        frames, _, _ = self._frames()
        curves: list[list[np.ndarray]] = [[], [], [], []]
        for s, R, p in frames:
            pts = subsegment_backbone_points(s, points_per_subsegment, circular)
            for j in range(4):
                w = pts[j] @ R.T + p
                curves[j].append(w if not curves[j] else w[1:])
        return [np.vstack(c) for c in curves]


def _half_profile(F, m, alpha, EI, k):
    """Along-chord A and normal B offsets of the distal half from the mid-span, k samples."""
    u = math.sin(0.25 * alpha)
    Q = m * m / (2.0 * EI) - 2.0 * F * u * u
    sc = math.sqrt(EI / 2.0)
    n = -2.0 * F / Q if Q > 0 else math.inf
    if F < 0 and n >= 0.25:
        P = -F
        beta_tip = math.atan2(2.0 * math.sqrt(P * EI) * u, -m)
        mu = m * m / (4.0 * P * EI) + u * u
        beta = np.linspace(0.0, beta_tip, k)
        Fv, Ev, _ = legendre(beta, mu)
        A = sc * math.sqrt(2.0 / P) * (2.0 * Ev - Fv)
        B = sc * 2.0 * math.sqrt(2.0 * mu / P) * (1.0 - np.cos(beta))
        return A, B
    t = np.linspace(0.0, 0.5 * alpha, k)
    Fv, _, Dv = legendre(0.5 * t, n)
    A = sc * 2.0 / math.sqrt(Q) * (Fv - 2.0 * Dv)
    Dt = Q * (1.0 - n * np.sin(0.5 * t) ** 2)
    B = sc * 2.0 * (1.0 - np.cos(t)) / (np.sqrt(Dt) + math.sqrt(Q))
    return A, B


def subsegment_backbone_points(sol: SubsegmentSolution, k: int = 41, circular: bool = False) -> list[np.ndarray]:
    """Points (k, 3) of backbones 1, 2, 3, p of one subsegment in its SPS frame, base to tip."""
    if k < 3 or k % 2 == 0:
        raise ParameterError("points_per_subsegment", k, "an odd integer >= 3")
    alpha = sol.alpha_rad
    r = sol.pitch_radius_m
    di = backbone_angles(sol.delta_rad)
    half = (k + 1) // 2
    chat = np.array([math.cos(0.5 * alpha), -math.sin(0.5 * alpha)])
    nhat = np.array([math.sin(0.5 * alpha), math.cos(0.5 * alpha)])
    out = []
    for j in range(4):
        base = np.zeros(3) if j == 3 else -r * np.array([0.0, math.cos(di[j]), math.sin(di[j])])
        if circular:
            rho = sol.chord_m[j] / (2.0 * math.sin(0.5 * alpha))
            th = np.linspace(0.0, alpha, k)
            xy = np.stack([rho * np.sin(th), -rho * (1.0 - np.cos(th))], axis=1)
        else:
            A, B = _half_profile(sol.force_signed_n[j], sol.m_nm[j], alpha, sol.EI_nm2[j], half)
            mid = 0.5 * sol.chord_m[j] * chat + B[-1] * nhat
            distal = mid + np.outer(A, chat) - np.outer(B, nhat)
            proximal = mid - np.outer(A[::-1], chat) - np.outer(B[::-1], nhat)
            xy = np.vstack([proximal, distal[1:]])
        pts = np.empty((k, 3))
        pts[:, :2] = xy + base[:2]
        pts[:, 2] = base[2]
        out.append(pts)
    return out


def _solve_next(prev: SubsegmentSolution, geom: SubsegmentGeometry) -> SubsegmentSolution:
    """Subsegment t from subsegment t-1 by Eq. (29) (see the module docstring)."""
    delta = prev.delta_rad
    a_prev = prev.alpha_rad
    axial = prev.force_signed_n * math.cos(0.5 * a_prev)
    ratio = geom.length_m / prev.geometry.length_m
    alpha = min(a_prev * ratio, math.pi * 0.999)
    # keeps Q = m^2/(2EI) - 2F sin^2(alpha/4) of tensioned backbones positive
    m = prev.m_nm * (math.sin(0.25 * alpha) / math.sin(0.25 * a_prev))
    resid = math.inf
    rows = [2, 3, 4, 5, 6]
    for it in range(1, 60):
        F = axial / math.cos(0.5 * alpha)
        x = np.concatenate([F, m])
        c, J, c_a, _, _ = reduced_constraints(x, alpha, delta, geom)
        r = c[rows]
        resid = float(np.abs(r).max()) if np.all(np.isfinite(r)) else math.inf
        if resid < CONSTRAINT_TOL:
            return build_solution(x, alpha, delta, geom, it, resid)
        dF_da = F * 0.5 * math.tan(0.5 * alpha)
        A = np.empty((5, 5))
        A[:, :4] = J[rows, 4:]
        A[:, 4] = c_a[rows] + J[rows, :4] @ dF_da
        try:
            step = np.linalg.solve(A, -r)
        except np.linalg.LinAlgError:
            break
        t = 1.0
        for _ in range(30):
            a_new = alpha + t * step[4]
            if 0 < a_new < math.pi:
                m_new = m + t * step[:4]
                F_new = axial / math.cos(0.5 * a_new)
                c_new = reduced_constraints(np.concatenate([F_new, m_new]), a_new, delta, geom, deriv=False)[0][rows]
                if np.all(np.isfinite(c_new)) and np.abs(c_new).max() <= max(2 * resid, 1e-8):
                    break
            t *= 0.5
        else:
            break
        alpha, m = a_new, m_new
    raise ConvergenceError("proximal subsegment (Eq. 29) did not converge", resid, it, alpha)


def solve_segment(
    alpha_rad: float,
    delta_rad: float = math.radians(15.0),
    geometry: SegmentGeometry | None = None,
    resolution: Resolution | None = None,
    warm_start: SegmentSolution | None = None,
) -> SegmentSolution:
    """Solve a segment whose distal subsegment is bent to ``alpha_rad`` in plane ``delta_rad``.

    With n equal subsegments the total bend is n * alpha (Eq. 32).  For the
    segment bent to a total tip angle use :func:`solve_segment_theta`.
    """
    geom = geometry or SegmentGeometry()
    check_alpha(alpha_rad)
    ws = warm_start.subsegments[0] if warm_start is not None else None
    first = solve_subsegment(alpha_rad, delta_rad, geom.subsegment(1), resolution, warm_start=ws)
    subs = [first]
    for t in range(2, geom.n + 1):
        g = geom.subsegment(t)
        prev = subs[-1]
        if g.length_m == prev.geometry.length_m:
            subs.append(prev)  # Eq. (30)
        else:
            subs.append(_solve_next(prev, g))
    return SegmentSolution(geom, tuple(subs))


def solve_segment_theta(
    theta_l_rad: float,
    delta_rad: float = math.radians(15.0),
    geometry: SegmentGeometry | None = None,
    resolution: Resolution | None = None,
) -> SegmentSolution:
    """Solve a segment for a total tip angle theta_L (pi/2 straight), by a secant on alpha^(1)."""
    geom = geometry or SegmentGeometry()
    total = THETA_0 - check_finite("theta_l_rad", theta_l_rad)
    if not (0.0 < total <= math.pi):
        raise ParameterError("theta_l_rad", theta_l_rad, "-pi/2 <= theta_L < pi/2 (a bent segment)")
    a0 = total * geom.subsegment_lengths_m[0] / geom.length_m
    sol0 = solve_segment(a0, delta_rad, geom, resolution)
    if geom.n == 1 or len(set(geom.subsegment_lengths_m)) == 1:
        if geom.n > 1:
            sol0 = solve_segment(total / geom.n, delta_rad, geom, resolution)
        return sol0
    e0 = sol0.alpha_rad.sum() - total
    a1 = a0 * total / sol0.alpha_rad.sum()
    for _ in range(30):
        sol1 = solve_segment(a1, delta_rad, geom, resolution, warm_start=sol0)
        e1 = sol1.alpha_rad.sum() - total
        if abs(e1) < 1e-13:
            return sol1
        a0, a1, e0, sol0 = a1, a1 - e1 * (a1 - a0) / (e1 - e0), e1, sol1
    raise ConvergenceError("total bending angle not reached", abs(e1), 30, theta_l_rad)
