"""The load and the equilibrium of one loaded subsegment, with the errors of the loaded solves.

:class:`PlanarWrench` (the in-plane tip wrench), :class:`LoadedSubsegment` (an
equilibrium under it), :class:`LoadLimitError` and :class:`BucklingError`, the
closed-form elastic energy, the backbones' buckling limit and the check of a
solve's input lengths.  Frames and units as in :mod:`cbr.statics.loads` (the
subsegment frame SPS, SI).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cbr.errors import CbrError, ConvergenceError, ParameterError
from cbr.model.params import SubsegmentGeometry, check_finite
from cbr.model.subsegment import full_constraints

__all__ = [
    "PlanarWrench",
    "LoadedSubsegment",
    "LoadLimitError",
    "BucklingError",
    "elastic_energy_j",
    "buckling_limit_n",
    "check_buckling",
    "check_lengths",
    "BUCKLING_MARGIN",
]

#: A compressed backbone may carry at most this fraction of its clamped-clamped Euler load.
BUCKLING_MARGIN = 0.8


class LoadLimitError(ConvergenceError):
    """No equilibrium near the unloaded one for this load (continuation in the load stalled).

    ``force_n`` (2,), ``moment_nm``: the load asked for (SPS); ``fraction``: the
    largest fraction of it for which an equilibrium was followed.
    """

    def __init__(self, force_n, moment_nm: float, fraction: float, residual: float, iterations: int,
                 alpha_rad: float | None = None):
        self.force_n = tuple(float(v) for v in force_n)
        self.moment_nm = float(moment_nm)
        self.fraction = float(fraction)
        ConvergenceError.__init__(
            self,
            f"no equilibrium near the unloaded one under f_e = ({self.force_n[0]:.6g}, {self.force_n[1]:.6g}) N, "
            f"m_e = {self.moment_nm:.6g} N m; followed up to {100.0 * self.fraction:.3g} % of that load",
            residual, iterations, alpha_rad)


class BucklingError(CbrError):
    """A backbone's compressive force exceeds its buckling limit.

    ``backbone`` ("1", "2", "3" or "p"), ``compression_n`` (N, > 0), ``limit_n``
    (BUCKLING_MARGIN times the clamped-clamped Euler load 4 pi^2 EI / L_s^2),
    ``force_n``, ``moment_nm``: the external load.
    """

    def __init__(self, backbone: str, compression_n: float, limit_n: float, force_n, moment_nm: float):
        self.backbone, self.compression_n, self.limit_n = backbone, float(compression_n), float(limit_n)
        self.force_n = tuple(float(v) for v in force_n)
        self.moment_nm = float(moment_nm)
        super().__init__(
            f"backbone {backbone} is compressed by {self.compression_n:.4g} N under f_e = "
            f"({self.force_n[0]:.6g}, {self.force_n[1]:.6g}) N, m_e = {self.moment_nm:.6g} N m; "
            f"its buckling limit is {self.limit_n:.4g} N ({BUCKLING_MARGIN:g} x 4 pi^2 EI / L_s^2)")


@dataclass(frozen=True)
class PlanarWrench:
    """External wrench on the end disk, in the bending plane.

    ``force_n`` (2,): force at the primary's tip G_p, N, components along
    (x_s, y_s) of the subsegment frame SPS; ``moment_nm``: moment about z_s, N m.
    """

    force_n: tuple[float, float] = (0.0, 0.0)
    moment_nm: float = 0.0

    def __post_init__(self):
        if len(self.force_n) != 2:
            raise ParameterError("force_n", self.force_n, "2 in-plane components (x_s, y_s) in N")
        fx = check_finite("force_n[0]", self.force_n[0], "a finite force in N")
        fy = check_finite("force_n[1]", self.force_n[1], "a finite force in N")
        object.__setattr__(self, "force_n", (fx, fy))
        object.__setattr__(self, "moment_nm", check_finite("moment_nm", self.moment_nm, "a finite moment in N m"))

    def scaled(self, s: float) -> "PlanarWrench":
        return PlanarWrench((s * self.force_n[0], s * self.force_n[1]), s * self.moment_nm)

    @property
    def is_zero(self) -> bool:
        return self.force_n == (0.0, 0.0) and self.moment_nm == 0.0


@dataclass(frozen=True)
class LoadedSubsegment:
    """Equilibrium of one subsegment under an external wrench.  SI units, SPS frame.

    Vectors in backbone order 1, 2, 3, p.
    """

    alpha_rad: float
    delta_rad: float
    force_sps_n: np.ndarray  #: (4, 2) force of the end disk on each backbone tip, SPS
    m_nm: np.ndarray  #: (4,) tip moments, N m
    length_m: np.ndarray  #: (4,) backbone lengths L_s
    chord_sps_m: np.ndarray  #: (4, 2) base-to-tip vector of each backbone, SPS
    wrench: PlanarWrench
    geometry: SubsegmentGeometry
    turn_base: tuple[bool, bool, bool, bool]  #: backbones whose tangent turns back near the base
    iterations: int
    residual: float  #: max scaled residual of the solved rows
    q_delta_nm: float = 0.0  #: Q_delta at the solution (0 unless delta was held)
    multiplier: np.ndarray | None = field(default=None, repr=False)

    @property
    def f_n(self) -> np.ndarray:
        """Force magnitudes f_j (Eq. 3), N."""
        return np.hypot(self.force_sps_n[:, 0], self.force_sps_n[:, 1])

    @property
    def phi_rad(self) -> np.ndarray:
        """Force directions phi_j (Eq. 3), rad; 0 for a zero force."""
        return np.arctan2(self.force_sps_n[:, 1], self.force_sps_n[:, 0])

    @property
    def tip_position_sps_m(self) -> np.ndarray:
        """Primary tip G_p in SPS (x, y, 0): Table 5's T_px, T_py."""
        return np.array([self.chord_sps_m[3, 0], self.chord_sps_m[3, 1], 0.0])

    @property
    def q_m(self) -> np.ndarray:
        """Actuation q_i = L_si - L_sp (Eq. 33), secondaries 1, 2, 3, m."""
        return self.length_m[:3] - self.geometry.length_m

    @property
    def full_residual(self) -> np.ndarray:
        """The paper's 13 rows (Eqs. 1, 12, 24) with the load, via :func:`full_constraints`.

        Rows 3 and 4 (out-of-plane moments) are not conditions of the planar
        loaded model (module docstring); the others vanish at the solution.
        """
        return full_constraints(self.f_n, self.phi_rad, self.m_nm, self.alpha_rad, self.delta_rad, self.geometry,
                                f_ext=self.wrench.force_n, m_ext=self.wrench.moment_nm,
                                turn_base=np.array(self.turn_base))

    @property
    def elastic_energy_j(self) -> float:
        """Elastic energy of the four backbones, J (closed form, :func:`elastic_energy_j`)."""
        return elastic_energy_j(self.force_sps_n, self.m_nm, self.alpha_rad, self.length_m, self.chord_sps_m,
                                self.geometry.EI)

    @property
    def potential_energy_j(self) -> float:
        """Elastic energy minus the work of the (dead) external wrench, J.

        The force acts at G_p, the moment turns with the end disk (angle -alpha).
        """
        fe = self.wrench.force_n
        work = fe[0] * self.chord_sps_m[3, 0] + fe[1] * self.chord_sps_m[3, 1] - self.wrench.moment_nm * self.alpha_rad
        return self.elastic_energy_j - work

    def as_vector(self) -> np.ndarray:
        """The 14 unknowns u (g_x, g_y, m, alpha, delta)."""
        return np.concatenate([self.force_sps_n[:, 0], self.force_sps_n[:, 1], self.m_nm,
                               [self.alpha_rad, self.delta_rad]])


def elastic_energy_j(force_sps_n, m_nm, alpha_rad, length_m, chord_sps_m, EI) -> float:
    """Bending energy sum_j int EI_j theta'^2 / 2 ds of the backbones, J.

    From Eq. (6), ``(EI/2) theta'^2 = a - f cos(theta - phi)``, so per backbone
    ``U = a L_s - g . chord`` with ``a = m^2/(2EI) + g . (cos alpha, -sin alpha)``
    (the tip value) and g the tip force vector.  Arrays: (4, 2), (4,), -, (4,), (4, 2), (4,).
    """
    g = np.asarray(force_sps_n, float)
    m = np.asarray(m_nm, float)
    a = m * m / (2.0 * np.asarray(EI, float)) + g[:, 0] * math.cos(alpha_rad) - g[:, 1] * math.sin(alpha_rad)
    return float(np.sum(a * np.asarray(length_m, float) - np.sum(g * np.asarray(chord_sps_m, float), axis=1)))


def buckling_limit_n(geometry: SubsegmentGeometry, length_m) -> np.ndarray:
    """BUCKLING_MARGIN x the clamped-clamped Euler load 4 pi^2 EI / L_s^2 of each backbone, N (4,).

    Both ends of every backbone are held perpendicular to a disk and their
    relative lateral motion is fixed by the other backbones (compatibility),
    hence the clamped-clamped (no sway) column.
    """
    L = np.asarray(length_m, float)
    return BUCKLING_MARGIN * 4.0 * math.pi ** 2 * geometry.EI / (L * L)


def check_buckling(sol: LoadedSubsegment) -> None:
    """Raise BucklingError when a backbone's compression (force against its chord) passes the limit."""
    chord = sol.chord_sps_m
    unit = chord / np.linalg.norm(chord, axis=1)[:, None]
    compression = -np.sum(sol.force_sps_n * unit, axis=1)
    limit = buckling_limit_n(sol.geometry, sol.length_m)
    for j in range(4):
        if compression[j] > limit[j]:
            raise BucklingError("123p"[j], compression[j], limit[j], sol.wrench.force_n, sol.wrench.moment_nm)


def check_lengths(lengths_m) -> np.ndarray:
    """The 3 secondary lengths (m) of a solve as an array; ParameterError unless finite and > 0."""
    L = np.asarray(lengths_m, dtype=float)
    if L.shape != (3,) or not np.all(np.isfinite(L)) or np.any(L <= 0):
        raise ParameterError("lengths_m", lengths_m, "3 finite secondary backbone lengths > 0 m (order 1, 2, 3)")
    return L

