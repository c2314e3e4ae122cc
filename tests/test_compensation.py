"""Online compensation of a tip load (cbr.statics.compensation, teleop.nodes.tip_load, teleop.nodes.compensator).

Checked against the truth independently: a compensated command is fed back through the loaded
deflection (cbr.statics.loads.deflect) and must give the unloaded orientation / position; the offline
acceptance loop (estimate -> restore -> truth) must cut the RMS error >= 5x under 0.5 N and
change nothing measurable without load.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import cbr
from cbr.model.params import SubsegmentGeometry
from cbr.statics import _newton, loads
from cbr.statics import compensation as C
from cbr.statics.loads import PlanarWrench
from teleop.nodes import compensator as TC
from teleop.nodes import tip_load as TL

GEOM = SubsegmentGeometry()
KAPPA = 1.169
LOAD = PlanarWrench((0.1, -0.5))


def _b(theta_deg, delta_deg):
    t, d = math.radians(theta_deg), math.radians(delta_deg)
    return (t * math.cos(d), t * math.sin(d))


def _trajectory(n=40, theta0=30.0, delta0=15.0):
    """n steps at 100 Hz: the bend swings 5 deg at 1 Hz while the plane turns at 45 deg/s."""
    t = np.arange(n) / 100.0
    th = np.radians(theta0 + 5.0 * np.sin(2 * math.pi * t))
    de = np.radians(delta0) + np.radians(45.0) * t
    return np.stack([th * np.cos(de), th * np.sin(de)], axis=1)


# ---------------------------------------------------------------------------
# Actuation model
# ---------------------------------------------------------------------------

def test_actuation_model_round_trip_and_mode1():
    act = C.ActuationModel(GEOM, KAPPA, tol_rad=1e-10)
    q = TC.circular_q(_b(40, 70), GEOM, KAPPA)
    bd = act.unloaded(q)
    L = bd.lengths_m
    # differential part of the lengths = q / kappa; the exact mode-1 solution has these lengths
    P = np.eye(3) - np.ones((3, 3)) / 3
    assert np.abs(P @ (L - GEOM.length_m - q / KAPPA)).max() < 1e-15
    assert np.abs(bd.solution.length_m[:3] - L).max() < 1e-12
    assert abs(bd.solution.f_n[3]) < 1e-9  # mode 1: primary force-free
    assert np.abs(act.command(L) - q).max() < 1e-12
    # a commanded common mode adds to the lengths
    assert np.abs(act.lengths(q + 1e-5) - (L + 1e-5 / KAPPA)).max() < 1e-12


def test_actuation_model_refuses_straight():
    with pytest.raises(cbr.ParameterError):
        C.ActuationModel(GEOM, KAPPA).unloaded(np.zeros(3))


# ---------------------------------------------------------------------------
# Restoration step
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("target", C.COMPENSATION_TARGETS)
def test_restored_command_restores_the_target_under_the_load(target):
    act = C.ActuationModel(GEOM, KAPPA)
    truth = C.ActuationModel(GEOM, KAPPA, tol_rad=1e-10)
    comp = C.Compensator(act, target)
    for k in range(4):
        q = TC.circular_q(_b(30 + k, 15 + 3 * k), GEOM, KAPPA)
        res = comp.step(q, LOAD)
        ref = truth.unloaded(q)
        d = loads.deflect(truth.lengths(res.q_m), LOAD, GEOM, start=ref.solution)
        # the controller's bends are refined quasi-Newton iterates (tol_rad 1e-4): within 1e-6 rad
        if target == "orientation":
            assert abs(d.alpha_rad - ref.solution.alpha_rad) < 1e-6
            assert abs(d.delta_rad - ref.solution.delta_rad) < 1e-6
        else:
            assert np.abs(d.tip_position_sps_m - ref.solution.tip_position_sps_m).max() < 3e-8
            assert abs(d.delta_rad - ref.solution.delta_rad) < 1e-6
        assert res.warm == (k > 0)
        # uncompensated, the load moves the tip by far more
        d0 = loads.deflect(ref.lengths_m, LOAD, GEOM, start=d)  # (from ref.solution: see the report on elliptic)
        assert abs(d0.alpha_rad - ref.solution.alpha_rad) > 1e-3


def test_zero_wrench_changes_nothing():
    """Without load the correction is at the level of the controller's bend tolerance (tol_rad 1e-4:
    nanometres), with a tight tolerance at rounding level."""
    for tol, rtol, bound in ((1e-4, C.RESTORE_TOL, 1e-8), (1e-10, 1e-12, 1e-11)):
        comp = C.Compensator(C.ActuationModel(GEOM, KAPPA, tol_rad=tol), tol=rtol)
        for k in range(3):
            res = comp.step(TC.circular_q(_b(25 + k, 100), GEOM, KAPPA), PlanarWrench())
            assert np.abs(res.delta_q_m).max() < bound, (tol, res.delta_q_m)


def test_mode1_resolution_gives_the_same_orientation():
    """Eq. (23) with mode 1 (the paper's redundancy resolution) instead of the held common mode:
    other lengths (another pretension), the same restored orientation."""
    q = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    a = C.Compensator(C.ActuationModel(GEOM, KAPPA)).step(q, LOAD)
    b = C.Compensator(C.ActuationModel(GEOM, KAPPA), resolution=cbr.mode1()).step(q, LOAD)
    assert abs(a.restored.alpha_rad - b.restored.alpha_rad) < 1e-10
    assert np.abs(a.lengths_m - b.lengths_m).max() > 1e-7
    assert abs(float(np.sum(a.lengths_m)) - float(np.sum(a.unloaded.lengths_m))) < 1e-12


def test_failure_is_typed_and_carries_the_command():
    comp = C.Compensator(C.ActuationModel(GEOM, KAPPA))
    q = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    with pytest.raises(C.CompensationError) as info:
        comp.step(q, PlanarWrench((-400.0, 0.0)))  # pushes every backbone past its buckling load
    assert info.value.q_cmd_m == tuple(q) and isinstance(info.value.cause, cbr.CbrError)
    with pytest.raises(cbr.ParameterError):
        comp.step((0.0, float("nan"), 0.0), LOAD)


# ---------------------------------------------------------------------------
# Tip loads and the loaded truth
# ---------------------------------------------------------------------------

def test_spring_contact_force():
    c = TL.SpringContact((0.0, 0.0, 0.02), (0.0, 0.0, -2.0), 300.0)
    f, m = c.wrench_bds(np.array([0.0, 0.0, 0.025]), np.eye(3))
    assert np.allclose(f, [0.0, 0.0, -1.5]) and not m.any()
    f, _ = c.wrench_bds(np.array([0.0, 0.0, 0.015]), np.eye(3))
    assert not f.any()
    with pytest.raises(cbr.ParameterError):
        TL.SpringContact((0, 0, 0), (0, 0, 0), 1.0)


def test_truth_under_contact_is_a_fixed_point_and_seeded():
    """The contact force at the loaded pose is the force the equilibrium was solved with; the
    noise is reproducible from its seed; the out-of-plane part is reported."""
    q = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    p0, _ = TL.pose_sps(C.ActuationModel(GEOM, KAPPA).unloaded(q).solution)
    normal = np.array([-1.0, 0.0, -0.3])
    contact = TL.SpringContact(p0 + 1e-3 * normal / np.linalg.norm(normal), normal, 400.0)  # 1 mm deep
    a = TL.LoadedTruth(GEOM, KAPPA, contact, 0.01, seed=5).solve(q)
    b = TL.LoadedTruth(GEOM, KAPPA, contact, 0.01, seed=5).solve(q)
    f_at_pose, _ = contact.wrench_bds(a.position_m, a.rotation)
    assert np.abs(f_at_pose - a.force_bds_n).max() < 1e-6
    w, oop = cbr.statics.estimation.wrench_from_bds(f_at_pose, a.state.delta_rad)
    assert np.abs(np.array(w.force_n) - a.wrench.force_n).max() < 1e-6
    assert 0.2 < float(np.linalg.norm(a.force_bds_n)) < 0.4  # 400 N/m x (1 mm less the deflection)
    assert np.array_equal(a.tau_measured_n, b.tau_measured_n) and not np.array_equal(a.tau_measured_n, a.tau_n)
    assert abs(float(np.linalg.norm(oop))
               - abs(float(f_at_pose @ TL.rotation_bds_from_sps(a.state.delta_rad)[:, 2]))) < 1e-12


@pytest.mark.parametrize("theta_deg", [23.0, 35.0])
def test_truth_follows_turns_of_the_plane_without_homotopies(monkeypatch, theta_deg):
    """The session robot's truth along two turns of the bending plane (1.5 deg a step, the bend swinging
    +-30 %): backbones' turning points pass their bases, end-disk moments pass zero, the plane wraps
    through 2 pi.  Every solve stays one Newton solve per pose-load iteration (no load homotopy: those
    took 0.1-1.5 s in a session and stalled the truth), and each state is a full equilibrium."""
    from teleop.nodes.tip_load import one_subsegment_geometry

    desc = cbr.load_description("xu-simaan-7.5mm")
    geom = one_subsegment_geometry(desc, "the test", plant=True)
    kappa = desc.segments[0].plant_calibration.kappa
    calls = []
    real = _newton.solve

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(_newton, "solve", counting)
    truth = TL.LoadedTruth(geom, kappa, TL.ConstantForce((0.5, 0.0, 0.0)), 0.0)
    worst = 0
    for k in range(480):
        de = math.radians(1.5 * k)
        th = math.radians(theta_deg) * (1.0 + 0.3 * math.sin(2 * math.pi * k / 97.0))
        n0 = len(calls)
        s = truth.solve(TC.circular_q((th * math.cos(de), th * math.sin(de)), geom, kappa))
        if k > 0:
            worst = max(worst, (len(calls) - n0) / s.iterations)
        rows = np.delete(s.state.full_residual, [3, 4])  # the out-of-plane moments: not planar conditions
        assert np.abs(rows).max() < 1e-9
    assert worst <= 1.5


@pytest.mark.parametrize("target", ["orientation", "position"])
def test_compensation_follows_turns_of_the_plane_warm(target):
    """The compensator on the same turns (noisy forces from the truth): every step succeeds from the
    previous one's solution (no cold restart), through the folds and the plane's wrap through pi, and
    its estimates stay within the noise of the true in-plane force."""
    from teleop.nodes.tip_load import one_subsegment_geometry

    desc = cbr.load_description("xu-simaan-7.5mm")
    geom = one_subsegment_geometry(desc, "the test", plant=True)
    kappa = desc.segments[0].plant_calibration.kappa
    truth = TL.LoadedTruth(geom, kappa, TL.ConstantForce((0.5, 0.0, 0.0)), 0.01, seed=1)
    online = TC.OnlineCompensation(geom, kappa, target)
    cold, err = 0, []
    for k in range(300):
        de = math.radians(1.5 * k)
        th = math.radians(23.0) * (1.0 + 0.3 * math.sin(2 * math.pi * k / 97.0))
        q = TC.circular_q((th * math.cos(de), th * math.sin(de)), geom, kappa)
        s = truth.solve(q)
        out = online.step(q, q, s.tau_measured_n, t_s=0.01 * k)
        cold += k > 0 and not out.result.warm
        err.append(np.array(out.estimate.wrench.force_n) - s.wrench.force_n)
    assert cold == 0
    assert np.sqrt(np.mean(np.square(err))) < 0.05


def test_radial_gain_table_matches_the_plants():
    """cbr's mean radial gain of the exact robot (exact inverses) against the simulated plant's (its table)."""
    from teleop.nodes.plant_model import PlantOptions, TruePlant
    from teleop.nodes.tip_load import one_subsegment_geometry

    desc = cbr.load_description("xu-simaan-7.5mm")
    plant = TruePlant(desc, PlantOptions(tip_force_n=(0.5, 0.0, 0.0)))
    th, g = C.radial_gain_table(one_subsegment_geometry(desc, "the test", plant=True), math.radians(60.0))
    assert g[0] == 1.0 and np.all(np.diff(g) < 0)  # the exact robot bends less than the circular model says
    np.testing.assert_allclose(g, np.interp(th, *plant.gains[0]), rtol=1e-2)
    with pytest.raises(cbr.ParameterError):
        C.ActuationModel(GEOM, KAPPA, radial_gain=([0.0, 0.1], [1.0]))


def test_truth_with_the_plants_gain_follows_the_plants_kinematics():
    """The loaded truth's actuation (lengths from q) with the plant's radial gain: at zero load its tip
    turns with q as the plant's unloaded kinematics does (within 2 % at 15-20 deg, where without the
    gain it is 3-25 % off): the compensation's target and the plant's then agree."""
    from teleop.nodes.plant_model import PlantOptions, TruePlant
    from teleop.nodes.tip_load import one_subsegment_geometry, pose_sps, rotvec_of

    desc = cbr.load_description("xu-simaan-7.5mm")
    plant = TruePlant(desc, PlantOptions(tip_force_n=(0.5, 0.0, 0.0)))
    geom = one_subsegment_geometry(desc, "the test", plant=True)
    kappa = plant.kappas[0]
    with_gain = C.ActuationModel(geom, kappa, tol_rad=1e-10, radial_gain=plant.gains[0])
    without = C.ActuationModel(geom, kappa, tol_rad=1e-10)
    dq = np.array([12e-6, -5e-6, -7e-6])
    worst_with, best_without = 0.0, math.inf
    for th_deg, de_deg in [(15, 10), (15, 100), (20, 10), (20, 100), (20, 200)]:
        th, de = math.radians(th_deg), math.radians(de_deg)
        q = TC.circular_q((th * math.cos(de), th * math.sin(de)), geom, kappa)
        Rp = [np.array(plant.unloaded_tip_bds(list(x))[1]) for x in (q, q + dq)]
        turn_plant = rotvec_of(Rp[1] @ Rp[0].T)
        for act, worse in ((with_gain, True), (without, False)):
            Re = [pose_sps(act.unloaded(x).solution)[1] for x in (q, q + dq)]
            off = float(np.linalg.norm(rotvec_of(Re[1] @ Re[0].T) - turn_plant) / np.linalg.norm(turn_plant))
            if worse:
                worst_with = max(worst_with, off)
            else:
                best_without = min(best_without, off)
    assert worst_with < 0.02 and best_without > 0.02


def test_command_lead_learns_the_lag_and_predicts_a_ramp():
    """CommandLead: the lag from submitting a command to applying the correction made for it is learnt
    (running mean over the ticks), and a ramp command is then submitted that far ahead."""
    lead = TC.CommandLead()
    v = np.array([1e-3, -2e-3, 1e-3])  # m/s
    t, sent = 0.0, []
    for k in range(3000):  # 3 s at 1 kHz; a submission every 10 ms, its correction back 40 ms later
        t = 1e-3 * k
        if k % 10 == 0:
            sent.append((t, lead.predict(v * t, t)))
        ready = [q for ts, q in sent if ts <= t - 0.04]
        if ready:
            lead.applied(ready[-1], t)
    # applied from 40 to 49 ms after submission: mean lag 44.5 ms
    assert abs(lead.lead_s - 0.0445) < 1e-3
    q = lead.predict(v * (t + 0.01), t + 0.01)
    np.testing.assert_allclose(q, v * (t + 0.01 + lead.lead_s), atol=1e-12)
    lead.applied((9.0, 9.0, 9.0), t)  # a command never submitted: ignored
    assert abs(lead.lead_s - 0.0445) < 1e-3
    assert TC.CommandLead().predict((1e-3, 0.0, -1e-3), 0.0) == (1e-3, 0.0, -1e-3)  # no rate yet


def test_truth_thread_interpolates_between_solves():
    truth = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.0)
    th = TL.TruthThread(truth, 200.0)
    assert th.read() is None
    th.set_q(TC.circular_q(_b(30, 15), GEOM, KAPPA))
    s0 = th.step()
    th.set_q(TC.circular_q(_b(32, 18), GEOM, KAPPA))
    s1 = th.step()
    t0, t1 = th._samples[0][0], th._samples[1][0]
    dt = t1 - t0
    mid = th.read(t1 + 0.5 * dt)
    assert np.allclose(mid.tau_n, 0.5 * (s0.tau_n + s1.tau_n), atol=1e-12)
    end = th.read(t1 + 3 * dt)
    assert np.allclose(end.deflection_m, s1.deflection_m, atol=1e-15)
    p, R = end.apply(s1.unloaded_position_m, s1.unloaded_rotation)
    assert np.abs(p - s1.position_m).max() < 1e-12 and np.abs(R - s1.rotation).max() < 1e-9
    # in a thread: it keeps solving the latest command; a failing command is counted, not raised
    th.start()
    time.sleep(0.3)
    th.set_q(np.zeros(3))  # straight: no loaded model
    time.sleep(0.1)
    th.stop()
    st = th.stats()
    assert st["solves"] >= 3 and st["errors"].get("ParameterError", 0) >= 1


def test_truth_reading_follows_the_current_command_along_the_path():
    """The pose offset for the plant's current q, carried along the last two solves' path: at a q one
    step beyond them it is far closer to the exact truth there than the time-interpolated offset (which
    still shows the older solves); the forces stay interpolated in time (paired with their q).  (The
    process's reading is checked live: tests/test_teleop_compensation.py.)"""
    truth = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.0)
    exact = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.0)
    th = TL.TruthThread(truth, 200.0)
    qs = [TC.circular_q(_b(30 + 0.2 * k, 15 + 0.5 * k), GEOM, KAPPA) for k in range(3)]
    for q in qs[:2]:
        th.set_q(q)
        th.step()
    t1 = th._samples[1][0]
    ahead = exact.solve(qs[2])
    on_path = th.read(t1, q_m=qs[2])
    in_time = th.read(t1)
    err_path = np.abs(np.array(on_path.deflection_rotvec) - ahead.deflection_rotvec).max()
    err_time = np.abs(np.array(in_time.deflection_rotvec) - ahead.deflection_rotvec).max()
    assert err_path < 0.05 * err_time
    assert np.abs(np.array(on_path.deflection_m) - ahead.deflection_m).max() < \
        0.05 * np.abs(np.array(in_time.deflection_m) - ahead.deflection_m).max()
    assert on_path.tau_n == in_time.tau_n and on_path.q_m == in_time.q_m
    # at the latest solve's own command: exactly that solve
    at_q1 = th.read(t1, q_m=qs[1])
    assert np.allclose(at_q1.deflection_m, th._samples[1][1].deflection_m, atol=1e-15)
    assert TL._path_fraction(qs[0], qs[1], qs[1] + 10 * (qs[1] - qs[0])) == 2.0  # clamped
    assert TL._path_fraction(qs[1], qs[1], qs[2]) == 0.0


# ---------------------------------------------------------------------------
# The compensator thread
# ---------------------------------------------------------------------------

def test_compensator_thread_holds_on_errors_and_never_gives_nan():
    ct = TC.CompensatorThread(TC.OnlineCompensation(GEOM, KAPPA, "orientation"), 100.0)
    assert ct.correction() == (0.0, 0.0, 0.0) and not ct.step()
    truth = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.01, seed=2)
    q = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    s = truth.solve(q)
    ct.submit(q, q, s.tau_measured_n)
    assert ct.step()
    good = ct.correction()
    assert all(math.isfinite(v) for v in good) and max(abs(v) for v in good) > 1e-6
    assert not ct.step()  # nothing new submitted
    ct.submit(q, q, (float("nan"), 0.0, 0.0))
    assert not ct.step() and ct.correction() == good
    ct.submit(np.zeros(3), np.zeros(3), s.tau_measured_n)  # straight
    assert not ct.step() and ct.correction() == good
    assert ct.stats.errors.get("ParameterError", 0) == 2
    ct.max_correction_m = 1e-9
    ct.submit(q, q, s.tau_measured_n)
    assert not ct.step() and ct.stats.refused == 1 and ct.correction() == good
    assert ct.estimate() is not None and ct.estimate().force_bds_n.shape == (3,)
    # the display's uncompensated prediction: the loaded truth of the uncompensated command
    p, R = ct.online.predict_uncompensated(q, ct.estimate())
    assert np.linalg.norm(p - s.position_m) < 0.02e-3 and np.linalg.norm(p - s.unloaded_position_m) > 0.2e-3
    # and as the viewer gets it: the deflection from the unloaded tip of the same command
    d = ct.online.predict_deflection(q, ct.estimate())
    assert np.linalg.norm(d - s.deflection_m) < 0.02e-3


# ---------------------------------------------------------------------------
# Acceptance, offline: the loop at 100 Hz without zenoh
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("target", C.COMPENSATION_TARGETS)
def test_offline_loop_cuts_the_error_five_times_under_half_a_newton(target):
    res = TC.offline_trial(_trajectory(), TL.ConstantForce((0.5, 0.0, 0.0)), target, GEOM, KAPPA, 0.01, seed=3)
    assert not res.errors
    if target == "orientation":
        assert res.orientation_ratio >= 5.0, res
        assert res.rms_orientation_uncompensated_rad > math.radians(0.1)
    else:
        assert res.position_ratio >= 5.0, res
        assert res.rms_position_uncompensated_m > 0.2e-3
    assert res.force_error_rms_n < 0.1


def test_offline_loop_under_contact():
    """A spring-like surface x_b = 7 mm (the tip reaches 6.4-8.9 mm): the load follows the pose."""
    B = _trajectory(30, delta0=0.0)
    contact = TL.SpringContact((0.007, 0.0, 0.0), (-1.0, 0.0, 0.0), 300.0)
    res = TC.offline_trial(B, contact, "orientation", GEOM, KAPPA, 0.01, seed=4)
    assert not res.errors and res.orientation_ratio >= 5.0, res


def test_offline_loop_without_load_changes_nothing_measurable():
    """No load: with the estimator's noise only (0.01 N) the compensated pose stays within a tenth of
    the tracker's noise (0.2 deg, 0.1 mm) of the uncompensated one; without noise, within 1e-5 rad
    and 0.1 um (the controller's actuation model is a refined quasi-Newton iterate, tol 1e-4 rad)."""
    res = TC.offline_trial(_trajectory(20), TL.NoLoad(), "orientation", GEOM, KAPPA, 0.01, seed=6)
    assert res.rms_orientation_uncompensated_rad < 1e-8 and res.rms_position_uncompensated_m < 1e-9
    assert res.rms_orientation_rad < math.radians(0.02) and res.rms_position_m < 0.01e-3
    quiet = TC.offline_trial(_trajectory(10), TL.NoLoad(), "orientation", GEOM, KAPPA, 0.0, seed=6)
    assert quiet.rms_orientation_rad < 1e-5 and quiet.rms_position_m < 1e-7


def test_compensator_process_gives_the_threads_correction():
    """The same step in a spawned process, through shared memory: the first correction equals the
    in-thread one for the same inputs (the process's default radial gain: the exact model's table, made
    in the worker); stop() ends the process."""
    truth = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.01, seed=7)
    q = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    s = truth.solve(q)
    gain = C.radial_gain_table(GEOM, TC.GAIN_TABLE_MAX_RAD)
    ct = TC.CompensatorThread(TC.OnlineCompensation(GEOM, KAPPA, "orientation", radial_gain=gain))
    ct.submit(q, q, s.tau_measured_n)
    assert ct.step()
    cp = TC.CompensatorProcess(GEOM, KAPPA, "orientation").start()
    try:
        assert cp.correction() == (0.0, 0.0, 0.0)
        cp.submit(q, q, s.tau_measured_n)
        t_end = time.monotonic() + 20.0
        while cp.counts()[0] < 1 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert cp.counts() == (1, 0, 0)
        assert np.abs(np.array(cp.correction()) - ct.correction()).max() < 1e-12
        f, std = cp.estimate_force()
        assert np.abs(np.array(f) - ct.estimate().force_bds_n).max() < 1e-12 and min(std) > 0
        # the first step also predicts the uncompensated deflection (for the viewer)
        np.testing.assert_allclose(cp.predicted_deflection(), ct.online.predict_deflection(q, ct.estimate()),
                                   atol=1e-12)
    finally:
        cp.stop()
    assert not cp._proc.is_alive()


def _stalled_trial(fuse_s, n=90, hold=(30, 20)):
    """RMS orientation error (rad) without and with compensation when the measured forces go stale: in each
    30 steps the last 20 reuse the forces (and applied q) of the step before the stall, as the plant's
    truth does when it is starved of CPU, while the command goes on turning."""
    B = _trajectory(n, theta0=25.0)
    load = TL.ConstantForce((0.5, 0.0, 0.0))
    tc_, tu_ = TL.LoadedTruth(GEOM, KAPPA, load, 0.01, 3), TL.LoadedTruth(GEOM, KAPPA, load, 0.0, 3)
    online = TC.OnlineCompensation(GEOM, KAPPA, "orientation", 0.01, fuse_s=fuse_s)
    dq, held, eo, euo = np.zeros(3), None, [], []
    for k, b in enumerate(B):
        q = TC.circular_q(b, GEOM, KAPPA)
        tc, tu = tc_.solve(q + dq), tu_.solve(q)
        if k >= 5:
            eo.append(np.linalg.norm(TL.rotvec_of(tc.rotation @ tu.unloaded_rotation.T)))
            euo.append(np.linalg.norm(TL.rotvec_of(tu.rotation @ tu.unloaded_rotation.T)))
        if held is None or not (k > hold[0] and k % hold[0] >= hold[0] - hold[1]):
            held = (q + dq, tc.tau_measured_n)
        dq = online.step(q, held[0], held[1], t_s=k / 100.0).delta_q_m.copy()
    rms = lambda v: math.sqrt(float(np.mean(np.square(v))))  # noqa: E731
    return rms(euo), rms(eo)


def test_fused_force_keeps_compensating_while_the_forces_are_stale():
    """The force fused over the turning planes (cbr.statics.estimation.PlaneForceFusion) carries the part the stale
    estimate cannot see into the commanded plane: under 200 ms stalls it compensates >= 2x better than the
    stale in-plane estimate alone (measured here: 45x against 19x; over 150 steps on a circle, 58x against
    11x)."""
    u0, plain = _stalled_trial(None)
    u1, fused = _stalled_trial(TC.FUSE_S)
    assert u0 == pytest.approx(u1)
    assert u1 / fused >= 5.0 and plain >= 2.0 * fused, (u1 / fused, u0 / plain)


def test_repeated_measurements_reuse_the_estimate():
    """A plant whose truth stalls repeats its last forces and applied q: the step then skips the estimate (the
    same inputs give the same estimate) and restores the new command with it; new measurements estimate again."""
    truth = TL.LoadedTruth(GEOM, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.01, seed=4)
    online = TC.OnlineCompensation(GEOM, KAPPA, "orientation", 0.01)
    q0 = TC.circular_q(_b(30, 15), GEOM, KAPPA)
    s = truth.solve(q0)
    first = online.step(q0, q0, s.tau_measured_n, t_s=0.0)
    q1 = TC.circular_q(_b(30, 16), GEOM, KAPPA)
    again = online.step(q1, q0, s.tau_measured_n, t_s=0.01)
    assert online.estimates == 1 and again.estimate is first.estimate
    # the correction of a compensator that estimated again from these measurements at q1: equal to what the
    # lengths' common mode taken near another command changes (nanometres of a 15 um correction)
    ref = TC.OnlineCompensation(GEOM, KAPPA, "orientation", 0.01)
    ref.step(q0, q0, s.tau_measured_n, t_s=0.0)
    ref._measured_key = None
    np.testing.assert_allclose(again.delta_q_m, ref.step(q1, q0, s.tau_measured_n, t_s=0.01).delta_q_m, atol=1e-8)
    s2 = truth.solve(q1)
    online.step(q1, q1, s2.tau_measured_n, t_s=0.02)
    assert online.estimates == 2
