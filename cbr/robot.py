"""The entry object: a whole robot (rigid base + segments) from its description, on either model.

>>> import cbr
>>> robot = cbr.load_robot("xu-simaan-7.5mm")                 # circular model, the controller's calibration
>>> b = [cbr.bending_vector_from_psi(*map(math.radians, (60.0, 15.0)))]   # (K, 2) rad
>>> q = robot.q_m(b)                                           # (K, 3) m
>>> exact = robot.with_model("exact")
>>> bool(abs(exact.bending_from_actuation(exact.q_m(b)).bending_rad - b).max() < 1e-9)
True

A configuration is ``bending_rad`` (K, 2): one bending vector
``(theta_x, theta_y)`` per segment, proximal first (:mod:`cbr.model.circular`),
plus the base's joints ``q_base`` (Pinocchio's, ``nq``; default: the base's
home).  Poses are ``transform_world_from_*`` (4, 4), m; Jacobians are spatial,
rows ``(v, omega)`` in world axes (docs/conventions.md).  The exact model's
solves and loads of one segment are reached through :meth:`Robot.exact_solution`,
:meth:`Robot.deflect` and :meth:`Robot.restore`; the layers below
(:mod:`cbr.model`, :mod:`cbr.statics`, :mod:`cbr.kinematics`) stay importable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbr.description import RobotDescription, load_description
from cbr.errors import ConvergenceError, ParameterError
from cbr.kinematics.wholebody import WholeBodyKinematics, WholeBodyRobot
from cbr.model.circular import Calibration
from cbr.model.multisegment import LimitViolation, MultiSegmentRobot, SegmentLimits
from cbr.model.segment import SegmentSolution
from cbr.model.segment_models import MODELS, ExactSegment, Segment
from cbr.robots import DEFAULT_ROBOT
from cbr.statics.estimation import wrench_from_bds
from cbr.statics.segment_loads import LoadedSegment, deflect_segment, restore_segment

__all__ = ["ActuationSolution", "Robot", "load_robot", "ACTUATION_TOL_M", "OUT_OF_PLANE_TOL"]

#: Gauss-Newton on q(b) stops when the step in the bending vector is below this (rad).
ACTUATION_STEP_TOL_RAD = 1e-12
#: A forward solve whose actuation the bend reproduces to within this (m) is consistent.
ACTUATION_TOL_M = 1e-9
#: Relative size of a wrench's out-of-plane part the planar statics refuse above.
OUT_OF_PLANE_TOL = 1e-9


@dataclass(frozen=True)
class ActuationSolution:
    """The bend of every segment for given actuation ``q_m`` (the forward problem).

    ``bending_rad`` (K, 2) is the bend whose actuation under the robot's model
    is nearest to the requested ``q_m`` (least squares); ``q_model_m`` (K, 3)
    is that actuation and ``residual_m`` its largest difference from the
    request: the part of ``q_m`` no bend reproduces under this model (for the
    circular model, the redundant common mode of each segment).
    """

    bending_rad: np.ndarray
    q_m: np.ndarray
    q_model_m: np.ndarray
    residual_m: float
    iterations: int

    @property
    def consistent(self) -> bool:
        """True when the model reproduces ``q_m`` to :data:`ACTUATION_TOL_M`."""
        return self.residual_m <= ACTUATION_TOL_M


class Robot:
    """A robot of K segments on a rigid base, on the ``"circular"`` or ``"exact"`` segment model.

    ``plant=True`` builds the description's simulated plant (its calibration
    and pitch radius) instead of the controller's model.  ``geometry=True``
    also loads the base's visual geometry (for a viewer).
    """

    def __init__(self, description: RobotDescription, model: str = "circular", *, plant: bool = False,
                 geometry: bool = False):
        if not isinstance(description, RobotDescription):
            raise ParameterError("description", description,
                                 "a cbr.description.RobotDescription (cbr.load_description)")
        if model not in MODELS:
            raise ParameterError("model", model, " or ".join(repr(m) for m in MODELS))
        self.description = description
        self.model = model
        self.plant = bool(plant)
        self.whole_body = WholeBodyRobot.from_description(description, model=model, plant=plant, geometry=geometry)

    # ------------------------------------------------------------------ what it is

    @property
    def name(self) -> str:
        return self.description.name

    @property
    def continuum(self) -> MultiSegmentRobot:
        """The segments chained on the BDS (:class:`cbr.model.multisegment.MultiSegmentRobot`)."""
        return self.whole_body.continuum

    @property
    def segments(self) -> tuple[Segment, ...]:
        return self.continuum.segments

    @property
    def n_segments(self) -> int:
        return self.continuum.n_segments

    @property
    def nq_base(self) -> int:
        return self.whole_body.nq_base

    @property
    def nv(self) -> int:
        """Velocity dimension: the base's ``nv`` plus two per segment."""
        return self.whole_body.nv

    @property
    def limits(self) -> tuple[SegmentLimits, ...]:
        return self.continuum.limits

    @property
    def calibration(self) -> tuple[Calibration, ...]:
        """Per segment, the calibration this model uses (the plant's with ``plant=True``)."""
        return tuple(s.plant_calibration if self.plant else s.calibration for s in self.description.segments)

    @property
    def home_q_base(self) -> np.ndarray:
        """(nq,) the base's home configuration (mid-range where limited)."""
        return self.whole_body.base.home()

    def with_model(self, model: str, plant: bool | None = None) -> "Robot":
        """The same description on another model (or as the plant)."""
        return Robot(self.description, model, plant=self.plant if plant is None else plant)

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, model={self.model!r}{', plant=True' if self.plant else ''}: "
                f"{self.n_segments} segment{'s' if self.n_segments != 1 else ''}, base nq = {self.nq_base})")

    # ------------------------------------------------------------------ kinematics

    def _b(self, bending_rad) -> np.ndarray:
        return self.whole_body.checked_bending(bending_rad)

    def _q_base(self, q_base) -> np.ndarray:
        return self.home_q_base if q_base is None else self.whole_body.checked_q_base(q_base)

    def q_m(self, bending_rad) -> np.ndarray:
        """(K, 3) actuation of every segment's secondaries (m, ``q = L_i - L``) at ``bending_rad`` (K, 2)."""
        return self.continuum.q_m(self._b(bending_rad))

    def kinematics(self, bending_rad, q_base=None) -> WholeBodyKinematics:
        """Every base frame, the BDS, each segment's base and the tip, in the world."""
        return self.whole_body.forward_kinematics(self._q_base(q_base), self._b(bending_rad))

    def tip_pose(self, bending_rad, q_base=None) -> np.ndarray:
        """(4, 4) world <- tip (the last segment's gripper frame GCS), m."""
        return self.whole_body.transform_world_from_tip(self._q_base(q_base), self._b(bending_rad))

    def jacobian(self, bending_rad, q_base=None) -> np.ndarray:
        """(6, nv) spatial Jacobian of the tip: rows ``(v, omega)`` in world axes; columns base, then segments."""
        return self.whole_body.jacobian(self._q_base(q_base), self._b(bending_rad))

    def backbone_curves(self, bending_rad, q_base=None, points_per_segment: int = 41) -> list[list[np.ndarray]]:
        """Per segment, backbones 1, 2, 3, p as (n, 3) points in the world (m), base to tip."""
        return self.whole_body.backbone_curves_world(self._q_base(q_base), self._b(bending_rad), points_per_segment)

    def limit_violations(self, bending_rad) -> list[LimitViolation]:
        """Every stroke and bending limit that ``bending_rad`` exceeds (empty when within)."""
        return self.continuum.limit_violations(self._b(bending_rad))

    # ------------------------------------------------------------------ the forward problem

    def bending_from_actuation(self, q_m, start_bending_rad=None, max_iterations: int = 30) -> ActuationSolution:
        """The bend for given actuation ``q_m`` (K, 3) m: Gauss-Newton on this model's ``q(b)``.

        Linear in ``b`` for the circular model (one step); for the exact model a
        few steps from the circular answer.  See :class:`ActuationSolution`.
        """
        K = self.n_segments
        try:
            q = np.asarray(q_m, dtype=float).reshape(K, 3)
        except (TypeError, ValueError):
            raise ParameterError("q_m", q_m, f"actuation of shape ({K}, 3) in m") from None
        if not np.all(np.isfinite(q)):
            raise ParameterError("q_m", q_m, "finite lengths in m")
        if start_bending_rad is None:
            start = self if self.model == "circular" else self.with_model("circular", plant=self.plant)
            b = _least_squares_step(start.continuum, np.zeros((K, 2)), q)[0]
        else:
            b = self._b(start_bending_rad).copy()
        for it in range(1, max_iterations + 1):
            b_new, q_model = _least_squares_step(self.continuum, b, q)
            step = float(np.abs(b_new - b).max())
            b = b_new
            if step <= ACTUATION_STEP_TOL_RAD or self.model == "circular":
                break
        else:
            raise ConvergenceError("actuation -> bend did not converge", step, max_iterations, float(np.abs(b).max()))
        q_model = self.continuum.q_m(b)
        return ActuationSolution(b, q, q_model, float(np.abs(q_model - q).max()), it)

    def tip_pose_from_actuation(self, q_m, q_base=None) -> np.ndarray:
        """(4, 4) world <- tip for actuation ``q_m`` (K, 3) m (:meth:`bending_from_actuation`)."""
        return self.tip_pose(self.bending_from_actuation(q_m).bending_rad, q_base)

    # ------------------------------------------------------------------ exact solves and loads

    def exact_solution(self, bending_rad, segment: int = 0) -> SegmentSolution | None:
        """The exact elliptic solution of one segment at its bend (None when straight).

        Shapes, backbone forces and moments, lengths: :class:`cbr.model.segment.SegmentSolution`.
        """
        seg = self._exact_segment(segment)
        return seg.solution(self._b(bending_rad)[segment])

    def deflect(self, bending_rad, force_bds_n, moment_bds_nm=(0.0, 0.0, 0.0)) -> LoadedSegment:
        """The exact equilibrium under a tip wrench, the actuation held at the unloaded bend's.

        One-segment robots; the wrench (N, N m) in the BDS, in the bending plane
        (the paper's planar statics).  The loaded tip: ``tip_position_m`` (BDS).
        """
        sol, wrench = self._loaded_start(bending_rad, force_bds_n, moment_bds_nm)
        return deflect_segment(sol.backbone_lengths_m[:3], wrench, sol.geometry, sol)

    def restore(self, bending_rad, force_bds_n, moment_bds_nm=(0.0, 0.0, 0.0),
                target: str = "orientation") -> LoadedSegment:
        """Shape restoration (paper Sec. 5): the actuation that keeps the unloaded tip's
        ``"orientation"`` (or ``"position-exact"``) under the wrench; lengths in ``backbone_lengths_m``.

        The redundancy is resolved as the exact model's (mode 1 unless built otherwise).
        """
        sol, wrench = self._loaded_start(bending_rad, force_bds_n, moment_bds_nm)
        return restore_segment(sol, wrench, target, self._exact_segment(0).resolution)

    def _exact_segment(self, segment: int) -> ExactSegment:
        if not (isinstance(segment, int) and 0 <= segment < self.n_segments):
            raise ParameterError("segment", segment, f"an index in [0, {self.n_segments - 1}]")
        seg = self.segments[segment]
        if not isinstance(seg, ExactSegment):
            seg = self.with_model("exact").segments[segment]
        return seg

    def _loaded_start(self, bending_rad, force_bds_n, moment_bds_nm):
        if self.n_segments != 1:
            raise ParameterError("robot", self.name, "a one-segment robot for the planar tip-load statics")
        b = self._b(bending_rad)
        sol = self.exact_solution(b)
        if sol is None:
            raise ParameterError("bending_rad", b.tolist(), "a bent configuration (the bending plane is undefined "
                                 "at straight)")
        wrench, out = wrench_from_bds(force_bds_n, sol.delta_rad, moment_bds_nm)
        scale = max(1.0, float(np.abs(np.concatenate([np.ravel(force_bds_n), np.ravel(moment_bds_nm)])).max()))
        if float(np.abs(out).max()) > OUT_OF_PLANE_TOL * scale:
            raise ParameterError("force_bds_n / moment_bds_nm", (list(force_bds_n), list(moment_bds_nm)),
                                 f"a wrench in the bending plane (delta = {math.degrees(sol.delta_rad):.4g} deg); "
                                 f"out-of-plane part {out.tolist()}")
        return sol, wrench


def _least_squares_step(continuum: MultiSegmentRobot, b: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step of ``q(b) = q`` from ``b``: (new b, q at the old b)."""
    kin = continuum.kinematics(b, jacobian=True)
    db = np.linalg.lstsq(kin.jacobian_q, (q - kin.q_m).reshape(-1), rcond=None)[0]
    return b + db.reshape(b.shape), kin.q_m


def load_robot(robot: str | Path = DEFAULT_ROBOT, model: str = "circular", *, plant: bool = False,
               geometry: bool = False) -> Robot:
    """A :class:`Robot` from a shipped robot's name (``cbr.robots.shipped_robots()``) or a description file."""
    return Robot(load_description(robot), model, plant=plant, geometry=geometry)
