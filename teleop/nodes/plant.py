"""The plant node: a simulated robot (:mod:`teleop.nodes.plant_model`) executing q at 1 kHz on zenoh.

What it does per tick: applies the latest valid actuation and base commands to
:class:`teleop.nodes.plant_model.TruePlant` (rate-limited actuators, the exact model as its truth),
publishes the state (q, b, tip pose) at 1 kHz and, every 1/60 s, a tracker
measurement of the tip pose with seeded Gaussian noise
(``TRACKER_POSITION_SIGMA_M``, ``TRACKER_ANGLE_SIGMA_RAD``).  With a tip load (``--tip-force-n``,
``--contact-plane-mm``; one-segment robots) the loaded truth runs in a process of its own
(:class:`teleop.nodes.tip_load.TruthProcess`), its deflection is added to the unloaded pose, and a load
message (the actuation forces with seeded noise) goes out at 100 Hz.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import cbr
import teleop.messages as msg
from cbr.robots import DEFAULT_ROBOT
from teleop.clock import RateLoop, StopFlag, loop_thread_setup
from teleop.errors import ConfigError, DecodeError
from teleop.geometry import matmul3, matrix_from_rotvec, quat_from_matrix
from teleop.nodes.plant_model import (
    ACTUATOR_RATE_M_S,
    CONTACT_STIFFNESS_N_M,
    LOAD_CELL_SIGMA_N,
    PLANT_RATE_HZ,
    TRACKER_RATE_HZ,
    TRUTH_RATE_HZ,
    PlantOptions,
    TruePlant,
)
from teleop.nodes.tip_load import ConstantForce, SpringContact, TruthProcess, one_subsegment_geometry
from teleop.transport import (
    INBOX_CAPACITY,
    TOPIC_BASE_CMD,
    TOPIC_LOAD,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_TRACKER,
    Node,
    key_prefix,
    open_session,
)

__all__ = ["run_plant", "add_plant_args", "options_from_args"]

#: The load message goes out every this many ticks (100 Hz); the largest tip force (N) --tip-force-n takes.
LOAD_PERIOD_TICKS = 10
MAX_TIP_FORCE_N = 5.0
#: The loaded model needs a bending plane: straighter commands are solved at this bend (rad).
LOAD_MIN_BEND_RAD = 1e-3
TRACKER_POSITION_SIGMA_M = 0.1e-3
TRACKER_ANGLE_SIGMA_RAD = math.radians(0.2)


def run_plant(config, prefix: str | None, o: PlantOptions, stop: StopFlag) -> dict:
    desc = cbr.load_description(o.robot_file)
    prefix = prefix or key_prefix(desc.name)
    plant = TruePlant(desc, o)
    rng = np.random.default_rng(o.seed)
    node = Node(open_session(config), prefix, "plant")
    node.declare(TOPIC_STATE)
    node.declare(TOPIC_TRACKER)
    invalid = msg.InvalidCounter()
    loaded = None
    if o.tip_force_n is not None or o.contact_plane is not None:
        loaded = _LoadedTip(desc, plant, o)
        node.declare(TOPIC_LOAD)
    seq_l = 0
    cmd = None

    def take(payload: bytes):
        try:
            c = msg.decode_command(payload)
        except DecodeError as e:
            invalid.add(e)
            return None
        if len(c.values) not in (3 * plant.K, 6 * plant.K):
            invalid.add(DecodeError("size", f"{len(c.values)} values, expected {3 * plant.K} actuators "
                                            f"(or {6 * plant.K}: q and the slave's compensation)"))
            return None
        return c

    # the commands wait in a ring drained at each tick (every one decoded and checked; the newest valid
    # one applies): no thread wake-up per command
    inbox = node.inbox(TOPIC_Q_CMD, INBOX_CAPACITY)
    base_inbox = node.inbox(TOPIC_BASE_CMD, INBOX_CAPACITY)
    base_cmd = None
    loop_thread_setup(realtime=False)
    loop = RateLoop(int(round(1e9 / o.rate_hz)), spin_margin_ns=0)  # its timing is stamped, not critical
    dt = 1.0 / o.rate_hz
    tracker_period_ns = int(round(1e9 / o.tracker_rate_hz))
    next_tracker = 0
    seq_s = seq_t = 0
    end_ns = None if o.seconds is None else time.monotonic_ns() + int(o.seconds * 1e9)
    try:
        while not stop.is_set():
            now = loop.wait()
            if end_ns is not None and now >= end_ns:
                break
            for payload in inbox.drain():
                c = take(payload)
                if c is not None:
                    cmd = c
            for payload in base_inbox.drain():
                try:
                    bc = msg.decode_command(payload)
                except DecodeError as e:
                    invalid.add(e)
                    continue
                if len(bc.values) != plant.nb:
                    if bc.values or plant.nb == 0:  # an empty command from a base-less controller: nothing to apply
                        invalid.add(DecodeError("size", f"{len(bc.values)} base joints, expected {plant.nb}"))
                    continue
                base_cmd = bc.values
            c = cmd
            n3 = 3 * plant.K
            q_cmd = c.values[:n3] if c is not None else plant.q
            q, b, p, R = plant.step_bds(q_cmd, dt, base_cmd)
            if loaded is not None:
                p, R = loaded.tick(q, p, R)
            p, R = plant.to_world(p, R)
            quat = quat_from_matrix(R)
            node.publish(TOPIC_STATE, msg.encode_state(seq_s, time.monotonic_ns(), c.seq if c else 0, q, b, p, quat,
                                                       plant.q_base))
            seq_s += 1
            if now >= next_tracker:
                next_tracker = now + tracker_period_ns if next_tracker == 0 else next_tracker + tracker_period_ns
                n = rng.normal(size=6)
                pm = tuple(p[i] + TRACKER_POSITION_SIGMA_M * n[i] for i in range(3))
                Rm = matmul3(matrix_from_rotvec(tuple(TRACKER_ANGLE_SIGMA_RAD * n[3 + i] for i in range(3))), R)
                node.publish(TOPIC_TRACKER, msg.encode_tracker(seq_t, time.monotonic_ns(), now, pm,
                                                               quat_from_matrix(Rm)))
                seq_t += 1
            if loaded is not None and loop.ticks % LOAD_PERIOD_TICKS == 0 and loaded.reading is not None:
                dq = c.values[n3:] if c is not None and len(c.values) == 2 * n3 else (0.0,) * n3
                p_ref, R_ref = plant.to_world(*plant.unloaded_tip_bds([a - d for a, d in zip(q, dq)]))
                r = loaded.reading
                tau = [t + o.load_cell_sigma_n * float(x) for t, x in zip(r.tau_n, rng.normal(size=3))]
                node.publish(TOPIC_LOAD, msg.encode_load(seq_l, time.monotonic_ns(), c.seq if c else 0, p, quat, p_ref,
                                                         quat_from_matrix(R_ref), tau, r.q_m, loaded.force_bds_n()))
                seq_l += 1
            loop.done()
    finally:
        node.close()
        if loaded is not None:
            loaded.stop()
    out = {"published": dict(node.published), "invalid": dict(invalid.by_reason), "loop": loop.stats()}
    if loaded is not None:
        out["tip_load"] = loaded.stats()
    return out


class _LoadedTip:
    """The tip load in the plant's loop: the loaded truth solved at ``truth_rate_hz`` on the latest applied q
    in a process of its own (:class:`teleop.nodes.tip_load.TruthProcess`: in a thread its solves would hold the GIL
    for ms and slow the 1 kHz loop), interpolated per tick, its deflection added to the unloaded pose.
    One subsegment only (teleop.nodes.tip_load's model)."""

    def __init__(self, desc, plant: TruePlant, o: PlantOptions):
        g = one_subsegment_geometry(desc, "a tip load (--tip-force-n, --contact-plane-mm)", plant=True)
        if o.tip_force_n is not None:
            load = ConstantForce(o.tip_force_n)
        else:
            load = SpringContact(o.contact_plane[0], o.contact_plane[1], o.contact_stiffness_n_m)
        # the truth's actuation is the plant's kinematics: the same mean radial gain (module docstring, step 4)
        self.thread = TruthProcess(g, plant.kappas[0], load, o.truth_rate_hz, o.seed, plant.gains[0]).start()
        self.plant = plant
        self.reading = None

    def tick(self, q, p, R):
        qb = self._bent(q[:3])
        self.thread.set_q(qb)
        r = self.thread.read(q_m=qb)
        self.reading = r
        if r is None:
            return p, R
        pl, Rl = r.apply(p, R)
        return pl.tolist(), Rl.tolist()

    def _bent(self, q):
        """The planar loaded model needs a bending plane: a command bent less than ``LOAD_MIN_BEND_RAD``
        (straight at start-up) is solved at that bend, in its own direction (x_b if none)."""
        P, xy, k = self.plant.pinv[0], self.plant.xy[0], self.plant.kappas[0]
        u = (P[0][0] * q[0] + P[0][1] * q[1] + P[0][2] * q[2]) / k
        v = (P[1][0] * q[0] + P[1][1] * q[1] + P[1][2] * q[2]) / k
        th = math.hypot(u, v)
        if th >= LOAD_MIN_BEND_RAD:
            return q
        cu, cv = (u / th, v / th) if th > 0.0 else (1.0, 0.0)
        du, dv = LOAD_MIN_BEND_RAD * cu - u, LOAD_MIN_BEND_RAD * cv - v
        return [qi - k * (x * du - y * dv) for qi, (x, y) in zip(q, xy)]

    def force_bds_n(self):
        return self.thread.latest_force_bds_n()

    def stop(self) -> None:
        self.thread.stop()

    def stats(self) -> dict:
        return self.thread.stats()


def add_plant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    p.add_argument("--rate-hz", type=float, default=PLANT_RATE_HZ)
    p.add_argument("--kappa", type=float, default=None,
                   help="true calibration kappa (default: the description's plant)")
    p.add_argument("--actuator-rate-mm-s", type=float, default=ACTUATOR_RATE_M_S * 1e3)
    p.add_argument("--model", choices=("exact", "circular"), default="exact", help="the true robot's model")
    p.add_argument("--seed", type=int, default=0, help="tracker noise seed")
    p.add_argument("--seconds", type=float, default=None)
    g = p.add_argument_group("tip load (one-segment robots; the loaded exact model at --truth-rate-hz)")
    g.add_argument("--tip-force-n", metavar="FX,FY,FZ", help="a constant tip force in segment 0's BDS, N")
    g.add_argument("--contact-plane-mm", metavar="PX,PY,PZ,NX,NY,NZ",
                   help="a spring-like surface: a point (mm) and its outward normal, BDS")
    g.add_argument("--contact-stiffness-n-m", type=float, default=CONTACT_STIFFNESS_N_M)
    g.add_argument("--load-cell-sigma-n", type=float, default=LOAD_CELL_SIGMA_N, help="actuation force noise, N")
    g.add_argument("--truth-rate-hz", type=float, default=TRUTH_RATE_HZ, help="loaded solves per second")


def options_from_args(a: argparse.Namespace) -> PlantOptions:
    if not (0 < a.rate_hz <= 10_000):
        raise ConfigError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 10000")
    if a.kappa is not None and not (0 < a.kappa <= 10):
        raise ConfigError(f"--kappa {a.kappa}: expected 0 < kappa <= 10")
    if not (a.actuator_rate_mm_s > 0):
        raise ConfigError(f"--actuator-rate-mm-s {a.actuator_rate_mm_s}: expected > 0")
    force = contact = None
    if a.tip_force_n is not None and a.contact_plane_mm is not None:
        raise ConfigError("--tip-force-n and --contact-plane-mm: give one tip load")
    if a.tip_force_n is not None:
        force = _floats("--tip-force-n", a.tip_force_n, 3, MAX_TIP_FORCE_N, "N")
    if a.contact_plane_mm is not None:
        v = _floats("--contact-plane-mm", a.contact_plane_mm, 6, 1e4, "mm / -")
        if math.hypot(*v[3:]) == 0.0:
            raise ConfigError(f"--contact-plane-mm {a.contact_plane_mm!r}: the normal (last three) must not be zero")
        contact = (tuple(x * 1e-3 for x in v[:3]), v[3:])
    if not (0 < a.contact_stiffness_n_m <= 1e6):
        raise ConfigError(f"--contact-stiffness-n-m {a.contact_stiffness_n_m}: expected 0 < k <= 1e6")
    if not (0 <= a.load_cell_sigma_n <= 10):
        raise ConfigError(f"--load-cell-sigma-n {a.load_cell_sigma_n}: expected 0 <= sigma <= 10")
    if not (1 <= a.truth_rate_hz <= 1000):
        raise ConfigError(f"--truth-rate-hz {a.truth_rate_hz}: expected 1 <= rate <= 1000")
    return PlantOptions(a.robot, a.rate_hz, TRACKER_RATE_HZ, a.actuator_rate_mm_s * 1e-3, a.kappa, a.seed, a.model,
                        a.seconds, force, contact, a.contact_stiffness_n_m, a.load_cell_sigma_n, a.truth_rate_hz)


def _floats(option: str, text: str, n: int, limit: float, unit: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(f"{option} {text!r}: expected {n} comma-separated numbers ({unit})") from None
    if len(v) != n or not all(math.isfinite(x) and abs(x) <= limit for x in v):
        raise ConfigError(f"{option} {text!r}: expected {n} finite numbers, each within +-{limit:g} ({unit})")
    return v

