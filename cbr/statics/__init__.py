"""Tip loads on the exact model: deflection, shape restoration, wrench estimation, compensation.

* :mod:`cbr.statics.loads`: one subsegment under an in-plane tip wrench
  (:class:`PlanarWrench`): :func:`deflect` (lengths held) and :func:`restore`
  (the lengths that restore the unloaded tip orientation or position), paper Sec. 5.
* :mod:`cbr.statics.segment_loads`: the same for a segment of n subsegments
  (:func:`deflect_segment`, :func:`restore_segment`).
* :mod:`cbr.statics.estimation`: the tip wrench from the actuation forces
  (:class:`WrenchEstimator`).
* :mod:`cbr.statics.compensation`: the command that restores the shape under an
  estimated wrench, step by step (:class:`Compensator`, :class:`ActuationModel`).

SI units; wrenches in the subsegment frame SPS (docs/conventions.md).  The
modules whose names begin with an underscore hold the shared machinery (rows and
their Jacobian, the Newton / SQP iteration) and are not part of this face.
"""

from cbr.statics.compensation import ActuationModel, CompensationError, Compensator
from cbr.statics.estimation import EstimationError, ObservabilityError, WrenchEstimate, WrenchEstimator
from cbr.statics.loads import BucklingError, LoadedSubsegment, LoadLimitError, PlanarWrench, deflect, restore
from cbr.statics.segment_loads import LoadedSegment, deflect_segment, restore_segment

__all__ = [
    "PlanarWrench",
    "LoadedSubsegment",
    "deflect",
    "restore",
    "LoadedSegment",
    "deflect_segment",
    "restore_segment",
    "WrenchEstimator",
    "WrenchEstimate",
    "Compensator",
    "ActuationModel",
    "LoadLimitError",
    "BucklingError",
    "EstimationError",
    "ObservabilityError",
    "CompensationError",
]
