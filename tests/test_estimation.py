"""Tip-wrench estimation from the actuation forces (cbr.statics.estimation).

Independent checks: the sensitivity against central differences of cbr.statics.loads.deflect, round
trips deflect -> estimate, the length sensitivity against a re-estimate, the force balance of the
primary, the linearised covariance against a seeded Monte Carlo.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cbr
from cbr.model.params import SubsegmentGeometry
from cbr.model.subsegment import solve_subsegment
from cbr.statics import estimation as E
from cbr.statics import loads
from cbr.statics.loads import PlanarWrench

GEOM = SubsegmentGeometry()
LOAD = PlanarWrench((0.2, -0.5), 0.0)


def _state(alpha_deg: float, delta_deg: float, wrench: PlanarWrench = LOAD):
    s0 = solve_subsegment(math.radians(alpha_deg), math.radians(delta_deg), GEOM, cbr.mode1())
    return loads.deflect(s0.length_m[:3], wrench, GEOM, start=s0)


@pytest.fixture(scope="module")
def loaded():
    return _state(30.0, 15.0)


def test_sensitivity_matches_central_differences(loaded):
    """d tau / d wrench (implicit function theorem) against deflect at w +- h, lengths held."""
    G = E.tau_sensitivity(loaded)
    L = loaded.length_m[:3]
    w0 = np.array([*LOAD.force_n, LOAD.moment_nm])
    for k, h in enumerate((1e-3, 1e-3, 1e-5)):
        taus = []
        for sgn in (1, -1):
            w = w0.copy()
            w[k] += sgn * h
            taus.append(E.tau_of(loads.deflect(L, PlanarWrench((w[0], w[1]), w[2]), GEOM, start=loaded)))
        fd = (taus[0] - taus[1]) / (2 * h)
        assert np.abs(G[:, k] - fd).max() < 1e-6 * max(1.0, float(np.abs(fd).max())), k


def test_tau_is_eq34_and_the_primary_takes_the_rest_of_the_axial_force(loaded):
    """tau_i = g_x,i (Eq. 34); force balance: sum tau + g_x,p = f_x, so the three forces alone do not
    give f_x: the primary's share is unmeasured (the redundant actuation)."""
    tau = E.tau_of(loaded)
    f = loaded.force_sps_n
    assert np.allclose(tau, f[:3, 0])
    assert abs(tau.sum() + f[3, 0] - LOAD.force_n[0]) < 1e-10
    assert abs(f[3, 0]) > 0.05  # the primary does carry a part


@pytest.mark.parametrize("alpha_deg,delta_deg", [(12.0, 40.0), (30.0, 15.0), (55.0, -100.0)])
def test_force_round_trip(alpha_deg, delta_deg):
    """deflect under a known tip force -> its forces -> the estimate returns that force (noise-free)."""
    st = _state(alpha_deg, delta_deg)
    est = E.WrenchEstimator(GEOM).estimate(st.length_m[:3], E.tau_of(st))
    assert np.abs(np.array(est.wrench.force_n) - LOAD.force_n).max() < 1e-6
    assert est.wrench.moment_nm == 0.0
    assert est.fully_observable and est.chi2 < 1e-12
    assert abs(est.state.alpha_rad - st.alpha_rad) < 1e-10 and abs(est.state.delta_rad - st.delta_rad) < 1e-10


def test_warm_start_follows_a_changing_load():
    est = E.WrenchEstimator(GEOM)
    s0 = solve_subsegment(math.radians(25), math.radians(70), GEOM, cbr.mode1())
    L = s0.length_m[:3]
    prev = s0
    for k in range(5):
        w = PlanarWrench((0.1 * k, -0.3 - 0.05 * k))
        prev = loads.deflect(L, w, GEOM, start=prev)
        e = est.estimate(L, E.tau_of(prev))
        assert np.abs(np.array(e.wrench.force_n) - w.force_n).max() < 1e-6
        if k:
            assert e.iterations <= 10


def test_three_components_the_third_direction_is_flagged(loaded):
    """All three components: the tip force / tip moment split is unobservable at 0.01 N noise; it is
    flagged (std inf, held at the prior) and strict=True refuses; with a loose threshold and no
    noise the same problem returns the true wrench."""
    L, tau = loaded.length_m[:3], E.tau_of(loaded)
    est = E.WrenchEstimator(GEOM, 0.01, components=("fx", "fy", "m")).estimate(L, tau)
    assert est.observable.tolist() == [True, True, False]
    assert not est.component_observable("fy") and not est.component_observable("m")
    assert math.isinf(est.std[1]) and math.isinf(est.std[2]) and math.isfinite(est.std[0])
    assert est.condition > 1e3
    # the held direction: the estimate has no component along it (prior zero)
    v = est.unobservable_directions[0]
    ws = np.array([est.wrench.force_n[0], est.wrench.force_n[1], est.wrench.moment_nm / GEOM.length_m])
    assert abs(float(v @ ws)) < 1e-6
    with pytest.raises(E.ObservabilityError) as info:
        E.WrenchEstimator(GEOM, 0.01, components=("fx", "fy", "m"), strict=True).estimate(L, tau)
    assert info.value.directions.shape == (1, 3) and info.value.std_n.max() > 0.05
    loose = E.WrenchEstimator(GEOM, 0.01, components=("fx", "fy", "m"), max_std_n=1e6).estimate(L, tau)
    assert np.abs(np.array(loose.wrench.force_n) - LOAD.force_n).max() < 1e-6
    assert abs(loose.wrench.moment_nm) < 1e-7


def test_singular_values_across_the_workspace():
    """The structure stated in the module docstring.  Three components: the third singular value
    vanishes where the bending plane contains a secondary (delta = 0, 60 deg: the other two are
    mirror images, tau_2 = tau_3 or tau_1 = tau_3) and stays below 0.07 N/N elsewhere.  Force only:
    one large (base moment) and one smaller singular value."""
    for a in (5.0, 20.0, 40.0, 65.0):
        for d in (0.0, 30.0, 45.0, 60.0):
            st = _state(a, d, PlanarWrench((0.1, -0.3)))
            sv, _ = E.singular_values(st)
            sv2, _ = E.singular_values(st, ("fx", "fy"))
            assert sv[0] > 3.0 and sv2[0] > 1.5, (a, d, sv, sv2)
            if d in (0.0, 60.0):
                assert sv[2] < 1e-9, (a, d, sv)
            else:
                assert 1e-7 < sv[2] < 0.07, (a, d, sv)
            assert 0.01 < sv2[1] < 0.7, (a, d, sv2)


def test_in_plane_symmetry_makes_two_forces_equal():
    st = _state(35.0, 0.0, PlanarWrench((0.2, -0.4), 0.003))
    tau = E.tau_of(st)
    assert abs(tau[1] - tau[2]) < 1e-9 * abs(tau).max()


def test_length_sensitivity_matches_a_re_estimate(loaded):
    """d w / d L from the estimate against estimating again with the lengths moved by 1 nm."""
    L, tau = loaded.length_m[:3], E.tau_of(loaded)
    est = E.WrenchEstimator(GEOM).estimate(L, tau)
    for dL in (np.full(3, 1e-9), np.array([1e-9, -1e-9, 0.0])):
        moved = E.WrenchEstimator(GEOM).estimate(L + dL, tau, start=est.state)
        got = np.array(moved.wrench.force_n) - est.wrench.force_n
        pred = (est.length_sensitivity @ dL)[:2]
        assert np.abs(got - pred).max() < 0.02 * np.abs(pred).max() + 1e-9
    # the common mode: tens of mN per micrometre at 30 deg (the inextensible model)
    assert 5e3 < float(np.abs(est.length_sensitivity @ np.ones(3)).max()) < 5e5


def test_covariance_against_monte_carlo(loaded):
    """Seeded load-cell noise: the sample covariance of 300 estimates against the linearised one."""
    sigma = 0.01
    L, tau = loaded.length_m[:3], E.tau_of(loaded)
    est = E.WrenchEstimator(GEOM, sigma)
    ref = est.estimate(L, tau)
    rng = np.random.default_rng(1234)
    samples = np.array([est.estimate(L, tau + sigma * rng.standard_normal(3)).wrench.force_n for _ in range(300)])
    C = np.cov(samples.T)
    Cl = ref.covariance[:2, :2]
    assert np.all(np.abs(np.sqrt(np.diag(C)) / np.sqrt(np.diag(Cl)) - 1.0) < 0.15)
    corr, corr_l = C[0, 1] / math.sqrt(C[0, 0] * C[1, 1]), Cl[0, 1] / math.sqrt(Cl[0, 0] * Cl[1, 1])
    assert abs(corr - corr_l) < 0.15
    assert np.abs(samples.mean(axis=0) - LOAD.force_n).max() < 4 * math.sqrt(Cl.diagonal().max() / 300)


def test_a_tip_moment_passes_for_a_tip_force():
    """The force / moment split is unobservable: a tip moment with a smaller tip force fits the three
    forces as a force alone (chi2 small), with a very different force.  Only the base moment agrees."""
    w = PlanarWrench((0.0, -0.3), 0.005)
    st = _state(30.0, 15.0, w)
    est = E.WrenchEstimator(GEOM, 0.01).estimate(st.length_m[:3], E.tau_of(st))
    assert est.chi2 < 1.0
    assert abs(est.wrench.force_n[1] - w.force_n[1]) > 0.2


def test_frames_round_trip():
    w = PlanarWrench((0.3, -0.4), 0.01)
    f, m = E.wrench_to_bds(w, 0.7)
    assert abs(f[2] - 0.3) < 1e-15  # x_s = z_b
    back, oop = E.wrench_from_bds(f + 0.2 * np.array([-math.sin(0.7), -math.cos(0.7), 0.0]), 0.7, m)
    assert np.allclose(back.force_n, w.force_n) and abs(back.moment_nm - w.moment_nm) < 1e-15
    assert abs(oop[0] - 0.2) < 1e-15  # the part along z_s = -y_1 is reported, not kept


def test_bad_input_raises_parameter_errors(loaded):
    est = E.WrenchEstimator(GEOM)
    L = loaded.length_m[:3]
    with pytest.raises(cbr.ParameterError):
        est.estimate(L, (1.0, float("nan"), 0.0))
    with pytest.raises(cbr.ParameterError):
        est.estimate(L, (1.0, 2.0))
    with pytest.raises(cbr.ParameterError):
        est.estimate(np.full(3, GEOM.length_m), (0.0, 0.0, 0.0))  # straight: no bending plane
    with pytest.raises(cbr.ParameterError):
        E.WrenchEstimator(GEOM, components=("fz",))
    with pytest.raises(cbr.ParameterError):
        E.WrenchEstimator(GEOM, sigma_tau_n=0.0)


# ---------------------------------------------------------------------------
# Fusing in-plane estimates of several bending planes into the full BDS force
# ---------------------------------------------------------------------------

def _in_plane(f_bds, delta):
    """The part of a BDS force an estimate in plane delta sees (the planar model's wrench, back in BDS)."""
    w, _ = E.wrench_from_bds(f_bds, delta)
    return E.wrench_to_bds(w, delta)[0]


def test_plane_fusion_recovers_the_full_force_as_the_plane_turns():
    f = np.array([0.5, -0.2, 0.1])
    fusion = E.PlaneForceFusion(time_constant_s=0.3)
    assert np.array_equal(fusion.force_bds_n(), np.zeros(3))
    for k in range(30):  # the plane turning 45 deg/s, 100 Hz
        d = math.radians(15.0 + 45.0 * k / 100.0)
        fusion.update(_in_plane(f, d), d, k / 100.0)
    np.testing.assert_allclose(fusion.force_bds_n(), f, atol=1e-4)  # the ridge: 1e-3 of one sample
    # the latest estimate alone misses the part normal to its plane; the fused force does not
    d = math.radians(15.0 + 45.0 * 29 / 100.0)
    assert np.linalg.norm(_in_plane(f, d) - f) > 0.05


def test_plane_fusion_in_one_plane_is_that_planes_estimate_and_forgets_old_loads():
    fusion = E.PlaneForceFusion(time_constant_s=0.1)
    d = math.radians(40.0)
    y = _in_plane(np.array([0.3, 0.4, -0.2]), d)
    for k in range(20):
        fusion.update(y, d, 0.01 * k)
    np.testing.assert_allclose(fusion.force_bds_n(), y, rtol=1e-3, atol=1e-6)
    y2 = _in_plane(np.array([-0.1, 0.2, 0.3]), d)
    for k in range(20, 120):  # ten time constants later only the new load remains
        fusion.update(y2, d, 0.01 * k)
    np.testing.assert_allclose(fusion.force_bds_n(), y2, rtol=1e-3, atol=1e-4)
    fusion.reset()
    assert fusion.samples == 0 and not fusion.force_bds_n().any()


def test_plane_fusion_bad_input():
    with pytest.raises(cbr.ParameterError):
        E.PlaneForceFusion(time_constant_s=0.0)
    with pytest.raises(cbr.ParameterError):
        E.PlaneForceFusion(prior_weight=float("nan"))
    fusion = E.PlaneForceFusion()
    with pytest.raises(cbr.ParameterError, match="force_in_plane_bds_n"):
        fusion.update([0.0, float("inf"), 0.0], 0.1, 0.0)
    with pytest.raises(cbr.ParameterError, match="delta_rad"):
        fusion.update([0.0, 0.0, 0.0], float("nan"), 0.0)
    with pytest.raises(cbr.ParameterError, match="t_s"):
        fusion.update([0.0, 0.0, 0.0], 0.1, "x")
