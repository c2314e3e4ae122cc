"""Exact subsegment model: the paper's Tables 3 and 4, constraints, redundancy, fold, bad input."""

import math

import numpy as np
import pytest

from cbr import FoldError, ParameterError, mode1, mode2
from cbr.model.params import Resolution, SubsegmentGeometry, Tube
from cbr.model.subsegment import full_constraints, reduced_constraints, solve_subsegment

DEG = math.pi / 180.0

# Table 3 (mode 1) and Table 4 (mode 2) of the paper, as printed:
# f in N, phi in rad, m in mN m, L_s in mm, backbone order 1, 2, 3, p.
TABLE3 = {
    "f": [12.144, 8.890, 3.254, 0.000],
    "phi": [-0.2618, 2.8798, 2.8798, 0.000],
    "m": [-28.888, -0.009, -10.483, -15.269],
    "L": [28.396, 31.291, 30.452, 30.000],
}
TABLE4 = {
    "f": [13.016, 8.120, 2.456, 2.440],
    "phi": [-0.2618, 2.8798, 2.8798, 2.8798],
    "m": [-29.680, -1.595, -11.681, -11.958],
    "L": [28.361, 31.236, 30.408, 30.000],
}
DECIMALS = {"f": 3, "phi": 4, "m": 3, "L": 3}


def _printed(sol):
    return {"f": sol.f_n, "phi": sol.phi_rad, "m": sol.m_nm * 1e3, "L": sol.length_m * 1e3}


def _check_table(sol, table, allow_one_unit=()):
    got = _printed(sol)
    for key, printed in table.items():
        unit = 10.0 ** -DECIMALS[key]
        for j, value in enumerate(printed):
            tol = 1.0 * unit if (key, j) in allow_one_unit else 0.5 * unit
            assert abs(got[key][j] - value) <= tol + 1e-12, (key, j, got[key][j], value)


def test_table3_mode1_every_printed_digit():
    sol = solve_subsegment(30 * DEG, 15 * DEG, SubsegmentGeometry(), mode1())
    _check_table(sol, TABLE3)


def test_table4_mode2_every_printed_digit():
    # m_3: one unit of the last digit, see docs/model.md ("Table 4, m_3").
    g = SubsegmentGeometry()
    sol = solve_subsegment(30 * DEG, 15 * DEG, g, mode2(g))
    _check_table(sol, TABLE4, allow_one_unit={("m", 2)})


def test_table4_branch_has_primary_pushed():
    g = SubsegmentGeometry()
    sol = solve_subsegment(30 * DEG, 15 * DEG, g, mode2(g))
    assert sol.force_signed_n[3] < 0  # compression
    assert abs(sol.phi_rad[3] - (math.pi - 15 * DEG)) < 1e-12


def test_mode1_primary_is_force_free_and_an_arc():
    g = SubsegmentGeometry()
    sol = solve_subsegment(30 * DEG, 15 * DEG, g, mode1())
    assert sol.f_n[3] < 1e-9
    # with zero force the primary is the arc of curvature m/EI: its length fixes m
    kappa = -sol.m_nm[3] / g.EI[3]
    assert abs(kappa * g.length_m - 30 * DEG) < 1e-12
    # chord of an arc
    assert abs(sol.chord_m[3] - 2 * g.length_m / (30 * DEG) * math.sin(15 * DEG)) < 1e-15


@pytest.mark.parametrize("mode", ["1", "2"])
def test_full_constraints_hold_at_solution(mode):
    g = SubsegmentGeometry()
    res = mode1() if mode == "1" else mode2(g)
    for a_deg, d_deg in [(5, 0), (30, 15), (45, 100), (60, 200), (70, 333)]:
        sol = solve_subsegment(a_deg * DEG, d_deg * DEG, g, res)
        full = sol.full_residual
        assert full.shape == (13,)
        assert np.abs(full).max() <= 1e-10, (a_deg, d_deg, full)
        # both out-of-plane moment rows of Eq. (1) hold, not only their combination
        assert abs(full[3]) <= 1e-12 and abs(full[4]) <= 1e-12


@pytest.mark.parametrize("a_deg, d_deg, mode", [(30, 15, "2"), (45, 100, "2"), (25, 200, "1"), (60, 300, "2")])
def test_full_jacobian_matches_finite_differences(a_deg, d_deg, mode):
    g = SubsegmentGeometry()
    res = mode1() if mode == "1" else mode2(g)
    sol = solve_subsegment(a_deg * DEG, d_deg * DEG, g, res)
    f = np.where(sol.f_n < 1e-6, 0.3, sol.f_n)  # keep phi meaningful for FD
    x0 = np.concatenate([f, sol.phi_rad, sol.m_nm, [sol.alpha_rad]])
    tb = sol.m_nm > 0

    def fun(x):
        return full_constraints(x[:4], x[4:8], x[8:12], x[12], sol.delta_rad, g, turn_base=tb)

    _, J = full_constraints(x0[:4], x0[4:8], x0[8:12], x0[12], sol.delta_rad, g, turn_base=tb, jacobian=True)
    for k in range(13):
        # Richardson-extrapolated central differences (backbones near a turning
        # point make the plain difference's truncation error visible)
        h = 2e-6 * max(abs(x0[k]), 1e-2)
        e = np.zeros(13)
        e[k] = h
        d1 = (fun(x0 + e) - fun(x0 - e)) / (2 * h)
        d2 = (fun(x0 + e / 2) - fun(x0 - e / 2)) / h
        fd = (4 * d2 - d1) / 3
        col_scale = max(np.abs(J[:, k]).max(), np.abs(fd).max(), 1e-12)
        assert np.allclose(J[:, k], fd, rtol=1e-6, atol=1e-7 * col_scale), (k, J[:, k], fd)


def test_full_jacobian_rank_deficient_by_one():
    """12 non-trivial rows of Eqs. (1), (12), (24) in the 12 paper unknowns: rank 11."""
    g = SubsegmentGeometry()
    sol = solve_subsegment(30 * DEG, 15 * DEG, g, mode2(g))
    rows = [0, 1, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]  # drop the identically zero force-z row
    _, J = full_constraints(sol.f_n, sol.phi_rad, sol.m_nm, sol.alpha_rad, sol.delta_rad, g, jacobian=True)
    J = J[rows, :12]
    scale = np.concatenate([np.full(4, 1.0), np.full(4, 1.0), np.full(4, 1e-2)])
    rs = np.array([1, 1, 1e-2, 1e-2, 1e-2] + [1e-2] * 7)
    sv = np.linalg.svd((J / rs[:, None]) * scale[None, :], compute_uv=False)
    assert sv[-1] / sv[0] < 1e-10, sv
    assert sv[-2] / sv[0] > 1e-5, sv
    # its null vector is the redundancy: the one free direction of the reduced problem
    c, Jr, _, _, _ = reduced_constraints(sol.as_vector(), sol.alpha_rad, sol.delta_rad, g)
    assert np.linalg.matrix_rank(Jr * np.array([1] * 4 + [1e2] * 4), tol=1e-8 * np.abs(Jr).max()) == 7


def test_reduced_jacobian_matches_finite_differences():
    g = SubsegmentGeometry()
    sol = solve_subsegment(35 * DEG, 40 * DEG, g, mode2(g))
    x = sol.as_vector() * (1 + 1e-3 * np.arange(8))
    c, J, c_a, _, _ = reduced_constraints(x, sol.alpha_rad, sol.delta_rad, g)
    for k in range(8):
        h = 1e-7 * max(abs(x[k]), 1e-3)
        e = np.zeros(8)
        e[k] = h
        fd = (reduced_constraints(x + e, sol.alpha_rad, sol.delta_rad, g, False)[0]
              - reduced_constraints(x - e, sol.alpha_rad, sol.delta_rad, g, False)[0]) / (2 * h)
        assert np.allclose(J[:, k], fd, rtol=1e-6, atol=1e-6 * np.abs(J).max()), k
    h = 1e-7
    fd = (reduced_constraints(x, sol.alpha_rad + h, sol.delta_rad, g, False)[0]
          - reduced_constraints(x, sol.alpha_rad - h, sol.delta_rad, g, False)[0]) / (2 * h)
    assert np.allclose(c_a, fd, rtol=1e-6, atol=1e-6 * np.abs(c_a).max())


def test_optimality_along_the_redundancy():
    """Moving along the constraint manifold (fixing |F_p| nearby) raises the mode-2 objective."""
    g = SubsegmentGeometry()
    res = mode2(g)
    sol = solve_subsegment(30 * DEG, 15 * DEG, g, res)

    def obj(s):
        e = s.f_n - res.f_user
        return float(e @ res.W @ e)

    best = obj(sol)
    for df in (-0.05, -0.01, 0.01, 0.05):
        target = sol.f_n[3] + df
        pinned = Resolution.diagonal((0, 0, 0, target), (0, 0, 0, 1))
        other = solve_subsegment(30 * DEG, 15 * DEG, g, pinned, warm_start=sol)
        assert abs(other.f_n[3] - target) < 1e-9
        assert np.abs(other.full_residual).max() < 1e-10
        assert obj(other) > best


def test_warm_start_gives_the_cold_answer():
    g = SubsegmentGeometry()
    for res in (mode1(), mode2(g)):
        cold = solve_subsegment(31 * DEG, 15 * DEG, g, res)
        near = solve_subsegment(30 * DEG, 15 * DEG, g, res)
        warm = solve_subsegment(31 * DEG, 15 * DEG, g, res, warm_start=near)
        assert np.allclose(warm.as_vector(), cold.as_vector(), rtol=1e-9, atol=1e-12)


def test_solution_continuous_from_1_deg_to_the_fold():
    """Mode 1 along alpha in 0.5 deg steps: smooth (small second differences) until the fold."""
    g = SubsegmentGeometry()
    sol = solve_subsegment(1 * DEG, 15 * DEG, g, mode1())
    xs = [sol.as_vector()]
    a = 1.0
    with pytest.raises(FoldError) as info:
        while True:
            a += 0.5
            sol = solve_subsegment(a * DEG, 15 * DEG, g, mode1(), warm_start=sol)
            assert np.abs(sol.full_residual).max() < 1e-9
            assert sol.f_n[3] < 1e-8  # still the force-free (circular) primary
            xs.append(sol.as_vector())
    assert 77.0 < a <= 78.0
    X = np.array(xs)
    X = X[:, np.abs(X).max(axis=0) > 1e-6]  # drop the primary force (zero)
    step = (np.abs(np.diff(X, axis=0)) / np.abs(X).max(axis=0)).max(axis=1)
    # no jump: each step at most 3x the previous one (a fold's sqrt growth gives < 2)
    assert np.all(step[1:] < 3.0 * step[:-1]), step.max()
    # the fold angle is located by bisection, the same from a warm start and a cold solve
    fold_warm = info.value.alpha_fold_rad
    with pytest.raises(FoldError) as cold:
        solve_subsegment(80 * DEG, 15 * DEG, g, mode1())
    assert 77.0 * DEG < fold_warm < 78.0 * DEG
    assert cold.value.alpha_fold_rad == pytest.approx(fold_warm, abs=2e-4)
    assert cold.value.alpha_requested_rad == pytest.approx(80 * DEG)


def test_mode2_minimiser_jumps_where_a_force_changes_sign():
    """Eq. (23) on magnitudes with f_user = 5 N has a kink at F_j = 0: the mode-2
    minimiser is discontinuous there (documented in docs/model.md)."""
    g = SubsegmentGeometry()
    res = mode2(g)
    sol = solve_subsegment(1 * DEG, 15 * DEG, g, res)
    jumps = []
    for a in np.arange(1.1, 20.0, 0.1):
        # plain vector warm start: no secant predictor, so the path itself decides
        new = solve_subsegment(a * DEG, 15 * DEG, g, res, warm_start=sol.as_vector())
        if np.abs(new.force_signed_n - sol.force_signed_n).max() > 0.5:
            jumps.append((sol, new))
        sol = new
    assert jumps, "expected at least one jump below 20 deg"
    for before, after in jumps:
        # each jump carries a secondary force across zero (the kink of |F|)
        flipped = np.sign(before.force_signed_n[:3]) != np.sign(after.force_signed_n[:3])
        assert flipped.any(), (before.force_signed_n, after.force_signed_n)


def test_cold_solve_below_fold_follows_the_straight_branch():
    """A cold solve at 75 deg equals the end of a fine sweep from 1 deg."""
    g = SubsegmentGeometry()
    sol = solve_subsegment(1 * DEG, 15 * DEG, g, mode1())
    for a in np.arange(2, 75.5, 1.0):
        sol = solve_subsegment(a * DEG, 15 * DEG, g, mode1(), warm_start=sol)
    cold = solve_subsegment(75 * DEG, 15 * DEG, g, mode1())
    assert np.allclose(cold.as_vector(), sol.as_vector(), rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(alpha_rad=0.0), "alpha_rad"),
        (dict(alpha_rad=-0.1), "alpha_rad"),
        (dict(alpha_rad=3.2), "alpha_rad"),
        (dict(alpha_rad=float("nan")), "alpha_rad"),
        (dict(alpha_rad=0.5, delta_rad=float("inf")), "delta_rad"),
    ],
)
def test_bad_angles_are_named(kwargs, name):
    with pytest.raises(ParameterError) as info:
        solve_subsegment(**kwargs)
    assert info.value.name == name
    assert name in str(info.value)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: Tube(outer_diameter_m=-1e-3), "outer_diameter_m"),
        (lambda: Tube(inner_diameter_m=1e-3), "inner_diameter_m"),
        (lambda: Tube(youngs_modulus_pa=0.0), "youngs_modulus_pa"),
        (lambda: Tube(youngs_modulus_pa=float("nan")), "youngs_modulus_pa"),
        (lambda: SubsegmentGeometry(pitch_radius_m=0.0), "pitch_radius_m"),
        (lambda: SubsegmentGeometry(length_m=-0.03), "length_m"),
        (lambda: Resolution.diagonal((5, 5, 5, 5), (1, 1, -1, 1)), "weights"),
        (lambda: Resolution.diagonal((5, 5, float("nan"), 5), (1, 1, 1, 1)), "f_user_n"),
        (lambda: Resolution((0, 0, 0, 0), ((1, 2, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1))), "weights"),
    ],
)
def test_bad_parameters_are_named(make, name):
    with pytest.raises(ParameterError) as info:
        make()
    assert info.value.name == name
    assert "expected" in str(info.value)


def test_custom_resolution_is_optimal_among_the_modes():
    """A custom resolution's optimum beats the mode-1 and mode-2 equilibria on its own objective."""
    g = SubsegmentGeometry()
    s1 = solve_subsegment(30 * DEG, 15 * DEG, g, mode1())
    s2 = solve_subsegment(30 * DEG, 15 * DEG, g, mode2(g))
    mix = Resolution.diagonal((5, 5, 5, 5), (0.2, 0.2, 0.2, 1.0))
    sm = solve_subsegment(30 * DEG, 15 * DEG, g, mix)
    assert np.abs(sm.full_residual).max() < 1e-10

    def obj(s):
        e = s.f_n - mix.f_user
        return float(e @ mix.W @ e)

    assert obj(sm) < obj(s1) and obj(sm) < obj(s2)
