"""Tests of the elliptic-integral primitives (cbr.model.elliptic) and of the symmetric
half-backbone integrals (cbr.model.elastica.half_backbone).

Every reference value is computed independently of the library, from the
integral definitions (paper Eqs. 19-20, 25-28, B4, B9-B11, 13-15) by
``scipy.integrate.quad``, and every derivative is checked against central
finite differences of the library's own values.  All random draws come from
seeded ``numpy.random.default_rng`` generators.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import IntegrationWarning, quad

from cbr.model.elastica import AMPLITUDE_FORM_MIN_PARAMETER, half_backbone
from cbr.model.elliptic import (
    SERIES_PARAMETER,
    backbone_integrals,
    i1_minus,
    i1_plus,
    ic_minus,
    ic_plus,
    int_cs,
    legendre,
    legendre_scalar,
)

PI = math.pi
EI0 = 8.75e-4  # N m^2, the typical backbone stiffness


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def qint(g, lo, hi):
    """High-accuracy quadrature of g over [lo, hi] (reference values)."""
    if hi == lo:
        return 0.0
    with warnings.catch_warnings():
        # epsrel=1e-13 is at the round-off limit; quad may report that it
        # could not quite reach it.  The result is still far inside our
        # tolerances (1e-10 and looser).
        warnings.simplefilter("ignore", IntegrationWarning)
        val, _err = quad(g, lo, hi, epsabs=0.0, epsrel=1e-13, limit=200)
    return val


def fd(fun, x, h):
    """Central five-point finite difference (error O(h^4))."""
    return (fun(x - 2 * h) - 8 * fun(x - h) + 8 * fun(x + h) - fun(x + 2 * h)) / (12 * h)


def close(got, ref, rtol, atol=0.0):
    got, ref = float(got), float(ref)
    return math.isfinite(got) and abs(got - ref) <= rtol * abs(ref) + atol


def relerr(got, ref):
    got, ref = float(got), float(ref)
    return abs(got - ref) / max(abs(ref), 1e-300)


def assert_close(got, ref, rtol, atol=0.0, what=""):
    assert close(got, ref, rtol, atol), (
        f"{what}: got {float(got)!r}, reference {float(ref)!r}, "
        f"abs err {abs(float(got) - float(ref)):.3e}, rel err {relerr(got, ref):.3e} "
        f"(rtol {rtol:g}, atol {atol:g})"
    )


def delta(m, t):
    return 1.0 - m * math.sin(t) ** 2


def ref_legendre(phi, m):
    F = qint(lambda t: delta(m, t) ** -0.5, 0.0, phi)
    E = qint(lambda t: delta(m, t) ** 0.5, 0.0, phi)
    D = qint(lambda t: math.sin(t) ** 2 * delta(m, t) ** -0.5, 0.0, phi)
    return F, E, D


def ref_legendre_m(phi, m):
    """m-derivatives by differentiating under the integral sign."""
    F_m = 0.5 * qint(lambda t: math.sin(t) ** 2 * delta(m, t) ** -1.5, 0.0, phi)
    E_m = -0.5 * qint(lambda t: math.sin(t) ** 2 * delta(m, t) ** -0.5, 0.0, phi)
    D_m = 0.5 * qint(lambda t: math.sin(t) ** 4 * delta(m, t) ** -1.5, 0.0, phi)
    return F_m, E_m, D_m


# ---------------------------------------------------------------------------
# 1. legendre
# ---------------------------------------------------------------------------

LEGENDRE_REGIONS = ["m_negative", "m_unit", "m_above_one", "upper_amplitude", "series"]


def draw_legendre(region, rng, n, phi_min=0.0):
    """(phi, m) with m sin^2(phi) < 0.9 in the requested region."""
    phis, ms = [], []
    while len(phis) < n:
        if region == "m_negative":
            m = -(10.0 ** rng.uniform(-3, 1.5))
            phi = rng.uniform(0.0, PI)
        elif region == "m_unit":
            m = rng.uniform(SERIES_PARAMETER, 1.0)
            phi = rng.uniform(0.0, PI)
        elif region == "m_above_one":
            m = 10.0 ** rng.uniform(0.0, 2.0)
            phi = rng.uniform(0.0, math.asin(math.sqrt(0.9 / m)))
        elif region == "upper_amplitude":
            phi = rng.uniform(0.5 * PI, PI)
            m = rng.uniform(-5.0, 0.9)
        elif region == "series":
            m = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-8, -3)
            phi = rng.uniform(0.0, PI)
        else:  # pragma: no cover
            raise ValueError(region)
        if phi < phi_min or m * math.sin(phi) ** 2 >= 0.9:
            continue
        phis.append(phi)
        ms.append(m)
    return np.array(phis), np.array(ms)


@pytest.mark.parametrize("region", LEGENDRE_REGIONS)
def test_legendre_values_vs_quad(region):
    rng = np.random.default_rng(1000 + LEGENDRE_REGIONS.index(region))
    phis, ms = draw_legendre(region, rng, 40)
    F, E, D = legendre(phis, ms)
    F2, E2, D2, *_ = legendre(phis, ms, deriv=True)
    for i, (phi, m) in enumerate(zip(phis, ms)):
        rF, rE, rD = ref_legendre(phi, m)
        tag = f"{region} phi={phi!r} m={m!r}"
        assert_close(F[i], rF, 1e-10, what="F " + tag)
        assert_close(E[i], rE, 1e-10, what="E " + tag)
        assert_close(D[i], rD, 1e-10, what="D " + tag)
        # deriv=True must not change the values
        assert_close(F2[i], rF, 1e-10, what="F(deriv) " + tag)
        assert_close(E2[i], rE, 1e-10, what="E(deriv) " + tag)
        assert_close(D2[i], rD, 1e-10, what="D(deriv) " + tag)


def test_legendre_special_points():
    # F(phi|0) = E(phi|0) = phi, D(phi|0) = phi/2 - sin(2 phi)/4; phi = 0 gives zeros;
    # F(pi|m) = 2 K(m) etc. (reflection formula), against quad.
    for phi in (0.3, 1.2, 0.5 * PI, 2.5, PI):
        F, E, D = legendre(phi, 0.0)
        assert_close(F, phi, 1e-14, what="F(phi|0)")
        assert_close(E, phi, 1e-14, what="E(phi|0)")
        assert_close(D, phi / 2 - math.sin(2 * phi) / 4, 1e-13, 1e-16, what="D(phi|0)")
    F, E, D = legendre(0.0, 0.7)
    assert float(F) == 0.0 and float(E) == 0.0 and float(D) == 0.0
    for m in (-3.0, 0.2, 0.85):
        F, E, D = legendre(PI, m)
        rF, rE, rD = ref_legendre(PI, m)
        assert_close(F, rF, 1e-10, what=f"F(pi|{m})")
        assert_close(E, rE, 1e-10, what=f"E(pi|{m})")
        assert_close(D, rD, 1e-10, what=f"D(pi|{m})")


@pytest.mark.parametrize("region", LEGENDRE_REGIONS)
def test_legendre_m_derivatives_vs_quad(region):
    # Amplitudes >= 0.2: see test_legendre_D_m_small_amplitude for small ones.
    rng = np.random.default_rng(1100 + LEGENDRE_REGIONS.index(region))
    phis, ms = draw_legendre(region, rng, 30, phi_min=0.2)
    _, _, _, F_m, E_m, D_m = legendre(phis, ms, deriv=True)
    for i, (phi, m) in enumerate(zip(phis, ms)):
        rF_m, rE_m, rD_m = ref_legendre_m(phi, m)
        tag = f"{region} phi={phi!r} m={m!r}"
        assert_close(F_m[i], rF_m, 1e-10, what="F_m " + tag)
        assert_close(E_m[i], rE_m, 1e-10, what="E_m " + tag)
        assert_close(D_m[i], rD_m, 1e-8, what="D_m " + tag)


@pytest.mark.parametrize("region", LEGENDRE_REGIONS)
def test_legendre_m_derivatives_vs_fd(region):
    rng = np.random.default_rng(1200 + LEGENDRE_REGIONS.index(region))
    phis, ms = draw_legendre(region, rng, 30, phi_min=0.05)
    for phi, m in zip(phis, ms):
        got = legendre(phi, m, deriv=True)
        h = 1e-4 * max(abs(m), 1.0)
        if m * math.sin(phi) ** 2 > 0.5:  # stay well inside the domain
            h = min(h, 1e-3 * (1.0 - m * math.sin(phi) ** 2) / math.sin(phi) ** 2)
        num = fd(lambda mm: np.array(legendre(phi, mm)), m, h)
        tag = f"{region} phi={phi!r} m={m!r}"
        for k, name in enumerate(("F_m", "E_m", "D_m")):
            assert_close(got[3 + k], num[k], 1e-6, what=f"{name} {tag}")


def test_legendre_series_threshold_continuity():
    """Both sides of the switch |m| sin^2(phi) = SERIES_PARAMETER (quadrature vs closed
    form for D_m; past pi/2 also the complete part's switch at |m| = SERIES_PARAMETER)."""
    assert 0.0 < SERIES_PARAMETER < 0.5
    rng = np.random.default_rng(1300)
    phis = np.concatenate([rng.uniform(0.2, PI, 25), [0.5 * PI, PI - 1e-3]])
    for phi in phis:
        principal = min(phi, PI - phi)
        switches = [SERIES_PARAMETER / np.sin(principal) ** 2, SERIES_PARAMETER]
        for m_sw in switches:
            for s in (1.0, -1.0):
                if s * m_sw * np.sin(phi) ** 2 >= 0.9 or (phi > 0.5 * PI and s * m_sw >= 0.9):
                    continue
                inner = s * m_sw * (1 - 1e-9)
                outer = s * m_sw * (1 + 1e-9)
                lo = legendre(phi, inner, deriv=True)
                hi = legendre(phi, outer, deriv=True)
                tag = f"phi={phi!r} m={s * m_sw!r}"
                dm = outer - inner
                for k, name in enumerate(("F", "E", "D")):
                    # no jump: the change across the switch is the first-order one
                    assert_close(hi[k], lo[k] + lo[3 + k] * dm, 1e-11, what=name + " " + tag)
                for k, name in enumerate(("F_m", "E_m", "D_m")):
                    assert_close(lo[3 + k], hi[3 + k], 1e-7, what=name + " " + tag)
                rD_m = ref_legendre_m(phi, s * m_sw)[2]
                assert_close(lo[5], rD_m, 1e-8, what="D_m(quadrature side) " + tag)
                assert_close(hi[5], rD_m, 1e-8, what="D_m(closed side) " + tag)


def test_legendre_m_derivatives_near_zero_parameter():
    """|m| < 1e-3 (series branch) including m = 0 exactly, against quad and FD."""
    for phi in (0.2, 0.9, 0.5 * PI, 2.2, PI):
        for m in (0.0, 1e-12, -1e-12, 3e-7, -3e-7, 2e-4, -6e-4, 9.99e-4):
            got = legendre(phi, m, deriv=True)
            ref = ref_legendre_m(phi, m)
            num = fd(lambda mm: np.array(legendre(phi, mm)), m, 1e-4)
            for k, name in enumerate(("F_m", "E_m", "D_m")):
                assert_close(got[3 + k], ref[k], 1e-10, what=f"{name} phi={phi} m={m} (quad)")
                assert_close(got[3 + k], num[k], 1e-6, what=f"{name} phi={phi} m={m} (fd)")


@pytest.mark.parametrize("phi", [0.03, 0.0125, 0.003, 0.001])
def test_legendre_D_m_small_amplitude(phi):
    """D_m = dD/dm = 1/2 int sin^4/Delta^3 at small amplitudes.

    Small amplitudes are in the model's range: half_backbone evaluates
    legendre at w = alpha/4, i.e. 0.0125 for alpha = 0.05; i1_plus at z/2 for
    any z.  Contract: relative error <= 1e-6 (same as the FD tests).
    """
    worst = []
    for m in (0.0, 5e-4, -5e-4, 1.001e-3, 2e-3, 0.1, -0.5, 0.5):
        got = legendre(phi, m, deriv=True)[5]
        got_s = legendre_scalar(phi, m)[5]
        ref = ref_legendre_m(phi, m)[2]
        worst.append((max(relerr(got, ref), relerr(got_s, ref)), m, float(got), ref))
    bad = [w for w in worst if w[0] > 1e-6]
    assert not bad, "D_m inaccurate at phi=%g: " % phi + "; ".join(
        f"m={m:g}: got {g:.10e} ref {r:.10e} (rel {e:.1e})" for e, m, g, r in bad
    )


@pytest.mark.parametrize("region", LEGENDRE_REGIONS)
def test_legendre_scalar_matches_array(region):
    rng = np.random.default_rng(1400 + LEGENDRE_REGIONS.index(region))
    phis, ms = draw_legendre(region, rng, 40, phi_min=0.05)
    arr = legendre(phis, ms, deriv=True)
    for i, (phi, m) in enumerate(zip(phis, ms)):
        sc = legendre_scalar(float(phi), float(m))
        assert len(sc) == 6
        for k in range(6):
            assert isinstance(sc[k], float)
            # D_m's closed form (T2 = ([s c/Delta] - F + (2 - m) U2)/m) cancels
            # ~1/(m phi^4) of its terms, so 1-ulp differences between math.sin and
            # np.sin are amplified (seen: 5e-12 for m ~ 30, phi ~ 0.1); the other
            # five entries are evaluated identically.
            rtol = 1e-10 if k == 5 else 1e-14
            assert_close(sc[k], arr[k][i], rtol, 1e-300, what=f"entry {k} phi={phi!r} m={m!r}")


# ---------------------------------------------------------------------------
# 2. I1+, Ic+, I1-, Ic-   (Eqs. 25-28)
# ---------------------------------------------------------------------------

PLUS_BRANCHES = ["a_gt_p_pos", "a_gt_absp_pneg", "inflectional"]


def draw_plus(branch, rng, n, zfrac_max=0.999):
    out = []
    for _ in range(n):
        if branch == "a_gt_p_pos":
            p = 10.0 ** rng.uniform(-1, 1.3)
            a = p * (1.0 + 10.0 ** rng.uniform(-3, 1))
            z = rng.uniform(0.0, PI)
        elif branch == "a_gt_absp_pneg":
            p = -(10.0 ** rng.uniform(-1, 1.3))
            a = -p * (1.0 + 10.0 ** rng.uniform(-3, 1))
            z = rng.uniform(0.0, PI)
        elif branch == "inflectional":
            p = 10.0 ** rng.uniform(-1, 1.3)
            a = p * rng.uniform(-0.98, 0.98)
            z = rng.uniform(0.0, zfrac_max) * math.acos(-a / p)
        else:  # pragma: no cover
            raise ValueError(branch)
        out.append((z, a, p))
    return out


def ref_plus(z, a, p, sign=1.0):
    """int_0^z (1, cos t) dt / sqrt(a + sign p cos t)."""
    I1 = qint(lambda t: 1.0 / math.sqrt(a + sign * p * math.cos(t)), 0.0, z)
    Ic = qint(lambda t: math.cos(t) / math.sqrt(a + sign * p * math.cos(t)), 0.0, z)
    return I1, Ic


@pytest.mark.parametrize("branch", PLUS_BRANCHES)
def test_plus_values_vs_quad(branch):
    rng = np.random.default_rng(2000 + PLUS_BRANCHES.index(branch))
    draws = draw_plus(branch, rng, 40)
    if branch != "inflectional":
        draws += [(PI, 3.0, 2.0 if branch == "a_gt_p_pos" else -2.0), (0.0, 3.0, 1.0)]
    z, a, p = (np.array(v) for v in zip(*draws))
    I1 = i1_plus(z, a, p)
    Ic = ic_plus(z, a, p)
    for i, (zi, ai, pi) in enumerate(draws):
        r1, rc = ref_plus(zi, ai, pi)
        tag = f"{branch} z={zi!r} a={ai!r} p={pi!r}"
        assert_close(I1[i], r1, 1e-10, 1e-14, what="I1+ " + tag)
        assert_close(Ic[i], rc, 1e-10, 1e-12 * r1, what="Ic+ " + tag)


def test_minus_values_vs_quad():
    rng = np.random.default_rng(2100)
    draws = []
    for _ in range(60):
        p = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-1, 1.3)
        a = abs(p) * (1.0 + 10.0 ** rng.uniform(-3, 1))
        draws.append((rng.uniform(0.0, PI), a, p))
    draws += [(PI, 3.0, 2.0), (PI, 3.0, -2.0), (0.0, 3.0, 2.0)]
    z, a, p = (np.array(v) for v in zip(*draws))
    I1 = i1_minus(z, a, p)
    Ic = ic_minus(z, a, p)
    for i, (zi, ai, pi) in enumerate(draws):
        r1, rc = ref_plus(zi, ai, pi, sign=-1.0)
        tag = f"z={zi!r} a={ai!r} p={pi!r}"
        assert_close(I1[i], r1, 1e-10, 1e-14, what="I1- " + tag)
        assert_close(Ic[i], rc, 1e-10, 1e-12 * r1, what="Ic- " + tag)


def _check_plus_derivs(fun1, func, z, a, p, sign, tag):
    """FD check of (d/dz, d/da, d/dp) of the pair (I1, Ic) at one point."""
    v1, d1 = fun1(z, a, p, deriv=True)
    vc, dc = func(z, a, p, deriv=True)
    # values are unchanged by deriv=True
    assert_close(v1, fun1(z, a, p), 1e-15, 1e-300, what="I1 value(deriv) " + tag)
    assert_close(vc, func(z, a, p), 1e-15, 1e-300, what="Ic value(deriv) " + tag)
    # step sizes on the natural scale of the integrand: its smallest value
    tt = np.linspace(0.0, z, 257)
    dmin = float(np.min(a + sign * p * np.cos(tt)))
    h_ap = 1e-3 * dmin
    infl = sign > 0 and p > abs(a)
    h_z = 1e-3 * (math.acos(-a / p) - z) if infl else 1e-4
    h_z = min(h_z, 1e-4)
    steps = (h_z, h_ap, h_ap)
    for k, (name, step) in enumerate(zip(("z", "a", "p"), steps)):
        def f1(x, k=k):
            args = [z, a, p]
            args[k] = x
            return float(fun1(*args))

        def fc(x, k=k):
            args = [z, a, p]
            args[k] = x
            return float(func(*args))

        x0 = (z, a, p)[k]
        if k == 0 and z < 2 * step:
            continue  # z = 0 boundary: no central stencil
        n1, nc = fd(f1, x0, step), fd(fc, x0, step)
        floor = 1e-9 * max(abs(n1), abs(nc))
        assert_close(d1[k], n1, 1e-6, floor, what=f"dI1/d{name} {tag}")
        assert_close(dc[k], nc, 1e-6, floor, what=f"dIc/d{name} {tag}")


@pytest.mark.parametrize("branch", PLUS_BRANCHES)
def test_plus_derivatives_vs_fd(branch):
    rng = np.random.default_rng(2200 + PLUS_BRANCHES.index(branch))
    for z, a, p in draw_plus(branch, rng, 25, zfrac_max=0.99):
        if z < 1e-3:
            z = 1e-3
        _check_plus_derivs(i1_plus, ic_plus, z, a, p, 1.0, f"{branch} z={z!r} a={a!r} p={p!r}")


def test_plus_z_derivative_is_integrand():
    rng = np.random.default_rng(2250)
    for branch in PLUS_BRANCHES:
        for z, a, p in draw_plus(branch, rng, 10, zfrac_max=0.99):
            _, d1 = i1_plus(z, a, p, deriv=True)
            _, dc = ic_plus(z, a, p, deriv=True)
            assert_close(d1[0], 1.0 / math.sqrt(a + p * math.cos(z)), 1e-13)
            assert_close(dc[0], math.cos(z) / math.sqrt(a + p * math.cos(z)), 1e-13, 1e-15)


def test_minus_derivatives_vs_fd():
    rng = np.random.default_rng(2300)
    for _ in range(40):
        p = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-1, 1.3)
        a = abs(p) * (1.0 + 10.0 ** rng.uniform(-3, 1))
        z = rng.uniform(1e-3, PI - 1e-3)
        _check_plus_derivs(i1_minus, ic_minus, z, a, p, -1.0, f"z={z!r} a={a!r} p={p!r}")


def test_plus_mixed_branch_arrays_match_scalar_calls():
    """One vectorised call mixing both branches equals the scalar calls."""
    rng = np.random.default_rng(2400)
    draws = []
    for branch in PLUS_BRANCHES:
        draws += draw_plus(branch, rng, 8, zfrac_max=0.99)
    order = rng.permutation(len(draws))
    draws = [draws[i] for i in order]
    z, a, p = (np.array(v) for v in zip(*draws))
    v1, d1 = i1_plus(z, a, p, deriv=True)
    vc, dc = ic_plus(z, a, p, deriv=True)
    for i, (zi, ai, pi) in enumerate(draws):
        s1, e1 = i1_plus(zi, ai, pi, deriv=True)
        sc, ec = ic_plus(zi, ai, pi, deriv=True)
        assert_close(v1[i], s1, 1e-14, 1e-300)
        assert_close(vc[i], sc, 1e-14, 1e-300)
        for k in range(3):
            assert_close(d1[k][i], e1[k], 1e-14, 1e-300)
            assert_close(dc[k][i], ec[k], 1e-14, 1e-300)


# ---------------------------------------------------------------------------
# 3. continuity across the a = p branch boundary
# ---------------------------------------------------------------------------

def test_plus_continuity_across_a_equals_p():
    rng = np.random.default_rng(3000)
    for _ in range(25):
        a = 10.0 ** rng.uniform(-1, 1.3)
        z = rng.uniform(0.01, PI - 0.01)
        below, above = a * (1 - 1e-9), a * (1 + 1e-9)  # p < a: non-inflectional; p > a: inflectional
        assert above > abs(a) and math.acos(-a / above) > z
        tag = f"z={z!r} a={a!r}"
        lo1, dlo1 = i1_plus(z, a, below, deriv=True)
        hi1, dhi1 = i1_plus(z, a, above, deriv=True)
        loc, dloc = ic_plus(z, a, below, deriv=True)
        hic, dhic = ic_plus(z, a, above, deriv=True)
        r1, rc = ref_plus(z, a, a)
        assert_close(lo1, hi1, 1e-6, what="I1+ across a=p " + tag)
        assert_close(loc, hic, 1e-6, 1e-12 * r1, what="Ic+ across a=p " + tag)
        for pp, v1, vc, side in ((below, lo1, loc, "p<a"), (above, hi1, hic, "p>a")):
            q1, qc = ref_plus(z, a, pp)
            assert_close(v1, q1, 1e-10, what=f"I1 {side} vs quad " + tag)
            assert_close(vc, qc, 1e-10, 1e-12 * q1, what=f"Ic {side} vs quad " + tag)
        # exactly on the boundary
        assert_close(i1_plus(z, a, a), r1, 1e-10, what="I1+(p=a) " + tag)
        assert_close(ic_plus(z, a, a), rc, 1e-10, 1e-12 * r1, what="Ic+(p=a) " + tag)
        # the derivatives are continuous too (the integrand is smooth in a, p there)
        for k in range(3):
            fl = 1e-9 * max(abs(dlo1[k]), abs(dloc[k]))
            assert_close(dlo1[k], dhi1[k], 1e-5, fl, what=f"dI1 entry {k} across a=p " + tag)
            assert_close(dloc[k], dhic[k], 1e-5, fl, what=f"dIc entry {k} across a=p " + tag)


# ---------------------------------------------------------------------------
# 4. backbone_integrals, monotone backbones, the four Table 2 phi ranges
# ---------------------------------------------------------------------------

def D_of(a, f, t):
    return a - f * np.cos(t)


def draw_monotone(case, rng, n, want_inflectional=None):
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        assert tries < 200000
        EI = EI0 * 10.0 ** rng.uniform(-0.5, 0.5)
        alpha = rng.uniform(0.05, PI - 0.05)
        if case == 1:
            phi = rng.uniform(0.0, PI - alpha)
        elif case == 2:
            phi = rng.uniform(PI - alpha, PI)
        elif case == 3:
            phi = rng.uniform(-alpha, 0.0)
        else:
            phi = rng.uniform(-PI, -alpha)
        f = 10.0 ** rng.uniform(-1, 1.3)
        DL = f * 10.0 ** rng.uniform(-2, 2)
        m = -math.sqrt(2.0 * EI * DL)
        a = m * m / (2.0 * EI) + f * math.cos(alpha + phi)
        if want_inflectional is not None and (f > abs(a)) != want_inflectional:
            continue
        t = np.linspace(phi, phi + alpha, 401)
        if np.min(D_of(a, f, t)) <= 1e-3 * (abs(a) + f):
            continue
        out.append((f, phi, m, alpha, EI, a))
    return out


def ref_backbone_monotone(f, phi, m, alpha, EI):
    a = m * m / (2.0 * EI) + f * math.cos(alpha + phi)

    def g(w):
        return lambda t: w(t) / math.sqrt(a - f * math.cos(t))

    lo, hi = phi, alpha + phi
    I1 = qint(g(lambda t: 1.0), lo, hi)
    Ic = qint(g(math.cos), lo, hi)
    Is = qint(g(math.sin), lo, hi)
    # Eqs. (B5)-(B6): Int_c, Int_s directly
    intc = qint(g(lambda t: math.cos(t - phi)), lo, hi)
    ints = qint(g(lambda t: math.sin(phi - t)), lo, hi)
    return I1, Ic, Is, intc, ints


def check_backbone(got, ref, rtol, tag):
    I1, Ic, Is = (float(v) for v in got)
    rI1, rIc, rIs = ref[:3]
    assert_close(I1, rI1, rtol, 1e-12, what="I1 " + tag)
    assert_close(Ic, rIc, rtol, 1e-12, what="Ic " + tag)
    assert_close(Is, rIs, rtol, 1e-12, what="Is " + tag)


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_backbone_monotone_vs_quad(case):
    rng = np.random.default_rng(4000 + case)
    draws = draw_monotone(case, rng, 20)
    if case != 3:  # case 3 contains theta = 0, where D = a - f > 0: never inflectional
        draws += draw_monotone(case, rng, 10, want_inflectional=True)
        draws += draw_monotone(case, rng, 5, want_inflectional=False)
    n_infl = sum(f > abs(a) for f, _, _, _, _, a in draws)
    assert n_infl >= (10 if case != 3 else 0) and len(draws) - n_infl >= 5
    f, phi, m, alpha, EI, _ = (np.array(v) for v in zip(*draws))
    I1, Ic, Is = backbone_integrals(f, phi, m, alpha, EI)
    Ic_, Is_ = np.asarray(Ic), np.asarray(Is)
    intc, ints = int_cs(Ic_, Is_, phi)
    for i, (fi, phii, mi, ai, EIi, _) in enumerate(draws):
        ref = ref_backbone_monotone(fi, phii, mi, ai, EIi)
        tag = f"case {case} f={fi!r} phi={phii!r} m={mi!r} alpha={ai!r} EI={EIi!r}"
        check_backbone((I1[i], Ic[i], Is[i]), ref, 1e-10, tag)
        assert_close(intc[i], ref[3], 1e-10, 1e-12, what="Int_c (Eq. 16) " + tag)
        assert_close(ints[i], ref[4], 1e-10, 1e-12, what="Int_s (Eq. 17) " + tag)


def test_backbone_monotone_angles_outside_principal_range():
    rng = np.random.default_rng(4100)
    draws = []
    for case in (1, 2, 3, 4):
        draws += draw_monotone(case, rng, 6)
    for fi, phii, mi, ai, EIi, _ in draws:
        base = [float(v) for v in backbone_integrals(fi, phii, mi, ai, EIi)]
        ref = ref_backbone_monotone(fi, phii, mi, ai, EIi)
        for shift in (2 * PI, -2 * PI, 4 * PI):
            tag = f"f={fi!r} phi={phii!r}{shift:+.4f} m={mi!r} alpha={ai!r}"
            got = backbone_integrals(fi, phii + shift, mi, ai, EIi)
            check_backbone(got, ref, 1e-10, tag)
            for k in range(3):
                assert_close(got[k], base[k], 1e-11, 1e-13, what=f"entry {k} shifted vs unshifted " + tag)


def test_backbone_table2_range_boundaries():
    """phi exactly on the edges of the Table 2 ranges."""
    EI = EI0
    for alpha in (0.4, 1.3, 2.5, PI):
        for phi in (0.0, PI - alpha, -alpha, PI, -PI, 1e-15, -1e-15, PI - 1e-15):
            for f, DL in ((1.0, 5.0), (0.3, 0.05)):
                m = -math.sqrt(2 * EI * DL)
                a = DL + f * math.cos(alpha + phi)
                if np.min(D_of(a, f, np.linspace(phi, phi + alpha, 401))) <= 1e-3 * (abs(a) + f):
                    continue
                ref = ref_backbone_monotone(f, phi, m, alpha, EI)
                got = backbone_integrals(f, phi, m, alpha, EI)
                check_backbone(got, ref, 1e-10, f"f={f} phi={phi!r} m={m!r} alpha={alpha}")


def test_backbone_mixed_array_matches_scalar_calls():
    rng = np.random.default_rng(4200)
    draws = []
    for case in (1, 2, 3, 4):
        draws += draw_monotone(case, rng, 5)
    # add f = 0 and turning entries to the same call
    extra = [(0.0, 0.4, -0.02, 0.7, EI0, 0.0)]
    tdraws = draw_turning(rng, 4)
    f, phi, m, alpha, EI, _ = (np.array(v) for v in zip(*(draws + extra)))
    f = np.concatenate([f, [d["f"] for d in tdraws]])
    phi = np.concatenate([phi, [d["phi"] for d in tdraws]])
    m = np.concatenate([m, [d["m"] for d in tdraws]])
    alpha = np.concatenate([alpha, [d["alpha"] for d in tdraws]])
    EI = np.concatenate([EI, [d["EI"] for d in tdraws]])
    tb = np.zeros(f.shape, bool)
    tb[-2:] = True
    I1, Ic, Is = backbone_integrals(f, phi, m, alpha, EI, turn_base=tb)
    for i in range(f.size):
        s = backbone_integrals(f[i], phi[i], m[i], alpha[i], EI[i], turn_base=bool(tb[i]))
        for k, arr in enumerate((I1, Ic, Is)):
            assert_close(arr[i], s[k], 1e-13, 1e-15, what=f"entry {k} element {i}")


# ---------------------------------------------------------------------------
# 5. backbones with turning points
# ---------------------------------------------------------------------------

def draw_turning(rng, n):
    """Inflectional backbones (f > |a|), interval well inside the band D > 0.

    In theta the band is [th_b, th_t] = [arccos(a/f), 2 pi - arccos(a/f)].
    """
    out = []
    while len(out) < n:
        EI = EI0 * 10.0 ** rng.uniform(-0.5, 0.5)
        f = 10.0 ** rng.uniform(-1, 1.3)
        a0 = f * rng.uniform(-0.9, 0.9)
        th_b = math.acos(a0 / f)
        th_t = 2 * PI - th_b
        margin = 0.03 * (th_t - th_b)
        alpha_hi = min(PI - 0.05, th_t - th_b - 2 * margin - 0.01)
        if alpha_hi <= 0.05:
            continue
        alpha = rng.uniform(0.05, alpha_hi)
        phi = rng.uniform(th_b + margin, th_t - margin - alpha)
        DL = a0 - f * math.cos(alpha + phi)
        m = math.sqrt(2 * EI * DL)
        out.append(dict(EI=EI, f=f, alpha=alpha, phi=phi, m=m))
    return out


def root_piece(f, r, x, w, root_is_upper):
    """int over [x, r] (root_is_upper) or [r, x] of w(t)/sqrt(D(t)) dt,
    D(t) = a - f cos t = f (cos r - cos t), by t = r -+ s^2 (no singularity)."""
    S = math.sqrt(abs(r - x))
    if root_is_upper:
        def g(s):
            if s == 0.0:
                return 2.0 * w(r) / math.sqrt(-f * math.sin(r))
            t = r - s * s
            return w(t) * 2.0 * s / math.sqrt(-2.0 * f * math.sin(r - 0.5 * s * s) * math.sin(0.5 * s * s))
    else:
        def g(s):
            if s == 0.0:
                return 2.0 * w(r) / math.sqrt(f * math.sin(r))
            t = r + s * s
            return w(t) * 2.0 * s / math.sqrt(2.0 * f * math.sin(r + 0.5 * s * s) * math.sin(0.5 * s * s))
    return qint(g, 0.0, S)


def ref_backbone_turning(f, phi, m, alpha, EI, turn_base, turn_tip):
    """Path integrals with |dt|: base phi, tip alpha + phi, roots of D in the band around pi."""
    a = m * m / (2.0 * EI) + f * math.cos(alpha + phi)
    assert f > abs(a)
    th_b = math.acos(a / f)
    th_t = 2 * PI - th_b
    th0, thL = phi, phi + alpha
    assert th_b < th0 < thL < th_t
    res = []
    for w in (lambda t: 1.0, math.cos, math.sin):
        tot = 0.0
        if turn_base:
            tot += root_piece(f, th_b, th0, w, False)  # phi down to th_b
            if turn_tip:
                # th_b up to th_t, split at pi (both ends are roots)
                tot += root_piece(f, th_b, PI, w, False) + root_piece(f, th_t, PI, w, True)
                tot += root_piece(f, th_t, thL, w, True)  # back down to the tip
            else:
                tot += root_piece(f, th_b, thL, w, False)  # th_b up to the tip
        else:
            assert turn_tip
            tot += root_piece(f, th_t, th0, w, True)  # phi up to th_t
            tot += root_piece(f, th_t, thL, w, True)  # th_t back down to the tip
        res.append(tot)
    return res


TURN_KINDS = ["tip_m_positive", "tip_flag", "base", "base_and_tip"]


@pytest.mark.parametrize("kind", TURN_KINDS)
def test_backbone_turning_vs_quad(kind):
    rng = np.random.default_rng(5000 + TURN_KINDS.index(kind))
    draws = draw_turning(rng, 20)
    sgn = 1.0 if kind in ("tip_m_positive", "base_and_tip") else -1.0
    turn_base = kind in ("base", "base_and_tip")
    turn_tip = kind != "base"
    flag_tip = kind == "tip_flag"
    arr = {k: np.array([d[k] for d in draws]) for k in draws[0]}
    I1, Ic, Is = backbone_integrals(arr["f"], arr["phi"], sgn * arr["m"], arr["alpha"], arr["EI"],
                                    turn_base=turn_base, turn_tip=flag_tip)
    for i, d in enumerate(draws):
        m = sgn * d["m"]
        ref = ref_backbone_turning(d["f"], d["phi"], m, d["alpha"], d["EI"], turn_base, turn_tip)
        tag = f"{kind} f={d['f']!r} phi={d['phi']!r} m={m!r} alpha={d['alpha']!r} EI={d['EI']!r}"
        tol = 1e-12 * ref[0]
        assert_close(I1[i], ref[0], 1e-9, tol, what="I1 " + tag)
        assert_close(Ic[i], ref[1], 1e-9, tol, what="Ic " + tag)
        assert_close(Is[i], ref[2], 1e-9, tol, what="Is " + tag)
        # the same backbone with the angle given outside (-pi, pi]
        for shift in (-2 * PI, 2 * PI):
            got = backbone_integrals(d["f"], d["phi"] + shift, m, d["alpha"], d["EI"],
                                     turn_base=turn_base, turn_tip=flag_tip)
            for k in range(3):
                assert_close(got[k], ref[k], 1e-9, tol, what=f"entry {k} shift {shift:+.3f} " + tag)


# ---------------------------------------------------------------------------
# 6. f -> 0 (pure moment, Eqs. 13-15)
# ---------------------------------------------------------------------------

def test_backbone_pure_moment_eqs_13_15():
    rng = np.random.default_rng(6000)
    for _ in range(40):
        EI = EI0 * 10.0 ** rng.uniform(-0.5, 0.5)
        alpha = rng.uniform(0.05, PI - 0.05)
        phi = rng.uniform(-PI, PI)
        m = -(10.0 ** rng.uniform(-3, -1))
        c = math.sqrt(2 * EI) / abs(m)
        for mm in (m, -m):  # Eq. (13)-(15) use |m|
            I1, Ic, Is = (float(v) for v in backbone_integrals(0.0, phi, mm, alpha, EI))
            tag = f"phi={phi!r} m={mm!r} alpha={alpha!r} EI={EI!r}"
            assert_close(I1, c * alpha, 1e-13, what="Eq. 13 " + tag)
            intc, ints = int_cs(Ic, Is, phi)
            assert_close(intc, c * math.sin(alpha), 1e-13, 1e-14 * c, what="Eq. 14 " + tag)
            assert_close(ints, c * (math.cos(alpha) - 1.0), 1e-13, 1e-14 * c, what="Eq. 15 " + tag)
            # and B9, B10 with D = m^2/(2 EI) const
            assert_close(Ic, c * (math.sin(alpha + phi) - math.sin(phi)), 1e-12, 1e-14 * c, what="B9 " + tag)
            assert_close(Is, c * (math.cos(phi) - math.cos(alpha + phi)), 1e-12, 1e-14 * c, what="B10 " + tag)


def test_backbone_small_force_is_continuous_with_pure_moment():
    rng = np.random.default_rng(6100)
    for _ in range(30):
        EI = EI0 * 10.0 ** rng.uniform(-0.5, 0.5)
        alpha = rng.uniform(0.05, PI - 0.05)
        phi = rng.uniform(-PI, PI)
        m = -(10.0 ** rng.uniform(-3, -1))
        DL = m * m / (2 * EI)
        zero = [float(v) for v in backbone_integrals(0.0, phi, m, alpha, EI)]
        for f in (1e-12, 1e-9, 1e-6):
            got = [float(v) for v in backbone_integrals(f, phi, m, alpha, EI)]
            tag = f"f={f} phi={phi!r} m={m!r} alpha={alpha!r} EI={EI!r}"
            # |dX/df| <= I1/DL (differentiate under the integral sign)
            tol = 2.0 * f / DL * zero[0] + 1e-13 * zero[0]
            for k in range(3):
                assert abs(got[k] - zero[k]) <= tol, (
                    f"entry {k} {tag}: f={f} gives {got[k]!r}, f=0 gives {zero[k]!r}, tol {tol:.2e}")
            ref = ref_backbone_monotone(f, phi, m, alpha, EI)
            check_backbone(got, ref, 1e-10, tag)


# ---------------------------------------------------------------------------
# 7. cbr.model.elastica.half_backbone
# ---------------------------------------------------------------------------

def hb_D(F, m, alpha, EI, t):
    # m^2/(2EI) + F (cos(alpha/2) - cos t), the bracket in product form (exact identity)
    return m * m / (2 * EI) - 2.0 * F * math.sin(0.5 * (0.5 * alpha + t)) * math.sin(0.5 * (0.5 * alpha - t))


def ref_half_backbone(F, m, alpha, EI):
    """(h1, hc) from the definitions; compressed with m > 0: 2 int_0^{t_r} - int_0^{alpha/2}."""
    A = 0.5 * alpha
    # the endpoint t = alpha/2 can be nearly singular (D(alpha/2) = m^2/(2EI)):
    # t = A - s^2 smooths it.
    # For compression with a tiny tip moment the smoothed integrand
    # 2s/sqrt(m^2/(2EI) + |F| sin(A) s^2 + ...) still has a narrow dip at
    # s ~ s_c = sqrt(m^2/(2EI) / (|F| sin A)); geometric breakpoints from s_c
    # make quad see it.
    S = math.sqrt(A)
    cuts = [0.0]
    if F < 0:
        sc = math.sqrt(m * m / (2 * EI) / (-F * math.sin(A)))
        while sc < S:
            cuts.append(sc)
            sc *= 10.0
    cuts.append(S)

    def mono(w):
        def g(s):
            return w(A - s * s) * 2.0 * s / math.sqrt(hb_D(F, m, alpha, EI, A - s * s))

        return sum(qint(g, lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:]))

    h1, hc = mono(lambda t: 1.0), mono(math.cos)
    if m > 0:
        assert F < 0
        c = math.cos(A) - m * m / (2 * EI * -F)
        assert c > -1.0
        tr = math.acos(c)
        # D = -F (cos t - cos t_r) = |F| 2 sin((t_r+t)/2) sin((t_r-t)/2); t = t_r - s^2 on [A, t_r]
        def tail(w):
            def g(s):
                if s == 0.0:
                    return 2.0 * w(tr) / math.sqrt(-F * math.sin(tr))
                return w(tr - s * s) * 2.0 * s / math.sqrt(
                    -2.0 * F * math.sin(tr - 0.5 * s * s) * math.sin(0.5 * s * s))
            return qint(g, 0.0, math.sqrt(tr - A))

        h1 += 2.0 * tail(lambda t: 1.0)
        hc += 2.0 * tail(math.cos)
    return h1, hc


def hb_steps(F, m, alpha, EI):
    u2 = math.sin(alpha / 4) ** 2
    DL = m * m / (2 * EI)
    h_F = 1e-4 * (abs(F) + DL / (2 * u2))
    h_m = 1e-4 * (abs(m) + math.sqrt(2 * EI * 2 * abs(F) * u2 + 2 * EI * DL))
    h_a = 1e-4 * alpha
    return h_F, h_m, h_a


def check_hb_derivs(F, m, alpha, EI, tag, steps=None):
    got = half_backbone(F, m, alpha, EI)
    assert all(math.isfinite(v) for v in got), tag
    steps = steps or hb_steps(F, m, alpha, EI)
    x0 = (F, m, alpha)
    for k, name in enumerate(("F", "m", "alpha")):
        def fun(x, k=k):
            args = [F, m, alpha]
            args[k] = x
            return np.array(half_backbone(*args, EI)[:2])

        num = fd(fun, x0[k], steps[k])
        floor = 1e-9 * max(abs(num[0]), abs(num[1]))
        assert_close(got[2 + k], num[0], 1e-6, floor, what=f"dh1/d{name} {tag}")
        assert_close(got[5 + k], num[1], 1e-6, floor, what=f"dhc/d{name} {tag}")
    return got


def n_param(F, m, alpha, EI):
    Q = m * m / (2 * EI) - 2 * F * math.sin(alpha / 4) ** 2
    return 2 * abs(F) / Q


def draw_half(rng, n, kind):
    out = []
    while len(out) < n:
        alpha = rng.uniform(0.05, 1.5)
        EI = EI0
        if kind == "tension":
            F = 10.0 ** rng.uniform(-3, math.log10(20))
            m = -rng.uniform(1e-3, 0.05)
            Q = m * m / (2 * EI) - 2 * F * math.sin(alpha / 4) ** 2
            if Q <= 0.05 * m * m / (2 * EI):
                continue
        elif kind == "compression":
            F = -(10.0 ** rng.uniform(-3, math.log10(20)))
            m = -rng.uniform(1e-3, 0.05)
        elif kind == "turning":
            F = -(10.0 ** rng.uniform(-1, math.log10(20)))
            m = rng.uniform(1e-4, 0.01) * rng.choice([1.0, 3.0])
            if math.cos(alpha / 2) - m * m / (2 * EI * -F) <= -0.95:
                continue
        else:  # pragma: no cover
            raise ValueError(kind)
        out.append((F, m, alpha, EI))
    return out


HB_KINDS = ["tension", "compression", "turning"]


@pytest.mark.parametrize("kind", HB_KINDS)
def test_half_backbone_vs_quad(kind):
    rng = np.random.default_rng(7000 + HB_KINDS.index(kind))
    draws = draw_half(rng, 30, kind)
    if kind == "compression":  # both of its forms are exercised
        ns = [n_param(*d) for d in draws]
        assert sum(x < AMPLITUDE_FORM_MIN_PARAMETER for x in ns) >= 3
        assert sum(x >= AMPLITUDE_FORM_MIN_PARAMETER for x in ns) >= 3
    for F, m, alpha, EI in draws:
        got = half_backbone(F, m, alpha, EI)
        assert len(got) == 8
        r1, rc = ref_half_backbone(F, m, alpha, EI)
        tag = f"{kind} F={F!r} m={m!r} alpha={alpha!r} EI={EI!r}"
        assert_close(got[0], r1, 1e-9, what="h1 " + tag)
        assert_close(got[1], rc, 1e-9, what="hc " + tag)


@pytest.mark.parametrize("kind", HB_KINDS)
def test_half_backbone_derivatives_vs_fd(kind):
    rng = np.random.default_rng(7100 + HB_KINDS.index(kind))
    for F, m, alpha, EI in draw_half(rng, 20, kind):
        check_hb_derivs(F, m, alpha, EI, f"{kind} F={F!r} m={m!r} alpha={alpha!r}")


def test_half_backbone_force_crossing_zero():
    for alpha in (0.05, 0.6, 1.5):
        for m in (-0.05, -0.01, -0.002):
            EI = EI0
            at0 = half_backbone(0.0, m, alpha, EI)
            # F = 0: a circular arc, h1 = sqrt(2EI)/|m| alpha/2, hc = sqrt(2EI)/|m| sin(alpha/2)
            c = math.sqrt(2 * EI) / abs(m)
            assert_close(at0[0], c * alpha / 2, 1e-13, what=f"h1(F=0) m={m} alpha={alpha}")
            assert_close(at0[1], c * math.sin(alpha / 2), 1e-13, what=f"hc(F=0) m={m} alpha={alpha}")
            for F in (-1e-9, 1e-9, 0.0):
                tag = f"F={F!r} m={m!r} alpha={alpha!r}"
                got = check_hb_derivs(F, m, alpha, EI, tag)
                r1, rc = ref_half_backbone(F, m, alpha, EI)
                assert_close(got[0], r1, 1e-9, what="h1 " + tag)
                assert_close(got[1], rc, 1e-9, what="hc " + tag)
                # continuity through F = 0: values move by ~F dh/dF, derivatives agree
                for k, kd in ((0, 2), (1, 5)):
                    assert abs(got[k] - at0[k]) <= 2 * abs(F) * abs(at0[kd]) + 1e-14 * abs(at0[k]), tag
                for k in range(2, 8):
                    assert_close(got[k], at0[k], 1e-6, 1e-9 * max(abs(at0[2]), abs(at0[5])),
                                 what=f"partial {k} vs F=0 " + tag)


def test_half_backbone_moment_crossing_zero_compressed():
    """F = -8 N, m = +-1e-7: no turning point / turning point just beyond the tip."""
    F = -8.0
    for alpha in (0.05, 0.5, 1.0, 1.5):
        EI = EI0
        neg = half_backbone(F, -1e-7, alpha, EI)
        pos = half_backbone(F, 1e-7, alpha, EI)
        for m, got in ((-1e-7, neg), (1e-7, pos)):
            tag = f"F={F} m={m!r} alpha={alpha!r}"
            r1, rc = ref_half_backbone(F, m, alpha, EI)
            assert_close(got[0], r1, 1e-9, what="h1 " + tag)
            assert_close(got[1], rc, 1e-9, what="hc " + tag)
            # the FD stencil (h_m ~ 1e-4 * 0.04) spans m = 0: smoothness through it
            check_hb_derivs(F, m, alpha, EI, tag)
        tag = f"F={F} alpha={alpha!r} m=+-1e-7"
        # values: continuous (the difference is 2e-7 dh/dm to first order)
        for k, kd in ((0, 3), (1, 6)):
            slope = 0.5 * (neg[kd] + pos[kd])
            assert abs((pos[k] - neg[k]) - 2e-7 * slope) <= 1e-6 * abs(2e-7 * slope) + 1e-14 * abs(neg[k]), tag
        # partials: continuous, and their jump between -1e-7 and +1e-7 is the
        # m-slope of the partial at m = 0 (FD of the library across m = 0);
        # a kink at m = 0 (branch switch) would break this.
        h_m = hb_steps(F, 0.0, alpha, EI)[1]
        # (Relative closeness of the partials themselves is no criterion: at
        # alpha = 0.05, dh1/dalpha ~ 1e-3 while d2h1/dalpha dm ~ -5e3.)
        for k in range(2, 8):
            slope = fd(lambda mm: half_backbone(F, mm, alpha, EI)[k], 0.0, h_m)
            assert_close((pos[k] - neg[k]) / 2e-7, slope, 1e-3, 1e-6 * abs(neg[k]) / h_m,
                         what=f"m-slope of partial {k} " + tag)


def test_half_backbone_form_switch_continuity():
    """Compression with n = 2|F|/Q on both sides of AMPLITUDE_FORM_MIN_PARAMETER."""
    n0 = AMPLITUDE_FORM_MIN_PARAMETER
    assert n0 == pytest.approx(0.25)
    EI = EI0
    for F in (-0.05, -1.0, -8.0):
        for alpha in (0.05, 0.7, 1.5):
            u2 = math.sin(alpha / 4) ** 2
            vals = []
            for n in (n0 * (1 - 1e-9), n0 * (1 + 1e-9)):
                Q = 2 * abs(F) / n
                m = -math.sqrt(2 * EI * (Q + 2 * F * u2))
                nn = n_param(F, m, alpha, EI)
                assert (nn < n0) == (n < n0), "test setup: n on the intended side"
                tag = f"F={F} m={m!r} alpha={alpha} n={nn!r}"
                got = check_hb_derivs(F, m, alpha, EI, tag)
                r1, rc = ref_half_backbone(F, m, alpha, EI)
                assert_close(got[0], r1, 1e-9, what="h1 " + tag)
                assert_close(got[1], rc, 1e-9, what="hc " + tag)
                vals.append((got, m))
            (lo, m_lo), (hi, m_hi) = vals
            tag = f"F={F} alpha={alpha} across n=0.25"
            # the two forms join without a jump: the change across the switch is
            # the first-order change dh/dm (m_hi - m_lo) (a jump of 1e-13 relative shows)
            for k, kd, name in ((0, 3, "h1"), (1, 6, "hc")):
                pred = 0.5 * (lo[kd] + hi[kd]) * (m_hi - m_lo)
                assert abs((hi[k] - lo[k]) - pred) <= 1e-3 * abs(pred) + 1e-13 * abs(lo[k]), (
                    f"{name} {tag}: jump {hi[k] - lo[k]!r}, first-order prediction {pred!r}")
            for k in range(2, 8):
                assert_close(lo[k], hi[k], 1e-6, 1e-9 * max(abs(lo[2]), abs(lo[5])), what=f"partial {k} " + tag)


def test_half_backbone_no_real_backbone_is_nan():
    EI = EI0
    # tension so large that Q = m^2/(2EI) - 2F sin^2(alpha/4) <= 0
    m, alpha = -0.01, 1.0
    F = 1.01 * m * m / (2 * EI) / (2 * math.sin(alpha / 4) ** 2)
    assert all(math.isnan(v) for v in half_backbone(F, m, alpha, EI))
    # tension with m >= 0: a non-inflectional backbone cannot turn back
    assert all(math.isnan(v) for v in half_backbone(2.0, 0.01, 1.0, EI))
    # compression, m > 0, but no root of D on [0, pi]: cos(alpha/2) - m^2/(2EI|F|) < -1
    F, m, alpha = -0.1, 0.03, 1.0
    assert math.cos(alpha / 2) - m * m / (2 * EI * -F) < -1
    assert all(math.isnan(v) for v in half_backbone(F, m, alpha, EI))


def test_turning_without_inflection_is_nan():
    """m > 0 needs a turning point, which only the inflectional elastica (f > |a|) has."""
    I1, Ic, Is = backbone_integrals(1e-12, 0.3, 0.01, 0.5, 8.75e-4)
    assert np.isnan(I1) and np.isnan(Ic)
    # the same backbone with m < 0 is an ordinary near-arc
    I1, Ic, Is = backbone_integrals(1e-12, 0.3, -0.01, 0.5, 8.75e-4)
    assert abs(I1 - np.sqrt(2 * 8.75e-4) * 0.5 / 0.01) < 1e-6
