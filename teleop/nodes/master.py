"""The master node: an operator input device published at the device rate (500 Hz).

Device-adapter interface (:class:`DeviceAdapter`): ``read(t_s)`` returns a
:class:`DeviceSample` (handle pose in the device frame, SI, and the operator
buttons) or ``None`` to quit; ``close()`` releases the device.  A haptic
device or a space mouse is added by implementing these two methods and
registering a factory in ``DEVICES``.

Adapters here:

* ``circle`` / ``figure8`` / ``sweep`` (:class:`ScriptedDevice`): paths defined in the
  robot's bending space and mapped back through the slave's default
  registration and scaling (device = tip / scale, orientation = tip's), so
  that the operator's scaled target is *reachable* (a 2-DoF segment cannot
  reach an arbitrary pose): tracking errors then measure the controller and
  the plant, not the workspace.  Amplitude ramps in over ``RAMP_S``.
* a trajectory file (:class:`FileDevice`): CSV with the header
  ``t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,operator_present,clutch``, linearly
  interpolated (positions; normalised quaternion lerp), held after the end.
* ``keyboard`` (:class:`KeyboardDevice`): the terminal in cbreak mode; keys in
  ``KEY_HELP``.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import select
import sys
import termios
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

from mcap.exceptions import McapError
from mcap.reader import make_reader

import cbr
import teleop.messages as msg
from cbr.robots import DEFAULT_ROBOT
from teleop.clock import RateLoop, StopFlag, loop_thread_setup
from teleop.errors import ConfigError
from teleop.geometry import matmul3, matrix_from_rotvec, quat_from_matrix, quat_multiply
from teleop.nodes.slave_controller import MOTION_SCALE
from teleop.transport import TOPIC_MASTER, Node, key_prefix, open_session

__all__ = ["MASTER_RATE_HZ", "DeviceSample", "DeviceAdapter", "ScriptedDevice", "FileDevice", "RecordingDevice",
           "KeyboardDevice",
           "make_device", "MasterOptions", "run_master", "add_master_args", "options_from_args", "KEY_HELP"]

MASTER_RATE_HZ = 500.0
#: Wait this long at most for a subscriber (the slave) before streaming.
MATCH_TIMEOUT_S = 10.0
RAMP_S = 1.0
#: Scripted paths; ``sweep`` takes its bend 0 .. amplitude .. 0 once every SWEEP_PERIOD_FACTOR circle periods.
SCRIPTED = ("circle", "figure8", "sweep")
SWEEP_PERIOD_FACTOR = 0.75
CIRCLE_AMPLITUDE_RAD = math.radians(25.0)
CIRCLE_PERIOD_S = 4.0
KEY_STEP_M = 0.005
KEY_STEP_RAD = math.radians(2.0)
KEY_HELP = ("w/s: +y/-y  a/d: -x/+x  r/f: +z/-z (5 mm)  i/k j/l u/o: rotate about x/y/z (2 deg)  "
            "space: toggle clutch  p: toggle operator present  q: quit")
FILE_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "operator_present", "clutch")


@dataclass(frozen=True)
class DeviceSample:
    position_m: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    operator_present: bool = True
    clutch: bool = False


class DeviceAdapter(Protocol):
    def read(self, t_s: float) -> DeviceSample | None: ...

    def close(self) -> None: ...


def _smoothstep(x: float) -> float:
    x = max(0.0, min(1.0, x))
    return x * x * (3.0 - 2.0 * x)


class ScriptedDevice:
    """A path ``b(t)`` in bending space (all segments alike, split evenly) mapped to device poses."""

    def __init__(self, robot, pattern: str, scale: float = MOTION_SCALE, amplitude_rad: float = CIRCLE_AMPLITUDE_RAD,
                 period_s: float = CIRCLE_PERIOD_S, orientation_offset_rad: float = 0.0):
        if pattern not in SCRIPTED:
            raise ConfigError(f"scripted pattern {pattern!r}: expected circle, figure8 or sweep")
        robot = getattr(robot, "continuum", robot)  # a WholeBodyRobot's continuum
        self.robot, self.pattern, self.scale = robot, pattern, scale
        self.amp, self.period = amplitude_rad, period_s
        self.K = robot.n_segments
        p0, _, _ = robot.tip_pose_and_jacobian_fast([(0.0, 0.0)] * self.K)
        self.p0 = p0
        self.q_off = quat_from_matrix(matrix_from_rotvec((orientation_offset_rad, 0.0, 0.0)))

    def bending(self, t_s: float) -> tuple[float, float]:
        a = self.amp * _smoothstep(t_s / RAMP_S)
        ph = 2.0 * math.pi * t_s / self.period
        if self.pattern == "circle":
            return a * math.cos(ph), a * math.sin(ph)
        if self.pattern == "sweep":  # the circle's directions with the bend swept 0 .. amplitude (calibration data)
            r = a * 0.5 * (1.0 - math.cos(2.0 * math.pi * t_s / (SWEEP_PERIOD_FACTOR * self.period)))
            return r * math.cos(ph), r * math.sin(ph)
        return a * math.sin(ph), 0.5 * a * math.sin(2.0 * ph)

    def read(self, t_s: float) -> DeviceSample:
        u, v = self.bending(t_s)
        p, R, _ = self.robot.tip_pose_and_jacobian_fast([(u / self.K, v / self.K)] * self.K)
        k = 1.0 / self.scale
        pos = ((p[0] - self.p0[0]) * k, (p[1] - self.p0[1]) * k, (p[2] - self.p0[2]) * k)
        return DeviceSample(pos, quat_multiply(self.q_off, quat_from_matrix(R)), True, False)

    def close(self) -> None:
        pass


class _SampledDevice:
    """Samples (t, position, quaternion, present, clutch) interpolated in time, held after the end."""

    def __init__(self, t, p, q, b):
        self.t, self.p, self.q, self.b = t, p, q, b
        self._i = 0

    def read(self, t_s: float) -> DeviceSample:
        t = self.t
        if t_s <= t[0]:
            return DeviceSample(self.p[0], self.q[0], *self.b[0])
        if t_s >= t[-1]:
            return DeviceSample(self.p[-1], self.q[-1], *self.b[-1])
        i = self._i if t[self._i] <= t_s else 0
        while t[i + 1] < t_s:
            i += 1
        self._i = i
        f = (t_s - t[i]) / (t[i + 1] - t[i])
        pos = tuple(a + f * (b - a) for a, b in zip(self.p[i], self.p[i + 1]))
        q0, q1 = self.q[i], self.q[i + 1]
        if sum(a * b for a, b in zip(q0, q1)) < 0.0:
            q1 = tuple(-x for x in q1)
        qt = tuple(a + f * (b - a) for a, b in zip(q0, q1))
        n = math.sqrt(sum(x * x for x in qt))
        # buttons hold their last sampled value (no interpolation)
        return DeviceSample(pos, tuple(x / n for x in qt), *(self.b[i + 1] if t_s >= t[i + 1] else self.b[i]))

    def close(self) -> None:
        pass


class FileDevice(_SampledDevice):
    """A CSV trajectory (``FILE_COLUMNS``, mm at the file's edge), interpolated, held after the end."""

    def __init__(self, path: str | Path):
        p = Path(path)
        try:
            with p.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
        except OSError as exc:
            raise ConfigError(f"trajectory file {str(p)!r}: {exc.strerror}") from None
        except (UnicodeDecodeError, csv.Error):
            raise ConfigError(f"trajectory file {str(p)!r}: not a CSV text file") from None
        if not rows or any(c not in rows[0] for c in FILE_COLUMNS):
            raise ConfigError(f"trajectory file {str(p)!r}: expected a CSV with columns {','.join(FILE_COLUMNS)}")
        t_, p_, q_, b_ = [], [], [], []
        for i, r in enumerate(rows):
            try:
                t = float(r["t_s"])
                pos = tuple(float(r[c]) * 1e-3 for c in ("x_mm", "y_mm", "z_mm"))
                qt = tuple(float(r[c]) for c in ("qw", "qx", "qy", "qz"))
                flags = (int(r["operator_present"]) != 0, int(r["clutch"]) != 0)
            except (TypeError, ValueError):
                raise ConfigError(f"trajectory file {str(p)!r} row {i + 2}: non-numeric value") from None
            n = math.sqrt(sum(x * x for x in qt))
            if not all(math.isfinite(x) for x in (t,) + pos + qt) or n == 0.0:
                raise ConfigError(f"trajectory file {str(p)!r} row {i + 2}: non-finite value or zero quaternion")
            if t_ and t <= t_[-1]:
                raise ConfigError(f"trajectory file {str(p)!r} row {i + 2}: times must increase")
            t_.append(t)
            p_.append(pos)
            q_.append(tuple(x / n for x in qt))
            b_.append(flags)
        super().__init__(t_, p_, q_, b_)


class RecordingDevice(_SampledDevice):
    """The master stream (``.../master/pose``) of a recorded MCAP trial, replayed on its own clock.

    Time zero is the first recorded sample (its device sample time); samples
    whose payload does not decode are skipped and counted (``skipped``).
    """

    def __init__(self, path: str | Path):
        p = Path(path)
        t_, p_, q_, b_ = [], [], [], []
        self.skipped = 0
        try:
            with p.open("rb") as fh:
                for _, channel, message in make_reader(fh).iter_messages():
                    # the raw stream only: derived channels (``/decoded/...``, ``/foxglove/...``) start with "/"
                    if channel.topic.startswith("/") or not channel.topic.endswith("/" + TOPIC_MASTER):
                        continue
                    try:
                        s = msg.decode_master(message.data)
                    except msg.DecodeError:
                        self.skipped += 1
                        continue
                    t = s.t_sample_ns * 1e-9
                    if t_ and t <= t_[-1]:
                        self.skipped += 1
                        continue
                    t_.append(t)
                    p_.append(s.position_m)
                    q_.append(s.quaternion)
                    b_.append((s.operator_present, s.clutch))
        except OSError as exc:
            raise ConfigError(f"recording {str(p)!r}: {exc.strerror}") from None
        except (McapError, ValueError, EOFError) as exc:
            raise ConfigError(f"recording {str(p)!r}: not a readable MCAP file ({exc})") from None
        if len(t_) < 2:
            raise ConfigError(f"recording {str(p)!r}: no master stream (topic .../{TOPIC_MASTER}) to replay")
        t0 = t_[0]
        super().__init__([t - t0 for t in t_], p_, q_, b_)


class KeyboardDevice:
    """Terminal keyboard (cbreak mode, non-blocking reads); keys in KEY_HELP."""

    def __init__(self):
        if not sys.stdin.isatty():
            raise ConfigError("--master keyboard needs a terminal on stdin")
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        self.pos = [0.0, 0.0, 0.0]
        self.R = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self.present, self.clutch = True, False
        print(KEY_HELP, file=sys.stderr)

    def read(self, t_s: float) -> DeviceSample | None:
        moves = {"d": (0, 1), "a": (0, -1), "w": (1, 1), "s": (1, -1), "r": (2, 1), "f": (2, -1)}
        rots = {"i": (0, 1), "k": (0, -1), "l": (1, 1), "j": (1, -1), "u": (2, 1), "o": (2, -1)}
        while select.select([self._fd], [], [], 0)[0]:
            c = os.read(self._fd, 1).decode(errors="ignore")
            if c == "q":
                return None
            if c in moves:
                ax, sg = moves[c]
                self.pos[ax] += sg * KEY_STEP_M
            elif c in rots:
                ax, sg = rots[c]
                w = [0.0, 0.0, 0.0]
                w[ax] = sg * KEY_STEP_RAD
                self.R = matmul3(self.R, matrix_from_rotvec(w))
            elif c == " ":
                self.clutch = not self.clutch
            elif c == "p":
                self.present = not self.present
        return DeviceSample(tuple(self.pos), quat_from_matrix(self.R), self.present, self.clutch)

    def close(self) -> None:
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)


@dataclass
class MasterOptions:
    device: str = "circle"
    robot_file: str = DEFAULT_ROBOT
    rate_hz: float = MASTER_RATE_HZ
    scale: float = MOTION_SCALE
    amplitude_rad: float = CIRCLE_AMPLITUDE_RAD
    period_s: float = CIRCLE_PERIOD_S
    orientation_offset_rad: float = 0.0
    seconds: float | None = None


def make_device(o: MasterOptions, robot=None) -> DeviceAdapter:
    if o.device in SCRIPTED:
        robot = robot or cbr.load_description(o.robot_file).build("circular")
        return ScriptedDevice(robot, o.device, o.scale, o.amplitude_rad, o.period_s, o.orientation_offset_rad)
    if o.device == "keyboard":
        return KeyboardDevice()
    if str(o.device).endswith(".mcap"):
        return RecordingDevice(o.device)
    return FileDevice(o.device)


def run_master(config, prefix: str | None, o: MasterOptions, stop: StopFlag,
               device_factory: Callable[[MasterOptions], DeviceAdapter] | None = None) -> dict:
    """Publish device samples at ``o.rate_hz`` until ``stop``, the device quits or ``o.seconds`` pass."""
    desc = cbr.load_description(o.robot_file)
    prefix = prefix or key_prefix(desc.name)
    dev = (device_factory or (lambda opts: make_device(opts, desc.build("circular"))))(o)
    node = Node(open_session(config), prefix, "master")
    node.declare(TOPIC_MASTER)
    node.wait_matched(TOPIC_MASTER, MATCH_TIMEOUT_S, stop)
    loop_thread_setup(realtime=False)
    loop = RateLoop(int(round(1e9 / o.rate_hz)), spin_margin_ns=0)  # its timing is stamped, not critical
    t0 = time.monotonic_ns()
    seq = 0
    try:
        while not stop.is_set():
            now = loop.wait()
            t = (now - t0) * 1e-9
            if o.seconds is not None and t >= o.seconds:
                break
            s = dev.read(t)
            if s is None:
                break
            node.publish(TOPIC_MASTER, msg.encode_master(seq, time.monotonic_ns(), now, s.position_m, s.quaternion,
                                                         s.operator_present, s.clutch))
            seq += 1
            loop.done()
    finally:
        dev.close()
        node.close()
    return {"published": dict(node.published), "loop": loop.stats()}


def add_master_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--master", default="circle", metavar="circle|figure8|sweep|keyboard|FILE.csv|TRIAL.mcap",
                   help="input device (sweep: the circle with its bend swept from 0 to the amplitude, for calibration)")
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    p.add_argument("--rate-hz", type=float, default=MASTER_RATE_HZ)
    p.add_argument("--scale", type=float, default=MOTION_SCALE, help="the slave's motion scaling (scripted paths)")
    p.add_argument("--amplitude-deg", type=float, default=math.degrees(CIRCLE_AMPLITUDE_RAD))
    p.add_argument("--period-s", type=float, default=CIRCLE_PERIOD_S)
    p.add_argument("--orientation-offset-deg", type=float, default=0.0,
                   help="rotate the scripted device about x (tests of alignment)")
    p.add_argument("--seconds", type=float, default=None)


def options_from_args(a: argparse.Namespace) -> MasterOptions:
    if not (0 < a.rate_hz <= 10_000):
        raise ConfigError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 10000")
    if not (0 < a.amplitude_deg < 180):
        raise ConfigError(f"--amplitude-deg {a.amplitude_deg}: expected 0 < amplitude < 180")
    if not (a.period_s > 0):
        raise ConfigError(f"--period-s {a.period_s}: expected > 0")
    if a.master not in SCRIPTED + ("keyboard",) and not Path(a.master).is_file():
        raise ConfigError(f"--master {a.master!r}: not circle, figure8, sweep, keyboard or an existing trajectory file")
    return MasterOptions(a.master, a.robot, a.rate_hz, a.scale, math.radians(a.amplitude_deg), a.period_s,
                         math.radians(a.orientation_offset_deg), a.seconds)
