"""The slave node: the controller (:mod:`teleop.nodes.slave_controller`) at 1 kHz on zenoh.

Per tick the node hands the latest master sample and the receive times to
:meth:`teleop.nodes.slave_controller.SlaveController.tick` and publishes its command: ``q`` every tick,
base joints every tick (a base without joints: an empty command at 100 Hz), the status at 20 Hz.
With ``--compensate`` a compensator process (:class:`teleop.nodes.compensator.CompensatorProcess`)
turns the plant's load messages into a correction added to ``q`` inside the strokes.

Latency: master samples arrive at 500 Hz, ticks run at 1 kHz.  A sample
waiting for the next tick would add up to 1 ms, so the loop **phase-locks**
its tick grid to the arrivals: each new sample's wait ``w`` moves the grid by
``-clip(PHASE_GAIN (w - PHASE_TARGET_NS), +-PHASE_MAX_SLEW_NS)``; the period
stays 1 ms on average (same monotonic clock; the phase error is circular,
and only ticks that started on time adjust it), single periods change by at
most the slew.  A sample still late (arrival jitter) would wait a whole
extra tick, so a tick whose sample is due (one master period after the last
arrival, estimated from the master's ``t_sample_ns``) may wait up to
``MASTER_HOLD_NS`` past its deadline for it (``RateLoop.wait(hold)``; the
period error counts it; ``--no-master-hold``).

Timing (``teleop.clock.realtime_setup`` / ``loop_thread_setup``): the loop
thread runs SCHED_FIFO on a CPU of its own, the node's other threads (zenoh's)
on the other CPUs.  No Python runs outside the loop thread: master samples and
plant states wait in zenoh ring buffers; the loop drains the master's on every
turn of its spin (``SLAVE_SPIN_MARGIN_NS`` before each deadline, wider than the
phase lock's target, so a sample is stamped within microseconds of arriving)
and the states after each tick's command is out.  A callback thread would take
the GIL in the middle of the spin and make the tick start late, and the spin
then needs a syscall per turn to let it run (measured wake-up lateness p99: 74-96
us with the callback, 25-33 us with the syscall alone, 2-3 us with neither).  The kinematics
of the configuration the next tick starts from are computed after the command is out
(:meth:`teleop.nodes.slave_controller.SlaveController.prefetch`).
"""

from __future__ import annotations

import argparse
import math
import time

import teleop.messages as msg
from cbr.robots import DEFAULT_ROBOT
from cbr.statics.estimation import DEFAULT_SIGMA_TAU_N
from teleop.clock import Histogram, RateLoop, StopFlag, loop_thread_setup, restore_thread_scheduling, thread_scheduling
from teleop.errors import ConfigError, DecodeError
from teleop.nodes.compensator import CommandLead, CompensatorProcess
from teleop.nodes.slave_controller import (
    ALIGN_TOL_RAD,
    BASE_WEIGHT,
    MOTION_SCALE,
    SLAVE_RATE_HZ,
    WATCHDOG_S,
    SlaveController,
    SlaveOptions,
    State,
    build_controller_robot,
)
from teleop.nodes.tip_load import one_subsegment_geometry
from teleop.transport import (
    INBOX_CAPACITY,
    TOPIC_BASE_CMD,
    TOPIC_LOAD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    Node,
    key_prefix,
    open_session,
)

__all__ = ["run_slave", "add_slave_args", "options_from_args"]

STATUS_PERIOD_TICKS = 50  # 20 Hz
#: --compensate: a correction older than this (s), or computed for a command farther than this from the
#: current one (m, any secondary), is not applied.  Along the default circle under 0.5 N the correction
#: (10-20 um) changes by about 2.7 % of the command's change: a correction lags its command by ~0.1 mm
#: (40 ms), costing ~3 um, and only a stalled compensator lets the drift approach 1 mm (~0.4 s of the
#: circle), where the stale correction's error grows towards its own size.  A 0.15 mm limit (~60 ms of the
#: circle) left 40 % of a recorded session's commands uncorrected whenever the compensator lagged.
COMPENSATION_MAX_AGE_S = 0.5
COMPENSATION_MAX_DRIFT_M = 1.0e-3
#: --compensate works on commands bent at least this much (rad); straighter ones get no correction.
COMPENSATION_MIN_BEND_RAD = math.radians(3.0)
BASE_PERIOD_TICKS = 10  # a base without joints: an empty base command at 100 Hz (else every tick)
PHASE_TARGET_NS = 55_000
#: The loop spins (polling the master inbox) this long before each deadline: wider than PHASE_TARGET_NS plus
#: the arrival jitter, so that a sample is stamped when it arrives (the CPU is the loop's own).
SLAVE_SPIN_MARGIN_NS = 120_000
PHASE_GAIN = 0.1
PHASE_MAX_SLEW_NS = 10_000
#: Adjust the phase only on ticks that started on time (a late tick says nothing about the arrivals).
PHASE_ON_TIME_NS = 30_000
#: A tick whose master sample is due (one master period after the last one, give or take half a
#: tick) waits up to this long past its deadline for it: a sample a little late then makes this tick
#: instead of the next one (+1 ms).  Counted in the period error (bounded by this).
MASTER_HOLD_NS = 80_000


class _Latest:
    """The latest decoded master sample and its receive time (drained by the loop thread)."""

    def __init__(self):
        self.sample = None
        self.rx_ns = 0
        self.count = 0
        self.period_ns = 0.0  # the master's sample period, estimated from its t_sample_ns stamps


def run_slave(config, prefix: str | None, opts: SlaveOptions, stop: StopFlag) -> dict:
    """Run the slave node until ``stop`` (or ``opts.seconds``); returns the final status body."""
    desc, robot = build_controller_robot(opts.robot_file, opts.uncalibrated, opts.lock_base)
    prefix = prefix or key_prefix(desc.name)
    ctl = SlaveController(robot, opts)
    node = Node(open_session(config), prefix, "slave")
    invalid = {"master": msg.InvalidCounter(), "state": msg.InvalidCounter(), "load": msg.InvalidCounter()}
    master, plant = _Latest(), _Latest()
    comp = _start_compensator(desc, opts) if opts.compensate else None
    if comp is not None:
        lead = CommandLead()  # the compensator works on the command the correction will meet

    def poll_master() -> None:
        """Drain the master inbox, from the loop's own thread (called on every turn of the spin): no
        callback thread takes the GIL while the loop waits for it.  The receive time is the drain's,
        within a few us of the arrival inside the spin window (SLAVE_SPIN_MARGIN_NS, wider than the
        phase lock's target wait)."""
        payloads = masters.drain()
        if not payloads:
            return
        t_rx = time.monotonic_ns()
        for payload in payloads:
            try:
                s = msg.decode_master(payload)
            except DecodeError as e:
                invalid["master"].add(e)
                continue
            prev = master.sample
            master.sample, master.rx_ns = s, t_rx
            master.count += 1
            if prev is not None and 0 < s.seq - prev.seq <= 4 and s.t_sample_ns > prev.t_sample_ns:
                dt = (s.t_sample_ns - prev.t_sample_ns) / (s.seq - prev.seq)
                master.period_ns = dt if master.period_ns == 0 else master.period_ns + 0.05 * (dt - master.period_ns)

    def take_states(t_rx: int) -> None:
        """Decode every plant state waiting in the ring (after the tick's command is out): the plant
        watchdog (100 ms) needs only the receive time to within a tick.  With compensation, the latest
        load message goes to the compensator with the uncompensated command."""
        for payload in states.drain():
            try:
                s = msg.decode_state(payload)
            except DecodeError as e:
                invalid["state"].add(e)
                continue
            plant.sample, plant.rx_ns = s, t_rx
            plant.count += 1
        if comp is not None:
            latest = None
            for payload in loads.drain():
                try:
                    latest = msg.decode_load(payload)
                except DecodeError as e:
                    invalid["load"].add(e)
            # only while following and bent: near straight the load is poorly observable (cbr.statics.estimation)
            if latest is not None and len(latest.tau_measured_n) == 3 and ctl.state == State.FOLLOWING \
                    and math.hypot(ctl.b[0], ctl.b[1]) >= COMPENSATION_MIN_BEND_RAD:
                comp.submit(lead.predict(ctl.q, t_rx * 1e-9), latest.q_of_tau_m, latest.tau_measured_n)

    for t in (TOPIC_Q_CMD, TOPIC_BASE_CMD):
        node.declare(t)
    # the periodic status may be dropped (a blocking publisher would let a slow subscriber, e.g. a viewer,
    # stall the node's whole pipeline, commands included); the final one waits (Node.publish_reliable)
    node.declare(TOPIC_STATUS)
    masters = node.inbox(TOPIC_MASTER, INBOX_CAPACITY)
    states = node.inbox(TOPIC_STATE, INBOX_CAPACITY)
    loads = node.inbox(TOPIC_LOAD, 64) if comp is not None else None
    saved_sched = thread_scheduling()
    rt = loop_thread_setup(realtime=True)
    loop = RateLoop(int(round(1e9 / opts.rate_hz)), spin_margin_ns=SLAVE_SPIN_MARGIN_NS)
    seq = {"q": 0, "base": 0, "status": 0}
    last_mseq = -1
    end_ns = None if opts.seconds is None else time.monotonic_ns() + int(opts.seconds * 1e9)
    period = loop.period_ns
    # where a fresh master sample's latency goes: transport (its receive time - its send stamp), the wait
    # for the tick (tick start - receive), the tick until the command's send stamp
    lat = {"transport": Histogram(), "wait": Histogram(), "tick": Histogram()}
    loop.extra_stats = lambda: {"latency_breakdown_us": {k: h.summary() for k, h in lat.items()}, "realtime": rt}
    held_for = {"count": -1}

    def hold(deadline: int, now: int) -> bool:
        """Keep the tick waiting (bounded by MASTER_HOLD_NS) while the master's next sample is due."""
        if not opts.master_hold or now - deadline >= MASTER_HOLD_NS:
            return False
        if held_for["count"] < 0:  # first poll of this tick: is a sample due?
            mp, last = master.period_ns, master.sample
            if mp == 0 or last is None or last.seq != last_mseq:
                return False  # no estimate yet, or a fresh sample is already here
            since = deadline - master.rx_ns
            if not (mp - period // 2 <= since < mp + MASTER_HOLD_NS):
                return False
            held_for["count"] = master.count
        return master.count == held_for["count"]

    try:
        while not stop.is_set():
            held_for["count"] = -1
            now = loop.wait(hold, poll_master)
            if end_ns is not None and now >= end_ns:
                break
            s, rx = master.sample, master.rx_ns
            prx = plant.rx_ns if plant.count else None
            if opts.phase_lock and s is not None and s.seq != last_mseq and loop.late_ns < PHASE_ON_TIME_NS:
                wait = now - rx
                if 0 <= wait < period:
                    e = wait - PHASE_TARGET_NS  # circular phase error in (-T/2, T/2]: no drift under random arrivals
                    if e > period // 2:
                        e -= period
                    shift = -PHASE_GAIN * e
                    loop.shift_ns(int(max(-PHASE_MAX_SLEW_NS, min(PHASE_MAX_SLEW_NS, shift))))
            out = ctl.tick(now, s, rx, prx)
            mseq, mt = (s.seq, s.t_send_ns) if s is not None else (0, 0)
            t_cmd = time.monotonic_ns()
            if s is not None and s.seq != last_mseq and out.state == State.FOLLOWING:
                lat["transport"].add_ns(max(0, rx - mt))
                lat["wait"].add_ns(max(0, now - rx))
                lat["tick"].add_ns(t_cmd - now)
            last_mseq = s.seq if s is not None else -1
            values, flags = out.q_m, out.flags
            if comp is not None:
                # a correction is right only near the command it was computed for: one computed for a command
                # farther than COMPENSATION_MAX_DRIFT_M, or older than COMPENSATION_MAX_AGE_S (the compensator
                # stopped, or fails, e.g. straight), is dropped rather than held
                dq, age, q_for = comp.correction_for()
                lead.applied(q_for, now * 1e-9)
                if age > COMPENSATION_MAX_AGE_S or \
                        max(abs(a - b) for a, b in zip(ctl.q, q_for)) > COMPENSATION_MAX_DRIFT_M:
                    dq = (0.0,) * len(ctl.q)
                values, f = ctl.compensated(dq)
                flags |= f
            node.publish(TOPIC_Q_CMD, msg.encode_command(seq["q"], t_cmd, mseq, mt, int(out.state),
                                                         flags, out.target_p, out.target_quat, values))
            seq["q"] += 1
            loop.done()  # compute: tick start -> the actuation command out (the latency-critical work)
            if ctl.nb or loop.ticks % BASE_PERIOD_TICKS == 0:
                node.publish(TOPIC_BASE_CMD, msg.encode_command(seq["base"], time.monotonic_ns(), mseq, mt,
                                                                int(out.state), out.flags, out.target_p,
                                                                out.target_quat, out.base_q))
                seq["base"] += 1
            take_states(now)
            if loop.ticks % STATUS_PERIOD_TICKS == 0:
                node.publish(TOPIC_STATUS, _status(ctl, loop, invalid, node, seq["status"], final=False, comp=comp))
                seq["status"] += 1
            ctl.prefetch()  # the next tick's kinematics, off the latency path
            loop.finished()  # work: everything this tick did
        body = _status_body(ctl, loop, invalid, node, final=True, comp=comp)
        node.publish_reliable(TOPIC_STATUS, msg.encode_status(seq["status"], time.monotonic_ns(),
                                                              ctl.state.name.lower(), body))
        time.sleep(0.05)  # let the final status leave before the session closes
        body["published"] = dict(node.published)  # the returned counts include the final status itself
        return body
    finally:
        restore_thread_scheduling(saved_sched)
        node.close()
        if comp is not None:
            comp.stop()


def _start_compensator(desc, opts: SlaveOptions):
    """Online wrench estimation + shape restoration (:class:`teleop.nodes.compensator.CompensatorProcess`, 100 Hz in
    a process of its own: it would share the GIL with the loop in a thread).  One segment of one subsegment."""
    g = one_subsegment_geometry(desc, "--compensate", plant=False)
    cp = CompensatorProcess(g, desc.segments[0].calibration.kappa, opts.compensate, max(opts.load_cell_sigma_n, 1e-4))
    return cp.start()


def _finite_or_none(v: float) -> float | None:
    """The status is strict JSON: no NaN (not measured yet is null)."""
    return v if math.isfinite(v) else None


def _status_body(ctl: SlaveController, loop: RateLoop, invalid, node: Node, final: bool, comp=None) -> dict:
    body = ctl.status_body()
    if comp is not None:
        steps, errors, refused = comp.counts()
        f, std = comp.estimate_force()
        step_ms = comp.step_ms()
        body["compensation"] = {"target": ctl.opts.compensate, "steps": steps, "errors": errors, "refused": refused,
                                "step_ms_p50": {"compute": _finite_or_none(step_ms[0]),
                                                "wall": _finite_or_none(step_ms[1])},
                                "correction_m": list(comp.correction()), "force_estimate_bds_n": list(f),
                                "force_std_n": list(std),
                                "uncompensated_deflection_bds_m": list(comp.predicted_deflection())}
    body["loop"] = loop.stats() if (final or loop.ticks % (10 * STATUS_PERIOD_TICKS) == 0) else {
        "ticks": loop.ticks, "rate_hz": loop.rate_hz()}
    body["invalid"] = {k: dict(v.by_reason) for k, v in invalid.items()}
    body["published"] = dict(node.published)
    body["final"] = final
    return body


def _status(ctl, loop, invalid, node, seq, final, comp=None) -> bytes:
    return msg.encode_status(seq, time.monotonic_ns(), ctl.state.name.lower(),
                             _status_body(ctl, loop, invalid, node, final, comp))


def add_slave_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE", help="robot description (TOML)")
    p.add_argument("--uncalibrated", action="store_true", help="controller with kappa = 1, theta_Lc = 0 (Eq. 36)")
    p.add_argument("--rate-hz", type=float, default=SLAVE_RATE_HZ)
    p.add_argument("--scale", type=float, default=MOTION_SCALE, help="motion scaling master -> robot")
    p.add_argument("--lock-base", action="store_true", help="hold the rigid base at home; the continuum alone follows")
    p.add_argument("--base-weight", type=float, default=BASE_WEIGHT,
                   help="IK cost of base motion relative to continuum motion (> 0)")
    p.add_argument("--align-tol-deg", type=float, default=math.degrees(ALIGN_TOL_RAD))
    p.add_argument("--watchdog-ms", type=float, default=WATCHDOG_S * 1e3)
    p.add_argument("--registration-rpy-deg", default="0,0,0", help="R_reg (robot <- device) as roll,pitch,yaw")
    p.add_argument("--no-phase-lock", action="store_true", help="do not lock the tick phase to master arrivals")
    p.add_argument("--no-master-hold", action="store_true",
                   help="never wait past a deadline (up to %d us) for a master sample that is due"
                        % (MASTER_HOLD_NS // 1000))
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--compensate", choices=("orientation", "position"), default=None,
                   help="estimate the tip load from the plant's actuation forces and restore the tip's orientation "
                        "or position online (100 Hz, one-segment robots)")
    p.add_argument("--load-cell-sigma-n", type=float, default=DEFAULT_SIGMA_TAU_N,
                   help="the estimator's actuation-force noise, N")


def options_from_args(a: argparse.Namespace) -> SlaveOptions:
    try:
        rpy = tuple(math.radians(float(x)) for x in a.registration_rpy_deg.split(","))
    except ValueError:
        raise ConfigError(f"--registration-rpy-deg {a.registration_rpy_deg!r}: expected three numbers") from None
    if len(rpy) != 3:
        raise ConfigError(f"--registration-rpy-deg {a.registration_rpy_deg!r}: expected three numbers")
    if not (0 < a.rate_hz <= 10_000):
        raise ConfigError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 10000")
    if not (0 < a.scale <= 10):
        raise ConfigError(f"--scale {a.scale}: expected 0 < scale <= 10")
    if not (0 < a.load_cell_sigma_n <= 10):
        raise ConfigError(f"--load-cell-sigma-n {a.load_cell_sigma_n}: expected 0 < sigma <= 10")
    if not (0 < a.base_weight <= 1e12):
        raise ConfigError(f"--base-weight {a.base_weight}: expected 0 < weight <= 1e12")
    if not (0 < a.watchdog_ms <= 10_000):
        raise ConfigError(f"--watchdog-ms {a.watchdog_ms}: expected 0 < t <= 10000")
    return SlaveOptions(robot_file=a.robot, uncalibrated=a.uncalibrated, rate_hz=a.rate_hz, scale=a.scale,
                        align_tol_rad=math.radians(a.align_tol_deg), watchdog_s=a.watchdog_ms * 1e-3,
                        registration_rpy_rad=rpy, phase_lock=not a.no_phase_lock,
                        master_hold=not a.no_master_hold, seconds=a.seconds, base_weight=a.base_weight,
                        lock_base=a.lock_base, compensate=a.compensate, load_cell_sigma_n=a.load_cell_sigma_n)

