"""cbr: kinestatics of multi-backbone continuum robots (Xu and Simaan, J. Mech. Robot. 2010).

A user starts from a robot:

>>> import math, cbr
>>> robot = cbr.load_robot("xu-simaan-7.5mm")          # or a path to a description (TOML)
>>> b = [cbr.bending_vector_from_psi(math.radians(60.0), math.radians(15.0))]
>>> T = robot.tip_pose(b)                              # (4, 4) world <- tip, m
>>> round(float(robot.q_m(b)[0, 0]) * 1e3, 3)          # backbone 1's actuation, mm
-6.411

The layers below stay importable from their modules: :mod:`cbr.model` (the
exact elliptic and the circular segment models), :mod:`cbr.statics` (tip
loads, estimation, compensation), :mod:`cbr.kinematics` (rigid base,
whole-robot kinematics and IK), :mod:`cbr.description` (robot files) and
:mod:`cbr.robots` (the shipped ones).  SI units inside (m, rad, N, N m);
frames and signs in docs/conventions.md; this face in docs/api.md.
"""

import importlib
import warnings

from cbr.description import RobotDescription, RobotFileError, load_description
from cbr.errors import CbrError, ConvergenceError, FoldError, ParameterError
from cbr.model.circular import Calibration, bending_vector_from_psi, psi_from_bending_vector
from cbr.model.params import mode1, mode2
from cbr.robot import ActuationSolution, Robot, load_robot
from cbr.robots import shipped_robots
from cbr.statics.loads import PlanarWrench

__all__ = [
    "load_robot",
    "Robot",
    "ActuationSolution",
    "load_description",
    "RobotDescription",
    "shipped_robots",
    "Calibration",
    "PlanarWrench",
    "bending_vector_from_psi",
    "psi_from_bending_vector",
    "mode1",
    "mode2",
    "CbrError",
    "ConvergenceError",
    "FoldError",
    "ParameterError",
    "RobotFileError",
]

__version__ = "0.2.0"

#: Names this package offered before its layers became sub-packages: name -> module now holding it.
_MOVED = {
    "CalibrationDataError": "cbr.model.calibration",
    "CalibrationFit": "cbr.model.calibration",
    "fit_calibration": "cbr.model.calibration",
    "PAPER_CALIBRATION": "cbr.model.circular",
    "CircularSegment": "cbr.model.segment_models",
    "ExactSegment": "cbr.model.segment_models",
    "make_segment": "cbr.model.segment_models",
    "LimitError": "cbr.model.multisegment",
    "MultiSegmentRobot": "cbr.model.multisegment",
    "SegmentLimits": "cbr.model.multisegment",
    "Resolution": "cbr.model.params",
    "SubsegmentGeometry": "cbr.model.params",
    "Tube": "cbr.model.params",
    "SegmentGeometry": "cbr.model.segment",
    "SegmentSolution": "cbr.model.segment",
    "solve_segment": "cbr.model.segment",
    "solve_segment_theta": "cbr.model.segment",
    "SubsegmentSolution": "cbr.model.subsegment",
    "full_constraints": "cbr.model.subsegment",
    "solve_subsegment": "cbr.model.subsegment",
}


def __getattr__(name: str):
    """The names above still resolve, with a DeprecationWarning naming their module."""
    if name in _MOVED:
        warnings.warn(f"cbr.{name} is deprecated: import it from {_MOVED[name]}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'cbr' has no attribute {name!r}")
