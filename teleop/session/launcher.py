"""``teleop session``: master, slave and plant (and the logger) as separate processes, watched by a monitor.

:func:`run_session` allocates a free loopback port per node, starts every
node with ``--listen`` its own port and ``--connect`` the others' (a full
mesh, multicast scouting off), waits until the slave and the plant are up,
starts the master, lets it run ``seconds`` from its first sample, sends SIGINT to every node and
waits ``STOP_TIMEOUT_S`` for each (then kills it, and says so).

It watches the traffic itself (:class:`teleop.session.monitor.Monitor`, drained every ``MONITOR_POLL_S``
in the session's main thread).  Loop timing comes from the slave's final status, per-node counts from
the JSON line each node prints when it exits (``teleop.results.RESULT_PREFIX``); the summary
(:class:`teleop.session.summary.SessionSummary`) puts them together.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

import cbr
from cbr.robots import DEFAULT_ROBOT
from teleop.clock import StopFlag
from teleop.errors import TeleopError
from teleop.nodes.recorder import wait_ready
from teleop.results import parse_result
from teleop.session.monitor import MONITOR_POLL_S, Monitor
from teleop.session.summary import (
    Latency,
    LoopCounts,
    Messages,
    PeriodError,
    PoseRms,
    SessionSummary,
    SlaveReport,
    TipLoadReport,
    TipTracking,
)
from teleop.transport import Node, free_port, key_prefix, loopback_endpoint, make_config, open_session
from teleop.viz import VizProcess

__all__ = ["STOP_TIMEOUT_S", "READY_TIMEOUT_S", "SessionOptions", "run_session"]

STOP_TIMEOUT_S = 2.0
READY_TIMEOUT_S = 30.0


@dataclass
class SessionOptions:
    """What :func:`run_session` runs: ``seconds`` from the master's first sample, the robot file, the master
    device, the controller's calibration, an optional recording (``record``: the MCAP path), the viewer,
    extra command-line arguments per node, the plant's tip force and the slave's compensation."""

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


def _node_cmd(node: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "teleop.cli", node] + args


def run_session(o: SessionOptions, stop: StopFlag, log: TextIO = sys.stderr) -> SessionSummary:
    """Run a session; returns its summary (:class:`teleop.session.summary.SessionSummary`)."""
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
            # the logger subscribed before the others start: it records their first messages
            wait_ready(procs["logger"], READY_TIMEOUT_S)
        start("plant", ["--robot", o.robot_file] + (["--tip-force-n", o.tip_force_n] if o.tip_force_n else [])
              + o.extra_plant_args)
        start("slave", ["--robot", o.robot_file] + (["--uncalibrated"] if o.uncalibrated else [])
              + (["--compensate", o.compensate] if o.compensate else []) + o.extra_slave_args)
        if o.viz:  # only subscribes: nothing waits for it, and the session goes on if it dies
            viz = VizProcess(o.robot_file, [loopback_endpoint(ports[n]) for n in names], free_port(), env=env)
            viz.when_ready(lambda url: print(f"teleop session: viewer at {url}", file=log, flush=True))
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
    return _summary(o, desc, mon, results, stop_times, {n: p.returncode for n, p in procs.items()}, viz_summary)


def _invalid_total(by_kind: dict) -> int:
    """A node's invalid-message count from its result's ``invalid`` ({reason: n}, or {kind: {reason: n}})."""
    return sum(sum(by.values()) if isinstance(by, dict) else int(by) for by in by_kind.values())


def _summary(o: SessionOptions, desc, mon: Monitor, results: dict, stop_times: dict, codes: dict,
             viz: dict | None) -> SessionSummary:
    """The summary of a finished session: the monitor's figures, the slave's final status (its exit
    result if the final status never arrived) and every node's exit result."""
    slave = results.get("slave", {})
    status = mon.final_status.body if mon.final_status else slave
    loop = status.get("loop", {})
    published = {n: results.get(n, {}).get("published_total", 0) for n in ("master", "slave", "plant")}
    invalid_nodes = sum(_invalid_total(results.get(n, {}).get("invalid", {})) for n in ("slave", "plant"))
    dropped = mon.dropped()
    tip_load = None
    if mon.load_p or o.tip_force_n or o.compensate:
        tip_load = TipLoadReport(force_true_bds_n=mon.load_force, compensate=o.compensate,
                                 error_rms=PoseRms.of(mon.load_p, mon.load_a),
                                 compensation=status.get("compensation", {}),
                                 truth=results.get("plant", {}).get("tip_load", {}))
    return SessionSummary(
        robot=desc.name,
        seconds=o.seconds,
        master=o.master,
        calibrated=not o.uncalibrated,
        loop_rate_hz=loop.get("rate_hz", math.nan),
        period_error_us=PeriodError.from_loop(loop),
        periods_over_2ms_fraction=loop.get("periods_over_2ms_fraction"),
        compute_us=loop.get("compute_us"),
        work_us=loop.get("work_us"),
        wake_lateness_us=loop.get("wake_lateness_us"),
        latency_breakdown_us=loop.get("latency_breakdown_us"),
        loop=LoopCounts.from_loop(loop),
        latency_us=Latency.of_ns(mon.latency_ns),
        tracking_rms=TipTracking.of(mon.err_p, mon.err_a, mon.err_bend),
        tracking_rms_tracker=PoseRms.of(mon.trk_p, mon.trk_a),
        messages=Messages(published=sum(published.values()), published_by_node=published,
                          received_by_monitor=sum(mon.received.values()),
                          invalid=invalid_nodes + mon.invalid.total,
                          invalid_by_reason_monitor={k: v for k, v in mon.invalid.by_reason.items() if v},
                          dropped=int(sum(max(0, v) for v in dropped.values())), dropped_by_topic=dropped),
        slave=SlaveReport(states=mon.states_seen, counters=status.get("counters", {})),
        stop_s=stop_times,
        exit_codes=codes,
        tip_load=tip_load,
        record=results.get("logger", {}) if o.record else None,
        viz=viz,
    )
