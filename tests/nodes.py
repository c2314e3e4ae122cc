"""Shared by the process tests: a full mesh of teleop nodes on loopback (multicast scouting off, explicit
tcp/127.0.0.1:<free port> endpoints, one port per node) and a test-side zenoh peer that records commands."""

import signal
import subprocess
import sys
import threading
import time

import pytest

import teleop.messages as msg
from teleop.transport import (
    TOPIC_BASE_CMD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    free_port,
    key_prefix,
    loopback_endpoint,
)

ROBOT = "xu-simaan-7.5mm"
PREFIX = key_prefix("xu-simaan-7.5mm")
WATCHDOG_MS = 50.0
PERIOD_MS = 1.0
#: Scheduling allowance on a shared 2-core machine (other processes run too), added to 50 ms + one period.
SCHED_SLACK_MS = 5.0


class Collector:
    """Test-side zenoh peer: records every command (receive time, state, q) and the latest status."""

    def __init__(self, node):
        self.lock = threading.Lock()
        self.cmds = []
        self.status = None
        self.master_last_send = 0
        node.subscribe(TOPIC_Q_CMD, self._cmd)
        node.subscribe(TOPIC_STATUS, self._status)
        node.subscribe(TOPIC_MASTER, self._master)
        self.base_cmds = []
        node.subscribe(TOPIC_BASE_CMD, self._base)
        self.plant_last_send = 0
        node.subscribe(TOPIC_STATE, self._state)

    def _state(self, p, t):
        self.plant_last_send = msg.decode_state(p).t_send_ns

    def _base(self, p, t):
        c = msg.decode_command(p)
        with self.lock:
            self.base_cmds.append((t, c.t_send_ns, c.state, c.values, c.limit_flags))

    def _cmd(self, p, t):
        c = msg.decode_command(p)
        with self.lock:
            self.cmds.append((t, c.t_send_ns, c.state, c.values, c.limit_flags))

    def _status(self, p, t):
        self.status = msg.decode_status(p)

    def _master(self, p, t):
        try:
            self.master_last_send = msg.decode_master(p).t_send_ns
        except msg.DecodeError:
            pass

    def wait_state_after(self, state, t_send_ns, timeout):
        """Wait for a command in ``state`` sent after ``t_send_ns``; returns it (or None)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                for c in reversed(self.cmds):
                    if c[1] <= t_send_ns:
                        break
                    if c[2] == state:
                        return next(x for x in self.cmds if x[1] > t_send_ns and x[2] == state)
            time.sleep(0.01)
        return None

    def wait_state(self, state, timeout):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                if self.cmds and self.cmds[-1][2] == state:
                    return True
            time.sleep(0.01)
        return False


class Mesh:
    def __init__(self, names):
        self.ports = {n: free_port() for n in names}

    def args(self, me):
        out = ["--listen", loopback_endpoint(self.ports[me])]
        for n, p in self.ports.items():
            if n != me:
                out += ["--connect", loopback_endpoint(p)]
        return out

    def start(self, node, me, *extra, robot=ROBOT):
        return subprocess.Popen([sys.executable, "-m", "teleop.cli", node, "--robot", robot, *extra, *self.args(me)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_node(p, timeout=2.0):
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail(f"node did not exit within {timeout} s after SIGINT")
    return time.monotonic() - t0, p.returncode, out, err
