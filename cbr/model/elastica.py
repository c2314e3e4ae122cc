"""One backbone of an unloaded subsegment, in the symmetric form the solver runs on.

Without an external wrench every backbone of a subsegment is symmetric about
the subsegment's central plane (paper Sec. 4.1, Fig. 9): the tip force is
parallel to the chord direction ``c = (cos(alpha/2), -sin(alpha/2))`` of the
SPS frame.  We write it as a *signed* magnitude ``F`` (``F > 0``: tension,
phi = -alpha/2; ``F < 0``: compression, phi = pi - alpha/2).  With theta measured
from the mid-span tangent the integrand of Eqs. (7)-(9) becomes

    D(t) = m^2/(2 EI) + F (cos(alpha/2) - cos t),   0 <= t <= alpha/2,

a function analytic in F through F = 0 (where phi jumps by pi) and in m
through m = 0 (where a compressed backbone starts to have turning points).
The half-backbone integrals are

    h1 = int dt / sqrt(D)         (backbone length  L_s   = sqrt(2 EI) h1)
    hc = int cos t dt / sqrt(D)   (chord length     |B G| = sqrt(2 EI) hc)

taken along the path (past a turning point the path goes back).  They are
the Table 2 primitives I1+(alpha/2, a, -F), Ic+(alpha/2, a, -F) with
a = m^2/(2EI) + F cos(alpha/2), written so that no branch switch breaks their
smoothness:

* tension and weak compression: ``D = Q (1 - n sin^2(t/2))``, Q = a - F,
  n = -2F/Q, amplitude t/2 (the a > p form of Eq. 25);
* compression: amplitude ``beta = atan2(2 sqrt(-F EI) sin(alpha/4), -m)``,
  parameter ``mu = -m^2/(4 F EI) + sin^2(alpha/4)`` (the p > |a| form of Eq. 25
  with its amplitude continued past pi/2 when m > 0, i.e. beyond the turning
  point).
"""

from __future__ import annotations

import math

import numpy as np

from cbr.model.elliptic import legendre_scalar

__all__ = ["half_backbone", "symmetric_backbone", "AMPLITUDE_FORM_MIN_PARAMETER"]

#: Compressed backbones with n = 2|F|/Q at or above this use the amplitude form.
AMPLITUDE_FORM_MIN_PARAMETER = 0.25

_NAN8 = (math.nan,) * 8


def _noninflectional(F, m, alpha, EI, Q, n):
    w = 0.25 * alpha
    Fv, Ev, Dv, F_n, E_n, D_n = legendre_scalar(w, n)
    rq = 1.0 / math.sqrt(Q)
    h1 = 2.0 * rq * Fv
    hc = 2.0 * rq * (Fv - 2.0 * Dv)
    # partials in (Q, n, w)
    h1_Q, hc_Q = -0.5 * h1 / Q, -0.5 * hc / Q
    h1_n, hc_n = 2.0 * rq * F_n, 2.0 * rq * (F_n - 2.0 * D_n)
    sw2 = math.sin(w) ** 2
    delta = math.sqrt(1.0 - n * sw2)
    h1_w = 2.0 * rq / delta
    hc_w = 2.0 * rq * (1.0 - 2.0 * sw2) / delta
    # Q = m^2/(2EI) - 2F sin^2(alpha/4), n = -2F/Q, w = alpha/4
    u = math.sin(0.25 * alpha)
    Q_F, Q_m, Q_a = -2.0 * u * u, m / EI, -0.5 * F * math.sin(0.5 * alpha)
    n_F = -2.0 / Q - n / Q * Q_F
    n_m = -n / Q * Q_m
    n_a = -n / Q * Q_a
    return (
        h1,
        hc,
        h1_Q * Q_F + h1_n * n_F,
        h1_Q * Q_m + h1_n * n_m,
        h1_Q * Q_a + h1_n * n_a + 0.25 * h1_w,
        hc_Q * Q_F + hc_n * n_F,
        hc_Q * Q_m + hc_n * n_m,
        hc_Q * Q_a + hc_n * n_a + 0.25 * hc_w,
    )


def _amplitude(F, m, alpha, EI):
    P = -F  # > 0
    u = math.sin(0.25 * alpha)
    u_a = 0.25 * math.cos(0.25 * alpha)
    w = 2.0 * math.sqrt(P * EI)
    Y = w * u
    beta = math.atan2(Y, -m)
    mu = m * m / (4.0 * P * EI) + u * u
    if mu >= 1.0 and beta > 0.5 * math.pi:
        return _NAN8  # a turning point needs the inflectional elastica (mu < 1)
    Fv, Ev, Dv, F_mu, E_mu, D_mu = legendre_scalar(beta, mu)
    pre = math.sqrt(2.0 / P)
    h1 = pre * Fv
    hc = pre * (2.0 * Ev - Fv)
    sb = math.sin(beta)
    delta = math.sqrt(max(1.0 - mu * sb * sb, 0.0))
    h1_b, hc_b = pre / delta, pre * (2.0 * delta - 1.0 / delta)
    h1_mu, hc_mu = pre * F_mu, pre * (2.0 * E_mu - F_mu)
    h1_P, hc_P = -0.5 * h1 / P, -0.5 * hc / P
    r2 = m * m + Y * Y
    # beta = atan2(Y, -m):  d beta = (-m dY + Y dm) / r2
    Y_P = u * w / (2.0 * P)
    b_m = Y / r2
    b_P = -m * Y_P / r2
    b_a = -m * w * u_a / r2
    mu_m = m / (2.0 * P * EI)
    mu_P = -m * m / (4.0 * P * P * EI)
    mu_a = 2.0 * u * u_a
    return (
        h1,
        hc,
        -(h1_P + h1_b * b_P + h1_mu * mu_P),
        h1_b * b_m + h1_mu * mu_m,
        h1_b * b_a + h1_mu * mu_a,
        -(hc_P + hc_b * b_P + hc_mu * mu_P),
        hc_b * b_m + hc_mu * mu_m,
        hc_b * b_a + hc_mu * mu_a,
    )


def half_backbone(F: float, m: float, alpha: float, EI: float) -> tuple[float, ...]:
    """Half-backbone integrals of one symmetric backbone and their partials (floats).

    Parameters: signed tip force ``F`` along the chord (N, > 0 tension), tip
    moment ``m`` (N m), subsegment angle ``alpha`` (rad), stiffness ``EI`` (N m^2).

    Returns ``(h1, hc, dh1/dF, dh1/dm, dh1/dalpha, dhc/dF, dhc/dm, dhc/dalpha)``,
    h1 and hc in 1/sqrt(N).  All NaN where no real backbone exists for these
    loads (for example a tension so large that the mid-span curvature would be
    imaginary); the solver treats NaN as "step too far".
    """
    u = math.sin(0.25 * alpha)
    Q = m * m / (2.0 * EI) - 2.0 * F * u * u
    if Q <= 0.0:
        if F < 0.0:
            return _amplitude(F, m, alpha, EI)
        return _NAN8
    n = -2.0 * F / Q
    if F < 0.0 and n >= AMPLITUDE_FORM_MIN_PARAMETER:
        return _amplitude(F, m, alpha, EI)
    if m >= 0.0:
        return _NAN8  # a non-inflectional backbone cannot turn back
    return _noninflectional(F, m, alpha, EI, Q, n)


def symmetric_backbone(F, m, alpha, EI):
    """Array version of :func:`half_backbone` (inputs broadcast).

    Returns ``h1, hc, (dh1/dF, dh1/dm, dh1/dalpha), (dhc/dF, dhc/dm, dhc/dalpha)``.
    """
    F, m, alpha, EI = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (F, m, alpha, EI)))
    out = np.empty((8,) + F.shape)
    for idx in np.ndindex(F.shape):
        out[(slice(None),) + idx] = half_backbone(float(F[idx]), float(m[idx]), float(alpha[idx]), float(EI[idx]))
    return out[0], out[1], (out[2], out[3], out[4]), (out[5], out[6], out[7])
