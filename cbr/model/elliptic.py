"""Elliptic-integral primitives of the planar elastica (paper Sec. 3.2, Table 2, App. B-C).

Everything here is dimension-free in the angles and works on numpy arrays
(broadcasting).  Symbols follow the paper:

* ``z``  integration limit (rad), ``a`` and ``p`` the constants of the
  integrand ``1/sqrt(a + p cos(t))`` (N, the same unit as the backbone force).
* ``F(phi|m)``, ``E(phi|m)`` incomplete elliptic integrals of the first and
  second kind in the *parameter* convention ``m = k**2`` (scipy's convention),
  ``D(phi|m) = (F - E)/m = int sin^2 / sqrt(1 - m sin^2)``.

Two layers:

1. :func:`legendre` -- F, E, D and their m-derivatives for any amplitude in
   ``[0, pi]`` and any parameter with ``m sin^2(phi) < 1`` (so also ``m < 0``
   and ``m > 1``), evaluated through scipy's Carlson symmetric integrals
   ``elliprf``/``elliprd``.  The symmetric forms have no removable
   singularities at ``m = 0`` or ``m = 1``; that is why the model uses them.
2. The paper's primitives ``I1+, Ic+, I1-, Ic-`` (Eqs. 25-28), the Table 2
   integrals ``I1, Ic`` for its four phi ranges, ``Is`` (Eq. B11), the f = 0
   limit (Eqs. 13-15), and backbones with turning points (theta' = 0 inside).

Analytic partial derivatives (App. C) are returned wherever a function takes
``deriv=True``.  The same formulas one backbone at a time in plain floats (the
solvers' hot path: :func:`legendre_scalar`, :func:`backbone_integrals_scalar`,
:func:`backbone_integrals_fast`) are in :mod:`cbr.model._elliptic_scalar` and
offered here.
"""

from __future__ import annotations

import numpy as np
from scipy import special as _sp

from cbr.model._elliptic_scalar import (
    GL_W,
    GL_X,
    SERIES_PARAMETER,
    backbone_integrals_fast,
    backbone_integrals_scalar,
    legendre_scalar,
)

__all__ = [
    "legendre",
    "legendre_scalar",
    "i1_plus",
    "ic_plus",
    "i1_minus",
    "ic_minus",
    "backbone_integrals",
    "backbone_integrals_scalar",
    "backbone_integrals_fast",
    "int_cs",
    "SERIES_PARAMETER",
]


def _sin4_over_delta3_quad(phi, m):
    """T2 = int_0^phi sin^4 (1 - m sin^2)^(-3/2) by 12-point Gauss-Legendre.

    Used where |m| sin^2(phi) <= SERIES_PARAMETER: there the integrand is a
    smooth, nearly polynomial function and the rule is exact to rounding,
    while the closed form below cancels (relative error ~ eps/(m phi^2)).
    """
    phi = np.asarray(phi, dtype=float)
    s = np.sin(phi[..., None] * GL_X)
    s2 = s * s
    vals = s2 * s2 * (1.0 - np.asarray(m, dtype=float)[..., None] * s2) ** -1.5
    return phi * (vals @ GL_W)


def _sin4_over_delta3(phi, m, F, U2):
    """T2 = int sin^4/Delta^3 = ([s c/Delta] - F + (2 - m) U2)/m, by quadrature where that cancels."""
    s, c = np.sin(phi), np.cos(phi)
    small = np.abs(m) * s * s <= SERIES_PARAMETER
    ms = np.where(small, 1.0, m)
    with np.errstate(invalid="ignore", divide="ignore"):
        closed = (s * c / np.sqrt(1.0 - m * s * s) - F + (2.0 - m) * U2) / ms
    if np.any(small):
        return np.where(small, _sin4_over_delta3_quad(phi, m), closed)
    return closed


def _legendre_principal(phi, m, deriv):
    s, c = np.sin(phi), np.cos(phi)
    s2, c2 = s * s, c * c
    d2 = 1.0 - m * s2
    F = s * _sp.elliprf(c2, d2, 1.0)
    s3 = s2 * s / 3.0
    D = s3 * _sp.elliprd(c2, d2, 1.0)
    E = F - m * D
    if not deriv:
        return F, E, D, None, None, None
    U2 = s3 * _sp.elliprd(c2, 1.0, d2)  # int sin^2 / Delta^3
    F_m = 0.5 * U2
    E_m = -0.5 * D
    D_m = 0.5 * _sin4_over_delta3(phi, m, F, U2)
    return F, E, D, F_m, E_m, D_m


def legendre(phi, m, deriv: bool = False):
    """Incomplete integrals F, E, D at amplitude ``phi`` in [0, pi], parameter ``m``.

    Requires ``m sin(phi)^2 < 1``; amplitudes past pi/2 (a backbone beyond its
    turning point) need ``m < 1`` and use ``X(phi) = 2 X(pi/2) - X(pi - phi)``.

    Returns ``(F, E, D)`` or, with ``deriv``, ``(F, E, D, F_m, E_m, D_m)``
    (partials with respect to m at fixed phi; the phi-partials are the
    integrands ``1/Delta``, ``Delta``, ``sin^2/Delta``).
    """
    phi = np.asarray(phi, dtype=float)
    m = np.asarray(m, dtype=float)
    phi, m = np.broadcast_arrays(phi, m)
    upper = phi > 0.5 * np.pi
    if not np.any(upper):
        res = _legendre_principal(phi, m, deriv)
        return res if deriv else res[:3]
    lower = _legendre_principal(np.where(upper, np.pi - phi, phi), m, deriv)
    half = np.full_like(phi, 0.5 * np.pi)
    comp = _legendre_principal(half, np.where(upper, m, 0.0), deriv)
    out = []
    for lo, co in zip(lower, comp):
        if lo is None:
            out.append(None)
            continue
        out.append(np.where(upper, 2.0 * co - lo, lo))
    return tuple(out) if deriv else tuple(out[:3])


# ---------------------------------------------------------------------------
# The paper's primitives, Eqs. (25)-(28).  I1+(z,a,p) = int_0^z dt/sqrt(a+p cos t)
# Ic+(z,a,p) = int_0^z cos t dt/sqrt(a+p cos t); the "-" versions have a - p cos t.
# ---------------------------------------------------------------------------

def _plus_noninflectional(z, a, p, deriv):
    """a > p branch of Eqs. (25)-(26), also valid for p < 0 (Eq. 27's integrand).

    a + p cos t = Q (1 - n sin^2(t/2)) with Q = a + p, n = 2p/(a+p).
    I1 = 2/sqrt(Q) F(z/2|n),  Ic = I1 - 4/sqrt(Q) D(z/2|n)  (cos t = 1 - 2 sin^2(t/2)),
    the second being Eq. (26) rewritten without its 1/p cancellation.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        return _plus_noninflectional_impl(z, a, p, deriv)


def _plus_noninflectional_impl(z, a, p, deriv):
    Q = a + p
    n = 2.0 * p / Q
    w = 0.5 * z
    if not deriv:
        F, E, D = legendre(w, n)
        rq = 1.0 / np.sqrt(Q)
        return 2.0 * rq * F, 2.0 * rq * (F - 2.0 * D)
    F, E, D, F_m, E_m, D_m = legendre(w, n, deriv=True)
    rq = 1.0 / np.sqrt(Q)
    I1 = 2.0 * rq * F
    Ic = 2.0 * rq * (F - 2.0 * D)
    denom = np.sqrt(a + p * np.cos(z))
    I1_z = 1.0 / denom
    Ic_z = np.cos(z) / denom
    # partials in (Q, n), then chain to (a, p): dQ = da + dp, dn = (2 dp - n dQ)/Q
    I1_Q, Ic_Q = -0.5 * I1 / Q, -0.5 * Ic / Q
    I1_n, Ic_n = 2.0 * rq * F_m, 2.0 * rq * (F_m - 2.0 * D_m)
    I1_a = I1_Q - I1_n * n / Q
    Ic_a = Ic_Q - Ic_n * n / Q
    I1_p = I1_a + I1_n * 2.0 / Q
    Ic_p = Ic_a + Ic_n * 2.0 / Q
    return I1, Ic, (I1_z, I1_a, I1_p), (Ic_z, Ic_a, Ic_p)


def _plus_inflectional(z, a, p, deriv):
    """p > |a| branch of Eqs. (25)-(26): amplitude gamma with sin(gamma) = sin(z/2)/k_p.

    I1 = sqrt(2/p) F(gamma|m_p), Ic = sqrt(2/p) (2E(gamma|m_p) - F(gamma|m_p)),
    m_p = k_p^2 = (a+p)/(2p).  Valid for 0 <= z <= z_max = arccos(-a/p).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        return _plus_inflectional_impl(z, a, p, deriv)


def _plus_inflectional_impl(z, a, p, deriv):
    mp = (a + p) / (2.0 * p)
    u = np.sin(0.5 * z)
    sg = np.clip(u / np.sqrt(mp), -1.0, 1.0)
    g = np.arcsin(sg)
    res = legendre(g, mp, deriv=deriv)
    F, E = res[0], res[1]
    pre = np.sqrt(2.0 / p)
    I1 = pre * F
    Ic = pre * (2.0 * E - F)
    if not deriv:
        return I1, Ic
    F_m, E_m = res[3], res[4]
    denom = np.sqrt(a + p * np.cos(z))
    I1_z = 1.0 / denom
    Ic_z = np.cos(z) / denom
    # gamma depends on m_p: cos(g) dg = -u/(2 m_p^1.5) dm_p; Delta(g) = cos(z/2)
    delta = np.sqrt(np.maximum(1.0 - mp * sg * sg, 0.0))
    g_m = -sg / (2.0 * mp * np.cos(g))
    I1_mp = pre * (F_m + g_m / delta)
    Ic_mp = pre * (2.0 * E_m - F_m + g_m * (2.0 * delta - 1.0 / delta))
    mp_a = 1.0 / (2.0 * p)
    mp_p = -a / (2.0 * p * p)
    I1_a, Ic_a = I1_mp * mp_a, Ic_mp * mp_a
    I1_p = -0.5 * I1 / p + I1_mp * mp_p
    Ic_p = -0.5 * Ic / p + Ic_mp * mp_p
    return I1, Ic, (I1_z, I1_a, I1_p), (Ic_z, Ic_a, Ic_p)


def _plus(z, a, p, deriv):
    z, a, p = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (z, a, p)))
    infl = p > np.abs(a)
    if not np.any(infl):
        return _plus_noninflectional(z, a, p, deriv)
    if np.all(infl):
        return _plus_inflectional(z, a, p, deriv)
    # each branch on its own elements only
    i2, i1 = np.nonzero(infl), np.nonzero(~infl)
    r1 = _plus_noninflectional(z[i1], a[i1], p[i1], deriv)
    r2 = _plus_inflectional(z[i2], a[i2], p[i2], deriv)

    def merge(v1, v2):
        out = np.empty(z.shape)
        out[i1], out[i2] = v1, v2
        return out

    out = [merge(r1[0], r2[0]), merge(r1[1], r2[1])]
    if deriv:
        for k in (2, 3):
            out.append(tuple(merge(c, b) for c, b in zip(r1[k], r2[k])))
    return tuple(out)


def i1_plus(z, a, p, deriv: bool = False):
    """Eq. (25): int_0^z dt / sqrt(a + p cos t).  deriv -> (value, (d/dz, d/da, d/dp))."""
    r = _plus(z, a, p, deriv)
    return (r[0], r[2]) if deriv else r[0]


def ic_plus(z, a, p, deriv: bool = False):
    """Eq. (26): int_0^z cos t dt / sqrt(a + p cos t)."""
    r = _plus(z, a, p, deriv)
    return (r[1], r[3]) if deriv else r[1]


def _minus_pair(z, a, p, deriv):
    """I1-, Ic- (Eqs. 27-28) from one evaluation, as :func:`_plus` returns I1+, Ic+."""
    r = _plus_noninflectional(*np.broadcast_arrays(*(np.asarray(v, float) for v in (z, a, -np.asarray(p)))), deriv)
    if not deriv:
        return r
    (d1z, d1a, d1p), (dcz, dca, dcp) = r[2], r[3]
    return r[0], r[1], (d1z, d1a, -d1p), (dcz, dca, -dcp)


def i1_minus(z, a, p, deriv: bool = False):
    """Eq. (27): int_0^z dt / sqrt(a - p cos t), a > p.

    Evaluated as the a > p form of Eq. (25) with p -> -p (negative parameter
    n = -2p/(a-p)); identical to Eq. (27)'s amplitude gamma_za- by Jacobi's
    imaginary-modulus transformation, but free of its 1/p terms.
    """
    r = _plus_noninflectional(*np.broadcast_arrays(*(np.asarray(v, float) for v in (z, a, -np.asarray(p)))), deriv)
    if not deriv:
        return r[0]
    dz, da, dp = r[2]
    return r[0], (dz, da, -dp)


def ic_minus(z, a, p, deriv: bool = False):
    """Eq. (28): int_0^z cos t dt / sqrt(a - p cos t), a > p."""
    r = _plus_noninflectional(*np.broadcast_arrays(*(np.asarray(v, float) for v in (z, a, -np.asarray(p)))), deriv)
    if not deriv:
        return r[1]
    dz, da, dp = r[3]
    return r[1], (dz, da, -dp)


# ---------------------------------------------------------------------------
# Table 2 and Eq. (B11): integrals of one backbone of one subsegment.
# ---------------------------------------------------------------------------

def _wrap(angle):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def backbone_integrals(f, phi, m, alpha, EI, turn_base=False, turn_tip=False, deriv: bool = False):
    """I1, Ic, Is of Eqs. (B4), (B9), (B10) for one backbone (arrays broadcast).

    Parameters
    ----------
    f : force magnitude on the backbone tip, N (>= 0).
    phi : force direction in the SPS frame, rad (any value; wrapped).
    m : tip moment (z component), N m.  m < 0 is the ordinary downward bend.
    alpha : subsegment bending angle, rad, in (0, pi].
    EI : bending stiffness, N m^2.
    turn_base, turn_tip : the backbone's tangent angle reverses (theta' = 0)
        between the base (tip) and the rest of the backbone.  Only possible
        in the inflectional case f > |a|.  ``turn_tip`` is implied by m > 0.
    deriv : also return the analytic partials (App. C).

    Returns ``(I1, Ic, Is)`` in 1/sqrt(N) (the backbone length is
    ``sqrt(EI/2) I1``; with Eqs. (16)-(17) its chord follows) or, with
    ``deriv``, ``(I1, Ic, Is, dI1, dIc, dIs)`` where each ``d*`` has a last
    axis of 4: partials with respect to (f, phi, m, alpha).

    The four phi ranges of Table 2 are used for monotone backbones; f = 0 uses
    Eqs. (13)-(15); backbones with turning points are split at the turning
    angle, each piece again a Table 2 primitive (complete at the turning point).
    NaN where no such backbone exists.
    """
    f, phi, m, alpha, EI = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (f, phi, m, alpha, EI)))
    turn_tip = np.asarray(turn_tip, bool) | (m > 0)
    turn_base = np.broadcast_to(np.asarray(turn_base, bool), f.shape)
    phi = _wrap(phi)
    sap, cap = np.sin(alpha + phi), np.cos(alpha + phi)
    a = m * m / (2.0 * EI) + f * cap
    D0 = a - f * np.cos(phi)
    DL = m * m / (2.0 * EI)
    zero = f == 0.0
    # partials of a with respect to (f, phi, m, alpha)
    a_q = (cap, -f * sap, m / EI, -f * sap)
    shape = f.shape
    I1 = np.full(shape, np.nan)
    Ic = np.full(shape, np.nan)
    dI1 = np.full(shape + (4,), np.nan)
    dIc = np.full(shape + (4,), np.nan)

    def accumulate(case, terms, pair, sign_c, p):
        """Sum s_k prim(z_k, a, p) with z_k = z0 + zphi*phi + zalpha*alpha, into I1, Ic (and partials)."""
        nonlocal I1, Ic, dI1, dIc
        aa, pp = np.where(case, a, 2.0), np.where(case, p, 1.0)
        v1 = np.zeros(shape)
        vc = np.zeros(shape)
        d1 = np.zeros(shape + (4,))
        dc = np.zeros(shape + (4,))
        for z, s_k, z_phi, z_alpha in terms:
            z = np.where(case, z, 0.0)
            if deriv:
                g1, gc, (g1z, g1a, g1p), (gcz, gca, gcp) = pair(z, aa, pp, True)
                z_q = (0.0, z_phi, 0.0, z_alpha)
                p_q = (1.0, 0.0, 0.0, 0.0)
                for q in range(4):
                    d1[..., q] += s_k * (g1z * z_q[q] + g1a * a_q[q] + g1p * p_q[q])
                    dc[..., q] += s_k * (gcz * z_q[q] + gca * a_q[q] + gcp * p_q[q])
            else:
                g1, gc = pair(z, aa, pp, False)
            v1 = v1 + s_k * g1
            vc = vc + s_k * gc
        I1 = np.where(case, v1, I1)
        Ic = np.where(case, sign_c * vc, Ic)
        if deriv:
            dI1 = np.where(case[..., None], d1, dI1)
            dIc = np.where(case[..., None], sign_c * dc, dIc)

    # Table 2, case by case (monotone backbones); the "+" rows have Ic with the
    # opposite sign since cos(pi - t) = -cos t.  Terms: (z, sign, dz/dphi, dz/dalpha).
    mono = ~(turn_tip | turn_base) | zero  # a pure moment has no turning point (Eqs. 13-15 use |m|)
    c1 = mono & (phi > 0) & (alpha + phi <= np.pi)
    c2 = mono & (phi > 0) & (alpha + phi > np.pi)
    c3 = mono & (phi <= 0) & (alpha + phi > 0)
    c4 = mono & (phi <= 0) & (alpha + phi <= 0)
    if np.any(c1):
        accumulate(c1, ((np.pi - phi, 1.0, -1.0, 0.0), (np.pi - alpha - phi, -1.0, -1.0, -1.0)), _plus, -1.0, f)
    if np.any(c2):
        accumulate(c2, ((alpha + phi - np.pi, 1.0, 1.0, 1.0), (np.pi - phi, 1.0, -1.0, 0.0)), _plus, -1.0, f)
    if np.any(c4):
        accumulate(c4, ((alpha + phi + np.pi, 1.0, 1.0, 1.0), (np.pi + phi, -1.0, 1.0, 0.0)), _plus, -1.0, f)
    if np.any(c3):
        accumulate(c3, ((alpha + phi, 1.0, 1.0, 1.0), (-phi, 1.0, -1.0, 0.0)), _minus_pair, 1.0, f)

    # Turning points: in t = pi - theta the band a + f cos t >= 0 is |t| <= t_max.
    turning = (turn_tip | turn_base) & ~zero
    impossible = np.zeros(shape, bool)
    if np.any(turning):
        fs = np.where(turning, f, 1.0)
        aa = np.where(turning, a, -2.0)
        t0 = _wrap(np.pi - phi)
        tL = t0 - alpha
        sb = np.where(turn_base, 1.0, 0.0)
        st = np.where(turn_tip, 1.0, 0.0)
        sign0 = np.where(turn_base, -1.0, 1.0)
        signL = np.where(turn_tip, 1.0, -1.0)
        # the two end pieces: sign0 K(t0) + signL K(tL), K the odd extension of I1+ / Ic+
        ends = ((t0, sign0, -1.0, 0.0), (tL, signL, -1.0, -1.0))
        accumulate(turning, _signed_terms(ends), _plus, -1.0, fs)
        # complete integrals at the turning angle, directly (an amplitude computed
        # as arcsin(~1) would lose half the digits)
        mp = (aa + fs) / (2.0 * fs)
        mpv = np.where((mp < 1.0) & turning, mp, 0.0)
        Kc, Ec, _, K_m, E_m, _ = legendre(np.full_like(mp, 0.5 * np.pi), mpv, deriv=True)
        pre = np.sqrt(2.0 / fs)
        n_c = 2.0 * (sb + st)
        K1c, Kcc = pre * Kc, pre * (2.0 * Ec - Kc)
        I1 = np.where(turning, I1 + n_c * K1c, I1)
        Ic = np.where(turning, Ic - n_c * Kcc, Ic)
        if deriv:
            mp_a, mp_p = 1.0 / (2.0 * fs), -aa / (2.0 * fs * fs)
            K1c_a, Kcc_a = pre * K_m * mp_a, pre * (2.0 * E_m - K_m) * mp_a
            K1c_p = -0.5 * K1c / fs + pre * K_m * mp_p
            Kcc_p = -0.5 * Kcc / fs + pre * (2.0 * E_m - K_m) * mp_p
            p_q = (1.0, 0.0, 0.0, 0.0)
            for q in range(4):
                dI1[..., q] = np.where(turning, dI1[..., q] + n_c * (K1c_a * a_q[q] + K1c_p * p_q[q]), dI1[..., q])
                dIc[..., q] = np.where(turning, dIc[..., q] - n_c * (Kcc_a * a_q[q] + Kcc_p * p_q[q]), dIc[..., q])
        # a turning point needs the inflectional elastica f > |a|; otherwise no such backbone
        impossible = turning & ~(fs > np.abs(aa))
        I1 = np.where(impossible, np.nan, I1)
        Ic = np.where(impossible, np.nan, Ic)

    # Eq. (B11), in the form 2/f (sigma_L sqrt(D_L) - sigma_0 sqrt(D_0)) and, for
    # monotone backbones, without its 1/f cancellation.
    sq0 = np.sqrt(np.maximum(D0, 0.0))
    sqL = np.sqrt(DL)
    sig0 = np.where(turn_base, -1.0, 1.0)
    sigL = np.where(turn_tip, -1.0, 1.0)
    num = 2.0 * (np.cos(phi) - cap)
    with np.errstate(divide="ignore", invalid="ignore"):
        S = sqL + sq0
        Is_mono = num / S
        fs = np.where(zero, 1.0, f)
        Is_turn = 2.0 / fs * (sigL * sqL - sig0 * sq0)
        Is = np.where(mono, Is_mono, Is_turn)
        if deriv:
            # partials of D0, DL, num with respect to (f, phi, m, alpha)
            D0_q = (cap - np.cos(phi), f * (np.sin(phi) - sap), m / EI, -f * sap)
            DL_q = (0.0, 0.0, m / EI, 0.0)
            num_q = (0.0, 2.0 * (sap - np.sin(phi)), 0.0, 2.0 * sap)
            dIs = np.empty(shape + (4,))
            for q in range(4):
                dsq0 = D0_q[q] / (2.0 * sq0)
                dsqL = DL_q[q] / (2.0 * sqL)
                d_mono = num_q[q] / S - num * (dsqL + dsq0) / (S * S)
                d_turn = 2.0 / fs * (sigL * dsqL - sig0 * dsq0) - (Is_turn / fs if q == 0 else 0.0)
                dIs[..., q] = np.where(mono, d_mono, d_turn)

    # f = 0: Eqs. (13)-(15) (pure moment, circular arc); the partials above hold there too
    if np.any(zero):
        am = np.sqrt(2.0 * EI) / np.abs(np.where(zero, m, 1.0))
        I1 = np.where(zero, am * alpha, I1)
        # Eqs. (14)-(15) give Int_c, Int_s directly; convert back to the B4 frame
        intc = am * np.sin(alpha)
        ints = am * (np.cos(alpha) - 1.0)
        Ic = np.where(zero, np.cos(phi) * intc + np.sin(phi) * ints, Ic)
        Is = np.where(zero, np.sin(phi) * intc - np.cos(phi) * ints, Is)
    # the integrand must be real at the base: D(phi) = a - f cos(phi) >= 0; and a turning
    # point needs the inflectional elastica
    bad = (D0 < -1e-14 * (np.abs(a) + f)) | impossible
    if np.any(bad):
        I1, Ic, Is = (np.where(bad, np.nan, v) for v in (I1, Ic, Is))
        if deriv:
            dI1, dIc, dIs = (np.where(bad[..., None], np.nan, v) for v in (dI1, dIc, dIs))
    if deriv:
        return I1, Ic, Is, dI1, dIc, dIs
    return I1, Ic, Is


def _signed_terms(ends):
    """Terms (|t|, s, dz/dphi, dz/dalpha) for sum_k sg_k K(t_k), K odd: K(t) = sign(t) G(|t|).

    With z = |t|, dz/dq = sign(t) dt/dq, and the sign(t) in front of G cancels it
    in the chain rule, so s = sg sign(t) and dz/dq = sign(t) dt/dq.
    """
    out = []
    for t, sg, t_phi, t_alpha in ends:
        st = np.sign(t)
        out.append((np.abs(t), sg * st, st * t_phi, st * t_alpha))
    return tuple(out)


def int_cs(Ic, Is, phi):
    """Eqs. (16)-(17): Int_c = cos(phi) Ic + sin(phi) Is, Int_s = sin(phi) Ic - cos(phi) Is."""
    c, s = np.cos(phi), np.sin(phi)
    return c * Ic + s * Is, s * Ic - c * Is
