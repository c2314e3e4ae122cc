"""External tip wrench on one subsegment: deflection and shape restoration (paper Sec. 5).

Frames, signs and units: docs/conventions.md.  Everything is in the subsegment
frame SPS of the (single, distal = proximal) subsegment: x along the base
disk's normal, the robot bends toward -y, z normal to the bending plane.

Unknowns (14, "u"): the disk's force on each backbone tip in Cartesian SPS
components (g_x,j, g_y,j), j = 1, 2, 3, p (smooth through f_j = 0, unlike
the paper's (f_j, phi_j)), the tip moments m_j, the bending angle alpha and
the bending-plane angle delta.

Rows (``_evaluate``), all with analytic partials from App. C:

0, 1   force balance of the end disk, x and y (Eq. 1), with the external force
2      moment balance about G_p, z (Eq. 1), with the external moment
3      Q_delta: generalised force conjugate to delta (virtual work, below)
4..9   compatibility x, y of backbones 1, 2, 3 (Eq. 12)
10     primary length (Eq. 24)
11..13 secondary lengths sqrt(EI_i/2) I1_i
14, 15 primary tip G_p in SPS (T_px, T_py of Table 5)

**The out-of-plane condition.**  Eq. (1)'s moment rows x and y are
``sum_i r sin(delta_i) f_i (-sin phi_i, cos phi_i)``.  Under an in-plane load
the forces are no longer parallel and the two rows are independent: taken
literally the problem is over-determined.  The planar model keeps one
condition, the generalised force conjugate to delta.  Rotating the bending
plane by d delta at fixed lengths and fixed in-plane shape moves secondary i's
tip relative to its base by ``r sin(delta_i) (sin alpha, cos alpha - 1) d delta``
(SPS), so ``Q_delta = sum_i g_i . r sin(delta_i) (sin alpha, cos alpha - 1)``;
an in-plane wrench at the end disk does no work in that rotation.  Unloaded
it is ``2 r sin(alpha/2) sum_i sin(delta_i) F_i``, the unloaded solver's row.
tests/test_loads.py checks it against the total potential energy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack as _lapack
from scipy.linalg import solve_triangular as _solve_tri

from cbr.errors import CbrError, ConvergenceError, ParameterError
from cbr.model.elliptic import backbone_integrals_fast
from cbr.model.params import BETA, Resolution, SubsegmentGeometry, check_finite, mode2
from cbr.model.subsegment import SubsegmentSolution, full_constraints, solve_subsegment

__all__ = [
    "PlanarWrench",
    "LoadedSubsegment",
    "LoadLimitError",
    "BucklingError",
    "deflect",
    "restore",
    "solve_delta_fixed",
    "elastic_energy_j",
    "buckling_limit_n",
    "TARGETS",
    "LOADED_TOL",
    "KINK_TOL",
    "wrap_angle_rad",
    "angle_step_rad",
    "BUCKLING_MARGIN",
]

#: Convergence tolerance on the scaled residual (max norm) of every loaded solve.
LOADED_TOL = 1e-12
#: A solve whose residual stops decreasing below this (ill-conditioned Jacobian) is converged.
ROUNDING_TOL = 1e-10
#: A solve that stalls with a backbone's end-disk moment ~0, or its base curvature ~0, is converged once
#: its scaled residual is below this (1e-6 of the row scales: 30 nm in a 30 mm length, 1e-6 of EI / L^2
#: in a force).  With |m| below ~1e-7 of the other moments the turning angle of the Table 2 integrals
#: meets alpha, and rows and partials lose their digits to cancellation (NaN from ~1e-8); with the base
#: curvature ~0 the solution sits on a fold, where the rows go as the square root of the distance to
#: it.  Newton stalls at 1e-8..1e-6 there though the shape is smooth (both tested against the ODE).
KINK_TOL = 1e-6
#: "~0": below this fraction of the subsegment's largest end-disk moment.
KINK_MOMENT_FRACTION = 1e-4
#: Tolerance on the reduced gradient of Eq. (23) relative to its full gradient (restoration).
OPTIMALITY_TOL = 1e-11
#: A compressed backbone may carry at most this fraction of its clamped-clamped Euler load.
BUCKLING_MARGIN = 0.8
#: Restoration targets: Eq. (40); Eq. (41) as the paper solves it (T_py only); Eq. (41) exactly.
TARGETS = ("orientation", "position", "position-exact")
_MAX_ITER = 50
#: A solve whose residual has not dropped tenfold in this many iterations has failed.
_STALL_ITER = 10
_FD_STEP = 1e-7
#: Force below which a backbone's Cartesian force is nudged off zero (the partials divide by f).
_F_FLOOR = 1e-13
_MIN_LOAD_STEP = 1.0 / 1024.0

# row indices
_R_EQ = (0, 1, 2)  # force x, y, moment z
_R_QD = 3
_R_COMP = tuple(range(4, 10))
_R_LP = 10
_R_LS = (11, 12, 13)
_R_TX, _R_TY = 14, 15
# column indices
_C_GX = (0, 1, 2, 3)
_C_GY = (4, 5, 6, 7)
_C_M = (8, 9, 10, 11)
_C_A, _C_D = 12, 13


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


# ---------------------------------------------------------------------------
# Rows and analytic Jacobian
# ---------------------------------------------------------------------------

def _scales(geom: SubsegmentGeometry):
    L = geom.length_m
    sF = geom.EI[3] / (L * L)
    sM = sF * L
    row = np.array([sF, sF, sM, sM] + [L] * 6 + [L] * 4 + [L, L])
    col = np.array([sF] * 8 + [sM] * 4 + [1.0, 1.0])
    return row, col


def _polar(gx, gy):
    """(g_x with vanishing forces nudged along x, f, phi) of Cartesian tip forces (any shape)."""
    f = np.hypot(gx, gy)
    tiny = f < _F_FLOOR
    if np.any(tiny):  # direction of a vanishing force: along x (the partials divide by f)
        gx = np.where(tiny, _F_FLOOR, gx)
        f = np.hypot(gx, gy)
    return gx, f, np.arctan2(gy, gx)


def _integrals(f, phi, m, alpha, EI, turn_base, jacobian: bool):
    """Table 2 integrals (and partials) on the plain-float path (cbr.model.elliptic.backbone_integrals_fast).

    A backbone whose turning point sits exactly on its base makes that path divide by sqrt(D(0)) = 0
    (the numpy path gives inf there): the point counts as outside the domain (NaN rows), so that the
    solvers' line searches step back from it instead of failing the solve."""
    try:
        res = backbone_integrals_fast(f, phi, m, alpha, EI, turn_base=np.asarray(turn_base, bool))
    except ZeroDivisionError:
        shape = np.broadcast(f, phi, m, alpha, EI).shape
        nan, dnan = np.full(shape, np.nan), np.full(shape + (4,), np.nan)
        res = (nan, nan, nan, dnan, dnan, dnan)
    return res if jacobian else res[:3]


def _evaluate(u, geom: SubsegmentGeometry, turn_base, wrench: PlanarWrench, jacobian: bool = True):
    """All 16 rows (SI, unscaled, targets not subtracted) and their (16, 14) Jacobian.

    Returns (rows, J) or (rows, None); rows are NaN where a backbone is not real.
    """
    u = np.asarray(u, float)
    gy, m = u[4:8], u[8:12]
    alpha, delta = float(u[12]), float(u[13])
    gx, f, phi = _polar(u[0:4], gy)
    EI = geom.EI
    r = geom.pitch_radius_m
    res = _integrals(f, phi, m, alpha, EI, turn_base, jacobian)
    I1, Ic, Is = res[:3]
    cph, sph = gx / f, gy / f
    intc, ints = cph * Ic + sph * Is, sph * Ic - cph * Is
    k = np.sqrt(EI / 2.0)
    di = delta + BETA * np.arange(3)
    cdi, sdi = np.cos(di), np.sin(di)
    ca, sa = math.cos(alpha), math.sin(alpha)
    fe, me = wrench.force_n, wrench.moment_nm
    gxs, gys = gx[:3], gy[:3]
    rows = np.empty(16)
    rows[0] = fe[0] - gx.sum()
    rows[1] = fe[1] - gy.sum()
    rows[2] = me - m.sum() + r * float(np.sum(cdi * (sa * gys - ca * gxs)))
    rows[3] = r * float(np.sum(sdi * (sa * gxs + (ca - 1.0) * gys)))
    cx, cy = k * intc, k * ints
    rows[4:10:2] = cx[3] - cx[:3] - r * sa * cdi
    rows[5:10:2] = cy[3] - cy[:3] - r * cdi * (ca - 1.0)
    lengths = k * I1
    rows[10] = lengths[3] - geom.length_m
    rows[11:14] = lengths[:3]
    rows[14], rows[15] = cx[3], cy[3]
    if not jacobian:
        return rows, None
    dI1, dIc, dIs = res[3:]
    # partials of Int_c, Int_s in (f, phi, m, alpha) (Eqs. C5-C9)
    dintc = cph[:, None] * dIc + sph[:, None] * dIs
    dints = sph[:, None] * dIc - cph[:, None] * dIs
    dintc[:, 1] += -sph * Ic + cph * Is
    dints[:, 1] += cph * Ic + sph * Is

    def cart(d):
        """(4, 4) partials in (f, phi, m, alpha) -> (4, 4) in (g_x, g_y, m, alpha)."""
        out = np.empty_like(d)
        out[:, 0] = cph * d[:, 0] - sph / f * d[:, 1]
        out[:, 1] = sph * d[:, 0] + cph / f * d[:, 1]
        out[:, 2:] = d[:, 2:]
        return out

    dcx = k[:, None] * cart(dintc)
    dcy = k[:, None] * cart(dints)
    dL = k[:, None] * cart(dI1)
    J = np.zeros((16, 14))
    J[0, 0:4] = -1.0
    J[1, 4:8] = -1.0
    J[2, 8:12] = -1.0
    J[2, 0:3] = -r * cdi * ca
    J[2, 4:7] = r * cdi * sa
    J[2, _C_A] = r * float(np.sum(cdi * (ca * gys + sa * gxs)))
    J[2, _C_D] = -r * float(np.sum(sdi * (sa * gys - ca * gxs)))
    J[3, 0:3] = r * sdi * sa
    J[3, 4:7] = r * sdi * (ca - 1.0)
    J[3, _C_A] = r * float(np.sum(sdi * (ca * gxs - sa * gys)))
    J[3, _C_D] = r * float(np.sum(cdi * (sa * gxs + (ca - 1.0) * gys)))
    for i in range(3):
        rx, ry = 4 + 2 * i, 5 + 2 * i
        for q, cols in enumerate(((3, i), (7, 4 + i), (11, 8 + i))):
            cp, cs = cols
            J[rx, cp] += dcx[3, q]
            J[ry, cp] += dcy[3, q]
            J[rx, cs] -= dcx[i, q]
            J[ry, cs] -= dcy[i, q]
        J[rx, _C_A] = dcx[3, 3] - dcx[i, 3] - r * ca * cdi[i]
        J[ry, _C_A] = dcy[3, 3] - dcy[i, 3] + r * cdi[i] * sa
        J[rx, _C_D] = r * sa * sdi[i]
        J[ry, _C_D] = r * sdi[i] * (ca - 1.0)
    for j in range(4):
        for q, c in enumerate((j, 4 + j, 8 + j, _C_A)):
            J[10 if j == 3 else 11 + j, c] += dL[j, q]
    for q, c in enumerate((3, 7, 11, _C_A)):
        J[14, c] = dcx[3, q]
        J[15, c] = dcy[3, q]
    return rows, J


def _evaluate_batch(U_blocks, lengths_m, geom: SubsegmentGeometry, turn_base, wrench: PlanarWrench,
                    jacobian: bool = True):
    """:func:`_evaluate` of n subsegments at once: ``U_blocks`` (n, 14), ``lengths_m`` (n,) their primary
    lengths (m), the same tubes and pitch radius (``geom``), ``turn_base`` (n, 4).  Returns rows (n, 16) and
    J (n, 16, 14) (or None), equal to n calls of :func:`_evaluate` (tested); the n-subsegment segment
    evaluates its subsegments through it (one numpy operation per term instead of n).  Kept beside
    :func:`_evaluate` rather than under it: for one subsegment (the online loops) the batch costs 50 %
    more (350 against 230 us with the Jacobian)."""
    U = np.asarray(U_blocks, float)
    n = U.shape[0]
    gy, m = U[:, 4:8], U[:, 8:12]
    alpha, delta = U[:, 12], U[:, 13]
    gx, f, phi = _polar(U[:, 0:4], gy)
    EI = geom.EI
    r = geom.pitch_radius_m
    res = _integrals(f, phi, m, alpha[:, None], EI[None, :], turn_base, jacobian)
    I1, Ic, Is = res[:3]
    cph, sph = gx / f, gy / f
    intc, ints = cph * Ic + sph * Is, sph * Ic - cph * Is
    k = np.sqrt(EI / 2.0)
    di = delta[:, None] + BETA * np.arange(3)
    cdi, sdi = np.cos(di), np.sin(di)
    ca, sa = np.cos(alpha), np.sin(alpha)
    ca_, sa_, cm1 = ca[:, None], sa[:, None], (ca - 1.0)[:, None]
    fe, me = wrench.force_n, wrench.moment_nm
    gxs, gys = gx[:, :3], gy[:, :3]
    rows = np.empty((n, 16))
    rows[:, 0] = fe[0] - gx.sum(axis=1)
    rows[:, 1] = fe[1] - gy.sum(axis=1)
    rows[:, 2] = me - m.sum(axis=1) + r * np.sum(cdi * (sa_ * gys - ca_ * gxs), axis=1)
    rows[:, 3] = r * np.sum(sdi * (sa_ * gxs + cm1 * gys), axis=1)
    cx, cy = k * intc, k * ints
    rows[:, 4:10:2] = cx[:, 3:4] - cx[:, :3] - r * sa_ * cdi
    rows[:, 5:10:2] = cy[:, 3:4] - cy[:, :3] - r * cdi * cm1
    lengths = k * I1
    rows[:, 10] = lengths[:, 3] - np.asarray(lengths_m, float)
    rows[:, 11:14] = lengths[:, :3]
    rows[:, 14], rows[:, 15] = cx[:, 3], cy[:, 3]
    if not jacobian:
        return rows, None
    dI1, dIc, dIs = res[3:]
    dintc = cph[..., None] * dIc + sph[..., None] * dIs
    dints = sph[..., None] * dIc - cph[..., None] * dIs
    dintc[..., 1] += -sph * Ic + cph * Is
    dints[..., 1] += cph * Ic + sph * Is

    def cart(d):
        out = np.empty_like(d)
        out[..., 0] = cph * d[..., 0] - sph / f * d[..., 1]
        out[..., 1] = sph * d[..., 0] + cph / f * d[..., 1]
        out[..., 2:] = d[..., 2:]
        return out

    kk = k[None, :, None]
    dcx, dcy, dL = kk * cart(dintc), kk * cart(dints), kk * cart(dI1)
    J = np.zeros((n, 16, 14))
    J[:, 0, 0:4] = -1.0
    J[:, 1, 4:8] = -1.0
    J[:, 2, 8:12] = -1.0
    J[:, 2, 0:3] = -r * cdi * ca_
    J[:, 2, 4:7] = r * cdi * sa_
    J[:, 2, _C_A] = r * np.sum(cdi * (ca_ * gys + sa_ * gxs), axis=1)
    J[:, 2, _C_D] = -r * np.sum(sdi * (sa_ * gys - ca_ * gxs), axis=1)
    J[:, 3, 0:3] = r * sdi * sa_
    J[:, 3, 4:7] = r * sdi * cm1
    J[:, 3, _C_A] = r * np.sum(sdi * (ca_ * gxs - sa_ * gys), axis=1)
    J[:, 3, _C_D] = r * np.sum(cdi * (sa_ * gxs + cm1 * gys), axis=1)
    for i in range(3):
        rx, ry = 4 + 2 * i, 5 + 2 * i
        for q, (cp, cs) in enumerate(((3, i), (7, 4 + i), (11, 8 + i))):
            J[:, rx, cp] += dcx[:, 3, q]
            J[:, ry, cp] += dcy[:, 3, q]
            J[:, rx, cs] -= dcx[:, i, q]
            J[:, ry, cs] -= dcy[:, i, q]
        J[:, rx, _C_A] = dcx[:, 3, 3] - dcx[:, i, 3] - r * ca * cdi[:, i]
        J[:, ry, _C_A] = dcy[:, 3, 3] - dcy[:, i, 3] + r * cdi[:, i] * sa
        J[:, rx, _C_D] = r * sa * sdi[:, i]
        J[:, ry, _C_D] = r * sdi[:, i] * (ca - 1.0)
    for j in range(4):
        for q, c in enumerate((j, 4 + j, 8 + j, _C_A)):
            J[:, 10 if j == 3 else 11 + j, c] += dL[:, j, q]
    for q, c in enumerate((3, 7, 11, _C_A)):
        J[:, 14, c] = dcx[:, 3, q]
        J[:, 15, c] = dcy[:, 3, q]
    return rows, J


# ---------------------------------------------------------------------------
# Generic solver: Newton (square) or null-space SQP (one or more redundancies)
# ---------------------------------------------------------------------------

@dataclass
class _Problem:
    geom: SubsegmentGeometry
    turn_base: tuple
    wrench: PlanarWrench
    rows: tuple  #: active row indices
    cols: tuple  #: free column indices
    targets: np.ndarray  #: (len(rows),) SI values subtracted from the rows
    resolution: Resolution | None = None  #: objective of Eq. (23), or None (square problem)
    #: The last row and last column are a shot: the column (alpha) is moved until the row
    #: meets its target, the other rows and the optimality of Eq. (23) being taken at fixed
    #: column (the paper's position restoration, solved in one loop; see _Shot).
    shoot: bool = False

    def __post_init__(self):
        rs, cs = _scales(self.geom)
        self.rs = rs[list(self.rows)]
        self.cs = cs[list(self.cols)]
        self.ri = np.array(self.rows)
        self.ci = np.array(self.cols)

    def residual(self, u, jacobian=True):
        rows, J = _evaluate(u, self.geom, self.turn_base, self.wrench, jacobian)
        self.last = (np.array(u, float), self.turn_base, rows)
        self.base_curvature = _base_curvature(u, rows, J, self.geom) if J is not None else None
        c = (rows[self.ri] - self.targets) / self.rs
        if not np.all(np.isfinite(c)):
            return None, None
        if J is None:
            return c, None
        Js = J[np.ix_(self.ri, self.ci)] * self.cs[None, :] / self.rs[:, None]
        if not np.all(np.isfinite(Js)):
            return None, None
        return c, Js

    def predict_turn_base(self, du) -> tuple:
        """turn_base flags at u + du from the linearised base curvature (continuity through theta'(0) = 0)."""
        if self.base_curvature is None:
            return self.turn_base
        M0, dM0 = self.base_curvature
        pred = M0 + dM0 @ du
        tol = 1e-12 * max(float(np.abs(M0).max()), 1e-300)
        return tuple(bool(pred[j] > 0.0) if abs(pred[j]) > tol else bool(self.turn_base[j]) for j in range(4))

    def objective(self, u):
        """Eq. (23) on the force magnitudes: value, gradient and Hessian in the scaled free variables."""
        res = self.resolution
        gx, gy = u[0:4], u[4:8]
        f = np.maximum(np.hypot(gx, gy), _F_FLOOR)
        e = f - res.f_user
        W = res.W
        We = W @ e
        val = float(e @ We)
        nx, ny = gx / f, gy / f
        grad = np.zeros(14)
        grad[0:4] = 2.0 * We * nx
        grad[4:8] = 2.0 * We * ny
        H = np.zeros((14, 14))
        D = np.zeros((4, 8))
        D[np.arange(4), np.arange(4)] = nx
        D[np.arange(4), 4 + np.arange(4)] = ny
        H[:8, :8] = 2.0 * D.T @ W @ D
        # curvature of |g|: (I - n n^T) / f per backbone
        for j in range(4):
            w = 2.0 * We[j] / f[j]
            H[j, j] += w * (1.0 - nx[j] * nx[j])
            H[4 + j, 4 + j] += w * (1.0 - ny[j] * ny[j])
            H[j, 4 + j] -= w * nx[j] * ny[j]
            H[4 + j, j] -= w * nx[j] * ny[j]
        ci = self.ci
        return val, grad[ci] * self.cs, H[np.ix_(ci, ci)] * np.outer(self.cs, self.cs)


def _base_curvature(u, rows, J, geom):
    """EI theta'(0) = m + (chord x g)_z of each backbone (4,) and its partials (4, 14).

    The tangent turns back near the base (turn_base) exactly when it is positive;
    where it vanishes both forms of the integrals agree, so the flag is switched
    there, predicted along each Newton step from this linearisation.
    """
    alpha, delta = float(u[12]), float(u[13])
    r = geom.pitch_radius_m
    di = delta + BETA * np.arange(3)
    cdi, sdi = np.cos(di), np.sin(di)
    ca, sa = math.cos(alpha), math.sin(alpha)
    C = _chords(u, rows, geom)
    dC = np.empty((4, 2, 14))
    dC[3] = J[14:16]
    for i in range(3):
        dC[i] = J[14:16] - J[4 + 2 * i:6 + 2 * i]
        dC[i, 0, _C_A] -= r * ca * cdi[i]
        dC[i, 1, _C_A] += r * cdi[i] * sa
        dC[i, 0, _C_D] += r * sa * sdi[i]
        dC[i, 1, _C_D] += r * sdi[i] * (ca - 1.0)
    gx, gy = u[0:4], u[4:8]
    M0 = u[8:12] + C[:, 0] * gy - C[:, 1] * gx
    dM0 = gy[:, None] * dC[:, 0] - gx[:, None] * dC[:, 1]
    for j in range(4):
        dM0[j, 8 + j] += 1.0
        dM0[j, 4 + j] += C[j, 0]
        dM0[j, j] -= C[j, 1]
    return M0, dM0


def _chords(u, rows, geom) -> np.ndarray:
    """(4, 2) base-to-tip vectors of the backbones from the evaluated rows (compatibility residuals included)."""
    alpha, delta = float(u[12]), float(u[13])
    r = geom.pitch_radius_m
    tip = rows[14:16]
    cdi = np.cos(delta + BETA * np.arange(3))
    chords = np.empty((4, 2))
    chords[3] = tip
    chords[:3, 0] = tip[0] - rows[4:10:2] - r * math.sin(alpha) * cdi
    chords[:3, 1] = tip[1] - rows[5:10:2] - r * cdi * (math.cos(alpha) - 1.0)
    return chords


def _base_curvature_batch(U_blocks, rows, J, geom):
    """:func:`_base_curvature` of n subsegments at once (rows (n, 16), J (n, 16, 14) from
    :func:`_evaluate_batch`): M0 (n, 4), dM0 (n, 4, 14)."""
    U = np.asarray(U_blocks, float)
    n = U.shape[0]
    alpha, delta = U[:, 12], U[:, 13]
    r = geom.pitch_radius_m
    cdi = np.cos(delta[:, None] + BETA * np.arange(3))
    sdi = np.sin(delta[:, None] + BETA * np.arange(3))
    ca, sa = np.cos(alpha)[:, None], np.sin(alpha)[:, None]
    tip = rows[:, 14:16]
    C = np.empty((n, 4, 2))
    C[:, 3] = tip
    C[:, :3, 0] = tip[:, 0:1] - rows[:, 4:10:2] - r * sa * cdi
    C[:, :3, 1] = tip[:, 1:2] - rows[:, 5:10:2] - r * cdi * (ca - 1.0)
    dC = np.empty((n, 4, 2, 14))
    dC[:, 3] = J[:, 14:16]
    for i in range(3):
        dC[:, i] = J[:, 14:16] - J[:, 4 + 2 * i:6 + 2 * i]
    dC[:, :3, 0, _C_A] -= r * ca * cdi
    dC[:, :3, 1, _C_A] += r * cdi * sa
    dC[:, :3, 0, _C_D] += r * sa * sdi
    dC[:, :3, 1, _C_D] += r * sdi * (ca - 1.0)
    gx, gy = U[:, 0:4], U[:, 4:8]
    M0 = U[:, 8:12] + C[:, :, 0] * gy - C[:, :, 1] * gx
    dM0 = gy[:, :, None] * dC[:, :, 0] - gx[:, :, None] * dC[:, :, 1]
    j = np.arange(4)
    dM0[:, j, 8 + j] += 1.0
    dM0[:, j, 4 + j] += C[:, :, 0]
    dM0[:, j, j] -= C[:, :, 1]
    return M0, dM0


#: From this many unknowns on, the SQP splits its Jacobian by an LU factorisation instead of a complete QR
#: (the n-subsegment problems: 131 unknowns at n = 10, where one QR costs ~1 ms and the LU ~0.2 ms).
LU_SPLIT_FROM = 40


class _Split:
    """The SQP's split of the scaled Jacobian Js (rows, cols), rows < cols: an orthonormal null-space basis
    ``Z`` (cols, cols - rows), the minimum-norm step ``p`` with Js p = -c, and multipliers ``lam`` with
    Js^T lam = g on the row space (least squares by QR; by LU the square part, equal at a KKT point).

    Small problems use the complete QR of Js^T (the original, Table 5's path); large ones partial-pivoting
    LU of Js^T, P Js^T = L U: the null space is P^T [-L1^-T l2^T; I] (orthonormalised), a particular step
    P^T [L1^-T U^-T (-c); 0] less its null-space part."""

    def __init__(self, Js: np.ndarray):
        nrow, ncol = Js.shape
        self.nrow = nrow
        self.lu = ncol >= LU_SPLIT_FROM
        if not self.lu:
            Q, R = np.linalg.qr(Js.T, mode="complete")
            self.Y, self.Z, self.R1 = Q[:, :nrow], Q[:, nrow:], R[:nrow]
            return
        lu, piv, info = _lapack.dgetrf(Js.T)
        if info > 0:
            raise np.linalg.LinAlgError("singular Jacobian")
        perm = np.arange(ncol)
        for i, j in enumerate(piv):  # LAPACK's row interchanges, in order
            perm[i], perm[j] = perm[j], perm[i]
        self.perm = perm
        self.L1 = np.tril(lu[:nrow], -1) + np.eye(nrow)
        self.l2 = lu[nrow:]  # (d, nrow)
        self.U = np.triu(lu[:nrow])
        Zp = np.vstack([-_solve_tri(self.L1, self.l2.T, trans="T", lower=True, unit_diagonal=True), np.eye(ncol - nrow)])
        Z = np.empty_like(Zp)
        Z[perm] = Zp
        self.Z = np.linalg.qr(Z)[0]

    def step(self, c: np.ndarray) -> np.ndarray:
        """The minimum-norm p with Js p = -c."""
        if not self.lu:
            return -self.Y @ np.linalg.solve(self.R1.T, c)
        v = _solve_tri(self.U, -c, trans="T")
        y = np.zeros(len(self.perm))
        y[:self.nrow] = _solve_tri(self.L1, v, trans="T", lower=True, unit_diagonal=True)
        p = np.empty_like(y)
        p[self.perm] = y
        return p - self.Z @ (self.Z.T @ p)

    def multipliers(self, g: np.ndarray) -> np.ndarray:
        if not self.lu:
            return np.linalg.solve(self.R1, self.Y.T @ g)
        gp = g[self.perm][:self.nrow]
        return _solve_tri(self.U, _solve_tri(self.L1, gp, lower=True, unit_diagonal=True))


#: A backbone whose base curvature is below this fraction of the subsegment's largest is near a fold
#: (its turning point near the base): its steps get a second-order correction (see _onto_folds).
_FOLD_CURVATURE_FRACTION = 0.2
#: ... and on it below this fraction.
_ON_FOLD_FRACTION = 1e-4
#: The constraint curvature of the SQP is measured by differences every this many iterations.
_CURVATURE_EVERY = 3
#: Below this scaled residual the iterations reuse the last Jacobian (chord Newton):
#: each then costs an evaluation without partials, about a third of one with them.
CHORD_BELOW = 1e-5


class _Shot:
    """The border of a shooting problem (``_Problem.shoot``) for the null-space SQP.

    Unknowns (u, a), rows c(u, a) = 0 and t(u, a) = 0, with u optimal for Eq. (23) at fixed a:
    Z^T grad f = 0, Z the null space of dc/du.  One Newton step on this square system
    is the SQP step at fixed a, du0 = p0 + Z h0, plus a times the change of that step with a,
    dua = pa + Z ha (dc/du pa = -dc/da; ha from the reduced Hessian and the mixed curvature
    Ha = -(d/da dc/du)^T lam, one difference of the analytic Jacobian along a); the t row then
    decides da.  Its fixed point is the paper's shooting on alpha (T_py) with an Eq. (23)
    solve at every trial alpha, converged at the cost of one solve."""

    def __init__(self, prob: _Problem):
        self.prob = prob
        self.Ha = None

    def border(self, c, Js):
        """(inner residual, inner Jacobian); keeps the shot row, column and corner."""
        self.ct, self.gt, self.tat, self.Ja = float(c[-1]), Js[-1, :-1], float(Js[-1, -1]), Js[:-1, -1]
        return c[:-1], Js[:-1, :-1]

    def measure(self, u, J_in, lam) -> None:
        du = np.zeros_like(u)
        du[self.prob.ci[-1]] = _FD_STEP * self.prob.cs[-1]
        _, Js_eps = self.prob.residual(u + du)
        if Js_eps is not None:
            self.Ha = -(Js_eps[:-1, :-1] - J_in).T @ lam / _FD_STEP
        elif self.Ha is None:
            self.Ha = np.zeros(J_in.shape[1])

    def step(self, split: "_Split", step0, V, w, HZ) -> np.ndarray:
        pa = split.step(self.Ja)
        Z = split.Z
        ha = -V @ ((V.T @ (HZ.T @ pa + Z.T @ self.Ha)) / w)
        dua = pa + Z @ ha
        da = -(self.ct + self.gt @ step0) / (self.gt @ dua + self.tat)
        return np.concatenate([step0 + da * dua, [da]])


def _solve(prob: _Problem, u0, max_iter: int = _MAX_ITER):
    """Solve prob from u0; returns (u, iterations, residual, multipliers or None). Raises ConvergenceError.

    Square problems: Newton.  With d = unknowns - rows > 0 redundancies: a
    null-space SQP for min Eq. (23) (Newton on the rows plus a Newton step in the
    d-dimensional null space, the constraint curvature lambda^T c'' Z measured by
    d directional differences of the analytic Jacobian).  Near the solution the
    last Jacobian and curvature are reused (chord iterations).
    """
    u = np.array(u0, float)
    ci, cs = prob.ci, prob.cs
    shot = _Shot(prob) if prob.shoot else None
    c, Js = prob.residual(u)
    if c is None:
        raise ConvergenceError("initial point outside the domain of real backbones", float("nan"), 0, float(u[12]))
    nrow, ncol = Js.shape
    d = ncol - nrow
    resid = float(np.abs(c).max())
    resid_prev = np.inf
    lam = None
    fresh = True  # Js (and the curvature) belong to the current point
    history = [resid]
    HZ_old = Z_old = None
    for it in range(1, max_iter + 1):
        if d > 0 and not fresh and resid < LOADED_TOL:
            # optimality is judged in the null space of the current Jacobian, not a reused one
            c, Js = prob.residual(u)
            fresh = True
        try:
            if d == 0:
                step = np.linalg.solve(Js, -c)
                opt = 0.0
            else:
                c_in, J_in = (c, Js) if shot is None else shot.border(c, Js)
                if fresh:
                    split = _Split(J_in)
                    Z = split.Z
                p = split.step(c_in)
                _, gyv, Hg = prob.objective(u)
                if shot is not None:  # the shot column does not enter Eq. (23)
                    gyv, Hg = gyv[:-1], Hg[:-1, :-1]
                lam = split.multipliers(gyv)
                if fresh and HZ_old is not None and (it % _CURVATURE_EVERY != 1 or resid < LOADED_TOL):
                    # reuse the measured curvature, carried into the new null basis
                    HZ = HZ_old @ (Z_old.T @ Z)
                    Hr = Z.T @ HZ
                    Hr = 0.5 * (Hr + Hr.T)
                    w, V = np.linalg.eigh(Hr)
                    w = np.maximum(np.abs(w), 1e-8)
                    HZ_old, Z_old = HZ, Z
                elif fresh:
                    HZ = Hg @ Z
                    for col in range(d):
                        du = np.zeros_like(u)
                        du[ci[:len(Z)]] = _FD_STEP * Z[:, col] * cs[:len(Z)]
                        _, Js_eps = prob.residual(u + du)
                        if Js_eps is None:
                            _, Js_eps = prob.residual(u - du)
                            sgn = -1.0
                        else:
                            sgn = 1.0
                        if Js_eps is not None:
                            J_eps = Js_eps if shot is None else Js_eps[:-1, :-1]
                            HZ[:, col] -= sgn * (J_eps - J_in).T @ lam / _FD_STEP
                    if shot is not None:
                        shot.measure(u, J_in, lam)
                    Hr = Z.T @ HZ
                    Hr = 0.5 * (Hr + Hr.T)
                    w, V = np.linalg.eigh(Hr)
                    w = np.maximum(np.abs(w), 1e-8)
                    HZ_old, Z_old = HZ, Z
                rg = Z.T @ gyv
                opt = float(np.abs(rg).max()) / max(1.0, float(np.abs(gyv).max()))
                h = -V @ ((V.T @ (rg + HZ.T @ p)) / w)
                step = p + Z @ h
                if shot is not None:
                    step = shot.step(split, step, V, w, HZ)
        except np.linalg.LinAlgError:
            raise ConvergenceError("singular Jacobian of the loaded problem", resid, it, float(u[12])) from None
        if opt < OPTIMALITY_TOL and (
            resid < LOADED_TOL
            or (resid < ROUNDING_TOL and it > 3 and resid >= 0.5 * resid_prev)  # stalled at rounding level
        ):
            return u, it, resid, lam
        chord = resid < CHORD_BELOW and resid < 0.2 * resid_prev
        resid_prev = resid
        t = 1.0
        turn_now = prob.turn_base
        bc_now = prob.base_curvature
        for _ in range(30):
            u_new = u.copy()
            u_new[ci] += t * step * cs
            prob.base_curvature = bc_now
            prob.turn_base = prob.predict_turn_base(u_new - u) if bc_now is not None else turn_now
            if chord:
                c_new, _ = prob.residual(u_new, jacobian=False)
                if c_new is not None and float(np.abs(c_new).max()) < 0.2 * resid:
                    Js_new = Js
                    prob.base_curvature = bc_now
                    break
                chord = False
            c_new, Js_new = prob.residual(u_new)
            if c_new is None:  # out of the domain by a fold? the step bent back onto it
                u_new, c_new, Js_new = retry_on_folds(prob, u, u_new, bc_now)
            if c_new is not None and (float(np.abs(c_new).max()) <= max(2.0 * resid, 1e-8) or t < 1e-3):
                break
            t *= 0.5
        else:
            raise ConvergenceError("line search failed in the loaded problem", resid, it, float(u[12]))
        fresh = not chord
        u, c, Js = u_new, c_new, Js_new
        resid = float(np.abs(c).max())
        history.append(resid)
        if it > _STALL_ITER and resid > ROUNDING_TOL and resid > 0.1 * history[-_STALL_ITER - 1]:
            if resid < KINK_TOL and opt < OPTIMALITY_TOL and (
                    _tip_moment_vanishes(u) or _on_base_fold(prob.base_curvature)):
                return u, it, resid, lam
            raise ConvergenceError("loaded subsegment solve stalled", resid, it, float(u[12]))
    raise ConvergenceError("loaded subsegment solve did not converge", resid, max_iter, float(u[12]))


def retry_on_folds(prob: "_Problem", u, u_new, base_curvature, residual=None):
    """A line search's trial ``u_new`` left the domain: the first of :func:`fold_candidates` that is
    real, as ``(u_f, c, J)`` of ``residual`` (default ``prob.residual``) with ``prob.turn_base`` set to
    its flags, else ``(u_new, None, None)``."""
    residual = residual or prob.residual
    for u_f, prob.turn_base in fold_candidates(prob, u, u_new, base_curvature):
        c, J = residual(u_f)
        if c is not None:
            return u_f, c, J
    return u_new, None, None


def fold_candidates(prob: "_Problem", u, u_new, base_curvature) -> list:
    """For a Newton trial point ``u_new`` (from ``u``, where the base curvatures and their partials were
    ``base_curvature``) that left the domain of real backbones: points moved back onto it for the
    backbones near a base fold, with their flags, as a list of ``(u_new, turn_base)`` to try in order
    (empty when no backbone is near a fold): the predicted side of each fold, then, for a backbone on
    its fold, the other side too (a turning point cannot move into a backbone that is not inflectional).
    The solvers' line searches (here, cbr.statics.estimation, cbr.statics.compensation) try them before halving the
    step (:func:`retry_on_folds`); see :func:`_onto_folds`."""
    folds = _near_folds(prob, base_curvature)
    if not folds:
        return []
    M0, dM0 = base_curvature
    on_fold = _ON_FOLD_FRACTION * float(np.abs(M0).max())
    on = tuple(j for j in folds if abs(M0[j]) <= on_fold)
    # not those the step takes away from their fold (the domain was left elsewhere then)
    folds = tuple(j for j in folds if j in on or (M0[j] + dM0[j] @ (u_new - u)) * M0[j] < M0[j] * M0[j])
    out = []
    for flip in ((), on) if on else ((),):
        if folds:
            u2, flags = _onto_folds(prob, u, u_new, base_curvature, folds, flip)
            out.append((u2, tuple(flags.get(k, v) for k, v in enumerate(prob.turn_base))))
    return out


def _near_folds(prob, base_curvature) -> tuple:
    """Backbones of a one-subsegment problem whose base curvature is below _FOLD_CURVATURE_FRACTION of
    the largest: near the fold where their turning point passes the base (see :func:`_onto_folds`)."""
    if base_curvature is None or not isinstance(prob, _Problem):
        return ()
    M0 = np.abs(np.asarray(base_curvature[0], float))
    if not np.all(np.isfinite(M0)):
        return ()
    return tuple(int(j) for j in np.flatnonzero(M0 <= _FOLD_CURVATURE_FRACTION * float(M0.max())))


def _onto_folds(prob: "_Problem", u, u_new, base_curvature, folds, flip=()) -> tuple:
    """A second-order correction of the step u -> u_new for backbones near a base fold.

    A backbone's base curvature is M0 = +-sqrt(P(u)) with the smooth
    P = m^2 + 2 EI (g_x (cos alpha - 1) - g_y sin alpha) (= 2 EI D(0), cbr.model.elliptic): the rows carry
    sqrt(P), so Newton's straight step, linear in M0, lands where P < 0 (no real backbone) as M0 goes
    through zero, and the line search then creeps towards the fold.  The step predicts the new M0
    linearly (w); the point is moved along grad P (Gauss-Newton, in the scaled free unknowns) until
    P(u_new) = w^2, and the flag follows the sign of w (of -w for the backbones in ``flip``).
    Returns (u_new, {backbone: flag})."""
    M0, dM0 = base_curvature
    w = {j: float(M0[j] + dM0[j] @ (u_new - u)) * (-1.0 if j in flip else 1.0) for j in folds}
    EI = prob.geom.EI
    ci, cs = prob.ci, prob.cs
    u_new = np.array(u_new, float)
    for _ in range(2):
        gx, gy, m, a = u_new[0:4], u_new[4:8], u_new[8:12], float(u_new[_C_A])
        ca, sa = math.cos(a), math.sin(a)
        G = np.zeros((len(folds), 14))
        r = np.zeros(len(folds))
        for k, j in enumerate(folds):
            P = m[j] * m[j] + 2.0 * EI[j] * (gx[j] * (ca - 1.0) - gy[j] * sa)
            r[k] = w[j] * w[j] - P
            G[k, j] = 2.0 * EI[j] * (ca - 1.0)
            G[k, 4 + j] = -2.0 * EI[j] * sa
            G[k, 8 + j] = 2.0 * m[j]
            G[k, _C_A] = 2.0 * EI[j] * (-gx[j] * sa - gy[j] * ca)
        Gs = G[:, ci] * cs[None, :]
        try:
            lam = np.linalg.solve(Gs @ Gs.T, r)
        except np.linalg.LinAlgError:
            break
        u_new[ci] += (Gs.T @ lam) * cs
    return u_new, {j: w[j] > 0.0 for j in folds}


def _on_base_fold(base_curvature) -> bool:
    """Whether a backbone's base curvature is ~0 (below _ON_FOLD_FRACTION of the largest): the iterate on
    a fold, where the rows go as sqrt of the distance to it and Newton stalls (see KINK_TOL)."""
    if base_curvature is None:
        return False
    M0 = np.abs(np.asarray(base_curvature[0], float)).ravel()
    return bool(np.all(np.isfinite(M0)) and M0.min() <= _ON_FOLD_FRACTION * M0.max())


def _tip_moment_vanishes(u) -> bool:
    """Whether a backbone's end-disk moment is ~0 (below KINK_MOMENT_FRACTION of the largest) in u: the
    unknowns of one subsegment (14,) or of a segment's n blocks of 13 plus delta (13 n + 1,).  See KINK_TOL."""
    u = np.asarray(u, float)
    m = u[8:12] if u.size == 14 else u[:-1].reshape(-1, 13)[:, 8:12]
    m = np.abs(m).reshape(-1, 4)
    return bool(np.any(m < KINK_MOMENT_FRACTION * np.maximum(m.max(axis=1, keepdims=True), 1e-300)))


def _build(prob: _Problem, u, it, resid, lam=None) -> LoadedSubsegment:
    last = getattr(prob, "last", None)
    if last is not None and last[1] == prob.turn_base and np.array_equal(last[0], u):
        rows = last[2]  # the solver's last evaluation was at the solution
    else:
        rows, _ = _evaluate(u, prob.geom, prob.turn_base, prob.wrench, jacobian=False)
    alpha, delta = float(u[12]), float(u[13])
    chords = _chords(u, rows, prob.geom)
    lengths = np.concatenate([rows[11:14], [rows[10] + prob.geom.length_m]])
    sol = LoadedSubsegment(
        alpha_rad=alpha, delta_rad=delta,
        force_sps_n=np.stack([u[0:4], u[4:8]], axis=1).copy(), m_nm=u[8:12].copy(),
        length_m=lengths, chord_sps_m=chords, wrench=prob.wrench, geometry=prob.geom,
        turn_base=tuple(bool(v) for v in prob.turn_base), iterations=it, residual=resid,
        q_delta_nm=float(rows[3]), multiplier=lam)
    _check_buckling(sol)
    return sol


def _check_buckling(sol: LoadedSubsegment) -> None:
    """Raise BucklingError when a backbone's compression (force against its chord) passes the limit."""
    chord = sol.chord_sps_m
    unit = chord / np.linalg.norm(chord, axis=1)[:, None]
    compression = -np.sum(sol.force_sps_n * unit, axis=1)
    limit = buckling_limit_n(sol.geometry, sol.length_m)
    for j in range(4):
        if compression[j] > limit[j]:
            raise BucklingError("123p"[j], compression[j], limit[j], sol.wrench.force_n, sol.wrench.moment_nm)


def _u_from_unloaded(s: SubsegmentSolution) -> np.ndarray:
    f, phi = s.f_n, s.phi_rad
    return np.concatenate([f * np.cos(phi), f * np.sin(phi), s.m_nm, [s.alpha_rad, s.delta_rad]])


#: A continuation step may change any bending or plane angle by at most this (rad);
#: a larger change is a jump to another branch (snap-through) and the step is refused.
MAX_ANGLE_STEP_RAD = math.radians(3.0)


def wrap_angle_rad(a):
    """An angle (float or array, rad) in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def angle_step_rad(u_new, u_old, cols=(_C_A, _C_D)) -> float:
    """The largest change of the angles ``cols`` between two unknown vectors, each taken modulo 2 pi
    (a bending plane may come back wrapped: delta and delta - 2 pi are one plane)."""
    d = np.asarray(u_new, float)[list(cols)] - np.asarray(u_old, float)[list(cols)]
    return float(np.abs(wrap_angle_rad(d)).max())


def _homotopy(make_problem, u0, fail):
    """Solve make_problem(s) for s = 1 from u0 (the solution at s = 0): s = 1 at once, else in
    growing fractions, refusing steps whose angles jump.  ``fail(s_done, exc)`` builds the error
    raised when the steps become too small.  Returns (prob, u, iterations, residual, multipliers)."""
    s_done, u, it_total = 0.0, np.array(u0, float), 0
    step = 1.0
    turn = None
    while True:
        s_next = min(1.0, s_done + step)
        prob = make_problem(s_next)
        if turn is not None:
            prob.turn_base = turn  # carried along: a turning point may have passed a base
        try:
            u_new, it, resid, lam = _solve(prob, u)
            jump = angle_step_rad(u_new, u, getattr(prob, "angle_cols", (_C_A, _C_D)))
            if jump > MAX_ANGLE_STEP_RAD:
                raise ConvergenceError(f"angle jump of {jump:.3g} rad (another branch)", resid, it, float(u_new[12]))
        except ConvergenceError as exc:
            step *= 0.5
            if step < _MIN_LOAD_STEP:
                raise fail(s_done, exc) from None
            continue
        it_total += it
        s_done, u, turn = s_next, u_new, prob.turn_base
        if s_done >= 1.0:
            return prob, u, it_total, resid, lam
        step = min(2.0 * step, 1.0 - s_done)


def _continuation(make_problem, u0, wrench: PlanarWrench):
    """:func:`_homotopy` in the load fraction; LoadLimitError when it stalls."""
    def fail(s_done, exc):
        return LoadLimitError(wrench.force_n, wrench.moment_nm, s_done, getattr(exc, "residual", float("nan")),
                              getattr(exc, "iterations", 0), exc.alpha_rad)
    if wrench.is_zero:
        prob = make_problem(1.0)
        return (prob,) + _solve(prob, u0)
    return _homotopy(make_problem, u0, fail)


# ---------------------------------------------------------------------------
# Public solves
# ---------------------------------------------------------------------------

def _check_lengths(lengths_m) -> np.ndarray:
    L = np.asarray(lengths_m, dtype=float)
    if L.shape != (3,) or not np.all(np.isfinite(L)) or np.any(L <= 0):
        raise ParameterError("lengths_m", lengths_m, "3 finite secondary backbone lengths > 0 m (order 1, 2, 3)")
    return L


def _circular_inverse(L, geom: SubsegmentGeometry):
    """(alpha, delta) of the circular model (Eq. 36: L_i = L - r alpha cos delta_i) from 3 lengths."""
    q = L - geom.length_m
    sig = BETA * np.arange(3)
    ac = -2.0 / (3.0 * geom.pitch_radius_m) * float(np.sum(q * np.cos(sig)))
    as_ = 2.0 / (3.0 * geom.pitch_radius_m) * float(np.sum(q * np.sin(sig)))
    return math.hypot(ac, as_), math.atan2(as_, ac)


#: Start lengths this close to the requested ones need no homotopy in the lengths (m).
_SAME_LENGTH_M = 1e-6
#: A loaded start this close in every length (m) is first tried with lengths and load changed at once.
_WARM_LENGTH_M = 100e-6
#: Below this circular-model bending angle the lengths are taken as a straight segment (rad).
_STRAIGHT_RAD = 1e-6


def deflect(lengths_m, wrench: PlanarWrench | None = None, geometry: SubsegmentGeometry | None = None,
            start: SubsegmentSolution | LoadedSubsegment | None = None) -> LoadedSubsegment:
    """Forward kinestatics of one subsegment: secondary lengths (3,) m and a wrench -> equilibrium.

    alpha and delta are unknowns (14 equations, 14 unknowns, Newton with the
    analytic Jacobian).  ``start``: a nearby solution (default: the unloaded
    mode-1 solution at the circular model's (alpha, delta) for these lengths).
    The load is applied at once, or in growing fractions when that fails.

    Raises LoadLimitError (no equilibrium near the unloaded one), BucklingError,
    ParameterError.
    """
    L = _check_lengths(lengths_m)
    geom = geometry or SubsegmentGeometry()
    wrench = wrench or PlanarWrench()
    if start is None:
        a0, d0 = _circular_inverse(L, geom)
        if a0 < _STRAIGHT_RAD:
            raise ParameterError("lengths_m", tuple(L), "lengths of a bent subsegment (the straight one has no bending plane)")
        start = solve_subsegment(min(a0, math.radians(170.0)), d0, geom)
    if isinstance(start, SubsegmentSolution):
        u0 = _u_from_unloaded(start)
        turn = tuple(bool(v) for v in start.turning)
    else:
        u0 = start.as_vector()
        turn = start.turn_base
    rows = _R_EQ + (_R_QD,) + _R_COMP + (_R_LP,) + _R_LS
    targets = np.zeros(14)
    targets[11:14] = L
    start_wrench = PlanarWrench() if isinstance(start, SubsegmentSolution) else start.wrench
    L_start = start.length_m[:3] if isinstance(start, SubsegmentSolution) else \
        _evaluate(u0, geom, turn, start_wrench, jacobian=False)[0][11:14]
    if isinstance(start, LoadedSubsegment) and np.abs(L_start - L).max() <= _WARM_LENGTH_M:
        # a warm start along a trajectory: new lengths and new load in one Newton solve (the homotopies
        # below when it fails or lands on another branch)
        prob = _Problem(geom, turn, wrench, rows, tuple(range(14)), targets)
        try:
            u, it, resid, lam = _solve(prob, u0)
            if angle_step_rad(u, u0) <= MAX_ANGLE_STEP_RAD:
                return _build(prob, u, it, resid)
        except ConvergenceError:
            pass
        turn = start.turn_base
    if np.abs(L_start - L).max() > _SAME_LENGTH_M:
        # the equilibrium with these lengths under the start's load first: a homotopy in the lengths
        def make_l(s):
            t = targets.copy()
            t[11:14] = L_start + s * (L - L_start)
            return _Problem(geom, turn, start_wrench, rows, tuple(range(14)), t)

        def fail_l(s_done, exc):
            return ConvergenceError(f"forward kinematics: lengths followed up to {100 * s_done:.3g} % of the way "
                                    f"from the start to {tuple(L)} m", getattr(exc, "residual", float("nan")),
                                    getattr(exc, "iterations", 0), exc.alpha_rad)

        prob_l, u0 = _homotopy(make_l, u0, fail_l)[:2]
        turn = prob_l.turn_base

    def make(s):
        w = start_wrench.scaled(1.0 - s)
        w = PlanarWrench((w.force_n[0] + s * wrench.force_n[0], w.force_n[1] + s * wrench.force_n[1]),
                         w.moment_nm + s * wrench.moment_nm)
        return _Problem(geom, turn, w, rows, tuple(range(14)), targets)

    if start_wrench == wrench:
        prob = make(1.0)
        u, it, resid, lam = _solve(prob, u0)
    else:
        prob, u, it, resid, lam = _continuation(make, u0, wrench)
    return _build(prob, u, it, resid)


def solve_delta_fixed(lengths_m, delta_rad: float, wrench: PlanarWrench, geometry: SubsegmentGeometry | None = None,
                      start: SubsegmentSolution | LoadedSubsegment | None = None) -> LoadedSubsegment:
    """Like :func:`deflect` with the bending plane held at ``delta_rad`` (the Q_delta row dropped).

    The result's ``q_delta_nm`` is the generalised force conjugate to delta that
    holding it requires; used by the energy check and to show what holding delta does.
    """
    L = _check_lengths(lengths_m)
    geom = geometry or SubsegmentGeometry()
    if start is None:
        start = deflect(L, PlanarWrench(), geom)
    u0 = start.as_vector() if isinstance(start, LoadedSubsegment) else _u_from_unloaded(start)
    u0[_C_D] = check_finite("delta_rad", delta_rad)
    turn = start.turn_base if isinstance(start, LoadedSubsegment) else tuple(bool(v) for v in start.turning)
    rows = _R_EQ + _R_COMP + (_R_LP,) + _R_LS
    targets = np.zeros(13)
    targets[10:13] = L

    def make(s):
        return _Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets)

    prob, u, it, resid, lam = _continuation(make, u0, wrench)
    return _build(prob, u, it, resid)


def _restore_at_alpha(alpha, unloaded: SubsegmentSolution, u_start, wrench, geom, res, turn):
    """Eq. (23) with alpha and delta held: 12 unknowns, 11 rows, one redundancy."""
    rows = _R_EQ + (_R_QD,) + _R_COMP + (_R_LP,)
    targets = np.zeros(len(rows))
    u0 = np.array(u_start, float)
    if u0[_C_A] != alpha:  # moments scale with the bending angle (circular model)
        u0[8:12] *= alpha / u0[_C_A]
        u0[_C_A] = alpha

    def make(s):
        return _Problem(geom, turn, wrench.scaled(s), rows, tuple(range(12)), targets, res)

    try:
        return _continuation(make, u0, wrench)
    except ConvergenceError:
        if u_start[_C_A] == alpha:
            raise
    # start again from the unloaded solution at this angle
    s_a = solve_subsegment(alpha, unloaded.delta_rad, geom, res, warm_start=unloaded)
    return _continuation(make, _u_from_unloaded(s_a), wrench)


def restore(alpha_rad: float, delta_rad: float, wrench: PlanarWrench, geometry: SubsegmentGeometry | None = None,
            resolution: Resolution | None = None, target: str = "orientation",
            unloaded: SubsegmentSolution | None = None) -> LoadedSubsegment:
    """Secondary lengths that restore the unloaded tip orientation or position under ``wrench``.

    The unloaded state is ``solve_subsegment(alpha_rad, delta_rad, geometry, resolution)``
    (``resolution`` defaults to mode 2, as in the paper's Table 5); the restored
    equilibrium keeps delta (Q_delta = 0 is then a condition on the loads).

    ``target``:

    * ``"orientation"`` (Eq. 40): alpha held; Eq. (23) resolves the one redundancy.
    * ``"position"`` (Eq. 41 as the paper solves it): for each trial alpha the
      loads solve Eq. (23) with alpha held; alpha is shot until T_py is the
      unloaded one (T_px is then not restored).
    * ``"position-exact"``: both tip coordinates restored with alpha free; the
      loads are fully decided (no redundancy left for Eq. 23).

    The restored lengths are the result's ``length_m``.  The solve starts from
    the unloaded solution's loads, which keeps mode 2 on the paper's branch
    (primary pushed).
    """
    if target not in TARGETS:
        raise ParameterError("target", target, " | ".join(TARGETS))
    geom = geometry or SubsegmentGeometry()
    res = resolution or mode2(geom)
    s0 = unloaded or solve_subsegment(alpha_rad, delta_rad, geom, res)
    u0 = _u_from_unloaded(s0)
    turn = tuple(bool(v) for v in s0.turning)
    if target == "orientation":
        prob, u, it, resid, lam = _restore_at_alpha(s0.alpha_rad, s0, u0, wrench, geom, res, turn)
        return _build(prob, u, it, resid, lam)
    tip0 = s0.tip_position_sps_m
    if target == "position-exact":
        rows = _R_EQ + (_R_QD,) + _R_COMP + (_R_LP,) + (_R_TX, _R_TY)
        targets = np.zeros(len(rows))
        targets[-2:] = tip0[:2]

        def make(s):
            return _Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets)

        prob, u, it, resid, lam = _continuation(make, u0, wrench)
        return _build(prob, u, it, resid)
    # the paper's Eq. (41): alpha shot until T_py is restored, the loads from Eq. (23) at that alpha
    rows = _R_EQ + (_R_QD,) + _R_COMP + (_R_LP,) + (_R_TY,)
    targets = np.zeros(len(rows))
    targets[-1] = tip0[1]

    def make(s):
        return _Problem(geom, turn, wrench.scaled(s), rows, tuple(range(13)), targets, res, shoot=True)

    prob, u, it, resid, lam = _continuation(make, u0, wrench)
    return _build(prob, u, it, resid, lam)
