"""The rigid base: a Pinocchio model loaded from a URDF, with the frame that carries the continuum robot.

Frames: **world** is the URDF's root link (Pinocchio's ``universe``).  The
continuum robot's BDS (docs/conventions.md) is attached to the URDF frame
named ``attach_frame`` through a constant mount transform
``transform_attach_from_bds`` (default identity: ``z_b`` along the frame's z
axis, ``x_b`` along its x axis).  Units: m, rad; joint velocities in m/s or
rad/s per the joint type.

Configuration ``q_base`` is Pinocchio's (``model.nq``), its velocity
``q_dot_base`` is in the tangent space (``model.nv``); they coincide for
URDFs without continuous, planar or floating joints.  Per velocity index the
loader derives position limits (``lower_position_limit_v`` /
``upper_position_limit_v``; +-inf where the joint has no limit, e.g. a
continuous joint) and velocity limits (the URDF's ``velocity``).

The visual and collision geometry (:class:`pinocchio.GeometryModel`) are loaded
for the visualiser (``pinocchio.visualize.MeshcatVisualizer(model,
collision_model, visual_model)``).  ``package://`` mesh URIs are resolved in
the URDF's ancestor directories (which covers example-robot-data's layout
under its cmeel prefix) and in any ``package_dirs`` given.

Errors: :class:`UrdfLoadError` names the URDF and Pinocchio's reason;
:class:`AttachFrameError` names the missing frame and lists the available
ones.  Pinocchio's own exceptions never escape.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

import cbr.robots as robots
from cbr.errors import CbrError
from cbr.robots import SHIPPED_BASES

__all__ = [
    "BaseModelError",
    "UrdfLoadError",
    "AttachFrameError",
    "RigidBase",
    "load_base",
    "SHIPPED_BASES",
    "shipped_base_urdf",
    "cmeel_share_file",
    "transform_from_position_rpy",
    "DEFAULT_JOINT_VELOCITY",
]

#: Velocity limit (m/s or rad/s) used for a joint whose URDF gives none (velocity <= 0 or missing).
DEFAULT_JOINT_VELOCITY = 1.0
#: How many ancestor directories of the URDF are searched for ``package://`` URIs.
PACKAGE_SEARCH_DEPTH = 6



class BaseModelError(CbrError, ValueError):
    """A rigid-base model cannot be built; ``urdf_path`` names the URDF."""

    def __init__(self, message: str, urdf_path: str):
        self.urdf_path = urdf_path
        super().__init__(message)


class UrdfLoadError(BaseModelError):
    """The URDF (or its geometry) does not load; ``reason`` is Pinocchio's / the parser's message."""

    def __init__(self, urdf_path: str, reason: str, what: str = "model"):
        self.reason, self.what = reason, what
        super().__init__(f"URDF {urdf_path!s}: cannot load the {what}: {reason}", str(urdf_path))


class AttachFrameError(BaseModelError):
    """The attach frame does not exist in the URDF; ``available_frames`` lists the frames that do."""

    def __init__(self, urdf_path: str, frame: str, available_frames: Sequence[str]):
        self.frame, self.available_frames = frame, tuple(available_frames)
        super().__init__(f"URDF {urdf_path!s}: no frame named {frame!r} to attach the continuum robot to; "
                         f"available frames: {', '.join(self.available_frames)}", str(urdf_path))


def transform_from_position_rpy(position_m: Sequence[float], rpy_rad: Sequence[float]) -> np.ndarray:
    """(4, 4) transform with translation ``position_m`` and rotation Rz(yaw) Ry(pitch) Rx(roll) (URDF rpy)."""
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(*(float(a) for a in rpy_rad))
    T[:3, 3] = [float(x) for x in position_m]
    return T


def shipped_base_urdf(name: str = "stage4") -> tuple[Path, str]:
    """(URDF path, attach frame) of a base shipped in ``cbr/robots/base`` (:mod:`cbr.robots`)."""
    if name not in SHIPPED_BASES:
        raise BaseModelError(f"no shipped base named {name!r}; shipped: {', '.join(SHIPPED_BASES)}", name)
    return robots.shipped_base_urdf(name)


def cmeel_share_file(relative: str) -> Path | None:
    """``<cmeel prefix>/share/<relative>`` if a cmeel wheel installed it (e.g. example-robot-data), else None.

    The cmeel prefix is ``<site-packages>/cmeel.prefix``; every ``sys.path``
    entry is tried.
    """
    for entry in sys.path:
        p = Path(entry) / "cmeel.prefix" / "share" / relative
        if p.is_file():
            return p
    return None


def _package_dirs(urdf: Path, extra: Sequence[str | Path] | None) -> list[str]:
    dirs = [str(Path(d)) for d in (extra or ())]
    parent = urdf.resolve().parent
    for _ in range(PACKAGE_SEARCH_DEPTH):
        dirs.append(str(parent))
        if parent.parent == parent:
            break
        parent = parent.parent
    return dirs


@dataclass(frozen=True, eq=False)
class RigidBase:
    """A loaded rigid base (see the module docstring).  Build with :func:`load_base`."""

    urdf_path: Path
    attach_frame: str
    model: pin.Model
    visual_model: pin.GeometryModel | None
    collision_model: pin.GeometryModel | None
    attach_frame_id: int
    transform_attach_from_bds: np.ndarray  # (4, 4) constant mount: attach frame <- BDS
    lower_position_limit_v: np.ndarray  # (nv,) per velocity index, -inf where unlimited
    upper_position_limit_v: np.ndarray  # (nv,)
    velocity_limit: np.ndarray  # (nv,) > 0
    q_index_of_v: np.ndarray  # (nv,) the q index of a bounded 1-DoF joint's coordinate, -1 otherwise
    joint_names_v: tuple[str, ...]  # (nv,) name of the joint owning each velocity index

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    @property
    def euclidean(self) -> bool:
        """True when q and v coincide (no continuous, planar or floating joints): q_next = q + v dt."""
        return self.model.nq == self.model.nv

    def frame_names(self) -> tuple[str, ...]:
        """Every frame of the model (links, joints, fixed joints), in Pinocchio's order."""
        return tuple(f.name for f in self.model.frames)

    def neutral(self) -> np.ndarray:
        """(nq,) Pinocchio's neutral configuration (clipped into the position limits)."""
        q = pin.neutral(self.model)
        idx = self.q_index_of_v >= 0
        qi = self.q_index_of_v[idx]
        q[qi] = np.clip(q[qi], self.lower_position_limit_v[idx], self.upper_position_limit_v[idx])
        return q

    def home(self) -> np.ndarray:
        """(nq,) the start configuration of a session: the middle of every bounded joint's range (room to
        move both ways), Pinocchio's neutral for the others."""
        q = pin.neutral(self.model)
        idx = self.q_index_of_v >= 0
        q[self.q_index_of_v[idx]] = 0.5 * (self.lower_position_limit_v[idx] + self.upper_position_limit_v[idx])
        return q

    def locked(self, q_base: np.ndarray) -> "RigidBase":
        """The same base with every joint locked at ``q_base`` (nq,): nq = nv = 0, the attach frame where
        ``q_base`` puts it (Pinocchio's ``buildReducedModel``).  Visual geometry is reduced too."""
        q = np.asarray(q_base, dtype=float)
        if q.shape != (self.nq,) or not np.all(np.isfinite(q)):
            raise CbrError(f"q_base = {q_base!r}: expected {self.nq} finite base coordinates")
        joints = list(range(1, self.model.njoints))
        if self.visual_model is not None:
            model, (visual, collision) = pin.buildReducedModel(self.model, [self.visual_model, self.collision_model],
                                                               joints, q)
        else:
            model, visual, collision = pin.buildReducedModel(self.model, joints, q), None, None
        return _from_model(self.urdf_path, self.attach_frame, model, visual, collision, self.transform_attach_from_bds)

    def integrate(self, q_base: np.ndarray, v_times_dt: np.ndarray) -> np.ndarray:
        """Configuration reached from ``q_base`` (nq,) by the tangent displacement ``v_times_dt`` (nv,)."""
        if self.euclidean:
            return q_base + v_times_dt
        return pin.integrate(self.model, q_base, v_times_dt)

    def position_limit_violations(self, q_base: np.ndarray) -> list[str]:
        """Human-readable list of the joint position limits ``q_base`` violates (empty: none)."""
        out = []
        for iv, iq in enumerate(self.q_index_of_v):
            if iq < 0:
                continue
            x, lo, hi = float(q_base[iq]), self.lower_position_limit_v[iv], self.upper_position_limit_v[iv]
            if x < lo or x > hi:
                out.append(f"joint {self.joint_names_v[iv]}: q = {x:.9g} outside [{lo:.9g}, {hi:.9g}]")
        return out


def load_base(urdf_path: str | Path, attach_frame: str, *, package_dirs: Sequence[str | Path] | None = None,
              transform_attach_from_bds: np.ndarray | None = None, geometry: bool = True) -> RigidBase:
    """Load a URDF base with Pinocchio and locate the frame carrying the continuum robot.

    ``transform_attach_from_bds`` (4, 4, m): constant pose of the continuum
    robot's BDS in ``attach_frame`` (default identity).  ``geometry=False``
    skips the visual/collision models (faster; ``visual_model`` is None).
    Raises :class:`UrdfLoadError` or :class:`AttachFrameError`.
    """
    path = Path(urdf_path)
    if not path.is_file():
        raise UrdfLoadError(str(path), "no such file")
    try:
        if geometry:
            model, collision, visual = pin.buildModelsFromUrdf(str(path),
                                                               package_dirs=_package_dirs(path, package_dirs))
        else:
            model, collision, visual = pin.buildModelFromUrdf(str(path)), None, None
    except (ValueError, RuntimeError, OSError) as exc:  # how Pinocchio/urdfdom/coal report parse and mesh errors
        what = "model" if "valid URDF" in str(exc) or not geometry else "model or its geometry"
        raise UrdfLoadError(str(path), str(exc).strip(), what) from exc
    M = np.eye(4) if transform_attach_from_bds is None else np.array(transform_attach_from_bds, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)) \
            or not np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9) \
            or not np.allclose(M[3], (0.0, 0.0, 0.0, 1.0)):
        raise BaseModelError(f"transform_attach_from_bds = {transform_attach_from_bds!r} is not a rigid transform "
                             "(4x4, orthonormal rotation, last row 0 0 0 1)", str(path))
    return _from_model(path, attach_frame, model, visual, collision, M)


def _from_model(path: Path, attach_frame, model: pin.Model, visual, collision, M: np.ndarray) -> RigidBase:
    names = tuple(f.name for f in model.frames)
    if not isinstance(attach_frame, str) or not model.existFrame(attach_frame):
        raise AttachFrameError(str(path), str(attach_frame), names)
    fid = model.getFrameId(attach_frame)
    nv = model.nv
    lo = np.full(nv, -math.inf)
    hi = np.full(nv, math.inf)
    vmax = np.array(model.velocityLimit, dtype=float).copy()
    qidx = np.full(nv, -1, dtype=int)
    jnames = [""] * nv
    for j in range(1, model.njoints):
        jm = model.joints[j]
        for k in range(jm.nv):
            jnames[jm.idx_v + k] = model.names[j]
        if jm.nq == 1 and jm.nv == 1:  # revolute / prismatic: a bounded coordinate
            l, u = float(model.lowerPositionLimit[jm.idx_q]), float(model.upperPositionLimit[jm.idx_q])
            if l < u:
                lo[jm.idx_v], hi[jm.idx_v] = l, u
                qidx[jm.idx_v] = jm.idx_q
    bad = ~(np.isfinite(vmax) & (vmax > 0.0))
    vmax[bad] = DEFAULT_JOINT_VELOCITY
    return RigidBase(path, attach_frame, model, visual, collision, fid, M, lo, hi, vmax, qidx, tuple(jnames))
