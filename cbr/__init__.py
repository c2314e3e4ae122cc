"""cbr: kinestatics of multi-backbone continuum robots (Xu and Simaan, J. Mech. Robot. 2010).

The exact elliptic-integral model of one segment:

>>> import math, cbr
>>> sol = cbr.solve_subsegment(math.radians(30), math.radians(15), resolution=cbr.mode1())
>>> round(float(sol.f_n[0]), 3)
12.144

SI units inside (m, rad, N, N m); frames and signs in docs/conventions.md.
"""

from .errors import CbrError, ConvergenceError, FoldError, ParameterError
from .params import Resolution, SubsegmentGeometry, Tube, mode1, mode2
from .subsegment import SubsegmentSolution, full_constraints, solve_subsegment

__all__ = [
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
