"""Master, slave and plant as separate processes over real zenoh on loopback (multicast scouting off,
explicit tcp/127.0.0.1:<free port> endpoints): faults, malformed payloads, SIGINT, a whole session."""

import json
import math
import os
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from nodes import PERIOD_MS, PREFIX, ROBOT, SCHED_SLACK_MS, WATCHDOG_MS, Collector, Mesh
from nodes import stop_node as _stop

import teleop.messages as msg
from teleop.nodes.slave_controller import State
from teleop.transport import TOPIC_MASTER, Node, loopback_endpoint, make_config, open_session


@pytest.fixture
def mesh_nodes():
    mesh = Mesh(["test", "plant", "slave", "master", "master2", "master3"])
    node = Node(open_session(make_config([loopback_endpoint(mesh.ports["test"])],
                                         [loopback_endpoint(p) for n, p in mesh.ports.items() if n != "test"])),
                PREFIX, "test")
    col = Collector(node)
    procs = {"plant": mesh.start("plant", "plant"), "slave": mesh.start("slave", "slave")}
    yield mesh, node, col, procs
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.communicate()
    node.close()


def test_faults_malformed_payloads_and_sigint(mesh_nodes):
    mesh, node, col, procs = mesh_nodes
    procs["master"] = mesh.start("master", "master", "--master", "circle")
    assert col.wait_state(State.FOLLOWING, 30.0), "the slave never followed the master"
    time.sleep(0.5)

    # --- malformed payloads on the master topic, interleaved with the real stream
    good = msg.encode_master(0, time.monotonic_ns(), 0, (0.0, 0.0, 0.0), (1, 0, 0, 0), True, False)
    rng = np.random.default_rng(0)
    off = msg.HEADER.size + 8
    bad = [good[:-3], good + b"\0", b"\x07" + good[1:],
           good[:off] + struct.pack("<d", math.nan) + good[off + 8:],
           good[:off] + struct.pack("<d", math.inf) + good[off + 8:],
           good[:off] + struct.pack("<d", 1e308) + good[off + 8:],
           good[:off + 24] + struct.pack("<4d", 0.5, 0.5, 0.5, 0.0) + good[off + 56:],
           good[:off + 24] + struct.pack("<4d", 0, 0, 0, 0) + good[off + 56:]]
    bad += [rng.bytes(int(n)) for n in rng.integers(0, 120, 40)]
    with col.lock:
        n_before = len(col.cmds)
    for _ in range(5):
        for p in bad:
            node.publish(TOPIC_MASTER, p)
        time.sleep(0.02)
    time.sleep(0.3)
    with col.lock:
        after = col.cmds[n_before:]
    assert after and all(all(math.isfinite(v) and abs(v) < 6e-3 + 1e-9 for v in c[3]) for c in after)
    assert all(c[2] == State.FOLLOWING for c in after)  # the real stream kept the slave following
    qs = np.array([c[3] for c in after])
    assert np.max(np.abs(np.diff(qs, axis=0))) < 2e-4  # no jump: at most the rate limit's step (m)
    time.sleep(0.2)
    inv = col.status.body["invalid"]["master"]
    for reason in ("size", "version", "non_finite", "range", "quaternion"):
        assert inv[reason] > 0, (reason, inv)
    assert sum(inv.values()) >= 5 * len(bad) - 5  # (random bytes may miss by being too short for a header: size)

    # --- master killed: hold within 50 ms + one period of its last sample
    procs["master"].kill()
    procs["master"].communicate()
    assert col.wait_state(State.HOLD, 2.0)
    with col.lock:
        cmds = list(col.cmds)
    last_master = col.master_last_send
    first_hold = next(c for c in cmds if c[2] == State.HOLD and c[1] > last_master)
    hold_after_ms = (first_hold[1] - last_master) / 1e6
    assert hold_after_ms <= WATCHDOG_MS + PERIOD_MS + SCHED_SLACK_MS, hold_after_ms
    assert hold_after_ms >= WATCHDOG_MS - 1.0, hold_after_ms
    q_hold = first_hold[3]
    time.sleep(0.3)
    with col.lock:
        held = [c for c in col.cmds if c[1] >= first_hold[1]]
    assert all(c[3] == q_hold for c in held)

    # --- a misaligned master comes back: ALIGNING, no motion
    procs["master2"] = mesh.start("master", "master2", "--master", "circle", "--orientation-offset-deg", "40")
    assert col.wait_state(State.ALIGNING, 20.0)
    time.sleep(1.0)
    with col.lock:
        since = [c for c in col.cmds if c[1] >= first_hold[1]]
    assert all(c[2] in (State.HOLD, State.ALIGNING) for c in since)
    assert all(c[3] == q_hold for c in since)
    procs["master2"].kill()
    procs["master2"].communicate()
    assert col.status.body["counters"]["watchdog_trips"] >= 1

    # --- SIGINT: every node exits within 2 s, status 0
    procs["master3"] = mesh.start("master", "master3", "--master", "circle")
    time.sleep(1.0)
    for name in ("master3", "slave", "plant"):
        dt, rc, out, err = _stop(procs[name])
        assert rc == 0 and dt < 2.0, (name, dt, rc, err[-500:])
        assert out.strip().splitlines()[-1].startswith("TELEOP_RESULT ")


def _session(tmp_path, *extra):
    path = tmp_path / f"summary{len(extra)}.json"
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", "5", "--robot", ROBOT,
                        "--summary-json", str(path), *extra], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(path.read_text()), r.stdout


def _predicted_static_error_m(uncalibrated: bool) -> float:
    """RMS tip error of the circle when the controller's q is applied statically to the true (exact) plant."""
    import cbr
    from teleop.nodes.master import ScriptedDevice
    from teleop.nodes.plant_model import PlantOptions, TruePlant
    from teleop.nodes.slave_controller import build_controller_robot
    desc, whole = build_controller_robot(ROBOT, uncalibrated)
    ctl_robot = whole.continuum
    plant = TruePlant(cbr.load_description(ROBOT), PlantOptions(), log=open(os.devnull, "w"))
    dev = ScriptedDevice(ctl_robot, "circle")
    errs = []
    for t in np.linspace(1.0, 5.0, 200):
        b = dev.bending(t)
        q = ctl_robot.q_m([b]).ravel()
        bt = plant.bending(q)
        p_t, _, _ = ctl_robot.tip_pose_and_jacobian_fast([b])
        p, _, _ = plant.circ.tip_pose_and_jacobian_fast([(bt[0], bt[1])])
        errs.append(math.dist(p, p_t))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_session_tracking_calibrated_vs_uncalibrated(tmp_path):
    s, out = _session(tmp_path, "--record", str(tmp_path / "rec.mcap"))
    assert "tracking RMS" in out
    # The loop's timing figures are the benchmark's (bench/bench_teleop.py); here only that it runs at
    # about 1 kHz: on a shared 2-core machine ticks later than 5 periods re-base the schedule (counted).
    # (a sanity bound: with five processes on two busy cores the loop re-bases late ticks)
    assert 500.0 <= s["loop_rate_hz"] <= 1010.0, s["loop_rate_hz"]
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert all(t < 2.0 for t in s["stop_s"].values()), s["stop_s"]
    assert s["messages"]["invalid"] == 0
    assert s["slave"]["states"][-1] == "following" and s["slave"]["counters"]["watchdog_trips"] == 0
    # Bound: the static model error (the calibrated circular model vs the exact plant, computed here
    # from the same tables) plus the lag of a ~10 mm/s tip behind its target (~3 ms: transport, one
    # tick, the plant's tick) and the ramp-in (the first second, smaller errors): x1.3 + 0.1 mm.
    e_cal = _predicted_static_error_m(False)
    e_unc = _predicted_static_error_m(True)
    assert 0.05e-3 < e_cal < e_unc
    assert s["tracking_rms"]["position_m"] <= 1.3 * e_cal + 0.1e-3, (s["tracking_rms"], e_cal)
    assert s["tracking_rms_tracker"]["samples"] > 100
    for key in ("loop_rate_hz", "period_error_us", "latency_us", "tracking_rms", "messages"):
        assert key in s
    assert set(s["messages"]) >= {"published", "invalid", "dropped"}
    rec = s["record"]["messages"]
    pub = s["messages"]["published_by_node"]
    # every topic recorded; the master's stream as published (rates vary on a loaded machine)
    assert rec.get("slave/q_cmd", 0) > 2000 and rec.get("plant/state", 0) > 2000
    assert rec.get("master/pose", 0) >= 0.95 * pub["master"] > 500, (rec, pub)
    # uncalibrated, driven by the recorded master stream of the first session (what-if replay of the
    # same operator input): visibly under-bends (larger error, close to its own static prediction)
    u, _ = _session(tmp_path, "--uncalibrated", "--master", str(tmp_path / "rec.mcap"))
    assert u["slave"]["states"][-1] == "following"
    assert u["tracking_rms"]["position_m"] > 2.0 * s["tracking_rms"]["position_m"]
    assert u["tracking_rms"]["position_m"] <= 1.3 * e_unc + 0.1e-3
