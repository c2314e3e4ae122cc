"""The continuum model: one segment of a multi-backbone robot and chains of them (paper Secs. 3-4).

* :mod:`cbr.model.params`: the tubes and geometry of a subsegment, the
  actuation-redundancy resolution of Eq. (23) (:func:`mode1`, :func:`mode2`).
* :mod:`cbr.model.subsegment`, :mod:`cbr.model.segment`: the exact elliptic-integral
  kinestatics of one unloaded subsegment and of a segment of n subsegments
  (:func:`solve_subsegment`, :func:`solve_segment`), built on :mod:`cbr.model.elliptic`
  and :mod:`cbr.model.elastica`.
* :mod:`cbr.model.circular`: the circular (constant-curvature) model and its
  calibration (:class:`Calibration`); :mod:`cbr.model.calibration` fits it.
* :mod:`cbr.model.segment_models`: one segment interface over both models
  (:func:`make_segment`); :mod:`cbr.model.multisegment`: chained segments
  (:class:`MultiSegmentRobot`).

SI units (m, rad, N, N m); frames in docs/conventions.md.
"""

from cbr.model.calibration import fit_calibration
from cbr.model.circular import Calibration
from cbr.model.multisegment import MultiSegmentRobot, SegmentLimits
from cbr.model.params import Resolution, SubsegmentGeometry, Tube, mode1, mode2
from cbr.model.segment import SegmentGeometry, SegmentSolution, solve_segment
from cbr.model.segment_models import CircularSegment, ExactSegment, make_segment
from cbr.model.subsegment import SubsegmentSolution, solve_subsegment

__all__ = [
    "Tube",
    "SubsegmentGeometry",
    "Resolution",
    "mode1",
    "mode2",
    "SubsegmentSolution",
    "solve_subsegment",
    "SegmentGeometry",
    "SegmentSolution",
    "solve_segment",
    "Calibration",
    "fit_calibration",
    "CircularSegment",
    "ExactSegment",
    "make_segment",
    "MultiSegmentRobot",
    "SegmentLimits",
]
