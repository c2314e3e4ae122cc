"""The plain-float path of the elliptic integrals: one backbone at a time, in floats.

:func:`legendre_scalar` and :func:`backbone_integrals_scalar` are the formulas of
:func:`cbr.model.elliptic.legendre` and :func:`cbr.model.elliptic.backbone_integrals`
(``deriv=True``) element by element, about an order of magnitude cheaper than numpy
on arrays of a few backbones (the solvers' hot path); :func:`backbone_integrals_fast`
is their array interface.  Tested against the array versions.  Also the constants
both paths share (the quadrature of dD/dm where its closed form cancels).
:mod:`cbr.model.elliptic` offers all of them under its name.
"""

from __future__ import annotations

import math as _m

import numpy as np
from scipy import special as _sp

_rf, _rd = _sp.elliprf, _sp.elliprd

__all__ = [
    "legendre_scalar",
    "backbone_integrals_scalar",
    "backbone_integrals_fast",
    "SERIES_PARAMETER",
    "GL_X",
    "GL_W",
]

#: Where |m| sin^2(phi) is below this, dD/dm = 1/2 int sin^4/Delta^3 is taken by
#: Gauss-Legendre quadrature (the closed form has a 1/(m phi^2) cancellation).
SERIES_PARAMETER = 0.05

#: 12-point Gauss-Legendre nodes and weights on [0, 1] (the quadrature below SERIES_PARAMETER).
GL_X, GL_W = np.polynomial.legendre.leggauss(12)
GL_X = 0.5 * (GL_X + 1.0)
GL_W = 0.5 * GL_W
_GL_PAIRS = tuple(zip(GL_X.tolist(), GL_W.tolist()))


def _legendre_scalar_principal(phi: float, m: float):
    s, c = _m.sin(phi), _m.cos(phi)
    s2 = s * s
    c2 = c * c
    d2 = 1.0 - m * s2
    F = s * float(_rf(c2, d2, 1.0))
    s3 = s2 * s / 3.0
    D = s3 * float(_rd(c2, d2, 1.0))
    U2 = s3 * float(_rd(c2, 1.0, d2))
    if abs(m) * s2 <= SERIES_PARAMETER:
        T2 = 0.0
        for x, w in _GL_PAIRS:
            sk = _m.sin(phi * x)
            sk2 = sk * sk
            T2 += w * sk2 * sk2 / (1.0 - m * sk2) ** 1.5
        T2 *= phi
    else:
        T2 = (s * c / _m.sqrt(d2) - F + (2.0 - m) * U2) / m
    return F, F - m * D, D, 0.5 * U2, -0.5 * D, 0.5 * T2


def legendre_scalar(phi: float, m: float):
    """Scalar :func:`legendre` with derivatives: (F, E, D, F_m, E_m, D_m).

    The solver's hot path: plain floats are about three times cheaper than
    numpy arrays of four elements.
    """
    if phi <= 0.5 * _m.pi:
        return _legendre_scalar_principal(phi, m)
    lo = _legendre_scalar_principal(_m.pi - phi, m)
    co = _legendre_scalar_principal(0.5 * _m.pi, m)
    return tuple(2.0 * b - a for a, b in zip(lo, co))


_NAN_PAIR = (_m.nan, _m.nan, (_m.nan,) * 3, (_m.nan,) * 3)


def _pair_scalar(z: float, a: float, p: float):
    """I1+, Ic+ of ``a + p cos t`` up to ``z`` and their (z, a, p) partials, floats (any sign of p)."""
    D_z = a + p * _m.cos(z)
    if D_z < 0.0:
        return _NAN_PAIR
    denom = _m.sqrt(D_z)
    if p > abs(a):  # inflectional branch of Eqs. (25)-(26)
        mp = (a + p) / (2.0 * p)
        sg = min(1.0, _m.sin(0.5 * z) / _m.sqrt(mp))
        g = _m.asin(sg)
        F, E, _, F_m, E_m, _ = legendre_scalar(g, mp)
        pre = _m.sqrt(2.0 / p)
        I1, Ic = pre * F, pre * (2.0 * E - F)
        delta = _m.sqrt(max(1.0 - mp * sg * sg, 0.0))
        cg = _m.cos(g)
        g_m = -sg / (2.0 * mp * cg) if cg > 0.0 else _m.inf
        I1_mp = pre * (F_m + g_m / delta)
        Ic_mp = pre * (2.0 * E_m - F_m + g_m * (2.0 * delta - 1.0 / delta))
        mp_a, mp_p = 1.0 / (2.0 * p), -a / (2.0 * p * p)
        return (I1, Ic, (1.0 / denom, I1_mp * mp_a, -0.5 * I1 / p + I1_mp * mp_p),
                (_m.cos(z) / denom, Ic_mp * mp_a, -0.5 * Ic / p + Ic_mp * mp_p))
    Q = a + p
    if Q <= 0.0:
        return _NAN_PAIR
    n = 2.0 * p / Q
    w = 0.5 * z
    if n * _m.sin(w) ** 2 >= 1.0:
        return _NAN_PAIR
    F, _, D, F_n, _, D_n = legendre_scalar(w, n)
    rq = 1.0 / _m.sqrt(Q)
    I1, Ic = 2.0 * rq * F, 2.0 * rq * (F - 2.0 * D)
    I1_Q, Ic_Q = -0.5 * I1 / Q, -0.5 * Ic / Q
    I1_n, Ic_n = 2.0 * rq * F_n, 2.0 * rq * (F_n - 2.0 * D_n)
    I1_a, Ic_a = I1_Q - I1_n * n / Q, Ic_Q - Ic_n * n / Q
    return (I1, Ic, (1.0 / denom, I1_a, I1_a + I1_n * 2.0 / Q),
            (_m.cos(z) / denom, Ic_a, Ic_a + Ic_n * 2.0 / Q))


def _minus_pair_scalar(z: float, a: float, p: float):
    """I1-, Ic- (Eqs. 27-28), floats: the a > p form with p -> -p."""
    I1, Ic, (d1z, d1a, d1p), (dcz, dca, dcp) = _pair_scalar(z, a, -p)
    return I1, Ic, (d1z, d1a, -d1p), (dcz, dca, -dcp)


def _wrap_scalar(x: float) -> float:
    return _m.pi - (_m.pi - x) % (2.0 * _m.pi)


def backbone_integrals_scalar(f: float, phi: float, m: float, alpha: float, EI: float,
                              turn_base: bool = False, turn_tip: bool = False):
    """:func:`backbone_integrals` with ``deriv=True`` for one backbone, in floats.

    Returns ``(I1, Ic, Is, dI1, dIc, dIs)``, each ``d*`` a 4-tuple of partials
    with respect to (f, phi, m, alpha).
    """
    turn_tip = bool(turn_tip) or m > 0.0
    phi = _wrap_scalar(phi)
    sap, cap = _m.sin(alpha + phi), _m.cos(alpha + phi)
    sph, cph = _m.sin(phi), _m.cos(phi)
    DL = m * m / (2.0 * EI)
    a = DL + f * cap
    D0 = a - f * cph
    zero = f == 0.0
    a_q = (cap, -f * sap, m / EI, -f * sap)
    mono = not (turn_tip or turn_base) or zero
    if D0 < -1e-14 * (abs(a) + f):
        nan4 = (_m.nan,) * 4
        return _m.nan, _m.nan, _m.nan, nan4, nan4, nan4
    pi = _m.pi
    if mono:
        if phi > 0.0 and alpha + phi <= pi:
            terms, pair, sign_c = ((pi - phi, 1.0, -1.0, 0.0), (pi - alpha - phi, -1.0, -1.0, -1.0)), _pair_scalar, -1.0
        elif phi > 0.0:
            terms, pair, sign_c = ((alpha + phi - pi, 1.0, 1.0, 1.0), (pi - phi, 1.0, -1.0, 0.0)), _pair_scalar, -1.0
        elif alpha + phi > 0.0:
            terms, pair, sign_c = ((alpha + phi, 1.0, 1.0, 1.0), (-phi, 1.0, -1.0, 0.0)), _minus_pair_scalar, 1.0
        else:
            terms, pair, sign_c = ((alpha + phi + pi, 1.0, 1.0, 1.0), (pi + phi, -1.0, 1.0, 0.0)), _pair_scalar, -1.0
    else:
        t0 = _wrap_scalar(pi - phi)
        tL = t0 - alpha
        sg0 = -1.0 if turn_base else 1.0
        sgL = 1.0 if turn_tip else -1.0
        terms = tuple((abs(t), sg * (1.0 if t >= 0 else -1.0), (1.0 if t >= 0 else -1.0) * tp,
                       (1.0 if t >= 0 else -1.0) * ta)
                      for t, sg, tp, ta in ((t0, sg0, -1.0, 0.0), (tL, sgL, -1.0, -1.0)))
        pair, sign_c = _pair_scalar, -1.0
    I1 = Ic = 0.0
    d1 = [0.0, 0.0, 0.0, 0.0]
    dc = [0.0, 0.0, 0.0, 0.0]
    for z, s_k, z_phi, z_alpha in terms:
        g1, gc, (g1z, g1a, g1p), (gcz, gca, gcp) = pair(z, a, f)
        I1 += s_k * g1
        Ic += s_k * gc
        z_q = (0.0, z_phi, 0.0, z_alpha)
        for q in range(4):
            p_q = 1.0 if q == 0 else 0.0
            d1[q] += s_k * (g1z * z_q[q] + g1a * a_q[q] + g1p * p_q)
            dc[q] += s_k * (gcz * z_q[q] + gca * a_q[q] + gcp * p_q)
    if not mono:
        mp = (a + f) / (2.0 * f)
        if not (f > abs(a)) or not (mp < 1.0):
            nan4 = (_m.nan,) * 4
            return _m.nan, _m.nan, _m.nan, nan4, nan4, nan4
        Kc, Ec, _, K_m, E_m, _ = legendre_scalar(0.5 * pi, mp)
        pre = _m.sqrt(2.0 / f)
        n_c = 2.0 * ((1.0 if turn_base else 0.0) + (1.0 if turn_tip else 0.0))
        K1c, Kcc = pre * Kc, pre * (2.0 * Ec - Kc)
        I1 += n_c * K1c
        Ic += n_c * Kcc  # the path's cos-integral; sign_c below turns it into Eq. (B9)'s Ic
        mp_a, mp_p = 1.0 / (2.0 * f), -a / (2.0 * f * f)
        K1c_a, Kcc_a = pre * K_m * mp_a, pre * (2.0 * E_m - K_m) * mp_a
        K1c_p = -0.5 * K1c / f + pre * K_m * mp_p
        Kcc_p = -0.5 * Kcc / f + pre * (2.0 * E_m - K_m) * mp_p
        for q in range(4):
            p_q = 1.0 if q == 0 else 0.0
            d1[q] += n_c * (K1c_a * a_q[q] + K1c_p * p_q)
            dc[q] += n_c * (Kcc_a * a_q[q] + Kcc_p * p_q)
    Ic *= sign_c
    dc = [sign_c * v for v in dc]
    # Eq. (B11)
    sq0, sqL = _m.sqrt(max(D0, 0.0)), _m.sqrt(DL)
    D0_q = (cap - cph, f * (sph - sap), m / EI, -f * sap)
    DL_q = (0.0, 0.0, m / EI, 0.0)
    if mono:
        num = 2.0 * (cph - cap)
        S = sqL + sq0
        Is = num / S
        num_q = (0.0, 2.0 * (sap - sph), 0.0, 2.0 * sap)
        dS = [(DL_q[q] / (2.0 * sqL) if sqL > 0 else 0.0) + D0_q[q] / (2.0 * sq0) for q in range(4)]
        dIs = tuple(num_q[q] / S - num * dS[q] / (S * S) for q in range(4))
    else:
        sig0 = -1.0 if turn_base else 1.0
        sigL = -1.0 if turn_tip else 1.0
        Is = 2.0 / f * (sigL * sqL - sig0 * sq0)
        dIs = tuple(2.0 / f * (sigL * DL_q[q] / (2.0 * sqL) - sig0 * D0_q[q] / (2.0 * sq0))
                    - (Is / f if q == 0 else 0.0) for q in range(4))
    if zero:  # Eqs. (13)-(15); the partials above hold there too
        am = _m.sqrt(2.0 * EI) / abs(m)
        intc, ints = am * _m.sin(alpha), am * (_m.cos(alpha) - 1.0)
        I1 = am * alpha
        Ic = cph * intc + sph * ints
        Is = sph * intc - cph * ints
    return I1, Ic, Is, tuple(d1), tuple(dc), dIs


def backbone_integrals_fast(f, phi, m, alpha, EI, turn_base=False, turn_tip=False):
    """Array interface of :func:`backbone_integrals` (``deriv=True``) on the plain-float path."""
    f, phi, m, alpha, EI = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (f, phi, m, alpha, EI)))
    tb = np.broadcast_to(np.asarray(turn_base, bool), f.shape)
    tt = np.broadcast_to(np.asarray(turn_tip, bool), f.shape)
    out = np.empty((3,) + f.shape)
    dout = np.empty((3,) + f.shape + (4,))
    for idx in np.ndindex(f.shape):
        r = backbone_integrals_scalar(float(f[idx]), float(phi[idx]), float(m[idx]), float(alpha[idx]),
                                      float(EI[idx]), bool(tb[idx]), bool(tt[idx]))
        out[(slice(None),) + idx] = r[:3]
        dout[(slice(None),) + idx] = r[3:]
    return out[0], out[1], out[2], dout[0], dout[1], dout[2]
