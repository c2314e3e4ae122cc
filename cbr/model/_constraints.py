"""The constraints of one unloaded subsegment (paper Eqs. 1, 12, 24), in two forms.

* :func:`reduced_constraints`: the 7 independent rows in the symmetric variables
  (signed chord forces and tip moments) that :func:`cbr.model.subsegment.solve_subsegment`
  solves, with their analytic Jacobian (:class:`Context` holds one (alpha, delta)'s constants).
* :func:`full_constraints`: the paper's full 13-row vector with the general Table 2
  integrals, independent of the symmetric form; every solution is checked against it.

:func:`scales` gives the rows' and variables' natural units; :func:`backbone_angles` the
angles delta_i.  SI units, subsegment frame SPS (docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np

from cbr.model.elastica import half_backbone
from cbr.model.elliptic import backbone_integrals, int_cs
from cbr.model.params import BETA, SubsegmentGeometry

__all__ = ["backbone_angles", "scales", "Context", "reduced_constraints", "full_constraints"]


def backbone_angles(delta_rad: float) -> np.ndarray:
    """delta_i = delta + (i - 1) beta, i = 1, 2, 3: angle from the bending plane to backbone i."""
    return delta_rad + BETA * np.arange(3)


def scales(geom: SubsegmentGeometry) -> tuple[float, float]:
    """(force scale EI_p / L^2 (N), moment scale EI_p / L (N m)) of the reduced rows and variables."""
    L = geom.length_m
    sF = geom.EI[3] / (L * L)
    return sF, sF * L


class Context:
    """Constants of one subsegment problem at fixed (alpha, delta), for fast evaluation."""

    def __init__(self, alpha: float, delta: float, geom: SubsegmentGeometry):
        self.alpha = alpha
        self.EI = geom.EI_tuple
        self.k = tuple(math.sqrt(2.0 * e) for e in self.EI)
        self.r = geom.pitch_radius_m
        self.L = geom.length_m
        self.sF, self.sM = scales(geom)
        di = (delta, delta + BETA, delta + 2.0 * BETA)
        self.cd = tuple(math.cos(v) for v in di)
        self.sd = tuple(math.sin(v) for v in di)
        self.ca, self.sa = math.cos(0.5 * alpha), math.sin(0.5 * alpha)
        sF, sM = self.sF, self.sM
        # constant rows of the Jacobian (equilibrium rows are linear in x)
        cd, sd, k = self.cd, self.sd, -self.r * self.ca / sM
        self.J0 = np.array((
            (1.0 / sF, 1.0 / sF, 1.0 / sF, 1.0 / sF, 0.0, 0.0, 0.0, 0.0),
            (sd[0] / sF, sd[1] / sF, sd[2] / sF, 0.0, 0.0, 0.0, 0.0, 0.0),
            (k * cd[0], k * cd[1], k * cd[2], 0.0, -1.0 / sM, -1.0 / sM, -1.0 / sM, -1.0 / sM),
            (0.0,) * 8, (0.0,) * 8, (0.0,) * 8, (0.0,) * 8,
        ))

    def constraints(self, x, deriv: bool = True):
        F0, F1, F2, F3, m0, m1, m2, m3 = (float(v) for v in x)
        a, EI, k, L, r = self.alpha, self.EI, self.k, self.L, self.r
        cd, sd, sF, sM = self.cd, self.sd, self.sF, self.sM
        h0 = half_backbone(F0, m0, a, EI[0])
        h1 = half_backbone(F1, m1, a, EI[1])
        h2 = half_backbone(F2, m2, a, EI[2])
        hp = half_backbone(F3, m3, a, EI[3])
        ch = (k[0] * h0[1], k[1] * h1[1], k[2] * h2[1], k[3] * hp[1])
        ln = (k[0] * h0[0], k[1] * h1[0], k[2] * h2[0], k[3] * hp[0])
        cdF = cd[0] * F0 + cd[1] * F1 + cd[2] * F2
        tw = 2.0 * r * self.sa
        c = np.array((
            (F0 + F1 + F2 + F3) / sF,
            (sd[0] * F0 + sd[1] * F1 + sd[2] * F2) / sF,
            (-(m0 + m1 + m2 + m3) - r * self.ca * cdF) / sM,
            (ch[0] - ch[3] + tw * cd[0]) / L,
            (ch[1] - ch[3] + tw * cd[1]) / L,
            (ch[2] - ch[3] + tw * cd[2]) / L,
            (ln[3] - L) / L,
        ))
        if not deriv:
            return c, None, None, ln, ch
        kp = k[3] / L
        pF, pm = -kp * hp[5], -kp * hp[6]
        k0, k1, k2 = k[0] / L, k[1] / L, k[2] / L
        J = self.J0.copy()
        J[3:7] = (
            (k0 * h0[5], 0.0, 0.0, pF, k0 * h0[6], 0.0, 0.0, pm),
            (0.0, k1 * h1[5], 0.0, pF, 0.0, k1 * h1[6], 0.0, pm),
            (0.0, 0.0, k2 * h2[5], pF, 0.0, 0.0, k2 * h2[6], pm),
            (0.0, 0.0, 0.0, kp * hp[2], 0.0, 0.0, 0.0, kp * hp[3]),
        )
        pa = kp * hp[7]
        rc = r * self.ca / L
        c_a = np.array((
            0.0,
            0.0,
            0.5 * r * self.sa * cdF / sM,
            k0 * h0[7] - pa + rc * cd[0],
            k1 * h1[7] - pa + rc * cd[1],
            k2 * h2[7] - pa + rc * cd[2],
            kp * hp[4],
        ))
        return c, J, c_a, ln, ch


def reduced_constraints(x, alpha, delta, geom: SubsegmentGeometry, deriv: bool = True):
    """The 7 independent constraints in the symmetric variables x = (F_1..F_p, m_1..m_p).

    Rows (scaled to be of order 1): force balance along the chord, out-of-plane
    moment sum_i sin(delta_i) F_i, in-plane moment about G_p, chord
    compatibility of backbones 1, 2, 3 (Eq. 12 along the chord), primary
    length (Eq. 24).

    Returns ``(c, J, c_alpha, lengths, chords)``: c (7,), J (7, 8) its Jacobian
    with respect to x in SI units, c_alpha (7,) its partial with respect to
    alpha, and the backbone lengths and chords (4 floats each) in m.  J and
    c_alpha are None unless ``deriv``.
    """
    return Context(alpha, delta, geom).constraints(x, deriv)


def full_constraints(f, phi, m, alpha, delta, geom: SubsegmentGeometry, f_ext=(0.0, 0.0), m_ext=0.0,
                     turn_base=None, jacobian: bool = False):
    """Eq. (1) (6 rows), Eq. (12) (6 rows) and Eq. (24) (1 row) in SI units.

    ``f``, ``phi``, ``m``: (4,) in backbone order 1, 2, 3, p (the paper's 12
    unknowns x_a).  ``turn_base`` (4,) bool marks backbones whose tangent
    reverses near the base (defaults to the symmetric rule: the same as at the
    tip, m > 0).  Rows: force x, y, z; moment about G_p x, y, z; compatibility
    x, y for backbones 1, 2, 3; primary length.

    With ``jacobian`` also returns the analytic (13, 13) Jacobian with respect
    to (f_1..f_p, phi_1..phi_p, m_1..m_p, alpha), from the partials of the
    Table 2 integrals (App. C, Eqs. C5-C9).
    """
    f, phi, m = (np.asarray(v, dtype=float) for v in (f, phi, m))
    EI = geom.EI
    r = geom.pitch_radius_m
    if turn_base is None:
        turn_base = m > 0
    res = backbone_integrals(f, phi, m, alpha, EI, turn_base=turn_base, deriv=jacobian)
    I1, Ic, Is = res[:3]
    intc, ints = int_cs(Ic, Is, phi)
    k = np.sqrt(EI / 2.0)
    di = backbone_angles(delta)
    cph, sph = np.cos(phi), np.sin(phi)
    fv = np.stack([f * cph, f * sph, np.zeros(4)], axis=1)  # (4, 3)
    ca, sa = math.cos(alpha), math.sin(alpha)
    cdi, sdi = np.cos(di), np.sin(di)
    GpGi = -r * np.stack([sa * cdi, ca * cdi, sdi], axis=1)
    force = -fv.sum(0) + np.array([f_ext[0], f_ext[1], 0.0])
    moment = np.array([0.0, 0.0, -m.sum() + m_ext]) + np.cross(GpGi, -fv[:3]).sum(0)
    comp = np.empty(6)
    comp[0::2] = k[3] * intc[3] - k[:3] * intc[:3] - r * sa * cdi
    comp[1::2] = k[3] * ints[3] - k[:3] * ints[:3] - r * cdi * (ca - 1.0)
    length = k[3] * I1[3] - geom.length_m
    c = np.concatenate([force, moment, comp, [length]])
    if not jacobian:
        return c
    dI1, dIc, dIs = res[3:]
    # Eqs. (C5)-(C9): partials of Int_c, Int_s; columns (f, phi, m, alpha) per backbone
    dintc = cph[:, None] * dIc + sph[:, None] * dIs
    dints = sph[:, None] * dIc - cph[:, None] * dIs
    dintc[:, 1] += -sph * Ic + cph * Is
    dints[:, 1] += cph * Ic + sph * Is
    J = np.zeros((13, 13))
    F, P, M, A = 0, 4, 8, 12  # column offsets
    for j in range(4):
        J[0, F + j], J[0, P + j] = -cph[j], f[j] * sph[j]
        J[1, F + j], J[1, P + j] = -sph[j], -f[j] * cph[j]
        J[5, M + j] = -1.0
    gx, gy, gz = GpGi[:, 0], GpGi[:, 1], GpGi[:, 2]
    for i in range(3):
        # moment rows: Mx = sum gz f sin(phi), My = -sum gz f cos(phi),
        # Mz = -sum m + sum f (gy cos(phi) - gx sin(phi))
        J[3, F + i], J[3, P + i] = gz[i] * sph[i], gz[i] * f[i] * cph[i]
        J[4, F + i], J[4, P + i] = -gz[i] * cph[i], gz[i] * f[i] * sph[i]
        J[5, F + i] = gy[i] * cph[i] - gx[i] * sph[i]
        J[5, P + i] = -f[i] * (gy[i] * sph[i] + gx[i] * cph[i])
    gx_a, gy_a = -r * ca * cdi, r * sa * cdi
    J[5, A] = np.sum(f[:3] * (gy_a * cph[:3] - gx_a * sph[:3]))
    for i in range(3):
        for q, off in enumerate((F, P, M)):
            J[6 + 2 * i, off + 3] = k[3] * dintc[3, q]
            J[7 + 2 * i, off + 3] = k[3] * dints[3, q]
            J[6 + 2 * i, off + i] = -k[i] * dintc[i, q]
            J[7 + 2 * i, off + i] = -k[i] * dints[i, q]
        J[6 + 2 * i, A] = k[3] * dintc[3, 3] - k[i] * dintc[i, 3] - r * ca * cdi[i]
        J[7 + 2 * i, A] = k[3] * dints[3, 3] - k[i] * dints[i, 3] + r * cdi[i] * sa
    for q, off in enumerate((F, P, M)):
        J[12, off + 3] = k[3] * dI1[3, q]
    J[12, A] = k[3] * dI1[3, 3]
    return c, J

