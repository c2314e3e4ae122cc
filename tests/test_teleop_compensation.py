"""Online wrench estimation and compensation in real sessions: master, slave, plant as processes
over zenoh on loopback; the plant carries a 0.5 N tip force (its loaded truth in a process of its own), the
slave estimates it from the plant's actuation forces and restores the tip orientation online.

The >= 5x acceptance is the offline trial's (tests/test_compensation.py: the same estimator and restoration
stepped in lock-step with the truth); in a live session on this 2-core machine the correction is applied
20-40 ms late (one step costs 4-5 ms on a quiet core, 20 ms while master, plant and truth share it), so here
the test asks that compensation runs cleanly and never makes the error worse, and that it has no effect
without a load (docs/benchmarks.md: figures and why)."""

import json
import math
import subprocess
import sys

ROBOT = "xu-simaan-7.5mm"
#: Live, the compensated load error must be below this fraction of the plain one: at least 2x better, where
#: 15-17x was measured (docs/benchmarks.md, bench/bench_compensation_live.py), with margin for a busy CI machine.
SESSION_RATIO = 0.5
#: Without a load, compensation may not move the tip by more than this (rad): far below the tracker's 0.2 deg.
NULL_EFFECT_RAD = math.radians(0.02)


def _session(tmp_path, name, *extra):
    path = tmp_path / f"{name}.json"
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", "8", "--robot", ROBOT,
                        "--summary-json", str(path), *extra], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(path.read_text()), r.stdout


def test_loaded_session_compensation_runs_and_never_worsens_the_load_error(tmp_path):
    plain, out = _session(tmp_path, "plain", "--tip-force-n", "0.5,0,0")
    comp, out_c = _session(tmp_path, "comp", "--tip-force-n", "0.5,0,0", "--compensate", "orientation")
    assert "load error RMS" in out and "compensator steps" in out_c
    e0, e1 = plain["tip_load"]["error_rms"], comp["tip_load"]["error_rms"]
    assert e0["samples"] > 300 and e1["samples"] > 300  # the plant's load messages at ~100 Hz while following
    assert e0["angle_rad"] > math.radians(0.05)  # the load visibly deflects the uncompensated robot
    c = comp["tip_load"]["compensation"]
    # a typed failure of a step is held and counted (the last correction stays): rare, not never
    assert c["steps"] > 20 and c["errors"] <= max(2, 0.02 * c["steps"]) and c["refused"] <= 0.02 * c["steps"], c
    assert all(math.isfinite(v) for v in c["correction_m"])
    assert e1["angle_rad"] < SESSION_RATIO * e0["angle_rad"], (e0, e1)
    assert comp["messages"]["invalid"] == 0 and all(v == 0 for v in comp["exit_codes"].values())


def test_without_a_load_compensation_changes_nothing_measurable(tmp_path):
    s, _ = _session(tmp_path, "null", "--tip-force-n", "0,0,0", "--compensate", "orientation")
    e = s["tip_load"]["error_rms"]
    assert e["samples"] > 300 and s["tip_load"]["compensation"]["steps"] > 20
    assert e["angle_rad"] < NULL_EFFECT_RAD and e["position_m"] < 20e-6, e
