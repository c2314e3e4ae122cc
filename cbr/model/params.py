"""Physical description of a subsegment and of an actuation-redundancy resolution.

SI units throughout (m, Pa, N, N m).  Backbone order is always 1, 2, 3, p
(three secondaries, then the primary).  Defaults are the paper's Table 1 and
Nomenclature: L_sp = 30 mm, r = 3 mm, E = 62 GPa, d_o = 0.889 mm, d_i = 0.762 mm.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from cbr.errors import ParameterError

__all__ = [
    "Tube",
    "SubsegmentGeometry",
    "Resolution",
    "mode1",
    "mode2",
    "BETA",
    "check_alpha",
    "check_finite",
]

#: Division angle of the secondary backbones on the pitch circle (Nomenclature).
BETA = 2.0 * math.pi / 3.0


def check_finite(name: str, value: float, allowed: str = "a finite number") -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, value, allowed) from None
    if not math.isfinite(v):
        raise ParameterError(name, value, allowed)
    return v


def check_positive(name: str, value: float) -> float:
    v = check_finite(name, value, "a finite number > 0")
    if v <= 0.0:
        raise ParameterError(name, value, "a finite number > 0")
    return v


def check_alpha(alpha_rad: float, name: str = "alpha_rad") -> float:
    """Bending angle of a subsegment: 0 < alpha <= pi."""
    a = check_finite(name, alpha_rad, "0 < alpha <= pi")
    if not (0.0 < a <= math.pi):
        raise ParameterError(name, alpha_rad, "0 < alpha <= pi (3.14159 rad, 180 deg)")
    return a


@dataclass(frozen=True)
class Tube:
    """A superelastic NiTi backbone tube (or rod when the inner diameter is 0)."""

    outer_diameter_m: float = 0.889e-3
    inner_diameter_m: float = 0.762e-3
    youngs_modulus_pa: float = 62e9

    def __post_init__(self):
        do = check_positive("outer_diameter_m", self.outer_diameter_m)
        di = check_finite("inner_diameter_m", self.inner_diameter_m, "0 <= d_i < d_o")
        if not (0.0 <= di < do):
            raise ParameterError("inner_diameter_m", self.inner_diameter_m, f"0 <= d_i < d_o = {do!r}")
        check_positive("youngs_modulus_pa", self.youngs_modulus_pa)

    @property
    def second_moment_m4(self) -> float:
        return math.pi / 64.0 * (self.outer_diameter_m**4 - self.inner_diameter_m**4)

    @property
    def bending_stiffness_nm2(self) -> float:
        """E I in N m^2."""
        return self.youngs_modulus_pa * self.second_moment_m4


def _default_tubes() -> tuple[Tube, Tube, Tube, Tube]:
    return (Tube(), Tube(), Tube(), Tube())


@dataclass(frozen=True)
class SubsegmentGeometry:
    """One subsegment: primary length, pitch radius, the four tubes (1, 2, 3, p).

    ``length_m`` is the primary backbone length L_sp of this subsegment.
    """

    length_m: float = 30e-3
    pitch_radius_m: float = 3e-3
    tubes: tuple[Tube, Tube, Tube, Tube] = field(default_factory=_default_tubes)

    def __post_init__(self):
        check_positive("length_m", self.length_m)
        check_positive("pitch_radius_m", self.pitch_radius_m)
        if len(self.tubes) != 4 or not all(isinstance(t, Tube) for t in self.tubes):
            raise ParameterError("tubes", self.tubes, "four Tube objects in backbone order 1, 2, 3, p")
        object.__setattr__(self, "_EI", tuple(t.bending_stiffness_nm2 for t in self.tubes))

    @property
    def EI(self) -> np.ndarray:
        """Bending stiffnesses, shape (4,), N m^2, order 1, 2, 3, p."""
        return np.array(self.EI_tuple)

    @property
    def EI_tuple(self) -> tuple[float, float, float, float]:
        return self._EI

    @classmethod
    def uniform(
        cls,
        length_m: float = 30e-3,
        pitch_radius_m: float = 3e-3,
        youngs_modulus_pa: float = 62e9,
        outer_diameter_m: float = 0.889e-3,
        inner_diameter_m: float = 0.762e-3,
    ) -> "SubsegmentGeometry":
        tube = Tube(outer_diameter_m, inner_diameter_m, youngs_modulus_pa)
        return cls(length_m, pitch_radius_m, (tube, tube, tube, tube))

    def with_length(self, length_m: float) -> "SubsegmentGeometry":
        return SubsegmentGeometry(length_m, self.pitch_radius_m, self.tubes)


@dataclass(frozen=True)
class Resolution:
    """Actuation-redundancy resolution, paper Eq. (23):

    minimise (f - f_user)^T W (f - f_user) over the backbone force magnitudes
    f = (f_1, f_2, f_3, f_p) (N).  ``W`` (4x4, symmetric positive semi-definite,
    in 1/N^2 up to a common factor) and ``f_user_n`` (4,).
    """

    f_user_n: tuple[float, float, float, float]
    weights: tuple[tuple[float, ...], ...]
    name: str = "custom"

    def __post_init__(self):
        fu = np.asarray(self.f_user_n, dtype=float)
        if fu.shape != (4,) or not np.all(np.isfinite(fu)):
            raise ParameterError("f_user_n", self.f_user_n, "4 finite forces in N (order 1, 2, 3, p)")
        if np.any(fu < 0):
            raise ParameterError("f_user_n", self.f_user_n, "force magnitudes >= 0 N")
        W = np.asarray(self.weights, dtype=float)
        if W.shape != (4, 4) or not np.all(np.isfinite(W)):
            raise ParameterError("weights", self.weights, "a finite 4x4 matrix")
        if not np.allclose(W, W.T, rtol=1e-12, atol=0.0):
            raise ParameterError("weights", self.weights, "a symmetric matrix")
        ev = np.linalg.eigvalsh(W)
        if ev.min() < -1e-12 * max(ev.max(), 1e-300):
            raise ParameterError("weights", self.weights,
                                 f"positive semi-definite (smallest eigenvalue {ev.min():.3g})")
        if ev.max() <= 0:
            raise ParameterError("weights", self.weights, "a non-zero matrix")

    @property
    def W(self) -> np.ndarray:
        return np.asarray(self.weights, dtype=float)

    @property
    def f_user(self) -> np.ndarray:
        return np.asarray(self.f_user_n, dtype=float)

    @classmethod
    def diagonal(cls, f_user_n, weights_diag, name: str = "custom") -> "Resolution":
        w = [float(x) for x in weights_diag]
        if len(w) != 4:
            raise ParameterError("weights", weights_diag, "4 diagonal weights (order 1, 2, 3, p)")
        W = tuple(tuple(w[i] if i == j else 0.0 for j in range(4)) for i in range(4))
        return cls(tuple(float(x) for x in f_user_n), W, name)


@functools.lru_cache(maxsize=1)
def mode1() -> Resolution:
    """Actuation mode 1: minimal force on the primary, f_user = 0, W = diag(0, 0, 0, 1)."""
    return Resolution.diagonal((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), "mode 1")


@functools.lru_cache(maxsize=64)
def mode2(geometry: SubsegmentGeometry | None = None, f_user_n: float = 5.0) -> Resolution:
    """Actuation mode 2: distributed loads, f_user = 5 N each, W = diag(1/EsIs, ..., 1/EpIp).

    The weights are scaled by EI_p so that they are of order 1 (the minimiser
    does not change).
    """
    g = geometry or SubsegmentGeometry()
    EI = g.EI
    w = EI[3] / EI
    return Resolution.diagonal((f_user_n,) * 4, tuple(w), "mode 2")
