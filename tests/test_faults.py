"""Fault injection on real processes over zenoh on loopback: a frozen master, a killed plant, targets beyond
every limit, listening sockets, and bad command-line input."""

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from nodes import PERIOD_MS, PREFIX, ROBOT, SCHED_SLACK_MS, WATCHDOG_MS, Collector, Mesh, stop_node

import cbr
from cbr.kinematics.wholebody import WholeBodyRobot
from teleop.nodes.slave_controller import PLANT_WATCHDOG_S, Flags, State
from teleop.transport import Node, loopback_endpoint, make_config, open_session


@pytest.fixture
def mesh():
    m = Mesh(["test", "plant", "slave", "master"])
    node = Node(open_session(make_config([loopback_endpoint(m.ports["test"])],
                                         [loopback_endpoint(p) for n, p in m.ports.items() if n != "test"])),
                PREFIX, "test")
    col = Collector(node)
    procs = {}
    yield m, node, col, procs
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.communicate()
    node.close()


def _status_after(col, t_send_ns, timeout=2.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        st = col.status
        if st is not None and st.t_send_ns > t_send_ns:
            return st
        time.sleep(0.01)
    return None


def test_frozen_master_holds_and_resumes_only_through_realignment(mesh):
    m, node, col, procs = mesh
    procs["plant"] = m.start("plant", "plant")
    procs["slave"] = m.start("slave", "slave")
    procs["master"] = m.start("master", "master", "--master", "circle")
    assert col.wait_state(State.FOLLOWING, 30.0), "the slave never followed"
    time.sleep(1.0)
    procs["master"].send_signal(signal.SIGSTOP)
    t_stop = time.monotonic_ns()
    first_hold = col.wait_state_after(State.HOLD, t_stop - 200_000_000, 2.0)
    assert first_hold is not None
    last_master = col.master_last_send
    hold_after_ms = (first_hold[1] - last_master) / 1e6
    assert WATCHDOG_MS - 1.0 <= hold_after_ms <= WATCHDOG_MS + PERIOD_MS + SCHED_SLACK_MS, hold_after_ms
    assert first_hold[4] & Flags.WATCHDOG
    time.sleep(0.5)
    with col.lock:
        held = [c for c in col.cmds if c[1] >= first_hold[1]]
    assert held and all(c[3] == first_hold[3] and c[2] == State.HOLD for c in held)  # nothing moves
    st = _status_after(col, first_hold[1])
    assert st is not None and st.body["fault"].startswith("watchdog") and st.body["counters"]["watchdog_trips"] == 1
    t_cont = time.monotonic_ns()
    procs["master"].send_signal(signal.SIGCONT)
    again = col.wait_state_after(State.FOLLOWING, t_cont, 5.0)
    assert again is not None, "following did not resume after SIGCONT"
    # resumed through a new alignment (re-registration at the held pose: no jump)
    st = _status_after(col, again[1] + 60_000_000)
    assert st is not None and st.body["counters"]["alignments"] == 2 and st.body["counters"]["watchdog_trips"] == 1
    step = max(abs(a - b) for a, b in zip(again[3], first_hold[3]))
    assert step < 2e-4, step  # at most one rate-limited step from the held q (m)
    for name in ("master", "slave", "plant"):
        dt, rc, out, err = stop_node(procs[name])
        assert rc == 0 and dt < 2.0, (name, dt, rc, err[-400:])


def test_killed_plant_makes_the_slave_hold_and_report(mesh):
    m, node, col, procs = mesh
    procs["plant"] = m.start("plant", "plant")
    procs["slave"] = m.start("slave", "slave")
    procs["master"] = m.start("master", "master", "--master", "circle")
    assert col.wait_state(State.FOLLOWING, 30.0)
    time.sleep(0.5)
    procs["plant"].kill()
    procs["plant"].communicate()
    t_kill = time.monotonic_ns()
    first_hold = col.wait_state_after(State.HOLD, t_kill - 200_000_000, 2.0)
    assert first_hold is not None, "the slave did not notice the plant's death"
    after_ms = (first_hold[1] - col.plant_last_send) / 1e6
    assert after_ms <= PLANT_WATCHDOG_S * 1e3 + PERIOD_MS + SCHED_SLACK_MS, after_ms
    assert first_hold[4] & Flags.PLANT_LOST
    time.sleep(0.3)
    with col.lock:
        held = [c for c in col.cmds if c[1] >= first_hold[1]]
    assert all(c[3] == first_hold[3] and c[2] == State.HOLD for c in held)  # holds while the master goes on
    st = _status_after(col, first_hold[1])
    assert st is not None and st.body["fault"] == "plant state lost" and st.body["counters"]["plant_lost"] == 1
    for name in ("master", "slave"):
        dt, rc, out, err = stop_node(procs[name])
        assert rc == 0 and dt < 2.0, (name, dt, rc, err[-400:])


def _listening_sockets(pid: int) -> list[str]:
    """Local addresses ("ip:port") of every listening TCP socket (and bound UDP socket) of a process."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for table, v6 in (("tcp", False), ("tcp6", True), ("udp", False), ("udp6", True)):
        try:
            lines = open(f"/proc/{pid}/net/{table}").read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if inode not in inodes or (table.startswith("tcp") and state != "0A"):  # 0A: LISTEN
                continue
            addr, port = local.split(":")
            if v6:
                ip = "::1" if addr == "00000000000000000000000001000000" else addr
            else:
                ip = ".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0))
            out.append(f"{ip}:{int(port, 16)}")
    return out


def test_limits_hold_on_every_published_sample_and_sockets_bind_loopback(mesh):
    """A master far beyond the workspace (the slave scales a 70 deg circle made for scale 1 by 10): every command
    inside the strokes, the bending limit, the base's joint limits and the rate limits, with the limit flags set;
    every listening socket on 127.0.0.1."""
    m, node, col, procs = mesh
    procs["plant"] = m.start("plant", "plant")
    procs["slave"] = m.start("slave", "slave", "--scale", "10")
    procs["master"] = m.start("master", "master", "--master", "circle", "--amplitude-deg", "70", "--scale", "1")
    assert col.wait_state(State.FOLLOWING, 30.0)
    time.sleep(3.0)
    for name, p in procs.items():
        socks = _listening_sockets(p.pid)
        assert socks, name
        assert all(s.startswith("127.0.0.1:") or s.startswith("::1:") for s in socks), (name, socks)
    for name in ("master", "slave", "plant"):
        stop_node(procs[name])
    desc = cbr.load_description(ROBOT)
    whole = WholeBodyRobot.from_description(desc, geometry=False)
    lim = desc.segments[0].limits
    C = whole.continuum.coupling_matrix()
    with col.lock:
        cmds, bases = list(col.cmds), list(col.base_cmds)
    flags = 0
    for c in cmds:
        q = np.array(c[3])
        flags |= c[4]
        assert np.all(np.isfinite(q)) and np.all(q >= -lim.pull_stroke_m) and np.all(q <= lim.push_stroke_m)
        b = np.linalg.lstsq(C, q, rcond=None)[0]
        assert math.hypot(*b) <= lim.max_bending_rad + 1e-9
    assert flags & (Flags.BENDING | Flags.STROKE) and flags & Flags.VELOCITY and flags & Flags.JOINT, flags
    lo, hi = whole.base.lower_position_limit_v, whole.base.upper_position_limit_v
    qb = np.array([c[3] for c in bases])
    assert len(qb) > 1000 and qb.shape[1] == whole.nq_base
    assert np.all(qb >= lo - 1e-12) and np.all(qb <= hi + 1e-12)
    seqs = [c[1] for c in bases]
    assert seqs == sorted(seqs)
    vmax = whole.base.velocity_limit
    # consecutive commands one tick apart: the step is within the velocity limit (dropped samples only add ticks)
    dq = np.abs(np.diff(qb, axis=0))
    assert np.all(dq <= vmax * 1e-3 * 1.000001 + 1e-15)


BAD_CLI = [
    (["session", "--seconds", "5", "--bogus"], "unrecognized arguments"),
    (["slave", "--rate-hz", "0"], "--rate-hz"),
    (["slave", "--base-weight", "-1"], "--base-weight"),
    (["master", "--amplitude-deg", "200"], "--amplitude-deg"),
    (["master", "--master", "/no/such/trajectory.csv"], "--master"),
    (["plant", "--robot", "/no/such/robot.toml"], "robot.toml"),
    (["inspect", "/no/such/trial.mcap"], "trial.mcap"),
    (["plant", "--kappa", "nan"], "--kappa"),
]


@pytest.mark.parametrize("argv,needle", BAD_CLI, ids=[" ".join(a) for a, _ in BAD_CLI])
def test_bad_cli_input_is_one_line_and_nonzero(argv, needle):
    r = subprocess.run([sys.executable, "-m", "teleop.cli", *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1 and needle in err, r.stderr[-600:]


#: A node stopped while starting finishes the start-up step under way (imports, tables) first.
STARTUP_STOP_TIMEOUT_S = 20.0


@pytest.mark.parametrize("node", ["master", "slave", "plant"])
def test_sigint_during_startup_exits_cleanly(node):
    """SIGINT while the node is still importing and building its models: status 0 and no traceback (the
    start-up step under way finishes first: imports, the plant's tables; seconds on a loaded machine)."""
    m = Mesh([node])
    p = m.start(node, node)
    time.sleep(0.3)  # past the signal handlers (installed first), inside the heavy imports / model build
    dt, rc, out, err = stop_node(p, timeout=STARTUP_STOP_TIMEOUT_S)
    assert rc == 0 and "Traceback" not in err, (dt, rc, err[-600:])


def test_an_in_process_replay_leaves_the_caller_unscheduled():
    """run_replay makes its thread real-time on the loop CPU; afterwards the caller is as before (else every
    process it starts later inherits SCHED_FIFO: a headless Chromium spinning there starved the machine)."""
    from teleop.clock import StopFlag
    from teleop.tools.replay import ReplayOptions, run_replay
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0))
    r = run_replay(make_config([], []), "recordings/sample_circle_xu_simaan.mcap",
                   ReplayOptions(rate=50.0, wait_subscriber_s=0, progress=False, keyboard=False),
                   StopFlag(install=False))
    assert r["messages"] > 1000
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)) == before
