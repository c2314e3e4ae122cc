"""The keyboard master device in a real terminal (a pty): keys move and turn the device, space toggles the
clutch, p the operator-present flag, q quits; the terminal mode is restored on close."""

import json
import math
import os
import pty
import subprocess
import sys
import time

from teleop.nodes.master import KEY_STEP_M, KEY_STEP_RAD

CHILD = r"""
import json, sys, time, termios
from teleop.nodes.master import KeyboardDevice
before = termios.tcgetattr(0)
dev = KeyboardDevice()
print("READY", flush=True)
t_end = time.monotonic() + 20
while time.monotonic() < t_end:
    s = dev.read(0.0)
    if s is None:
        print("QUIT", flush=True)
        break
    print(json.dumps([s.position_m, s.quaternion, s.operator_present, s.clutch]), flush=True)
    time.sleep(0.02)
dev.close()
print("RESTORED" if termios.tcgetattr(0) == before else "NOT RESTORED", flush=True)
"""


def test_keyboard_device_in_a_terminal():
    master_fd, slave_fd = pty.openpty()
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=slave_fd, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True)
    os.close(slave_fd)
    try:
        assert p.stdout.readline().strip() == "READY"

        def last_after(keys: bytes):
            os.write(master_fd, keys)
            time.sleep(0.3)
            line = None
            os.set_blocking(p.stdout.fileno(), False)
            try:
                while True:
                    chunk = p.stdout.readline()
                    if not chunk:
                        break
                    line = chunk
            finally:
                os.set_blocking(p.stdout.fileno(), True)
            return line

        pos, quat, present, clutch = json.loads(last_after(b"ddw"))
        assert math.isclose(pos[0], 2 * KEY_STEP_M) and math.isclose(pos[1], KEY_STEP_M) and pos[2] == 0.0
        assert present and not clutch and quat == [1.0, 0.0, 0.0, 0.0]
        pos, quat, present, clutch = json.loads(last_after(b"u p"))
        assert clutch and not present
        assert math.isclose(quat[0], math.cos(KEY_STEP_RAD / 2)) and math.isclose(quat[3], math.sin(KEY_STEP_RAD / 2))
        os.write(master_fd, b"q")
        out, _ = p.communicate(timeout=10)
        assert "QUIT" in out and "RESTORED" in out.splitlines()[-1] and "NOT" not in out.splitlines()[-1]
    finally:
        if p.poll() is None:
            p.kill()
        os.close(master_fd)
