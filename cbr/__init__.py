"""cbr: kinestatics of multi-backbone continuum robots (Xu and Simaan, J. Mech. Robot. 2010).

The exact elliptic-integral model of one segment:

>>> import math, cbr
>>> sol = cbr.solve_subsegment(math.radians(30), math.radians(15), resolution=cbr.mode1())
>>> round(float(sol.f_n[0]), 3)
12.144

SI units inside (m, rad, N, N m); frames and signs in docs/conventions.md.
"""

from .calibration import CalibrationDataError, CalibrationFit, fit_calibration
from .circular import PAPER_CALIBRATION, Calibration, bending_vector_from_psi, psi_from_bending_vector
from .errors import CbrError, ConvergenceError, FoldError, ParameterError
from .model import CircularSegment, ExactSegment, make_segment
from .multisegment import LimitError, MultiSegmentRobot, SegmentLimits
from .params import Resolution, SubsegmentGeometry, Tube, mode1, mode2
from .robot import RobotFileError, load_robot
from .segment import SegmentGeometry, SegmentSolution, solve_segment, solve_segment_theta
from .subsegment import SubsegmentSolution, full_constraints, solve_subsegment

__all__ = [
    "Calibration",
    "PAPER_CALIBRATION",
    "fit_calibration",
    "CalibrationFit",
    "CalibrationDataError",
    "bending_vector_from_psi",
    "psi_from_bending_vector",
    "CircularSegment",
    "ExactSegment",
    "make_segment",
    "LimitError",
    "MultiSegmentRobot",
    "SegmentLimits",
    "RobotFileError",
    "load_robot",
    "SegmentGeometry",
    "SegmentSolution",
    "solve_segment",
    "solve_segment_theta",
    "CbrError",
    "ConvergenceError",
    "FoldError",
    "ParameterError",
    "Resolution",
    "SubsegmentGeometry",
    "Tube",
    "mode1",
    "mode2",
    "SubsegmentSolution",
    "full_constraints",
    "solve_subsegment",
]

__version__ = "0.1.0"
