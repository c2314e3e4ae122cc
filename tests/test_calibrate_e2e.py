"""End to end: an uncalibrated session recorded, `cbr calibrate` on it, a session with the fitted file.

Real processes (master, slave, plant, logger) over real zenoh on loopback, a real MCAP recording
written and read back; the plant's truth is the description's kappa = 1.169, theta_Lc = 15.21 deg
with its tracker noise on (seed 0).  Acceptance: kappa within 1 %, theta_Lc within 0.3 deg,
and the calibrated session's RMS tip bending-angle error at least 10x smaller.

Which error: the bend the plant really reaches against the bend the controller's model assigns to
the actuation (its calibrated circular model's inverse of the q applied, recomputed here from the
recording), over every plant state while following.  That is what a calibration corrects, and only
that: the actuators' lag behind the commands (a plant process stalled on a loaded machine lags by
tens of ms) is left out by taking the q applied rather than the q commanded.  The session summary's
``tracking_rms`` compares the tip with the operator's target instead, so it also holds the
controller's lag behind a moving target; with the slave's orientation weight (which keeps its orientation
from drifting ~1 deg into the base-roll / bend direction) the summary's ``bending_angle_rad``
improves by 14x too (3.46 -> 0.24 deg): it is checked for the same 10x as well (the factors are
printed and in docs/benchmarks.md).
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import cbr
import teleop.messages as msg

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "xu-simaan-7.5mm"
SECONDS = "10"


def _session(tmp_path, name, *extra):
    summary = tmp_path / f"{name}.json"
    rec = tmp_path / f"{name}.mcap"
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", SECONDS, "--record", str(rec),
                        "--summary-json", str(summary), *extra], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(summary.read_text()), rec


def _bend_error_vs_model(path: Path, kappa_controller: float) -> tuple[float, int]:
    """RMS (rad) of |b_true| - |b_model| over the plant states of a recording while following;
    |b_model| = |pinv(J_q36) q_applied| / kappa_controller (one segment, o = 0)."""
    desc = cbr.load_description(ROBOT)
    xy = np.asarray(desc.build("circular").segments[0].secondary_xy_m)
    P = np.linalg.pinv(np.stack([-xy[:, 0], xy[:, 1]], axis=1))
    following, states = set(), []
    with path.open("rb") as fh:
        for _, ch, m in make_reader(fh).iter_messages():
            if ch.topic.startswith("/"):
                continue  # derived (decoded) channels
            if ch.topic.endswith("/slave/q_cmd"):
                c = msg.decode_command(m.data)
                if c.state == 2:  # FOLLOWING
                    following.add(c.seq)
            elif ch.topic.endswith("/plant/state"):
                states.append(msg.decode_state(m.data))
    err = [math.hypot(*s.bending_rad[:2]) - float(np.hypot(*(P @ np.asarray(s.q_m)))) / kappa_controller
           for s in states if s.command_seq in following]
    return float(np.sqrt(np.mean(np.square(err)))), len(err)


def test_uncalibrated_session_calibrate_and_calibrated_session(tmp_path):
    a, rec_a = _session(tmp_path, "A", "--uncalibrated", "--robot", ROBOT)
    assert a["calibrated"] is False and "following" in a["slave"]["states"]

    fitted, png = tmp_path / "fitted.toml", tmp_path / "fit.png"
    r = subprocess.run([sys.executable, "-m", "cbr.cli", "calibrate", str(rec_a), "--json", "--write", str(fitted),
                        "--plot", str(png)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    print("\n" + json.dumps({k: rep[k] for k in ("kappa", "kappa_ci", "theta_lc_deg", "residual_rms_deg",
                                                  "samples_used", "samples_rejected")}))
    assert rep["source"] == "tracker" and rep["samples_used"] > 100
    assert abs(rep["kappa"] - 1.169) / 1.169 < 0.01, rep
    assert abs(rep["theta_lc_deg"] - 15.21) < 0.3, rep
    assert rep["kappa_ci"][0] < rep["kappa"] < rep["kappa_ci"][1]
    assert rep["residual_rms_deg"] < 0.5  # the tracker's 0.2 deg and the exact model's anisotropy
    assert png.is_file()
    d = cbr.load_description(fitted)
    assert d.segments[0].calibration.kappa == pytest.approx(rep["kappa"], abs=1e-6)
    assert d.segments[0].plant_calibration == cbr.load_description(ROBOT).segments[0].plant_calibration

    b, rec_b = _session(tmp_path, "B", "--robot", str(fitted))
    assert b["calibrated"] is True and "following" in b["slave"]["states"]

    e_a, n_a = _bend_error_vs_model(rec_a, 1.0)
    e_b, n_b = _bend_error_vs_model(rec_b, rep["kappa"])
    assert n_a > 1500 and n_b > 1500
    print(f"\nbend error vs the controller's model: uncalibrated {math.degrees(e_a):.3f} deg, "
          f"calibrated {math.degrees(e_b):.3f} deg, "
          f"ratio {e_a / e_b:.1f}; summary bending {math.degrees(a['tracking_rms']['bending_angle_rad']):.3f} -> "
          f"{math.degrees(b['tracking_rms']['bending_angle_rad']):.3f} deg, orientation "
          f"{math.degrees(a['tracking_rms']['angle_rad']):.3f} -> "
          f"{math.degrees(b['tracking_rms']['angle_rad']):.3f} deg, "
          f"tracker position {a['tracking_rms_tracker']['position_m'] * 1e3:.3f} -> "
          f"{b['tracking_rms_tracker']['position_m'] * 1e3:.3f} mm")
    assert e_a > math.radians(2.0)  # the uncalibrated controller under-bends by ~1/1.169
    assert e_a >= 10.0 * e_b, (e_a, e_b)
    # the summary's bend error against the operator's target improves too (the controller's lag and, on a
    # loaded machine, its holds stay in it; its orientation and position errors are printed, not checked:
    # they are mostly that lag once calibrated)
    ta, tb = a["tracking_rms"], b["tracking_rms"]
    assert ta["bending_angle_rad"] >= 10.0 * tb["bending_angle_rad"], (ta, tb)
