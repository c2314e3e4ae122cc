"""Multi-segment robots: chained segments, backbone coupling, tip pose, spatial Jacobian, limits.

Segments are numbered from the base, ``k = 0`` proximal.  Frames: the robot
base frame is segment 0's BDS; segment ``k``'s base frame (its BDS) is the end
disk (GCS) of segment ``k - 1``: ``T_0k = T_0,k-1 T_k-1(b_k-1)`` with
``T_k(b)`` the segment's BDS <- GCS transform.  The configuration is one
bending vector ``b_k = (theta_x, theta_y)_k`` (rad, :mod:`cbr.model.circular`) per
segment, shape (K, 2).

Routing layout (the choice made here)
-------------------------------------
Segment ``k``'s secondary ``i`` sits at ``(x_ki, y_ki) = r_k (cos sigma_ki,
sin sigma_ki)`` in segment k's disks and runs through every proximal
segment ``j < k`` at **the same** ``(x_ki, y_ki)`` in segment j's disks
(the holes line up: GCS of one segment = BDS of the next, no twist).  In a
circular segment j such a backbone is the offset arc of radius
``L_j/theta_j - d`` with ``d = x cos delta_j - y sin delta_j`` its offset
toward the bending direction ``x_1``, so its length there is exactly
``L_j - (x theta_x,j - y theta_y,j)``.  Hence

    q_ki = -kappa_k (x_ki theta_x,k - y_ki theta_y,k)  -  sum_{j<k} (x_ki theta_x,j - y_ki theta_y,j),

linear in the configuration (``coupling_matrix``, (3K, 2K)).  The
calibration ``kappa_k`` of Eq. (39) corrects only the segment's own bend (it
models how the segment responds to its own actuation); the pass-through
terms are geometric.  With the exact model a segment's own ``q`` comes from
the elliptic solution and the pass-through terms are the same offset-arc
lengths (the exact model does not include the distal backbones in a
proximal segment's mechanics: an approximation there).

Spatial Jacobian ``J`` (6, 2K): rows ``(v, omega)`` of the robot tip (end
disk of the last segment) in the robot base frame, ``v`` the velocity of the
tip point; column pair ``2k, 2k+1`` is segment k's bending vector.  With
``R_b, p_b`` segment k's base pose and ``p_e`` its end point (robot frame),
``omega = R_b omega_k`` and ``v = R_b v_k + omega x (p_tip - p_e)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cbr.errors import CbrError, ParameterError
from cbr.model.circular import arc_coefficients, circular_backbone_curves
from cbr.model.segment_models import CircularSegment, Segment

__all__ = ["SegmentLimits", "LimitViolation", "LimitError", "RobotKinematics", "MultiSegmentRobot"]


@dataclass(frozen=True)
class SegmentLimits:
    """Per-segment limits: pull and push stroke of every secondary (m, both >= 0) and bending (rad).

    A secondary's total ``q`` (including the pass-through terms) must satisfy
    ``-pull_stroke_m <= q <= push_stroke_m``; the bend ``theta = |b| <= max_bending_rad``.
    """

    pull_stroke_m: float = math.inf
    push_stroke_m: float = math.inf
    max_bending_rad: float = math.pi

    def __post_init__(self):
        for name in ("pull_stroke_m", "push_stroke_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and not math.isnan(v)):
                raise ParameterError(name, v, "a stroke > 0 m")
        if not (0.0 < self.max_bending_rad <= math.pi):
            raise ParameterError("max_bending_rad", self.max_bending_rad, "0 < theta_max <= pi rad")


@dataclass(frozen=True)
class LimitViolation:
    """``segment`` index, ``what`` ("q[i]" or "bending"), ``value`` and the violated ``limit`` (SI)."""

    segment: int
    what: str
    value: float
    limit: float

    def __str__(self) -> str:
        if self.what == "bending":
            return (f"segment {self.segment}: bending {math.degrees(self.value):.4g} deg exceeds "
                    f"{math.degrees(self.limit):.4g} deg")
        return (f"segment {self.segment}: {self.what} = {self.value * 1e3:.4g} mm outside the stroke limit "
                f"{self.limit * 1e3:.4g} mm")


class LimitError(CbrError, ValueError):
    """A configuration violates limits; ``violations`` lists all of them."""

    def __init__(self, violations: Sequence[LimitViolation]):
        self.violations = tuple(violations)
        super().__init__("; ".join(str(v) for v in self.violations))


@dataclass(frozen=True)
class RobotKinematics:
    """Whole-robot kinematics; SI units, robot base frame (segment 0's BDS)."""

    q_m: np.ndarray  # (K, 3) actuation of every segment's secondaries, including pass-through
    segment_poses: tuple[np.ndarray, ...]  # K + 1 (4, 4): base of segment k, last = tip (robot <- GCS)
    jacobian: np.ndarray | None  # (6, 2K)
    jacobian_q: np.ndarray  # (3K, 2K) dq/db (constant for the circular model)

    @property
    def tip_pose(self) -> np.ndarray:
        return self.segment_poses[-1]


def _config(config, K: int) -> np.ndarray:
    try:
        b = np.asarray(config, dtype=float).reshape(K, 2)
    except (TypeError, ValueError):
        raise ParameterError("config", config,
                             f"{K} bending vectors (theta_x, theta_y) in rad, shape ({K}, 2)") from None
    if not np.all(np.isfinite(b)):
        raise ParameterError("config", config, "finite angles in rad")
    return b


class MultiSegmentRobot:
    """K segments chained base to tip (see the module docstring), each a :class:`cbr.model.segment_models.Segment`."""

    def __init__(self, segments: Sequence[Segment], limits: Sequence[SegmentLimits] | None = None):
        segs = tuple(segments)
        if not segs or not all(isinstance(s, Segment) for s in segs):
            raise ParameterError("segments", segments, "one or more cbr.model.segment_models.Segment objects")
        self.segments = segs
        lim = tuple(limits) if limits is not None else tuple(SegmentLimits() for _ in segs)
        if len(lim) != len(segs) or not all(isinstance(x, SegmentLimits) for x in lim):
            raise ParameterError("limits", limits, f"{len(segs)} SegmentLimits")
        self.limits = lim
        K = len(segs)
        # pass-through coupling, (3K, 2K); the own-segment blocks are filled per model
        C = np.zeros((3 * K, 2 * K))
        for k, s in enumerate(segs):
            for i, (x, y) in enumerate(s.secondary_xy_m):
                for j in range(k):
                    C[3 * k + i, 2 * j:2 * j + 2] = (-x, y)
        self._pass_through = C
        self._all_circular = all(isinstance(s, CircularSegment) for s in segs)
        self._fast = tuple((s.length_m,) for s in segs) if self._all_circular else None

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def all_circular(self) -> bool:
        """Every segment is a :class:`cbr.model.segment_models.CircularSegment` (q is then linear in b)."""
        return self._all_circular

    def coupling_matrix(self) -> np.ndarray:
        """(3K, 2K) ``q = C b`` (circular models): rows segment-major (k, i), columns (k, theta_x/theta_y)."""
        if not self._all_circular:
            raise ParameterError("model", "exact", "circular segments (the exact q is not linear)")
        C = self._pass_through.copy()
        for k, s in enumerate(self.segments):
            kap = s.calibration.kappa
            for i, (x, y) in enumerate(s.secondary_xy_m):
                C[3 * k + i, 2 * k:2 * k + 2] = (-kap * x, kap * y)
        return C

    def kinematics(self, config, jacobian: bool = True) -> RobotKinematics:
        """q of every segment, the chained poses and (optionally) the spatial Jacobian at ``config`` (K, 2)."""
        K = self.n_segments
        b = _config(config, K)
        Jq = self._pass_through.copy()
        q = (self._pass_through @ b.reshape(-1)).reshape(K, 3)
        poses = [np.eye(4)]
        locals_ = []
        for k, s in enumerate(self.segments):
            ks = s.kinematics(b[k], jacobians=jacobian)
            q[k] += ks.q_m
            if jacobian:
                Jq[3 * k:3 * k + 3, 2 * k:2 * k + 2] = ks.jacobian_q
            poses.append(poses[-1] @ ks.tip_pose)
            locals_.append(ks)
        J = None
        if jacobian:
            J = np.empty((6, 2 * K))
            p_tip = poses[-1][:3, 3]
            for k, ks in enumerate(locals_):
                Rb = poses[k][:3, :3]
                w = Rb @ ks.jacobian_x[3:]
                J[3:, 2 * k:2 * k + 2] = w
                J[:3, 2 * k:2 * k + 2] = Rb @ ks.jacobian_x[:3] + np.cross(w.T, p_tip - poses[k + 1][:3, 3]).T
        return RobotKinematics(q, tuple(poses), J, Jq)

    def q_m(self, config) -> np.ndarray:
        """(K, 3) actuation, m."""
        return self.kinematics(config, jacobian=False).q_m

    def tip_pose(self, config) -> np.ndarray:
        """(4, 4) robot base <- tip GCS."""
        return self.kinematics(config, jacobian=False).tip_pose

    def jacobian(self, config) -> np.ndarray:
        """(6, 2K) spatial Jacobian (see the module docstring)."""
        return self.kinematics(config).jacobian

    def tip_pose_and_jacobian_fast(self, config, R0=None, p0=None):
        """Circular robots only, plain floats: ``(p, R, J)`` with p 3-tuple (m), R 3 row tuples,
        J 6 row lists of 2K entries (same convention as :meth:`jacobian`).

        ``R0`` (3 rows of 3) and ``p0`` (3,) (m), the pose of the robot frame in another frame F
        (default: identity), give ``p``, ``R`` and ``J`` in F instead (the tip pose F <- tip and the
        Jacobian's rows on F's axes)."""
        if not self._all_circular:
            raise ParameterError("model", "exact", "circular segments for the fast path")
        # chain: Rw, pw = base of the current segment in the robot frame (or in F)
        Rw = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) if R0 is None else R0
        pw = (0.0, 0.0, 0.0) if p0 is None else p0
        cols = []  # per segment: (v0, v1, w0, w1, p_end) in robot frame
        if isinstance(config, np.ndarray):
            config = config.reshape(-1, 2).tolist()  # plain floats: numpy scalars are slow here
        for (L,), (u, v) in zip(self._fast, config):
            uu, vv, uv = u * u, v * v, u * v
            t2 = uu + vv
            A, B, C, dA, dB = arc_coefficients(t2)
            Bu, Bv = B * u, B * v
            (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = Rw
            # local columns
            w = 2.0 * L * dB * uv
            lv0 = (L * (B + 2.0 * uu * dB), -w, 2.0 * L * u * dA)
            lv1 = (w, -L * (B + 2.0 * vv * dB), 2.0 * L * v * dA)
            Cuv = C * uv
            lw0 = (Cuv, 1.0 - C * vv, Bv)
            lw1 = (1.0 - C * uu, Cuv, -Bu)
            x, y, z = L * Bu, -L * Bv, L * A
            pe = (pw[0] + a0 * x + a1 * y + a2 * z, pw[1] + b0 * x + b1 * y + b2 * z, pw[2] + c0 * x + c1 * y + c2 * z)
            cols.append((
                (a0 * lv0[0] + a1 * lv0[1] + a2 * lv0[2], b0 * lv0[0] + b1 * lv0[1] + b2 * lv0[2],
                 c0 * lv0[0] + c1 * lv0[1] + c2 * lv0[2]),
                (a0 * lv1[0] + a1 * lv1[1] + a2 * lv1[2], b0 * lv1[0] + b1 * lv1[1] + b2 * lv1[2],
                 c0 * lv1[0] + c1 * lv1[1] + c2 * lv1[2]),
                (a0 * lw0[0] + a1 * lw0[1] + a2 * lw0[2], b0 * lw0[0] + b1 * lw0[1] + b2 * lw0[2],
                 c0 * lw0[0] + c1 * lw0[1] + c2 * lw0[2]),
                (a0 * lw1[0] + a1 * lw1[1] + a2 * lw1[2], b0 * lw1[0] + b1 * lw1[1] + b2 * lw1[2],
                 c0 * lw1[0] + c1 * lw1[1] + c2 * lw1[2]),
                pe,
            ))
            r00, r01, r02 = 1.0 - B * uu, B * uv, A * u
            r11, r12 = 1.0 - B * vv, -A * v
            r20, r21, r22 = -A * u, A * v, 1.0 - B * t2
            Rw = (
                (a0 * r00 + a1 * r01 + a2 * r20, a0 * r01 + a1 * r11 + a2 * r21, a0 * r02 + a1 * r12 + a2 * r22),
                (b0 * r00 + b1 * r01 + b2 * r20, b0 * r01 + b1 * r11 + b2 * r21, b0 * r02 + b1 * r12 + b2 * r22),
                (c0 * r00 + c1 * r01 + c2 * r20, c0 * r01 + c1 * r11 + c2 * r21, c0 * r02 + c1 * r12 + c2 * r22),
            )
            pw = pe
        px, py, pz = pw
        J = [[], [], [], [], [], []]
        for v0, v1, w0, w1, pe in cols:
            dx, dy, dz = px - pe[0], py - pe[1], pz - pe[2]
            for vv_, ww in ((v0, w0), (v1, w1)):
                J[0].append(vv_[0] + ww[1] * dz - ww[2] * dy)
                J[1].append(vv_[1] + ww[2] * dx - ww[0] * dz)
                J[2].append(vv_[2] + ww[0] * dy - ww[1] * dx)
                J[3].append(ww[0])
                J[4].append(ww[1])
                J[5].append(ww[2])
        return pw, Rw, J

    def limit_violations(self, config) -> list[LimitViolation]:
        """Every stroke and bending limit that ``config`` (K, 2) violates (empty: within limits)."""
        b = _config(config, self.n_segments)
        q = self.q_m(b)
        out = []
        for k, lim in enumerate(self.limits):
            th = float(math.hypot(*b[k]))
            if th > lim.max_bending_rad:
                out.append(LimitViolation(k, "bending", th, lim.max_bending_rad))
            for i in range(3):
                if q[k, i] < -lim.pull_stroke_m:
                    out.append(LimitViolation(k, f"q[{i}]", float(q[k, i]), -lim.pull_stroke_m))
                elif q[k, i] > lim.push_stroke_m:
                    out.append(LimitViolation(k, f"q[{i}]", float(q[k, i]), lim.push_stroke_m))
        return out

    def check_limits(self, config) -> None:
        """Raise :class:`LimitError` listing every violated limit."""
        v = self.limit_violations(config)
        if v:
            raise LimitError(v)

    def backbone_curves(self, config, points_per_segment: int = 41) -> list[list[np.ndarray]]:
        """``curves[k]``: backbones 1, 2, 3, p of segment k in the robot frame, base to tip.

        A secondary of segment k is sampled in every segment j <= k it runs
        through (``points_per_segment`` points each, joined at the disks), so
        the primary only in segment k.  Pass-through parts are offset arcs of
        segment j's arc; segment k's own part is the segment model's curve
        with ``points_per_segment`` points per subsegment (odd for the exact
        model).
        """
        K = self.n_segments
        b = _config(config, K)
        kin = self.kinematics(b, jacobian=False)
        out = []
        for k, s in enumerate(self.segments):
            parts: list[list[np.ndarray]] = [[], [], []]
            for j in range(k):
                T = kin.segment_poses[j]
                cj = circular_backbone_curves(b[j, 0], b[j, 1], self.segments[j].length_m, s.secondary_xy_m,
                                              points_per_segment)
                for i in range(3):
                    w = cj[i] @ T[:3, :3].T + T[:3, 3]
                    parts[i].append(w if not parts[i] else w[1:])
            T = kin.segment_poses[k]
            own = s.backbone_curves(b[k], points_per_segment)
            own = [c @ T[:3, :3].T + T[:3, 3] for c in own]
            for i in range(3):
                parts[i].append(own[i] if not parts[i] else own[i][1:])
            out.append([np.vstack(p) for p in parts] + [own[3]])
        return out
