"""The rows of one loaded subsegment and their analytic Jacobian (paper Sec. 5, App. C).

Frames, signs and units: docs/conventions.md.  Everything is in the subsegment
frame SPS of the (single, distal = proximal) subsegment: x along the base
disk's normal, the robot bends toward -y, z normal to the bending plane.

Unknowns (14, "u"): the disk's force on each backbone tip in Cartesian SPS
components (g_x,j, g_y,j), j = 1, 2, 3, p (smooth through f_j = 0, unlike
the paper's (f_j, phi_j)), the tip moments m_j, the bending angle alpha and
the bending-plane angle delta.

Rows (:func:`evaluate`), all with analytic partials from App. C:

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

The index constants name the rows (``R_*``) and the unknowns (``C_*``); :func:`scales`
gives their natural units (the solvers work in rows and unknowns divided by them).
"""

from __future__ import annotations

import math

import numpy as np

from cbr.model.elliptic import backbone_integrals_fast
from cbr.model.params import BETA, SubsegmentGeometry
from cbr.model.subsegment import SubsegmentSolution
from cbr.statics._equilibrium import PlanarWrench

__all__ = [
    "R_EQ", "R_QD", "R_COMP", "R_LP", "R_LS", "R_TX", "R_TY",
    "C_GX", "C_GY", "C_M", "C_A", "C_D",
    "F_FLOOR",
    "scales",
    "evaluate",
    "evaluate_batch",
    "backbone_chords",
    "base_curvature",
    "base_curvature_batch",
    "u_from_unloaded",
]

#: Force below which a backbone's Cartesian force is nudged off zero (the partials divide by f).
F_FLOOR = 1e-13

# row indices
R_EQ = (0, 1, 2)  # force x, y, moment z
R_QD = 3
R_COMP = tuple(range(4, 10))
R_LP = 10
R_LS = (11, 12, 13)
R_TX, R_TY = 14, 15
# column indices
C_GX = (0, 1, 2, 3)
C_GY = (4, 5, 6, 7)
C_M = (8, 9, 10, 11)
C_A, C_D = 12, 13


def scales(geom: SubsegmentGeometry):
    """(row scales (16,), unknown scales (14,)): EI_p / L^2 for forces, that times L for moments, L for
    lengths and positions, 1 for angles (L, EI_p the primary's length and stiffness)."""
    L = geom.length_m
    sF = geom.EI[3] / (L * L)
    sM = sF * L
    row = np.array([sF, sF, sM, sM] + [L] * 6 + [L] * 4 + [L, L])
    col = np.array([sF] * 8 + [sM] * 4 + [1.0, 1.0])
    return row, col


def _polar(gx, gy):
    """(g_x with vanishing forces nudged along x, f, phi) of Cartesian tip forces (any shape)."""
    f = np.hypot(gx, gy)
    tiny = f < F_FLOOR
    if np.any(tiny):  # direction of a vanishing force: along x (the partials divide by f)
        gx = np.where(tiny, F_FLOOR, gx)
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


def evaluate(u, geom: SubsegmentGeometry, turn_base, wrench: PlanarWrench, jacobian: bool = True):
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
    J[2, C_A] = r * float(np.sum(cdi * (ca * gys + sa * gxs)))
    J[2, C_D] = -r * float(np.sum(sdi * (sa * gys - ca * gxs)))
    J[3, 0:3] = r * sdi * sa
    J[3, 4:7] = r * sdi * (ca - 1.0)
    J[3, C_A] = r * float(np.sum(sdi * (ca * gxs - sa * gys)))
    J[3, C_D] = r * float(np.sum(cdi * (sa * gxs + (ca - 1.0) * gys)))
    for i in range(3):
        rx, ry = 4 + 2 * i, 5 + 2 * i
        for q, cols in enumerate(((3, i), (7, 4 + i), (11, 8 + i))):
            cp, cs = cols
            J[rx, cp] += dcx[3, q]
            J[ry, cp] += dcy[3, q]
            J[rx, cs] -= dcx[i, q]
            J[ry, cs] -= dcy[i, q]
        J[rx, C_A] = dcx[3, 3] - dcx[i, 3] - r * ca * cdi[i]
        J[ry, C_A] = dcy[3, 3] - dcy[i, 3] + r * cdi[i] * sa
        J[rx, C_D] = r * sa * sdi[i]
        J[ry, C_D] = r * sdi[i] * (ca - 1.0)
    for j in range(4):
        for q, c in enumerate((j, 4 + j, 8 + j, C_A)):
            J[10 if j == 3 else 11 + j, c] += dL[j, q]
    for q, c in enumerate((3, 7, 11, C_A)):
        J[14, c] = dcx[3, q]
        J[15, c] = dcy[3, q]
    return rows, J


def evaluate_batch(U_blocks, lengths_m, geom: SubsegmentGeometry, turn_base, wrench: PlanarWrench,
                    jacobian: bool = True):
    """:func:`evaluate` of n subsegments at once: ``U_blocks`` (n, 14), ``lengths_m`` (n,) their primary
    lengths (m), the same tubes and pitch radius (``geom``), ``turn_base`` (n, 4).  Returns rows (n, 16) and
    J (n, 16, 14) (or None), equal to n calls of :func:`evaluate` (tested); the n-subsegment segment
    evaluates its subsegments through it (one numpy operation per term instead of n).  Kept beside
    :func:`evaluate` rather than under it: for one subsegment (the online loops) the batch costs 50 %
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
    J[:, 2, C_A] = r * np.sum(cdi * (ca_ * gys + sa_ * gxs), axis=1)
    J[:, 2, C_D] = -r * np.sum(sdi * (sa_ * gys - ca_ * gxs), axis=1)
    J[:, 3, 0:3] = r * sdi * sa_
    J[:, 3, 4:7] = r * sdi * cm1
    J[:, 3, C_A] = r * np.sum(sdi * (ca_ * gxs - sa_ * gys), axis=1)
    J[:, 3, C_D] = r * np.sum(cdi * (sa_ * gxs + cm1 * gys), axis=1)
    for i in range(3):
        rx, ry = 4 + 2 * i, 5 + 2 * i
        for q, (cp, cs) in enumerate(((3, i), (7, 4 + i), (11, 8 + i))):
            J[:, rx, cp] += dcx[:, 3, q]
            J[:, ry, cp] += dcy[:, 3, q]
            J[:, rx, cs] -= dcx[:, i, q]
            J[:, ry, cs] -= dcy[:, i, q]
        J[:, rx, C_A] = dcx[:, 3, 3] - dcx[:, i, 3] - r * ca * cdi[:, i]
        J[:, ry, C_A] = dcy[:, 3, 3] - dcy[:, i, 3] + r * cdi[:, i] * sa
        J[:, rx, C_D] = r * sa * sdi[:, i]
        J[:, ry, C_D] = r * sdi[:, i] * (ca - 1.0)
    for j in range(4):
        for q, c in enumerate((j, 4 + j, 8 + j, C_A)):
            J[:, 10 if j == 3 else 11 + j, c] += dL[:, j, q]
    for q, c in enumerate((3, 7, 11, C_A)):
        J[:, 14, c] = dcx[:, 3, q]
        J[:, 15, c] = dcy[:, 3, q]
    return rows, J


def base_curvature(u, rows, J, geom):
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
    C = backbone_chords(u, rows, geom)
    dC = np.empty((4, 2, 14))
    dC[3] = J[14:16]
    for i in range(3):
        dC[i] = J[14:16] - J[4 + 2 * i:6 + 2 * i]
        dC[i, 0, C_A] -= r * ca * cdi[i]
        dC[i, 1, C_A] += r * cdi[i] * sa
        dC[i, 0, C_D] += r * sa * sdi[i]
        dC[i, 1, C_D] += r * sdi[i] * (ca - 1.0)
    gx, gy = u[0:4], u[4:8]
    M0 = u[8:12] + C[:, 0] * gy - C[:, 1] * gx
    dM0 = gy[:, None] * dC[:, 0] - gx[:, None] * dC[:, 1]
    for j in range(4):
        dM0[j, 8 + j] += 1.0
        dM0[j, 4 + j] += C[j, 0]
        dM0[j, j] -= C[j, 1]
    return M0, dM0


def backbone_chords(u, rows, geom) -> np.ndarray:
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


def base_curvature_batch(U_blocks, rows, J, geom):
    """:func:`base_curvature` of n subsegments at once (rows (n, 16), J (n, 16, 14) from
    :func:`evaluate_batch`): M0 (n, 4), dM0 (n, 4, 14)."""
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
    dC[:, :3, 0, C_A] -= r * ca * cdi
    dC[:, :3, 1, C_A] += r * cdi * sa
    dC[:, :3, 0, C_D] += r * sa * sdi
    dC[:, :3, 1, C_D] += r * sdi * (ca - 1.0)
    gx, gy = U[:, 0:4], U[:, 4:8]
    M0 = U[:, 8:12] + C[:, :, 0] * gy - C[:, :, 1] * gx
    dM0 = gy[:, :, None] * dC[:, :, 0] - gx[:, :, None] * dC[:, :, 1]
    j = np.arange(4)
    dM0[:, j, 8 + j] += 1.0
    dM0[:, j, 4 + j] += C[:, :, 0]
    dM0[:, j, j] -= C[:, :, 1]
    return M0, dM0


def u_from_unloaded(s: SubsegmentSolution) -> np.ndarray:
    """The 14 unknowns u of an unloaded solution (its forces in Cartesian SPS components)."""
    f, phi = s.f_n, s.phi_rad
    return np.concatenate([f * np.cos(phi), f * np.sin(phi), s.m_nm, [s.alpha_rad, s.delta_rad]])
