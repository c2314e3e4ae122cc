"""External tip wrench on one subsegment (paper Sec. 5, Table 5): cbr.statics.loads.

Table 5: alpha = 30 deg, delta = 15 deg (Table 1), mode 2, f_e = (0, -0.5) N in
SPS, m_e = 0.  Printed values are in mm and deg.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import cbr
from cbr.model.params import SubsegmentGeometry
from cbr.model.segment import SegmentGeometry, solve_segment
from cbr.model.subsegment import full_constraints, solve_subsegment
from cbr.statics import _newton, _problem, _rows, loads
from cbr.statics import segment_loads as LS
from cbr.statics.loads import PlanarWrench

GEOM = SubsegmentGeometry()
RES2 = cbr.mode2(GEOM)
LOAD = PlanarWrench((0.0, -0.5), 0.0)

# Table 5 columns: alpha (deg), T_px, T_py, L_s1, L_s2, L_s3, L_sp (mm)
TABLE5 = {
    "none": (30.0, 28.618, -7.668, 28.361, 31.236, 30.408, 30.000),
    "deflected": (30.23, 28.524, -8.013, 28.361, 31.236, 30.408, 30.000),
    "orientation": (30.0, 28.539, -7.955, 28.367, 31.209, 30.402, 30.000),
    "position": (28.81, 28.619, -7.668, 28.438, 31.150, 30.385, 30.000),
}


@pytest.fixture(scope="module")
def unloaded():
    return solve_subsegment(math.radians(30.0), math.radians(15.0), GEOM, RES2)


@pytest.fixture(scope="module")
def deflected(unloaded):
    return loads.deflect(unloaded.length_m[:3], LOAD, GEOM, start=unloaded)


def _column(sol):
    t = sol.tip_position_sps_m * 1e3
    L = sol.length_m * 1e3
    return (math.degrees(sol.alpha_rad), t[0], t[1], L[0], L[1], L[2], L[3])


def _units_off(value, printed, decimals):
    return abs(value - printed) * 10 ** decimals


# ---------------------------------------------------------------------------
# The rows and their Jacobian
# ---------------------------------------------------------------------------

def test_jacobian_matches_central_differences(deflected):
    u = deflected.as_vector()
    rs, cs = _rows.scales(GEOM)
    _, J = _rows.evaluate(u, GEOM, deflected.turn_base, LOAD)
    for k in range(14):
        h = 1e-6 * cs[k]
        up, um = u.copy(), u.copy()
        up[k] += h
        um[k] -= h
        fd = (_rows.evaluate(up, GEOM, deflected.turn_base, LOAD, False)[0]
              - _rows.evaluate(um, GEOM, deflected.turn_base, LOAD, False)[0]) / (2 * h)
        assert np.abs((J[:, k] - fd) * cs[k] / rs).max() < 1e-6, k


def test_rows_agree_with_the_papers_full_constraints():
    """Our loaded rows vs full_constraints (an independent assembly) at random states."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        s = solve_subsegment(math.radians(rng.uniform(10, 50)), rng.uniform(0, 2 * math.pi), GEOM, RES2)
        u = _rows.u_from_unloaded(s)
        u[:8] += rng.normal(0, 0.3, 8)
        u[8:12] *= 1 + rng.normal(0, 0.05, 4)
        w = PlanarWrench(tuple(rng.normal(0, 1, 2)), rng.normal(0, 0.01))
        f, phi = np.hypot(u[:4], u[4:8]), np.arctan2(u[4:8], u[:4])
        ref = full_constraints(f, phi, u[8:12], u[12], u[13], GEOM, f_ext=w.force_n, m_ext=w.moment_nm,
                                   turn_base=np.array(s.turning))
        rows, _ = _rows.evaluate(u, GEOM, tuple(s.turning), w, False)
        if not np.all(np.isfinite(ref)):
            continue
        np.testing.assert_allclose(rows[[0, 1, 2]], ref[[0, 1, 5]], atol=1e-12)
        np.testing.assert_allclose(rows[4:11], ref[6:13], atol=1e-14)


def test_q_delta_reduces_to_the_unloaded_row(unloaded):
    """Unloaded, Q_delta = 2 r sin(alpha/2) sum_i sin(delta_i) F_i = 0 and both out-of-plane rows vanish."""
    rows, _ = _rows.evaluate(_rows.u_from_unloaded(unloaded), GEOM, tuple(unloaded.turning), PlanarWrench(), False)
    di = unloaded.delta_rad + cbr.model.params.BETA * np.arange(3)
    expect = (2 * GEOM.pitch_radius_m * math.sin(unloaded.alpha_rad / 2)
              * np.sum(np.sin(di) * unloaded.force_signed_n[:3]))
    assert abs(rows[3] - expect) < 1e-15
    assert abs(rows[3]) < 1e-14


# ---------------------------------------------------------------------------
# Table 5
# ---------------------------------------------------------------------------

def test_table5_no_load(unloaded):
    got = _column(unloaded)
    for v, p, dec in zip(got, TABLE5["none"], (2, 3, 3, 3, 3, 3, 3)):
        assert _units_off(v, p, dec) <= 0.5 + 1e-9


def test_table5_deflected(deflected):
    """Lengths held, delta free.  alpha 30.238 (printed 30.23), T_px 28.5225 (28.524),
    T_py -8.0140 (-8.013): the model's equilibrium (energy check below) is up to
    1.5 units of the printed last digit away; documented in docs, not hidden."""
    got = _column(deflected)
    dev = [_units_off(v, p, d) for v, p, d in zip(got, TABLE5["deflected"], (2, 3, 3, 3, 3, 3, 3))]
    assert dev[0] <= 1.0 and dev[1] <= 2.0 and dev[2] <= 1.5
    assert max(dev[3:]) <= 0.5 + 1e-9  # the lengths are held
    assert deflected.residual < 1e-11


def test_holding_delta_misses_table5_t_py(unloaded, deflected):
    """With delta held, T_py is 4 units off Table 5; releasing delta brings it within one."""
    held = loads.solve_delta_fixed(unloaded.length_m[:3], unloaded.delta_rad, LOAD, GEOM, start=unloaded)
    assert _units_off(held.tip_position_sps_m[1] * 1e3, -8.013, 3) > 3.5
    assert _units_off(deflected.tip_position_sps_m[1] * 1e3, -8.013, 3) <= 1.5
    assert abs(held.q_delta_nm) > 1e-5  # holding delta needs a generalised force


def test_table5_orientation_restored(unloaded):
    sol = loads.restore(math.radians(30), math.radians(15), LOAD, GEOM, RES2, "orientation", unloaded=unloaded)
    got = _column(sol)
    for v, p, dec in zip(got, TABLE5["orientation"], (2, 3, 3, 3, 3, 3, 3)):
        assert _units_off(v, p, dec) <= 0.5 + 1e-9
    assert sol.phi_rad[3] > math.radians(150)  # the paper's branch: primary pushed


def test_table5_position_restored_paper_variant(unloaded):
    """T_py restored, alpha shot.  alpha 28.8150 (printed 28.81), L_s1 28.4372 (28.438),
    L_s2 31.1491 (31.150): one unit; T_px is not restored in this variant (28.647, printed 28.619)."""
    sol = loads.restore(math.radians(30), math.radians(15), LOAD, GEOM, RES2, "position", unloaded=unloaded)
    got = _column(sol)
    dev = [_units_off(v, p, d) for v, p, d in zip(got, TABLE5["position"], (2, 3, 3, 3, 3, 3, 3))]
    assert dev[0] <= 1.0
    assert dev[2] <= 0.5 and abs(got[2] - unloaded.tip_position_sps_m[1] * 1e3) < 1e-9
    assert max(dev[3:]) <= 1.0
    assert got[1] - TABLE5["position"][1] > 0.01  # T_px stays off: the printed 28.619 is not this variant's


@pytest.mark.parametrize("alpha_deg, force_n", [(30.0, (0.0, -0.5)), (50.0, (0.3, -0.2)), (12.0, (-0.2, 0.4))])
def test_position_paper_variant_is_the_nested_shooting(alpha_deg, force_n):
    """The one-loop solve (alpha as a shot column) is the paper's nested definition: alpha found by
    a root finder on T_py(alpha) - T_py0, the loads at every trial alpha from the fixed-alpha Eq. (23)."""
    from scipy.optimize import brentq

    s0 = solve_subsegment(math.radians(alpha_deg), math.radians(15.0), GEOM, RES2)
    w = PlanarWrench(force_n, 0.0)
    sol = loads.restore(s0.alpha_rad, s0.delta_rad, w, GEOM, RES2, "position", unloaded=s0)
    turn = tuple(bool(v) for v in s0.turning)
    u0 = _rows.u_from_unloaded(s0)

    def inner(alpha):
        prob, u, *_ = loads._restore_at_alpha(alpha, s0, u0, w, GEOM, RES2, turn)
        return prob, u

    def ty_off(alpha):
        prob, u = inner(alpha)
        return _rows.evaluate(u, GEOM, prob.turn_base, w, False)[0][15] - s0.tip_position_sps_m[1]

    a = brentq(ty_off, sol.alpha_rad - 0.05, sol.alpha_rad + 0.05, xtol=1e-15, rtol=1e-15)
    assert abs(a - sol.alpha_rad) < 1e-10
    _, u = inner(a)
    np.testing.assert_allclose(sol.as_vector()[:12], u[:12], rtol=1e-7, atol=1e-9 * np.abs(u[:12]).max())
    assert abs(sol.tip_position_sps_m[1] - s0.tip_position_sps_m[1]) / GEOM.length_m < 1e-12


def test_position_exact_restores_both_coordinates(unloaded):
    sol = loads.restore(math.radians(30), math.radians(15), LOAD, GEOM, RES2, "position-exact", unloaded=unloaded)
    np.testing.assert_allclose(sol.tip_position_sps_m, unloaded.tip_position_sps_m, atol=1e-13)
    assert abs(sol.delta_rad - unloaded.delta_rad) == 0.0


# ---------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("target", loads.TARGETS)
def test_forward_of_restore_returns_the_target(unloaded, target):
    sol = loads.restore(math.radians(30), math.radians(15), LOAD, GEOM, RES2, target, unloaded=unloaded)
    fwd = loads.deflect(sol.length_m[:3], LOAD, GEOM, start=sol)
    assert abs(fwd.delta_rad - unloaded.delta_rad) < 1e-9
    if target == "orientation":
        assert abs(fwd.alpha_rad - unloaded.alpha_rad) < 1e-9
    elif target == "position":
        assert abs(fwd.tip_position_sps_m[1] - unloaded.tip_position_sps_m[1]) / GEOM.length_m < 1e-9
    else:
        assert np.abs(fwd.tip_position_sps_m - unloaded.tip_position_sps_m).max() / GEOM.length_m < 1e-9
    # and from a cold start (the unloaded mode-1 state at the circular model's angles)
    cold = loads.deflect(sol.length_m[:3], LOAD, GEOM)
    assert abs(cold.alpha_rad - fwd.alpha_rad) < 1e-9 and abs(cold.delta_rad - fwd.delta_rad) < 1e-9


@pytest.mark.parametrize("mode", [1, 2])
def test_unloaded_forward_kinematics(mode):
    rng = np.random.default_rng(11 + mode)
    for _ in range(4):
        a, d = math.radians(rng.uniform(8, 50)), rng.uniform(-math.pi, math.pi)
        res = cbr.mode1() if mode == 1 else RES2
        s = solve_subsegment(a, d, GEOM, res)
        fwd = loads.deflect(s.length_m[:3], None, GEOM)
        assert abs(fwd.alpha_rad - a) < 1e-10
        assert abs(math.remainder(fwd.delta_rad - d, 2 * math.pi)) < 1e-10


# ---------------------------------------------------------------------------
# Energy check of the out-of-plane condition
# ---------------------------------------------------------------------------

def test_potential_energy_is_stationary_in_delta(unloaded, deflected):
    """Pi(delta) = elastic energy - work of the dead load, with delta held and the Q_delta row dropped.

    dPi/ddelta by central differences equals Q_delta; it vanishes at the solution's delta,
    which is a minimum."""
    L = unloaded.length_m[:3]
    d0 = deflected.delta_rad

    def pi(delta):
        return loads.solve_delta_fixed(L, delta, LOAD, GEOM, start=deflected)

    h = 1e-4
    for off in (-0.02, 0.0, 0.02):
        lo, mid, hi = pi(d0 + off - h), pi(d0 + off), pi(d0 + off + h)
        dpi = (hi.potential_energy_j - lo.potential_energy_j) / (2 * h)
        assert abs(dpi - mid.q_delta_nm) < 1e-5 * 5e-3 + 1e-9, off
        if off == 0.0:
            assert abs(dpi) < 1e-9
            assert hi.potential_energy_j > mid.potential_energy_j < lo.potential_energy_j
        else:
            assert abs(dpi) > 1e-3  # away from the solution it does not vanish


# ---------------------------------------------------------------------------
# Continuity and limits
# ---------------------------------------------------------------------------

def test_deflection_is_continuous_in_the_load(unloaded):
    forces = np.linspace(0.0, -6.0, 25)
    alphas, prev = [], unloaded
    for fy in forces:
        prev = loads.deflect(unloaded.length_m[:3], PlanarWrench((0.0, float(fy))), GEOM, start=prev)
        alphas.append(prev.alpha_rad)
    a = np.array(alphas)
    assert np.all(np.diff(a) > 0)  # a downward push bends it further
    # smooth: the step-to-step change of the increments is small against the increments
    assert np.abs(np.diff(a, 2)).max() < 0.1 * np.diff(a).min()
    # the sweep equals a direct solve at the end load
    direct = loads.deflect(unloaded.length_m[:3], PlanarWrench((0.0, -6.0)), GEOM, start=unloaded)
    assert abs(direct.alpha_rad - a[-1]) < 1e-10


def test_no_equilibrium_raises_a_typed_error(unloaded):
    with pytest.raises((loads.LoadLimitError, loads.BucklingError)) as exc:
        loads.deflect(unloaded.length_m[:3], PlanarWrench((-60.0, 0.0)), GEOM, start=unloaded)
    if isinstance(exc.value, loads.LoadLimitError):
        assert exc.value.force_n == (-60.0, 0.0) and 0.0 <= exc.value.fraction < 1.0
    else:
        assert exc.value.compression_n > exc.value.limit_n


def test_buckling_criterion():
    lim = loads.buckling_limit_n(GEOM, np.full(4, GEOM.length_m))
    np.testing.assert_allclose(lim, loads.BUCKLING_MARGIN * 4 * math.pi ** 2 * GEOM.EI / GEOM.length_m ** 2)
    err = loads.BucklingError("2", 40.0, 30.0, (1.0, 2.0), 0.0)
    assert "backbone 2" in str(err) and err.limit_n == 30.0 and isinstance(err, cbr.CbrError)


def test_bad_input():
    with pytest.raises(cbr.ParameterError):
        loads.restore(0.5, 0.2, LOAD, target="tip")
    with pytest.raises(cbr.ParameterError):
        loads.deflect((0.03, 0.03), LOAD)
    with pytest.raises(cbr.ParameterError):
        PlanarWrench((float("nan"), 0.0))
    with pytest.raises(cbr.ParameterError):
        loads.deflect((0.03, 0.03, 0.03), LOAD)  # straight: no bending plane


# ---------------------------------------------------------------------------
# Independent check: direct integration of the loaded elastica (no elliptic integrals)
# ---------------------------------------------------------------------------

def _integrate(g, m, chord, EI, length):
    """From the base: theta(0) = 0, EI kappa(0) = m + (chord x g)_z; returns the tip state."""
    def rhs(s, y):
        x, yy, th, k = y
        return [math.cos(th), math.sin(th), k, -(math.cos(th) * g[1] - math.sin(th) * g[0]) / EI]

    k0 = (m + chord[0] * g[1] - chord[1] * g[0]) / EI
    sol = solve_ivp(rhs, (0.0, length), [0.0, 0.0, 0.0, k0], method="DOP853", rtol=1e-13, atol=1e-16)
    return sol.y[:, -1]


@pytest.mark.parametrize("case", ["deflected", "orientation", "position-exact", "push"])
def test_loaded_shape_against_ode(unloaded, deflected, case):
    if case == "deflected":
        sol = deflected
    elif case == "push":
        sol = loads.deflect(unloaded.length_m[:3], PlanarWrench((-3.0, 1.0), 0.01), GEOM, start=unloaded)
    else:
        sol = loads.restore(math.radians(30), math.radians(15), LOAD, GEOM, RES2, case, unloaded=unloaded)
    EI = GEOM.EI
    tips = []
    for j in range(4):
        x, y, th, k = _integrate(sol.force_sps_n[j], sol.m_nm[j], sol.chord_sps_m[j], EI[j], sol.length_m[j])
        scale = float(np.linalg.norm(sol.chord_sps_m[j]))
        assert abs(x - sol.chord_sps_m[j, 0]) / scale < 1e-8
        assert abs(y - sol.chord_sps_m[j, 1]) / scale < 1e-8
        assert abs(th + sol.alpha_rad) < 1e-8
        assert abs(k * EI[j] - sol.m_nm[j]) / np.abs(sol.m_nm).max() < 1e-8
        tips.append((x, y))
    # the end disk's equilibrium and compatibility rebuilt from the ODE tips
    tips = np.array(tips)
    fe, me = sol.wrench.force_n, sol.wrench.moment_nm
    g = sol.force_sps_n
    assert np.abs(np.array(fe) - g.sum(0)).max() < 1e-10
    r, a = GEOM.pitch_radius_m, sol.alpha_rad
    di = sol.delta_rad + cbr.model.params.BETA * np.arange(3)
    for i in range(3):
        gpgi = -r * np.cos(di[i]) * np.array([math.sin(a), math.cos(a)])
        bpbi = -r * np.cos(di[i]) * np.array([0.0, 1.0])
        np.testing.assert_allclose(bpbi + tips[i], tips[3] + gpgi, atol=1e-8 * GEOM.length_m)
    moment = me - sol.m_nm.sum() + sum(
        -r * math.cos(di[i]) * (math.sin(a) * -g[i, 1] - math.cos(a) * -g[i, 0]) for i in range(3))
    assert abs(moment) < 1e-12


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------

def test_cli_restore_table5_json(capsys):
    from cbr.cli import main

    assert main(["restore", "--mode", "2", "--force-n=0,-0.5", "--target", "orientation", "--json"]) == 0
    import json

    rep = json.loads(capsys.readouterr().out)
    for key in ("alpha_rad", "delta_rad", "tip_m", "L_s_m", "q_m", "f_N", "phi_rad", "m_Nm"):
        assert key in rep
    assert [round(v * 1e3, 3) for v in rep["L_s_m"]] == [28.367, 31.209, 30.402, 30.0]
    assert round(rep["deflected"]["tip_sps_m"][1] * 1e3, 2) == -8.01


def test_cli_deflect_table(capsys):
    from cbr.cli import main

    assert main(["deflect", "--mode", "2", "--force-n=0,-0.5", "--lengths-mm", "28.361,31.236,30.408"]) == 0
    out = capsys.readouterr().out
    assert "Deflected" in out and "T_py" in out


@pytest.mark.parametrize("argv", [
    ["deflect", "--force-n", "1,2,3"],
    ["deflect", "--lengths-mm", "30,30"],
    ["restore", "--subsegments", "2", "--target", "position"],
    ["deflect", "--force-n=nan,0", "--mode", "2"],
    ["restore", "--alpha-deg", "-3"],
])
def test_cli_bad_input_one_line_exit_2(capsys, argv):
    from cbr.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err


# ---------------------------------------------------------------------------
# Segments of n subsegments (cbr.statics.segment_loads)
# ---------------------------------------------------------------------------



def test_segment_of_one_equals_the_subsegment_solve(unloaded, deflected):
    G = SegmentGeometry((30e-3,))
    S = solve_segment(math.radians(30), math.radians(15), G, RES2)
    d = LS.deflect_segment(S.backbone_lengths_m[:3], LOAD, G, S, "subsegment")
    assert abs(d.alpha_rad[0] - deflected.alpha_rad) < 1e-12
    assert abs(d.delta_rad - deflected.delta_rad) < 1e-12
    np.testing.assert_allclose(d.tip_position_base_m, deflected.tip_position_sps_m[:2], atol=1e-15)


def test_batched_rows_equal_one_subsegment_at_a_time():
    """_rows.evaluate_batch (what the n-subsegment rows use) is _rows.evaluate on each block: rows and
    Jacobian, subsegments of different lengths, under a wrench, off the solution."""
    G = SegmentGeometry((20e-3, 25e-3, 30e-3))
    S = solve_segment(math.radians(20), math.radians(40), G, RES2)
    U, turn = LS._u_segment(S)
    U[:-1] *= 1.0 + 0.01 * np.sin(np.arange(len(U) - 1))
    blocks = np.empty((3, 14))
    blocks[:, :13] = U[:39].reshape(3, 13)
    blocks[:, 13] = U[-1]
    subs = [G.subsegment(t) for t in (1, 2, 3)]
    w = PlanarWrench((0.3, -0.7), 0.004)
    R, J = _rows.evaluate_batch(blocks, [g.length_m for g in subs], subs[0], turn, w)
    for t in range(3):
        r, j = _rows.evaluate(blocks[t], subs[t], turn[t], w)
        np.testing.assert_allclose(R[t], r, rtol=1e-13, atol=1e-18)
        np.testing.assert_allclose(J[t], j, rtol=1e-13, atol=1e-15)
    R2, J2 = _rows.evaluate_batch(blocks, [g.length_m for g in subs], subs[0], turn, w, jacobian=False)
    assert J2 is None and np.array_equal(R2, R)


@pytest.mark.parametrize("d", [1, 2])
def test_lu_split_equals_the_qr_split(d, monkeypatch):
    """The SQP's Jacobian split (_newton._Split): by LU (large problems) as by the complete QR (small ones): the
    same null space, minimum-norm step and (on the row space) multipliers, 130 rows, d redundancies."""
    rng = np.random.default_rng(11 + d)
    Js = rng.normal(size=(130, 130 + d))
    c = rng.normal(size=130)
    g = Js.T @ rng.normal(size=130)
    lu = _newton._Split(Js)
    monkeypatch.setattr(_newton, "LU_SPLIT_FROM", 10 ** 9)
    qr = _newton._Split(Js)
    assert lu.lu and not qr.lu
    np.testing.assert_allclose(lu.Z @ lu.Z.T, qr.Z @ qr.Z.T, atol=1e-13)
    np.testing.assert_allclose(lu.Z.T @ lu.Z, np.eye(d), atol=1e-13)
    np.testing.assert_allclose(lu.step(c), qr.step(c), atol=1e-12)
    np.testing.assert_allclose(Js @ lu.step(c), -c, atol=1e-12)
    np.testing.assert_allclose(lu.multipliers(g), qr.multipliers(g), atol=1e-12)


@pytest.mark.parametrize("frame", LS.WRENCH_FRAMES)
@pytest.mark.parametrize("target", ["lengths", "orientation", "position-exact"])
def test_segment_jacobian_matches_central_differences(frame, target):
    G = SegmentGeometry((20e-3, 25e-3, 30e-3))
    S = solve_segment(math.radians(20), math.radians(40), G, RES2)
    U, turn = LS._u_segment(S)
    U[:-1] *= 1.0 + 0.01 * np.sin(np.arange(len(U) - 1))  # off the solution
    w = PlanarWrench((0.3, -0.7), 0.004)
    prob = LS._SegmentProblem(G, turn, w, frame, target, [0.03, 0.03, 0.03][: {"lengths": 3, "orientation": 1,
                                                                                   "position-exact": 2}[target]],
                              True, RES2)
    _, J, _, _ = prob.evaluate(U)
    cs = np.concatenate([np.tile(_rows.scales(G.subsegment(1))[1][:13], 3), [1.0]])
    for k in range(len(U)):
        h = 1e-6 * cs[k]
        up, um = U.copy(), U.copy()
        up[k] += h
        um[k] -= h
        fd = (prob.evaluate(up, False)[0] - prob.evaluate(um, False)[0]) / (2 * h)
        assert np.abs((J[:, k] - fd) * cs[k] / prob.rs).max() < 1e-5, k


@pytest.mark.parametrize("n", [2, 3, 10])
def test_segment_round_trips(n):
    G = SegmentGeometry.uniform(n, 30e-3 / n) if n != 3 else SegmentGeometry((8e-3, 10e-3, 12e-3))
    S = solve_segment(math.radians(30 / n), math.radians(15), G, RES2)
    w = PlanarWrench((0.0, -0.3))
    for frame in LS.WRENCH_FRAMES:
        r = LS.restore_segment(S, w, "orientation", RES2, frame)
        assert abs(r.delta_rad - S.delta_rad) < 1e-14
        f = LS.deflect_segment(r.backbone_lengths_m[:3], w, G, S, frame)
        assert abs(f.alpha_rad.sum() - S.alpha_rad.sum()) < 1e-9
        assert abs(f.delta_rad - S.delta_rad) < 1e-9
    if n == 2:
        r = LS.restore_segment(S, w, "position-exact", RES2, "base")
        f = LS.deflect_segment(r.backbone_lengths_m[:3], w, G, S, "base")
        assert np.abs(f.tip_position_m - S.tip_position_m).max() / G.length_m < 1e-9
    # no load: forward kinematics of the unloaded lengths from another start
    other = solve_segment(math.radians(30 / n) * 1.05, math.radians(17), G, RES2)
    z = LS.deflect_segment(S.backbone_lengths_m[:3], PlanarWrench(), G, other, "base")
    assert np.abs(z.alpha_rad - S.alpha_rad).max() < 1e-10
    assert abs(z.delta_rad - S.delta_rad) < 1e-10


def test_segment_load_moves_the_subsegments_unequally():
    """With sliding secondaries a tip force redistributes the bend among the subsegments."""
    G = SegmentGeometry.uniform(2, 15e-3)
    S = solve_segment(math.radians(15), math.radians(15), G, RES2)
    d = LS.deflect_segment(S.backbone_lengths_m[:3], PlanarWrench((0.0, -0.5)), G, S, "base")
    assert abs(d.alpha_rad[0] - d.alpha_rad[1]) > 1e-3
    np.testing.assert_allclose(d.backbone_lengths_m[:3], S.backbone_lengths_m[:3], atol=1e-14)


def test_cli_segment_restore_json(capsys):
    import json

    from cbr.cli import main

    argv = ["restore", "--subsegments", "2", "--subsegment-length-mm", "15", "--alpha-deg", "15", "--mode", "2",
            "--force-n=0,-0.3", "--wrench-frame", "subsegment", "--json"]
    assert main(argv) == 0
    rep = json.loads(capsys.readouterr().out)
    assert len(rep["alpha_rad"]) == 2
    assert abs(sum(rep["alpha_rad"]) - math.radians(30)) < 1e-9
    assert abs(sum(rep["no_load"]["alpha_rad"]) - math.radians(30)) < 1e-9


def _segment_energy_slope(G, w, off=0.02, h=1e-4):
    S = solve_segment(math.radians(15), math.radians(15), G, RES2)
    d = LS.deflect_segment(S.backbone_lengths_m[:3], w, G, S, "base")
    L = S.backbone_lengths_m[:3]
    lo, _ = LS.deflect_segment_delta_held(L, d.delta_rad + off - h, w, d)
    _, q = LS.deflect_segment_delta_held(L, d.delta_rad + off, w, d)
    hi, _ = LS.deflect_segment_delta_held(L, d.delta_rad + off + h, w, d)
    return (LS.potential_energy_j(hi) - LS.potential_energy_j(lo)) / (2 * h), q


def test_segment_q_delta_is_the_energy_slope_for_equal_subsegments():
    dpi, q = _segment_energy_slope(SegmentGeometry((15e-3, 15e-3)), PlanarWrench((0.5, 0.0)))
    assert abs(dpi / q - 1) < 2e-5


def test_paper_spacer_condition_is_not_variational_for_unequal_subsegments():
    """Finding: with unequal subsegments the paper's spacer-disk condition (axial force of a sliding
    secondary continuous, Eq. 2) makes sum Q_delta differ from dPi/ddelta by ~0.2 %; adding the
    Eshelby-like configurational force (M_-^2 - M_+^2)/(2 EI) at the hole closes the gap to 1e-6
    (docs).  The library follows the paper; this test pins the size of the discrepancy."""
    dpi, q = _segment_energy_slope(SegmentGeometry((12e-3, 15e-3)), PlanarWrench())
    assert 1e-3 < abs(dpi / q - 1) < 5e-3


# ---------------------------------------------------------------------------
# Hard spots along a trajectory: a moment through zero, a turning point on a base
# ---------------------------------------------------------------------------

def test_end_disk_moment_through_zero_against_ode():
    """The load where backbone 3's end-disk moment is zero (brentq on m_3): the rows lose digits there
    (loads.KINK_TOL), the solve still converges, and the shape agrees with the ODE integration."""
    from scipy.optimize import brentq

    s0 = solve_subsegment(math.radians(23.0), math.radians(-35.0), GEOM)
    L = s0.length_m[:3]
    near = loads.deflect(L, PlanarWrench((0.0, 0.1)), GEOM, start=s0)
    sols = {}

    def m3(fy):
        sols[fy] = loads.deflect(L, PlanarWrench((0.0, fy)), GEOM, start=near)
        return sols[fy].m_nm[2]

    fy = brentq(m3, 0.0, 0.1, xtol=1e-15, rtol=1e-15)
    sol = sols[fy]
    assert abs(sol.m_nm[2]) < 1e-6 * np.abs(sol.m_nm).max() and sol.residual < loads.KINK_TOL
    for j in range(4):
        x, y, th, k = _integrate(sol.force_sps_n[j], sol.m_nm[j], sol.chord_sps_m[j], GEOM.EI[j], sol.length_m[j])
        scale = float(np.linalg.norm(sol.chord_sps_m[j]))
        assert abs(x - sol.chord_sps_m[j, 0]) / scale < 1e-8 and abs(y - sol.chord_sps_m[j, 1]) / scale < 1e-8
        assert abs(th + sol.alpha_rad) < 1e-8


def _near_a_base_fold(g):
    """(unloaded state, its unknowns, flags, backbone) at 23 deg in the first plane (5 deg steps) where a
    secondary's base curvature is below 5 % of the largest: a load then takes it through its fold."""
    for delta_deg in np.arange(0.0, 360.0, 5.0):
        s0 = solve_subsegment(math.radians(23.0), math.radians(float(delta_deg)), g)
        u0 = _rows.u_from_unloaded(s0)
        turn = tuple(bool(v) for v in s0.turning)
        rows, J = _rows.evaluate(u0, g, turn, PlanarWrench())
        M0 = _rows.base_curvature(u0, rows, J, g)[0]
        j = int(np.argmin(np.abs(M0)))
        if abs(M0[j]) < 0.05 * np.abs(M0).max() and j < 3:
            return s0, u0, turn, j
    raise AssertionError("no plane near a base fold")


def test_turning_point_through_the_base_in_one_newton_solve():
    """Under the load a backbone's turning point passes its base (its base curvature changes sign):
    the step that leaves the domain is bent back onto it (_folds._onto_folds), so the full load is
    reached in one Newton solve from the unloaded state; the result is checked against the ODE."""
    g = SubsegmentGeometry()
    s0, u0, turn, j = _near_a_base_fold(g)
    rows_i = _rows.R_EQ + (_rows.R_QD,) + _rows.R_COMP + (_rows.R_LP,) + _rows.R_LS
    targets = np.zeros(14)
    targets[11:14] = s0.length_m[:3]
    crossed = 0
    for f in np.linspace(-0.6, 0.6, 13):
        w = PlanarWrench((0.0, float(f)))
        prob = _problem.Problem(g, turn, w, rows_i, tuple(range(14)), targets)
        u, it, resid, _ = _newton.solve(prob, u0)
        sol = _newton.build(prob, u, it, resid)
        x, y, th, k = _integrate(sol.force_sps_n[j], sol.m_nm[j], sol.chord_sps_m[j], g.EI[j], sol.length_m[j])
        scale = float(np.linalg.norm(sol.chord_sps_m[j]))
        assert abs(x - sol.chord_sps_m[j, 0]) / scale < 1e-8 and abs(th + sol.alpha_rad) < 1e-8
        crossed += sol.turn_base[j] != turn[j]
    assert crossed >= 1  # the sweep took the turning point through the base


def test_solution_on_a_base_fold_against_ode():
    """The load where a backbone's base curvature is zero at the equilibrium (brentq on it): the rows go
    as the square root of the distance to the fold there, Newton stalls below loads.KINK_TOL, the solve
    is still converged, and the shape agrees with the ODE integration."""
    from scipy.optimize import brentq

    g = SubsegmentGeometry()
    s0, _, _, j = _near_a_base_fold(g)
    L = s0.length_m[:3]

    def signed_m0(fy):
        sol = loads.deflect(L, PlanarWrench((0.0, fy)), g, start=s0)
        u = sol.as_vector()
        rows, J = _rows.evaluate(u, g, sol.turn_base, sol.wrench)
        return float(_rows.base_curvature(u, rows, J, g)[0][j])

    fs = np.linspace(-0.6, 0.6, 13)
    vals = [signed_m0(float(f)) for f in fs]
    k = next(i for i in range(12) if vals[i] * vals[i + 1] < 0)
    fy = brentq(signed_m0, fs[k], fs[k + 1], xtol=1e-15, rtol=1e-15)
    sol = loads.deflect(L, PlanarWrench((0.0, fy)), g, start=s0)
    assert sol.residual < loads.KINK_TOL
    for b in range(4):
        x, y, th, kk = _integrate(sol.force_sps_n[b], sol.m_nm[b], sol.chord_sps_m[b], g.EI[b], sol.length_m[b])
        scale = float(np.linalg.norm(sol.chord_sps_m[b]))
        assert abs(x - sol.chord_sps_m[b, 0]) / scale < 1e-7 and abs(y - sol.chord_sps_m[b, 1]) / scale < 1e-7
        assert abs(th + sol.alpha_rad) < 1e-7
