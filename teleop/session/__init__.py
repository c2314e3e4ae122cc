"""``teleop session``: master, slave and plant (and the logger) as separate processes, a monitor, a summary.

The session process allocates a free loopback port per node, starts every
node with ``--listen`` its own port and ``--connect`` the others' (a full
mesh, multicast scouting off), waits until the slave and the plant are up,
starts the master, lets it run ``seconds`` from its first sample, sends SIGINT to every node and
waits ``STOP_TIMEOUT_S`` for each (then kills it, and says so).

It watches the traffic itself (:class:`Monitor`, subscribed to
``cbr/<robot>/**`` into a ring buffer that the session's main thread drains
every ``MONITOR_POLL_S``, so the monitor costs no wake-up per message): master-to-command latency (the slave's send stamp of the
first command that used a master sample minus the master's send stamp of the
sample, both CLOCK_MONOTONIC of this machine), tip tracking error of the
plant's true tip and of the tracker against the operator's scaled target
while FOLLOWING, invalid and dropped messages (sequence gaps).  Loop timing
comes from the slave's final status, per-node counts from the JSON line each
node prints when it exits (``RESULT_PREFIX``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

import cbr
import teleop.messages as msg
from cbr.robots import DEFAULT_ROBOT
from teleop.clock import StopFlag
from teleop.errors import DecodeError, TeleopError
from teleop.geometry import matmul3, matrix_from_quat, rotation_angle, transpose3
from teleop.nodes.slave_controller import State
from teleop.results import RESULT_PREFIX, parse_result
from teleop.transport import (
    TOPIC_LOAD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    TOPIC_TRACKER,
    TOPICS,
    Node,
    free_port,
    key_prefix,
    loopback_endpoint,
    make_config,
    open_session,
)

__all__ = ["STOP_TIMEOUT_S", "SessionOptions", "Monitor", "run_session", "format_summary"]

STOP_TIMEOUT_S = 2.0
READY_TIMEOUT_S = 30.0
#: The monitor drains its ring this often (s), in the session's main thread: no per-message wake-ups.
MONITOR_POLL_S = 0.02
#: Samples the monitor's ring holds (all topics: ~2.7 k/s, so several seconds between polls).
MONITOR_INBOX_CAPACITY = 32768


@dataclass
class SessionOptions:
    seconds: float = 10.0
    robot_file: str = DEFAULT_ROBOT
    master: str = "circle"
    uncalibrated: bool = False
    record: str | None = None
    summary_json: str | None = None
    viz: bool = False  # also run `teleop viz` as a process (teleop.viz.VizProcess); its exit is no failure
    extra_master_args: list = field(default_factory=list)
    extra_slave_args: list = field(default_factory=list)
    extra_plant_args: list = field(default_factory=list)
    tip_force_n: str | None = None  # "FX,FY,FZ" (N, BDS) for the plant
    compensate: str | None = None  # "orientation" | "position" for the slave


def _tilt(R, z_bds) -> float:
    """Bending angle (rad) of a tip orientation ``R`` (world): the angle of its z axis from the BDS's ``z_bds``."""
    c = R[0][2] * z_bds[0] + R[1][2] * z_bds[1] + R[2][2] * z_bds[2]
    return math.acos(max(-1.0, min(1.0, c)))


class _BdsAxis:
    """The BDS's z axis in the world at the plant's applied base joints (recomputed only when they move)."""

    def __init__(self, desc):
        from cbr.kinematics.wholebody import WholeBodyRobot
        self.whole = WholeBodyRobot.from_description(desc, geometry=False)
        self._key, self._z = None, None

    def z(self, base_q) -> tuple[float, float, float]:
        key = tuple(base_q)
        if key != self._key:
            import pinocchio as pin
            w = self.whole
            pin.forwardKinematics(w.model, w.data, np.asarray(key, dtype=float))
            R = pin.updateFramePlacement(w.model, w.data, w.base.attach_frame_id).rotation @ \
                w.base.transform_attach_from_bds[:3, :3]
            self._key, self._z = key, tuple(R[:, 2].tolist())
        return self._z


class Monitor:
    """Subscribes to every topic of the robot and accumulates what the summary needs."""

    def __init__(self, node: Node, desc):
        self.node = node
        self.bds = _BdsAxis(desc)
        self.lock = threading.Lock()
        self.invalid = msg.InvalidCounter()
        self.received: dict[str, int] = {t: 0 for t in TOPICS}
        self.seq_range: dict[str, list[int]] = {}
        self.latency_ns: list[int] = []
        self._last_mseq = -1
        self._target = None
        self.err_p: list[float] = []
        self.err_a: list[float] = []
        self.err_bend: list[float] = []
        self.trk_p: list[float] = []
        self.trk_a: list[float] = []
        self.load_p: list[float] = []  # true tip vs the unloaded tip of the uncompensated command (plant/load)
        self.load_a: list[float] = []
        self.load_force: list = []
        self.status: msg.SlaveStatus | None = None
        self.final_status: msg.SlaveStatus | None = None
        self.states_seen: list[str] = []
        self.plant_seen = self.slave_seen = self.master_seen = False
        self._inbox = node.inbox("**", MONITOR_INBOX_CAPACITY, with_keys=True)

    def poll(self) -> int:
        """Process every sample waiting in the monitor's ring (called every ``MONITOR_POLL_S``); returns how many."""
        batch = self._inbox.drain()
        on = self._on
        for key, payload in batch:
            on(key, payload, 0)
        return len(batch)

    def _seq(self, topic: str, seq: int) -> None:
        r = self.seq_range.get(topic)
        if r is None:
            self.seq_range[topic] = [seq, seq]
        else:
            r[0], r[1] = min(r[0], seq), max(r[1], seq)

    def _on(self, key: str, payload: bytes, t_rx: int) -> None:
        topic = key[len(self.node.prefix) + 1:]
        try:
            with self.lock:
                if topic in self.received:
                    self.received[topic] += 1
                if topic == TOPIC_Q_CMD:
                    c = msg.decode_command(payload)
                    self._seq(topic, c.seq)
                    if c.state == State.FOLLOWING and c.master_seq != self._last_mseq:
                        self.latency_ns.append(c.t_send_ns - c.master_t_send_ns)
                    self._last_mseq = c.master_seq
                    self._target = (c.target_position_m, matrix_from_quat(c.target_quaternion)) \
                        if c.state == State.FOLLOWING else None
                elif topic == TOPIC_STATE:
                    s = msg.decode_state(payload)
                    self._seq(topic, s.seq)
                    self.plant_seen = True
                    if self._target is not None:
                        tp, tR = self._target
                        R = matrix_from_quat(s.tip_quaternion)
                        self.err_p.append(math.dist(tp, s.tip_position_m))
                        self.err_a.append(rotation_angle(matmul3(tR, transpose3(R))))
                        z = self.bds.z(s.base_q) if len(s.base_q) == self.bds.whole.nq_base else self.bds.z(
                            self.bds.whole.base.home())
                        self.err_bend.append(abs(_tilt(tR, z) - _tilt(R, z)))
                elif topic == TOPIC_TRACKER:
                    m = msg.decode_tracker(payload)
                    self._seq(topic, m.seq)
                    if self._target is not None:
                        tp, tR = self._target
                        self.trk_p.append(math.dist(tp, m.position_m))
                        self.trk_a.append(rotation_angle(matmul3(tR, transpose3(matrix_from_quat(m.quaternion)))))
                elif topic == TOPIC_LOAD:
                    ld = msg.decode_load(payload)
                    self._seq(topic, ld.seq)
                    if self._target is not None:  # while following, like the tracking errors
                        self.load_p.append(math.dist(ld.tip_position_m, ld.reference_position_m))
                        self.load_a.append(rotation_angle(matmul3(matrix_from_quat(ld.tip_quaternion),
                                                                  transpose3(matrix_from_quat(ld.reference_quaternion)))))
                        self.load_force = list(ld.force_true_bds_n)
                elif topic == TOPIC_MASTER:
                    self._seq(topic, msg.decode_master(payload).seq)
                    self.master_seen = True
                elif topic == TOPIC_STATUS:
                    st = msg.decode_status(payload)
                    self._seq(topic, st.seq)
                    self.slave_seen = True
                    self.status = st
                    if not self.states_seen or self.states_seen[-1] != st.state:
                        self.states_seen.append(st.state)
                    if st.body.get("final"):
                        self.final_status = st
                else:
                    msg.peek_header(payload)
        except DecodeError as e:
            self.invalid.add(e)

    def dropped(self) -> dict[str, int]:
        with self.lock:
            return {t: (r[1] - r[0] + 1) - self.received[t] for t, r in self.seq_range.items()}


def _rms(v: list[float]) -> float:
    return float(math.sqrt(np.mean(np.square(v)))) if v else float("nan")


def _pct_us(v: list[int], p: float) -> float:
    return float(np.percentile(np.asarray(v) / 1e3, p)) if v else float("nan")


def _node_cmd(node: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "teleop.cli", node] + args


def run_session(o: SessionOptions, stop: StopFlag, log=sys.stderr) -> dict:
    """Run a session; returns the summary dict (see :func:`format_summary`)."""
    desc = cbr.load_description(o.robot_file)
    prefix = key_prefix(desc.name)
    names = ["monitor", "plant", "slave", "master"] + (["logger"] if o.record else [])
    ports = {n: free_port() for n in names}

    def endpoints(me: str) -> list[str]:
        out = ["--listen", loopback_endpoint(ports[me])]
        for n in names:
            if n != me:
                out += ["--connect", loopback_endpoint(ports[n])]
        return out

    cfg = make_config([loopback_endpoint(ports["monitor"])],
                      [loopback_endpoint(ports[n]) for n in names if n != "monitor"])
    node = Node(open_session(cfg), prefix, "monitor")
    mon = Monitor(node, desc)
    procs: dict[str, subprocess.Popen] = {}
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")

    def start(name: str, args: list[str]) -> None:
        procs[name] = subprocess.Popen(_node_cmd(name if name != "logger" else "record", args + endpoints(name)),
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

    stop_times: dict[str, float] = {}
    outputs: dict[str, tuple[str, str]] = {}
    viz = None
    try:
        if o.record:
            meta = [f"seconds={o.seconds}", f"master={o.master}", f"uncalibrated={o.uncalibrated}",
                    f"robot_file={o.robot_file}"]
            start("logger", ["--robot", o.robot_file, "--out", o.record] + [a for m in meta for a in ("--meta", m)])
            from teleop.nodes.recorder import (
                wait_ready,  # subscribed before the others start: it records their first messages
            )
            wait_ready(procs["logger"], READY_TIMEOUT_S)
        start("plant", ["--robot", o.robot_file] + (["--tip-force-n", o.tip_force_n] if o.tip_force_n else [])
              + o.extra_plant_args)
        start("slave", ["--robot", o.robot_file] + (["--uncalibrated"] if o.uncalibrated else [])
              + (["--compensate", o.compensate] if o.compensate else []) + o.extra_slave_args)
        if o.viz:  # only subscribes: nothing waits for it, and the session goes on if it dies
            from teleop.viz import VizProcess
            viz = VizProcess(o.robot_file, [loopback_endpoint(ports[n]) for n in names], free_port(), env=env)
            print(f"teleop session: viewer at {viz.url}", file=log)
        t_wait = time.monotonic()
        while not (mon.plant_seen and mon.slave_seen):
            mon.poll()
            if stop.wait(MONITOR_POLL_S):
                break
            for n, p in procs.items():
                if p.poll() is not None:
                    raise TeleopError(f"{n} exited early with status {p.returncode}: {p.stderr.read().strip()[-500:]}")
            if time.monotonic() - t_wait > READY_TIMEOUT_S:
                raise TeleopError(f"slave/plant not up within {READY_TIMEOUT_S:g} s")
        start("master", ["--robot", o.robot_file, "--master", o.master] + o.extra_master_args)
        t_wait = time.monotonic()
        while not mon.master_seen and not stop.is_set():  # the session's seconds count from the master's first sample
            mon.poll()
            if procs["master"].poll() is not None:
                break  # a master that ends at once (an empty trial) still gets its summary
            if time.monotonic() - t_wait > READY_TIMEOUT_S:
                raise TeleopError(f"master not publishing within {READY_TIMEOUT_S:g} s")
            stop.wait(MONITOR_POLL_S)
        t_end = time.monotonic() + o.seconds
        t_check = 0.0
        while time.monotonic() < t_end and not stop.is_set():
            stop.wait(min(MONITOR_POLL_S, max(0.0, t_end - time.monotonic())))
            mon.poll()
            if time.monotonic() - t_check < 0.1:
                continue
            t_check = time.monotonic()
            for n, p in procs.items():
                if p.poll() is not None and n != "master":
                    raise TeleopError(f"{n} exited early with status {p.returncode}: {p.stderr.read().strip()[-500:]}")
    finally:
        if viz is not None:
            viz.interrupt()
        order = [n for n in ("slave", "plant", "master", "logger") if n in procs]
        t0 = time.monotonic()
        for n in order:
            if procs[n].poll() is None:
                procs[n].send_signal(signal.SIGINT)
        for n in order:
            p = procs[n]
            try:
                out, err = p.communicate(timeout=max(0.1, STOP_TIMEOUT_S + 3.0 - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
                print(f"teleop session: {n} did not stop within {STOP_TIMEOUT_S:g} s after SIGINT; killed", file=log)
            stop_times[n] = time.monotonic() - t0
            outputs[n] = (out, err)
            mon.poll()
        t_drain = time.monotonic() + 0.05
        while time.monotonic() < t_drain:
            mon.poll()
            time.sleep(0.01)
        node.close()
        viz_summary = viz.stop() if viz is not None else None
    results = {n: parse_result(outputs[n][0]) for n in outputs}
    for n, (_, err) in outputs.items():
        if err.strip() and procs[n].returncode not in (0, None):
            print(f"teleop session: {n} (status {procs[n].returncode}): {err.strip()[-800:]}", file=log)
    s = _summary(o, desc, mon, results, stop_times, {n: p.returncode for n, p in procs.items()})
    if viz_summary is not None:
        s["viz"] = viz_summary
    return s


def _summary(o, desc, mon: Monitor, results: dict, stop_times: dict, codes: dict) -> dict:
    slave = results.get("slave", {})
    st = mon.final_status.body if mon.final_status else slave
    loop = st.get("loop", {})
    pe = loop.get("period_error_us", {})
    published = {}
    for n in ("master", "slave", "plant"):
        published.update({f"{n}": results.get(n, {}).get("published_total", 0)})
    invalid_nodes = 0
    for n in ("slave", "plant"):
        for by in results.get(n, {}).get("invalid", {}).values():
            invalid_nodes += sum(by.values()) if isinstance(by, dict) else int(by)
    dropped = mon.dropped()
    summary = {
        "robot": desc.name,
        "seconds": o.seconds,
        "master": o.master,
        "calibrated": not o.uncalibrated,
        "loop_rate_hz": loop.get("rate_hz", float("nan")),
        "period_error_us": {"p50": pe.get("p50"), "p99": pe.get("p99"), "max": pe.get("max")},
        "periods_over_2ms_fraction": loop.get("periods_over_2ms_fraction"),
        "compute_us": loop.get("compute_us"),
        "work_us": loop.get("work_us"),
        "wake_lateness_us": loop.get("wake_lateness_us"),
        "latency_breakdown_us": loop.get("latency_breakdown_us"),
        "loop": {k: loop.get(k) for k in ("ticks", "rebases", "holds", "realtime")},
        "latency_us": {"p50": _pct_us(mon.latency_ns, 50), "p99": _pct_us(mon.latency_ns, 99),
                       "max": _pct_us(mon.latency_ns, 100), "n": len(mon.latency_ns)},
        "tracking_rms": {"position_m": _rms(mon.err_p), "angle_rad": _rms(mon.err_a),
                         "bending_angle_rad": _rms(mon.err_bend), "samples": len(mon.err_p)},
        "tracking_rms_tracker": {"position_m": _rms(mon.trk_p), "angle_rad": _rms(mon.trk_a),
                                 "samples": len(mon.trk_p)},
        "messages": {"published": sum(published.values()), "published_by_node": published,
                     "received_by_monitor": sum(mon.received.values()),
                     "invalid": invalid_nodes + mon.invalid.total,
                     "invalid_by_reason_monitor": {k: v for k, v in mon.invalid.by_reason.items() if v},
                     "dropped": int(sum(max(0, v) for v in dropped.values())), "dropped_by_topic": dropped},
        "slave": {"states": mon.states_seen, "counters": st.get("counters", {})},
        "stop_s": stop_times,
        "exit_codes": codes,
    }
    if mon.load_p or o.tip_force_n or o.compensate:
        comp = st.get("compensation", {})
        summary["tip_load"] = {"force_true_bds_n": mon.load_force, "compensate": o.compensate,
                               "error_rms": {"position_m": _rms(mon.load_p), "angle_rad": _rms(mon.load_a),
                                             "samples": len(mon.load_p)},
                               "compensation": comp,
                               "truth": results.get("plant", {}).get("tip_load", {})}
    if o.record:
        summary["record"] = results.get("logger", {})
    return summary


def format_summary(s: dict) -> str:
    def f(v, scale=1.0, fmt="{:.1f}"):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v * scale)

    pe, la, tr, tt, m = s["period_error_us"], s["latency_us"], s["tracking_rms"], s["tracking_rms_tracker"], s["messages"]
    rows = [
        ("robot", s["robot"] + (" (calibrated)" if s["calibrated"] else " (UNCALIBRATED controller)")),
        ("slave loop rate", f(s["loop_rate_hz"], fmt="{:.2f}") + " Hz"),
        ("period error p50 / p99 / max", f"{f(pe['p50'])} / {f(pe['p99'])} / {f(pe['max'])} us"),
        ("master-to-command latency p50 / p99", f"{f(la['p50'])} / {f(la['p99'])} us  ({la['n']} samples)"),
        ("tracking RMS vs target (true tip)", f"{f(tr['position_m'], 1e3, '{:.3f}')} mm, "
                                              f"{f(tr['angle_rad'], 180 / math.pi, '{:.2f}')} deg orientation, "
                                              f"{f(tr['bending_angle_rad'], 180 / math.pi, '{:.2f}')} deg bending"),
        ("tracking RMS vs target (tracker)", f"{f(tt['position_m'], 1e3, '{:.3f}')} mm, "
                                             f"{f(tt['angle_rad'], 180 / math.pi, '{:.2f}')} deg"),
        ("messages published / invalid / dropped", f"{m['published']} / {m['invalid']} / {m['dropped']}"),
        ("slave states", " -> ".join(s["slave"]["states"])),
    ]
    if "tip_load" in s:
        tl = s["tip_load"]
        er = tl["error_rms"]
        comp = tl.get("compensation") or {}
        rows.append(("tip load (true force, BDS)", ", ".join(f"{v:.3f}" for v in tl["force_true_bds_n"]) + " N"))
        rows.append((f"load error RMS ({tl['compensate'] or 'no'} compensation)",
                     f"{f(er['position_m'], 1e3, '{:.4f}')} mm, {f(er['angle_rad'], 180 / math.pi, '{:.4f}')} deg "
                     f"({er['samples']} samples; true tip vs the unloaded tip of the uncompensated command)"))
        if comp:
            rows.append(("compensator steps / errors / refused", f"{comp.get('steps')} / {comp.get('errors')} / "
                                                                 f"{comp.get('refused')}"))
    if "viz" in s:
        from teleop.viz import format_viz_summary
        rows.append(("viewer (teleop viz)", format_viz_summary(s["viz"])))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
