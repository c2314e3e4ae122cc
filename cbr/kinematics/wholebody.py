"""Whole-robot model: a rigid base (Pinocchio, :mod:`cbr.kinematics.base`) carrying a multi-segment continuum robot.

Configuration: the base's ``q_base`` (Pinocchio's, ``nq``) and the segments'
bending vectors ``b`` (K, 2) rad (:mod:`cbr.model.multisegment`).  Velocity
``x_dot = (q_dot_base (nv_base), b_dot.ravel() (2K))``, ``nv = nv_base + 2K``.

Frames (docs/conventions.md): **world** = the URDF's root link.  The robot's
BDS is ``transform_world_from_bds = T_world_attach(q_base) T_attach_bds``
(``T_attach_bds`` constant, see :class:`cbr.kinematics.base.RigidBase`); the continuum
tip (GCS of the last segment) is ``T_world_tip = T_world_bds T_bds_tip(b)``.

Whole-robot spatial Jacobian ``J`` (6, nv): rows ``(v, omega)`` in world
axes, ``v`` the velocity of the tip point (Pinocchio's
``LOCAL_WORLD_ALIGNED`` convention, the same as :mod:`cbr.model.multisegment`).
With ``J_a = (J_a_v; J_a_w)`` Pinocchio's frame Jacobian of the attach frame
(its origin ``p_a``), ``R_bds`` the BDS axes in the world and ``J_c`` the
continuum's spatial Jacobian in BDS::

    J = [ J_a_v - [p_tip - p_a]x J_a_w    R_bds J_c_v ]
        [ J_a_w                           R_bds J_c_w ]

Why compose outside Pinocchio instead of an equivalent rigid chain inside it
---------------------------------------------------------------------------
* A constant-curvature segment is not a kinematic chain of independent
  joints: its usual rigid equivalent (rotate delta, rotate theta/2,
  translate the chord, rotate theta/2, rotate -delta) has 5 joints coupled to
  2 DoF, singular at straight (delta undefined), exactly where the
  singularity-free bending vector ``b`` is used.  The chain's Jacobian
  would still have to be mapped to ``b`` by a hand-written chain rule.
* The exact (elliptic) model is not a rigid chain at all; composing keeps
  one code path for both segment models.
* Limits of the continuum (strokes ``q = C b`` coupled across segments,
  bending ``|b_k|``) live in ``b``, not in joint coordinates of a chain.
* It is fast: one Pinocchio frame Jacobian plus a (6, 2K) product (see
  ``bench/bench_base.py``).
Pinocchio still owns everything rigid: URDF parsing, FK of every frame,
joint limits, visual geometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

from cbr.errors import ParameterError
from cbr.kinematics.base import RigidBase, load_base, shipped_base_urdf, transform_from_position_rpy
from cbr.model.multisegment import MultiSegmentRobot

__all__ = ["WholeBodyKinematics", "WholeBodyRobot"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class WholeBodyKinematics:
    """Poses of every frame at one configuration; (4, 4) homogeneous, m, world <- frame."""

    transform_world_from_frame: dict[str, np.ndarray]  # every Pinocchio frame of the base
    transform_world_from_bds: np.ndarray  # the continuum robot's base disk
    transform_world_from_segment: tuple[np.ndarray, ...]  # K + 1: BDS of segment k, last = tip (GCS)
    q_m: np.ndarray  # (K, 3) actuation of the secondaries, m

    @property
    def transform_world_from_tip(self) -> np.ndarray:
        return self.transform_world_from_segment[-1]


class WholeBodyRobot:
    """A :class:`cbr.kinematics.base.RigidBase` carrying a :class:`cbr.model.multisegment.MultiSegmentRobot`
    (module docstring)."""

    def __init__(self, base: RigidBase, continuum: MultiSegmentRobot):
        if not isinstance(base, RigidBase):
            raise ParameterError("base", base, "a cbr.kinematics.base.RigidBase (cbr.kinematics.base.load_base)")
        if not isinstance(continuum, MultiSegmentRobot):
            raise ParameterError("continuum", continuum, "a cbr.model.multisegment.MultiSegmentRobot")
        self.base = base
        self.continuum = continuum
        self.model = base.model
        self.data = base.model.createData()
        self.nq_base = base.model.nq
        self.nv_base = base.model.nv
        self.n_segments = continuum.n_segments
        self.nv = self.nv_base + 2 * self.n_segments
        M = base.transform_attach_from_bds
        self._mount_identity = bool(np.array_equal(M, np.eye(4)))
        self._R_attach_bds = M[:3, :3].copy()
        self._p_attach_bds = M[:3, 3].copy()
        self._fast = continuum.all_circular
        # preallocated outputs of tip_pose_and_jacobian
        self._pose = np.eye(4)
        self._jac = np.zeros((6, self.nv))

    @classmethod
    def from_description(cls, description, urdf_path: str | Path | None = None, attach_frame: str | None = None, *,
                         model: str = "circular", plant: bool = False,
                         package_dirs: Sequence[str | Path] | None = None,
                         geometry: bool = True) -> "WholeBodyRobot":
        """Build from a :class:`cbr.description.RobotDescription` and a URDF.

        The URDF and attach frame default to the description's ``[base]``
        ``urdf`` and ``attach_frame``; its pose (``position_mm``, ``rpy_deg``)
        is applied as the mount ``T_attach_bds`` (pose of the BDS in the
        attach frame).  A description without a base URDF gets the shipped
        fixed base (``cbr/robots/base/fixed.urdf``, no joints: world = the mount).
        """
        urdf_path = urdf_path if urdf_path is not None else description.base_urdf
        attach_frame = attach_frame if attach_frame is not None else description.base_attach_frame
        if urdf_path is None and attach_frame is None:  # no [base] urdf: the shipped fixed base (nq = 0)
            urdf_path, attach_frame = shipped_base_urdf("fixed")
        if urdf_path is None or attach_frame is None:
            raise ParameterError("base.urdf", urdf_path,
                                 f"a URDF and attach frame, given or in {description.source}'s [base] table")
        mount = transform_from_position_rpy(description.base_position_m, description.base_rpy_rad)
        base = load_base(urdf_path, attach_frame, package_dirs=package_dirs, transform_attach_from_bds=mount,
                         geometry=geometry)
        return cls(base, description.build(model, plant=plant))

    # ------------------------------------------------------------------ checks

    def checked_q_base(self, q_base) -> np.ndarray:
        """``q_base`` as a (nq,) float array; ParameterError unless finite and of that shape."""
        q = np.asarray(q_base, dtype=float)
        if q.shape != (self.nq_base,) or not np.all(np.isfinite(q)):
            raise ParameterError("q_base", q_base, f"{self.nq_base} finite base coordinates (Pinocchio's q)")
        return q

    def checked_bending(self, b) -> np.ndarray:
        """``b`` as a (K, 2) float array of bending vectors (rad); ParameterError unless finite and of that shape."""
        try:
            a = np.asarray(b, dtype=float).reshape(self.n_segments, 2)
        except (TypeError, ValueError):
            K = self.n_segments
            raise ParameterError("b", b, f"{K} bending vectors (theta_x, theta_y) rad, shape ({K}, 2)") from None
        if not np.all(np.isfinite(a)):
            raise ParameterError("b", b, "finite angles in rad")
        return a

    # ------------------------------------------------------------------ kinematics

    def forward_kinematics(self, q_base, b) -> WholeBodyKinematics:
        """Every base frame, the BDS, every segment's base and the tip, in the world."""
        q, bb = self.checked_q_base(q_base), self.checked_bending(b)
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacements(m, d)
        frames = {f.name: d.oMf[i].homogeneous.copy() for i, f in enumerate(m.frames)}
        T_bds = d.oMf[self.base.attach_frame_id].homogeneous @ self.base.transform_attach_from_bds
        kin = self.continuum.kinematics(bb, jacobian=False)
        segs = tuple(T_bds @ T for T in kin.segment_poses)
        return WholeBodyKinematics(frames, T_bds, segs, kin.q_m)

    def transform_world_from_tip(self, q_base, b) -> np.ndarray:
        """(4, 4) world <- continuum tip (GCS of the last segment)."""
        return self.tip_pose_and_jacobian(q_base, b)[0].copy()

    def jacobian(self, q_base, b) -> np.ndarray:
        """(6, nv) whole-robot spatial Jacobian (module docstring), a new array."""
        return self.tip_pose_and_jacobian(q_base, b)[1].copy()

    def tip_pose_and_jacobian(self, q_base, b) -> tuple[np.ndarray, np.ndarray]:
        """``(transform_world_from_tip (4, 4), J (6, nv))`` for ``q_base`` (nq,) and ``b`` (K, 2).

        The fast path (no validation beyond shapes Pinocchio checks): the two
        arrays are preallocated and **overwritten by the next call**; copy them
        to keep them.
        """
        T, J, nvb = self._pose, self._jac, self.nv_base
        if self._fast:
            bl = np.asarray(b, dtype=float).reshape(-1, 2).tolist()
            p, R, J[:] = self.tip_pose_and_jacobian_lists(np.asarray(q_base, dtype=float), bl)
            T[:3, :3] = R
            T[:3, 3] = p
            return T, J
        m, d, fid = self.model, self.data, self.base.attach_frame_id
        Ja = pin.computeFrameJacobian(m, d, q_base, fid, _LWA)  # also updates d.oMf[fid]
        oMf = d.oMf[fid]
        Ra = oMf.rotation
        pa = oMf.translation
        if self._mount_identity:
            Rb, pb = Ra, pa
        else:
            Rb = Ra @ self._R_attach_bds
            pb = pa + Ra @ self._p_attach_bds
        kin = self.continuum.kinematics(np.asarray(b, dtype=float).reshape(-1, 2))
        Rt, pt, Jc = kin.tip_pose[:3, :3], kin.tip_pose[:3, 3], kin.jacobian
        np.matmul(Rb, Rt, out=T[:3, :3])
        p = pb + Rb @ pt
        T[:3, 3] = p
        rx, ry, rz = (p - pa).tolist()
        S = np.array(((0.0, -rz, ry), (rz, 0.0, -rx), (-ry, rx, 0.0)))
        np.subtract(Ja[:3], S @ Ja[3:], out=J[:3, :nvb])
        J[3:, :nvb] = Ja[3:]
        np.matmul(Rb, Jc[:3], out=J[:3, nvb:])
        np.matmul(Rb, Jc[3:], out=J[3:, nvb:])
        return T, J

    def tip_pose_and_jacobian_lists(self, q_base: np.ndarray, b_pairs) -> tuple[list, list, np.ndarray]:
        """Circular continuum only: ``(p (3,) m, R (3 rows of 3), J (6, nv))`` of the tip in the world,
        p and R as plain floats, J a new array (what :meth:`tip_pose_and_jacobian` returns for a circular
        continuum).  ``q_base``
        (nq,) array, ``b_pairs`` K pairs of floats (rad).  For the 1 kHz controller: the chain is
        composed in plain floats (small-array calls cost ~1 us each)."""
        m, d, fid = self.model, self.data, self.base.attach_frame_id
        Jl = pin.computeFrameJacobian(m, d, q_base, fid, _LWA).tolist()
        oMf = d.oMf[fid]
        pa = oMf.translation.tolist()
        if self._mount_identity:
            Rb, pb = oMf.rotation.tolist(), pa
        else:
            H = oMf.homogeneous @ self.base.transform_attach_from_bds
            Rb, pb = H[:3, :3].tolist(), H[:3, 3].tolist()
        p, R, Jc = self.continuum.tip_pose_and_jacobian_fast(b_pairs, Rb, pb)
        rx, ry, rz = p[0] - pa[0], p[1] - pa[1], p[2] - pa[2]
        vx, vy, vz, wx, wy, wz = Jl
        J = np.array((
            [a - (ry * c - rz * bb) for a, bb, c in zip(vx, wy, wz)] + Jc[0],
            [a - (rz * c - rx * bb) for a, c, bb in zip(vy, wx, wz)] + Jc[1],
            [a - (rx * c - ry * bb) for a, bb, c in zip(vz, wx, wy)] + Jc[2],
            wx + Jc[3], wy + Jc[4], wz + Jc[5]))
        return p, R, J

    def backbone_curves_world(self, q_base, b, points_per_segment: int = 41) -> list[list[np.ndarray]]:
        """:meth:`cbr.model.multisegment.MultiSegmentRobot.backbone_curves` in the world frame (m)."""
        q, bb = self.checked_q_base(q_base), self.checked_bending(b)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.base.attach_frame_id)
        T = self.data.oMf[self.base.attach_frame_id].homogeneous @ self.base.transform_attach_from_bds
        R, p = T[:3, :3], T[:3, 3]
        return [[c @ R.T + p for c in seg] for seg in self.continuum.backbone_curves(bb, points_per_segment)]
