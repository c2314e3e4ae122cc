"""Calibration fitting (cbr.model.calibration), reading recordings (teleop.recording.samples) and `cbr calibrate`.

Recordings here are real MCAP files written with the mcap library and the teleop message encoders
(what the logger writes: one channel per key, payloads as published), from a seeded synthetic plant
obeying Eq. (38) exactly; the end-to-end test with real sessions is tests/test_calibrate_e2e.py.
"""

import json
import math
import os
import shutil
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

import cbr
import teleop.messages as msg
from cbr.cli.calibrate import rewrite_calibration
from cbr.model.calibration import CalibrationDataError, fit_calibration
from cbr.model.circular import THETA_0, circular_tip_pose
from teleop.errors import ConfigError
from teleop.geometry import matmul3, matrix_from_rotvec, quat_from_matrix
from teleop.recording.samples import read_calibration_samples

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "cbr" / "robots" / "xu_simaan_7p5mm.toml"
TWO = ROOT / "cbr" / "robots" / "two_segment_4p2mm.toml"
CBR = shutil.which("cbr") or os.path.join(os.path.dirname(sys.executable), "cbr")
KAPPA, TLC_DEG = 1.169, 15.21


def synthetic(n=600, kappa=KAPPA, offset_rad=0.0, sigma_rad=math.radians(0.2), seed=0, max_bend_deg=40.0):
    """Desired (Eq. 36) and measured bends of a plant obeying theta_des = kappa theta - o, noisy measurement."""
    rng = np.random.default_rng(seed)
    true = math.radians(max_bend_deg) * 0.5 * (1.0 - np.cos(np.linspace(0.0, 6.0 * math.pi, n)))
    desired = kappa * true - offset_rad
    keep = desired > 0.0
    measured = true + sigma_rad * rng.normal(size=n)
    return desired[keep], np.abs(measured[keep])


# ------------------------------------------------------------------ the fit


def test_constrained_fit_recovers_kappa_with_a_covering_interval():
    d, m = synthetic()
    f = fit_calibration(d, m)
    assert f.kappa == pytest.approx(KAPPA, rel=2e-3)
    assert math.degrees(f.theta_lc_rad) == pytest.approx(TLC_DEG, abs=0.2)
    assert f.kappa_ci[0] < KAPPA < f.kappa_ci[1]
    assert f.kappa_ci[1] - f.kappa_ci[0] < 0.01
    assert f.theta_lc_rad == pytest.approx((f.kappa - 1.0) * THETA_0)  # the constraint o = 0
    assert f.residual_rms_rad == pytest.approx(math.radians(0.2), rel=0.15)
    assert f.n_used + f.n_rejected == d.size and f.rejected["near_straight"] > 0
    assert f.free is not None and f.offset_warning is None
    assert f.free.offset_ci_rad[0] < 0.0 < f.free.offset_ci_rad[1]
    cal = f.calibration()
    assert isinstance(cal, cbr.Calibration) and cal.kappa == f.kappa


def test_interval_coverage_over_seeds():
    """The 95 % interval of kappa covers the truth in most of 40 seeded trials (not 5 of them)."""
    hits = 0
    for seed in range(40):
        d, m = synthetic(n=300, seed=seed)
        lo, hi = fit_calibration(d, m).kappa_ci
        hits += lo < KAPPA < hi
    assert hits >= 33, hits


def test_residual_on_the_measured_side_is_unbiased():
    """Large measurement noise: the fit (residual on the noisy side) stays unbiased; a regression of the
    desired on the measured bends would be biased toward kappa = 1 (errors in variables)."""
    d, m = synthetic(n=4000, sigma_rad=math.radians(4.0), seed=3, max_bend_deg=20.0)
    f = fit_calibration(d, m, min_bend_rad=0.0)
    naive = float(m @ d) / float(m @ m)  # d = kappa m, least squares on the desired side
    assert abs(f.kappa - KAPPA) < 0.01
    assert abs(naive - KAPPA) > 3 * abs(f.kappa - KAPPA)


def test_free_fit_finds_an_offset_and_warns():
    d, m = synthetic(offset_rad=math.radians(2.0), sigma_rad=math.radians(0.05))
    f = fit_calibration(d, m)
    assert math.degrees(f.free.offset_rad) == pytest.approx(2.0, abs=0.1)
    assert math.degrees(f.free.theta_lc_rad) == pytest.approx(TLC_DEG - 2.0, abs=0.1)
    assert f.offset_warning is not None and "o =" in f.offset_warning
    # the written values stay the constrained ones (Calibration accepts them)
    assert f.calibration().straight_offset_rad == pytest.approx(0.0, abs=1e-12)


def test_direction_weights_remove_the_bias_of_a_dwell():
    """A three-fold anisotropic error (+-1.5 %) and a recording that dwells at one direction: weighting
    the direction sectors equally recovers kappa, time weighting takes that direction's error."""
    rng = np.random.default_rng(7)
    n = 3000
    delta = np.concatenate([np.linspace(0.0, 4.0 * math.pi, n), np.zeros(n)])  # two turns, then a hold at 0
    true = np.full(2 * n, math.radians(25.0))
    measured = true * (1.0 + 0.015 * np.cos(3.0 * delta)) + math.radians(0.2) * rng.normal(size=2 * n)
    desired = KAPPA * true
    plain = fit_calibration(desired, measured)
    weighted = fit_calibration(desired, measured, direction_rad=delta)
    assert abs(plain.kappa - KAPPA) > 0.005  # ~ half the samples 1.5 % over-bent
    assert abs(weighted.kappa - KAPPA) < 0.001
    assert weighted.direction_sectors == (36, 36) and plain.direction_sectors == (0, 0)
    assert weighted.n_effective < plain.n_effective  # the dwell's samples count as few
    with pytest.raises(cbr.ParameterError):
        fit_calibration(desired, measured, direction_rad=delta[:-1])


def test_robust_loss_resists_outliers():
    d, m = synthetic(n=800, seed=5)
    rng = np.random.default_rng(1)
    bad = rng.choice(d.size, 60, replace=False)
    m = m.copy()
    m[bad] += math.radians(8.0)  # one-sided gross errors (a tracker glitch)
    ols = fit_calibration(d, m)
    for loss in ("huber", "soft_l1"):
        rob = fit_calibration(d, m, robust=loss)
        assert abs(rob.kappa - KAPPA) < 0.25 * abs(ols.kappa - KAPPA), (loss, rob.kappa, ols.kappa)
        assert rob.n_downweighted >= 50 and rob.robust == loss


def test_nan_rows_rejected_and_counted():
    d, m = synthetic(n=200)
    d, m = d.copy(), m.copy()
    d[[3, 7]] = np.nan
    m[[11]] = np.inf
    m[[20]] = -0.1
    f = fit_calibration(d, m)
    assert f.rejected["non_finite"] == 3 and f.rejected["out_of_range"] == 1
    assert np.isfinite(f.kappa)


def test_bad_input_is_refused_with_the_numbers():
    d, m = synthetic(n=200)
    with pytest.raises(CalibrationDataError) as e:
        fit_calibration(d[:5], m[:5], min_bend_rad=0.0)
    assert e.value.reason == "too_few" and e.value.n_used == 5
    with pytest.raises(CalibrationDataError) as e:  # all near straight: rejected, then too few
        fit_calibration(np.full(50, 0.01), np.full(50, 0.009))
    assert e.value.reason == "too_few" and e.value.rejected["near_straight"] == 50
    with pytest.raises(CalibrationDataError) as e:  # no variation in angle
        fit_calibration(np.full(50, 0.03), np.full(50, 0.025), min_bend_rad=0.0)
    assert e.value.reason == "degenerate"
    with pytest.raises(cbr.ParameterError):
        fit_calibration(d, m[:-1])
    with pytest.raises(cbr.ParameterError):
        fit_calibration(d, m, robust="cauchy")
    # constant bend away from straight: kappa is determined, the intercept of the free fit is not
    f = fit_calibration(np.full(50, 0.5 * KAPPA), 0.5 + 1e-3 * np.random.default_rng(0).normal(size=50))
    assert f.kappa == pytest.approx(KAPPA, rel=1e-3) and f.free is None and "spread" in f.free_skipped


def test_out_of_bounds_fit_is_not_a_calibration():
    d, m = synthetic(kappa=2.5)
    f = fit_calibration(d, m)
    assert f.kappa == pytest.approx(2.5, rel=1e-2)
    with pytest.raises(CalibrationDataError) as e:
        f.calibration()
    assert e.value.reason == "bounds"


# ------------------------------------------------------------------ recordings


def _write_recording(path, duration_s=10.0, kappa=KAPPA, seed=0, robot=ROBOT, tracker=True, nan_trackers=0,
                     bend_amp_deg=30.0):
    """A recording of a synthetic session: q_cmd (1 kHz), plant/state (1 kHz, the plant obeys Eq. 38 with
    ``kappa`` and o = 0), plant/tracker (60 Hz, seeded noise), the logger's metadata."""
    desc = cbr.load_description(robot)
    K = len(desc.segments)
    from dataclasses import replace
    # the commands of an uncalibrated controller (Eq. 36, kappa = 1, pass-through included)
    uncalibrated = tuple(replace(s, calibration=cbr.Calibration()) for s in desc.segments)
    circ = replace(desc, segments=uncalibrated).build("circular")
    prefix = "cbr/" + desc.name
    rng = np.random.default_rng(seed)
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
        w.start(profile="", library="test")
        w.add_metadata("robot", {"name": desc.name, "file": str(robot), "description_toml": Path(robot).read_text()})
        sch = w.register_schema("cbr.teleop.binary", "", b"")
        ch = {t: w.register_channel(f"{prefix}/{t}", "cbr-binary-v1", sch)
              for t in ("slave/q_cmd", "plant/state") + (("plant/tracker",) if tracker else ())}
        t0 = 10**12
        n_trk = 0
        for i in range(int(duration_s * 1000)):
            t = i * 1e-3
            amp = math.radians(bend_amp_deg) * 0.5 * (1.0 - math.cos(2 * math.pi * t / 3.0))
            ph = 2 * math.pi * t / 4.0
            b_true = [(amp / K * math.cos(ph), amp / K * math.sin(ph))] * K
            b_cmd = [(kappa * u, kappa * v) for u, v in b_true]  # Eq. (36) bend of the command
            q = circ.q_m(b_cmd).ravel()
            # the plant's own actuation carries the pass-through of its *true* proximal bends
            for k in range(1, K):
                xy = np.asarray(circ.segments[k].secondary_xy_m)
                for j in range(k):
                    q[3 * k:3 * k + 3] += (kappa - 1.0) * (xy[:, 0] * b_true[j][0] - xy[:, 1] * b_true[j][1])
            ts = t0 + i * 1_000_000
            w.add_message(ch["slave/q_cmd"], log_time=ts, publish_time=ts, sequence=i,
                          data=msg.encode_command(i, ts, 0, 0, 2, 0, (0, 0, 0), (1, 0, 0, 0), q))
            T = np.eye(4)
            for u, v in b_true:
                T = T @ circular_tip_pose(u, v, desc.segments[0].geometry.length_m)
            R = tuple(tuple(r) for r in T[:3, :3])
            quat = quat_from_matrix(R)
            bflat = [x for uv in b_true for x in uv]
            w.add_message(ch["plant/state"], log_time=ts + 20_000, publish_time=ts + 20_000, sequence=i,
                          data=msg.encode_state(i, ts + 20_000, i, q, bflat, T[:3, 3], quat))
            if tracker and i % 17 == 0:
                nz = rng.normal(size=6)
                Rm = matmul3(matrix_from_rotvec(tuple(math.radians(0.2) * nz[3:])), R)
                data = msg.encode_tracker(n_trk, ts + 30_000, ts, T[:3, 3] + 1e-4 * nz[:3], quat_from_matrix(Rm))
                if n_trk < nan_trackers:  # a NaN in the position: the decoder rejects it
                    data = data[:msg.HEADER.size + 8] + struct.pack("<d", math.nan) + data[msg.HEADER.size + 16:]
                w.add_message(ch["plant/tracker"], log_time=ts + 30_000, publish_time=ts + 30_000,
                              sequence=n_trk, data=data)
                n_trk += 1
        w.finish()
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return _write_recording(tmp_path_factory.mktemp("rec") / "trial.mcap", nan_trackers=7)


def test_recording_read_back_and_fitted(recording):
    seen = []
    rec, desc = read_calibration_samples([recording], progress=lambda p, f: seen.append(f))
    assert rec.source == "tracker" and rec.n_segments == 1 and desc.name == "xu-simaan-7.5mm"
    assert rec.skipped == {"invalid_tracker_non_finite": 7}
    assert seen and seen[-1] == 1.0
    s = rec.segments[0]
    assert s.desired_rad.size == rec.tracker_messages - 7
    f = fit_calibration(s.desired_rad, s.measured_rad)
    assert f.kappa == pytest.approx(KAPPA, rel=2e-3)
    assert math.degrees(f.theta_lc_rad) == pytest.approx(TLC_DEG, abs=0.2)


def test_recording_errors(tmp_path):
    no_trk = _write_recording(tmp_path / "notracker.mcap", duration_s=1.0, tracker=False)
    with pytest.raises(ConfigError, match="no tracker data"):
        read_calibration_samples([no_trk])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    with pytest.raises(ConfigError):
        read_calibration_samples([bad])
    two = _write_recording(tmp_path / "two.mcap", duration_s=3.0, robot=TWO)
    with pytest.raises(ConfigError, match="tracker measures only the tip"):
        read_calibration_samples([two], source="tracker")
    rec, _ = read_calibration_samples([two])  # auto: the plant's true bends, flagged
    assert rec.source == "plant_state" and rec.n_segments == 2
    for k in range(2):
        f = fit_calibration(rec.segments[k].desired_rad, rec.segments[k].measured_rad)
        assert f.kappa == pytest.approx(KAPPA, rel=1e-6)  # noise-free truth, pass-through removed


def test_truncated_recording_is_read_as_far_as_it_goes(recording, tmp_path):
    data = Path(recording).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec, _ = read_calibration_samples([cut])
    full, _ = read_calibration_samples([recording])
    n_full = full.segments[0].desired_rad.size
    assert 0.3 * n_full < rec.segments[0].desired_rad.size < n_full


# ------------------------------------------------------------------ the command


def run(*args):
    return subprocess.run([CBR, "calibrate", *map(str, args)], capture_output=True, text=True, timeout=120)


def test_cli_json_write_and_plot(recording, tmp_path):
    out, png = tmp_path / "fitted.toml", tmp_path / "fig.png"
    r = run(recording, "--json", "--robot", ROBOT, "--write", out, "--plot", png)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    for key in ("kappa", "kappa_ci", "theta_lc_deg", "theta_lc_ci_deg", "residual_rms_deg", "samples_used",
                "samples_rejected"):
        assert key in rep
    assert rep["kappa"] == pytest.approx(KAPPA, rel=2e-3)
    assert rep["kappa_ci"][0] < rep["kappa"] < rep["kappa_ci"][1]
    assert rep["skipped"] == {"invalid_tracker_non_finite": 7}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    d = cbr.load_description(out)
    s = d.segments[0]
    assert s.calibration.kappa == pytest.approx(rep["kappa"], abs=1e-6)
    assert math.degrees(s.calibration.theta_lc_rad) == pytest.approx(rep["theta_lc_deg"], abs=1e-4)
    assert s.plant_calibration.kappa == KAPPA  # the simulated plant's truth is kept
    assert d.base_urdf is not None and Path(d.base_urdf).is_file()  # the URDF path follows the new file
    text = out.read_text()
    assert text.startswith("# The paper's 7.5 mm") and "fitted by cbr calibrate" in text
    # a second write to the same file is refused; --in-place rewrites it
    r = run(recording, "--write", out)
    assert r.returncode == 2 and "--in-place" in r.stderr
    r = run(recording, "--write", out, "--in-place", "--robust")
    assert r.returncode == 0, r.stderr
    assert "robust huber" in r.stdout


def test_several_recordings_are_pooled(recording, tmp_path):
    other = _write_recording(tmp_path / "other.mcap", duration_s=6.0, seed=4)
    one = json.loads(run(recording, "--json").stdout)
    both = json.loads(run(recording, other, "--json").stdout)
    assert both["samples_used"] > one["samples_used"] + 200
    assert both["recordings"] == [str(recording), str(other)]
    assert both["kappa"] == pytest.approx(KAPPA, rel=2e-3)
    two = _write_recording(tmp_path / "two.mcap", duration_s=2.0, robot=TWO)
    r = run(recording, two)  # two robots: one line, exit 2
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_cli_text_report(recording):
    r = run(recording)
    assert r.returncode == 0, r.stderr
    assert "kappa        =" in r.stdout and "theta_Lc     =" in r.stdout and "free Eq. 38" in r.stdout
    assert "rejected" in r.stdout and "\r" not in r.stderr  # no progress bar without a terminal


@pytest.mark.parametrize("case", ["missing", "segment", "notracker", "degenerate", "bounds", "not_mcap"])
def test_cli_bad_input_one_line_exit_2(case, tmp_path, recording):
    out = tmp_path / "never.toml"
    if case == "missing":
        args = [tmp_path / "nope.mcap"]
    elif case == "segment":
        args = [recording, "--segment", "3"]
    elif case == "notracker":
        args = [_write_recording(tmp_path / "nt.mcap", duration_s=1.0, tracker=False)]
    elif case == "degenerate":
        args = [_write_recording(tmp_path / "flat.mcap", duration_s=2.0, bend_amp_deg=0.5)]
    elif case == "bounds":
        args = [_write_recording(tmp_path / "k.mcap", duration_s=4.0, kappa=2.6), "--write", out]
    else:
        args = [ROBOT]
    r = run(*args)
    assert r.returncode == 2, (case, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cbr calibrate: error: "), r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_rewrite_keeps_layout_and_adds_the_plant_table():
    text = TWO.read_text()
    new = rewrite_calibration(text, {1: (1.2, 18.0)}, {0: (1.0, 0.0), 1: (1.0, 0.0)}, "note")
    d = cbr.description.parse_robot(tomllib.loads(new), str(TWO))
    old = cbr.load_description(TWO)
    assert d.segments[1].calibration.kappa == 1.2
    assert d.segments[0].calibration == old.segments[0].calibration
    assert d.segments[1].plant_calibration == cbr.Calibration(1.0, 0.0)
    def comments(t):
        return [ln for ln in t.splitlines() if ln.startswith("#")]

    assert comments(text) == comments(new)


def test_rewrite_keeps_inline_comments_and_completes_the_tables():
    """Comments inside tables and after values stay; a segment without a calibration table gets one, a plant
    table without kappa gets it (and its theta_lc_deg once)."""
    text = ('# top\nname = "x"\n[base]\nurdf = "a.urdf"   # the stage\n[[segments]]\nname = "p"\n'
            '[segments.calibration]  # measured\n# factory values\nkappa = 1.0  # old\ntheta_lc_deg = 0.0\n'
            '[segments.limits]\nmax_bending_deg = 90.0\n[[segments]]\nname = "d"\n[segments.plant]\n'
            'theta_lc_deg = 3.0\n')
    new = rewrite_calibration(text, {0: (1.1, 9.0), 1: (1.2, 18.0)}, {0: (1.0, 0.0), 1: (1.05, 3.0)}, "fitted",
                              "b/c.urdf")
    for kept in ("# top", "# the stage", "[segments.calibration]  # measured", "# factory values"):
        assert kept in new, kept
    assert 'urdf = "b/c.urdf"   # the stage' in new and "kappa = 1.100000  # fitted" in new
    d = tomllib.loads(new)
    assert d["segments"][0]["plant"] == {"kappa": 1.0, "theta_lc_deg": 0.0}
    assert d["segments"][1]["calibration"] == {"kappa": 1.2, "theta_lc_deg": 18.0}
    assert d["segments"][1]["plant"] == {"kappa": 1.05, "theta_lc_deg": 3.0}


def test_sweep_preset_spans_the_bend_range_in_every_direction():
    """teleop master --master sweep: the circle's directions with the bend swept 0 .. amplitude."""
    from teleop.nodes.master import CIRCLE_AMPLITUDE_RAD, ScriptedDevice

    dev = ScriptedDevice(cbr.load_description(ROBOT).build("circular"), "sweep")
    b = np.array([dev.bending(t) for t in np.linspace(1.0, 13.0, 2400)])
    th, de = np.hypot(b[:, 0], b[:, 1]), np.arctan2(b[:, 1], b[:, 0])
    assert th.min() < math.radians(0.5) and th.max() > 0.99 * CIRCLE_AMPLITUDE_RAD
    # both small and large bends in each of six direction sectors
    for k in range(6):
        sel = (de >= -math.pi + k * math.pi / 3) & (de < -math.pi + (k + 1) * math.pi / 3)
        assert th[sel].min() < 0.4 * CIRCLE_AMPLITUDE_RAD < 0.8 * CIRCLE_AMPLITUDE_RAD < th[sel].max()
    circle = np.array([ScriptedDevice(dev.robot, "circle").bending(t) for t in np.linspace(1.0, 13.0, 200)])
    assert np.ptp(np.hypot(circle[:, 0], circle[:, 1])) < 1e-9  # the circle holds one bend after its ramp


def test_plant_truth_is_the_description_calibration_relative_to_the_circular_model():
    """teleop.nodes.plant_model: under Eq. (36) actuation the plant's bend, averaged over delta, is theta / kappa at
    every bend (the exact model contributes only its anisotropy, zero-mean over delta)."""
    from teleop.nodes.plant_model import PlantOptions, TruePlant

    desc = cbr.load_description(ROBOT)
    plant = TruePlant(desc, PlantOptions(), log=open(os.devnull, "w"))
    assert plant.inverses[0] is not None  # the exact model is in use
    xy = np.asarray(desc.build("circular").segments[0].secondary_xy_m)
    J36 = np.stack([-xy[:, 0], xy[:, 1]], axis=1)
    deltas = np.arange(72) * (2 * math.pi / 72)
    spread = []
    for deg in (5.0, 15.0, 25.0, 40.0):
        th = math.radians(deg)
        bends = [math.hypot(*plant.bending((J36 @ (th * np.array([math.cos(d), math.sin(d)]))).tolist()))
                 for d in deltas]
        assert np.mean(bends) == pytest.approx(th / KAPPA, rel=2e-4), deg
        spread.append(np.ptp(bends) / np.mean(bends))
    assert 0.01 < spread[2] < 0.05  # the exact model's three-fold anisotropy at 25 deg stays
    circ = TruePlant(desc, PlantOptions(model="circular"), log=open(os.devnull, "w"))
    q = (J36 @ np.array([0.3, 0.1])).tolist()
    assert circ.bending(q) == pytest.approx([0.3 / KAPPA, 0.1 / KAPPA], rel=1e-12)  # Eq. (39) exactly
