"""Whole-robot kinematics: a rigid base (URDF, Pinocchio) carrying the continuum robot, and its IK.

* :mod:`cbr.kinematics.base`: the rigid base loaded from a URDF (:func:`load_base`,
  :class:`RigidBase`), with the frame that carries the continuum robot.
* :mod:`cbr.kinematics.wholebody`: base plus :class:`cbr.model.multisegment.MultiSegmentRobot`
  (:class:`WholeBodyRobot`): tip pose and spatial Jacobian in the world frame.
* :mod:`cbr.kinematics.ik`: differential inverse kinematics inside every limit, for
  teleoperation (:class:`DifferentialIK`).

SI units (m, rad); frames in docs/conventions.md.
"""

from cbr.kinematics.base import BaseModelError, RigidBase, load_base, shipped_base_urdf
from cbr.kinematics.ik import DifferentialIK, IKResult, IKStep, InfeasibleConfigurationError
from cbr.kinematics.wholebody import WholeBodyKinematics, WholeBodyRobot

__all__ = [
    "RigidBase",
    "load_base",
    "shipped_base_urdf",
    "WholeBodyRobot",
    "WholeBodyKinematics",
    "DifferentialIK",
    "IKStep",
    "IKResult",
    "InfeasibleConfigurationError",
    "BaseModelError",
]
