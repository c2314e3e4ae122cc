"""``teleop replay FILE``: republish a recording's topics on zenoh with their recorded timing.

Every raw channel of the recording (the payloads as they were published; derived ``/...`` channels
are never republished) whose topic matches ``--topics`` is published again on its recorded key,
in file order (the order the logger received them), message ``i`` at the absolute deadline
``t_start + (log_time_i - log_time_window_start) / rate`` (CLOCK_MONOTONIC): the replay thread sleeps
until ``SPIN_NS`` before the deadline, then spins, so lateness never accumulates.  A reader thread
decompresses the file ahead of the deadlines (``READ_AHEAD`` messages), so chunk decoding does not
delay a message.  Options: ``--rate``, ``--loop``, ``--start``/``--end`` offsets (s from the
recording's first message), ``--topics`` globs; the space bar pauses and resumes (stdin a TTY),
``q`` stops; a progress bar on stderr (a TTY).  Replay waits (``--wait-subscriber``) for a
subscriber before the first message, so nothing is published into the void.

Per-message sinks (:data:`Sink`): ``run_replay(..., sinks=[f])`` calls ``f(key, payload,
log_time_ns)`` from the replay thread right after each publish (``--viz`` adds meshcat's).  A sink
must return quickly (tens of microseconds: hand heavy work to a thread of its own); one that raises
is dropped with a note on stderr and the replay goes on.

What-if replay (:func:`resimulate`, ``--resimulate``): the recording's master stream drives a new
live session (slave and plant processes, :func:`teleop.session.run_session`), possibly with another
robot file or the uncalibrated controller, and the new run's tracking error is reported beside the
recorded run's, computed from the file by the session's own :class:`~teleop.session.Monitor` (the
plant's true tip against the slave's target while following).
"""

from __future__ import annotations

import fnmatch
import gc
import math
import os
import queue
import select
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TextIO

import numpy as np
from tqdm import tqdm

import cbr
import cbr.robots as robots
import teleop.viz as viz
from cbr.robots import DEFAULT_ROBOT
from teleop.clock import Histogram, StopFlag, loop_thread_setup, restore_thread_scheduling, thread_scheduling
from teleop.errors import ConfigError, TeleopError
from teleop.recording import is_derived_topic
from teleop.recording.reader import open_scanner, read_summary
from teleop.session import Monitor, SessionOptions, run_session
from teleop.transport import Node, free_port, loopback_endpoint, make_config, open_session
from teleop.viz import VizProcess

__all__ = ["SPIN_NS", "READ_AHEAD", "Sink", "viz_sink", "viz_process", "recorded_robot_file", "ReplayOptions",
           "ReplayPlan", "plan_replay", "run_replay", "recorded_tracking", "resimulate", "format_resimulation",
           "MAX_RATE"]

#: Sleep until this long before a message's deadline, then spin (ns).
SPIN_NS = 200_000
#: Messages the reader thread keeps decoded ahead of the replay thread (about 1.5 s of a session).
READ_AHEAD = 4096
#: Largest --rate.
MAX_RATE = 1000.0
#: What-if replay: the new session runs this much longer than the master stream (s): the master
#: process's start-up (imports, reading the recording) counts in the session's time.
RESIM_STARTUP_S = 5.0
#: SCHED_FIFO priority of the replay thread (on the loop CPU, below the slave loop's, so a session's slave
#: on the same machine preempts it); best effort, off with TELEOP_REALTIME=0.
REPLAY_PRIORITY = 30
#: A sink: ``sink(key, payload, log_time_ns)``, called after each publish.
Sink = Callable[[str, bytes, int], None]
#: The progress bar: ``[####------]  t / duration s  x<rate>  <n> msgs[ loop k][ PAUSED (space: resume)]``.
_BAR_FORMAT = "[{bar:30}] {n:7.2f}/{total:.2f} s  {desc}"
#: Its terminal's size when the terminal reports none (a new pseudo-terminal's is 0 x 0).
_BAR_COLUMNS, _BAR_ROWS = 100, 24
_END = object()


@dataclass
class ReplayOptions:
    """``rate`` (x recorded speed, 0 < rate <= MAX_RATE), ``loop``, ``start_s``/``end_s`` (s from the first
    message; None: the end), ``topics`` (globs on the topic after ``cbr/<robot>/`` or on the whole key),
    ``progress``/``keyboard`` (None: when stderr / stdin is a TTY), ``wait_subscriber_s`` (s, 0: none)."""

    rate: float = 1.0
    loop: bool = False
    start_s: float = 0.0
    end_s: float | None = None
    topics: list[str] = field(default_factory=list)
    progress: bool | None = None
    keyboard: bool | None = None
    wait_subscriber_s: float = 5.0


@dataclass
class ReplayPlan:
    path: str
    prefix: str
    channels: dict[int, str]  # channel id -> key
    t_first_ns: int
    t_last_ns: int
    window_ns: tuple[int, int]
    counts: dict[str, int]


def _topic_of(key: str, prefix: str) -> str:
    return key[len(prefix) + 1:] if key.startswith(prefix + "/") else key


def plan_replay(path: str | Path, o: ReplayOptions) -> ReplayPlan:
    """Check the options against the file (complete, topics, window); one ConfigError naming what is wrong."""
    if not (isinstance(o.rate, (int, float)) and math.isfinite(o.rate) and 0 < o.rate <= MAX_RATE):
        raise ConfigError(f"--rate {o.rate}: expected 0 < rate <= {MAX_RATE:g}")
    if not (math.isfinite(o.start_s) and o.start_s >= 0):
        raise ConfigError(f"--start {o.start_s}: expected a time >= 0 s")
    if not (math.isfinite(o.wait_subscriber_s) and 0 <= o.wait_subscriber_s <= 3600):
        raise ConfigError(f"--wait-subscriber {o.wait_subscriber_s}: expected 0 <= seconds <= 3600")
    fh, sc = open_scanner(path)
    try:
        s = read_summary(fh, sc.size)
    finally:
        fh.close()
    if s is None:
        raise ConfigError(f"{str(path)!r}: no readable summary section (a truncated or damaged recording?); "
                          f"`teleop recover {path}` rewrites it into a complete file")
    stats, channels = s.statistics, s.channels
    raw = {cid: c.topic for cid, c in channels.items() if not is_derived_topic(c.topic)}
    if not raw:
        raise ConfigError(f"{str(path)!r}: no recorded topic to replay")
    keys = sorted(raw.values())
    parts = [k.split("/") for k in keys]
    common = 0
    while all(len(p) > common + 1 and p[common] == parts[0][common] for p in parts) and common < 2:
        common += 1
    if common == 0:
        raise ConfigError(f"{str(path)!r}: the recorded keys share no prefix ({', '.join(keys[:4])}): cannot replay")
    prefix = "/".join(parts[0][:common])
    if o.topics:
        sel = {cid: k for cid, k in raw.items()
               if any(fnmatch.fnmatchcase(_topic_of(k, prefix), g) or fnmatch.fnmatchcase(k, g) for g in o.topics)}
        if not sel:
            raise ConfigError(f"--topics {' '.join(o.topics)}: matches none of the recorded topics "
                              f"({', '.join(_topic_of(k, prefix) for k in keys)})")
    else:
        sel = raw
    t0, t1 = stats.message_start_time, stats.message_end_time
    dur = (t1 - t0) * 1e-9
    if o.start_s >= dur and dur > 0:
        raise ConfigError(f"--start {o.start_s}: expected 0 <= start < {dur:.3f} s (the recording's duration)")
    end_s = dur if o.end_s is None else o.end_s
    if not (math.isfinite(end_s) and (o.start_s < end_s or (o.end_s is None and dur == 0))):  # (one message: 0 s)
        raise ConfigError(f"--end {end_s}: expected a time after --start {o.start_s} s")
    counts = {_topic_of(k, prefix): int(stats.channel_message_counts.get(cid, 0)) for cid, k in sel.items()}
    return ReplayPlan(str(path), prefix, sel, t0, t1, (t0 + int(o.start_s * 1e9), t0 + int(min(end_s, dur) * 1e9)),
                      counts)


def _foreground_tty() -> bool:
    """stdin is a terminal, and not one whose background job this process is (changing the mode of the
    controlling terminal from a background job stops it with SIGTTOU)."""
    try:
        if not sys.stdin.isatty():
            return False
        fd = sys.stdin.fileno()
    except (OSError, ValueError):
        return False
    try:
        return os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:  # not this process's controlling terminal: no job control applies
        return True


class _Keyboard:
    """Space toggles pause, q quits (stdin in cbreak mode, restored on close)."""

    def __init__(self):
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)

    def keys(self) -> str:
        out = ""
        while select.select([self._fd], [], [], 0)[0]:
            c = os.read(self._fd, 1)
            if not c:
                break
            out += c.decode(errors="ignore")
        return out

    def close(self) -> None:
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)


class _ProgressBar(tqdm):
    """tqdm drawn by the replay thread alone: tqdm's monitor thread (which would wake up in the replay
    and take the GIL) stays off."""

    monitor_interval = 0


def _progress_bar(total_s: float, log: TextIO, show: bool) -> tqdm:
    """The replay's progress bar on ``log`` (nothing drawn unless ``show``); :func:`_draw` updates it."""
    try:
        size = os.get_terminal_size(log.fileno())
        columns, rows = size.columns or _BAR_COLUMNS, size.lines or _BAR_ROWS
    except (AttributeError, OSError, ValueError):
        columns, rows = _BAR_COLUMNS, _BAR_ROWS
    return _ProgressBar(total=total_s, file=log, disable=not show, bar_format=_BAR_FORMAT, ascii="-#",
                        ncols=columns, nrows=rows, leave=True)


def _draw(bar: tqdm, t_s: float, rate: float, n: int, paused: bool, loop: int) -> None:
    state = " PAUSED (space: resume)" if paused else ""
    lp = f" loop {loop + 1}" if loop else ""
    bar.n = t_s
    bar.set_description_str(f"x{rate:g}  {n} msgs{lp}{state}", refresh=False)
    bar.refresh()


def _replay_thread_setup(priority: int = REPLAY_PRIORITY) -> dict:
    """The calling thread on the loop CPU at SCHED_FIFO ``priority`` (best effort), garbage frozen.

    A thread that sleeps and spins to deadlines is late whenever another process runs on its CPU; on
    the loop CPU, real-time, the OS wakes it on time.  The reader thread runs there too, one priority
    lower: it decodes while the replay thread sleeps, and the replay thread preempts it at once (and
    waits at most one GIL switch interval for it), whereas a reader on a busy CPU could be preempted
    holding the GIL and stall the replay for the other process's time slice.  zenoh's threads stay off it.
    """
    # the slave loop's placement, below its priority: a slave on this machine preempts us
    return loop_thread_setup(realtime=True, priority=priority)


def run_replay(config, path: str | Path, o: ReplayOptions, stop: StopFlag, sinks: list[Sink] | None = None,
               log: TextIO = sys.stderr) -> dict:
    """Replay ``path`` (see the module docstring) until its end (or ``stop``, or ``q``).

    Returns ``{path, published (per topic), messages, loops, late_over_1ms, timing_error_us {n, p50, p99,
    max}, wall_s}``; the timing error is publish time minus deadline (us, 1-us bins), over every message.
    """
    plan = plan_replay(path, o)
    sinks = list(sinks or [])
    lo, hi = plan.window_ns
    span_ns = max(1, hi - lo)
    q: queue.Queue = queue.Queue(maxsize=READ_AHEAD)
    done = threading.Event()
    read_error: list[str] = []

    def reader() -> None:
        _replay_thread_setup(REPLAY_PRIORITY - 1)
        n_pass = 0
        while not done.is_set():
            fh, sc = open_scanner(plan.path)
            try:
                for ch, m in sc.messages():
                    if done.is_set():
                        return
                    key = plan.channels.get(ch.id)
                    if key is None or m.log_time < lo:
                        continue
                    if m.log_time > hi:
                        continue
                    q.put((key, m.data, m.log_time))
                if sc.stop_reason is not None and not sc.complete:
                    read_error.append(f"{plan.path!r}: {sc.stop_reason}")
                    break
            except OSError as exc:
                read_error.append(f"{plan.path!r}: {exc.strerror}")
                break
            finally:
                fh.close()
            q.put(_END)
            n_pass += 1
            if not o.loop:
                break
        q.put(_END)

    node = Node(open_session(config), plan.prefix, "replay")
    topics = {key: _topic_of(key, plan.prefix) for key in plan.channels.values()}
    for topic in topics.values():
        node.declare(topic, drop=False)  # a slow subscriber delays the replay rather than losing messages
    th = threading.Thread(target=reader, name="replay-reader", daemon=True)
    th.start()
    show = sys.stderr.isatty() if o.progress is None else o.progress
    kb = None
    if (_foreground_tty() if o.keyboard is None else o.keyboard):
        try:
            kb = _Keyboard()
        except (OSError, ValueError, termios.error):
            kb = None
    bar = None
    saved_sched = thread_scheduling()
    rt = _replay_thread_setup(REPLAY_PRIORITY)
    errs = Histogram(100_000)  # 1-us bins: constant memory however long (or often looped) the replay
    n = loops = late = 0
    paused = quit_ = False
    t_wall0 = time.monotonic()
    try:
        if o.wait_subscriber_s > 0:
            # the first subscriber of any topic (one of cbr/<robot>/** matches every topic at once); then a
            # moment for the other topics' declarations to arrive
            names = sorted(topics.values())
            t_end = time.monotonic() + o.wait_subscriber_s
            first = None
            while first is None and time.monotonic() < t_end and not stop.is_set():
                first = next((t for t in names if node.wait_matched(t, 0.001, stop)), None)
            if first is not None:
                for t in names:
                    if t != first:
                        node.wait_matched(t, 0.05, stop)
            else:
                print(f"teleop replay: no subscriber within {o.wait_subscriber_s:g} s; replaying anyway", file=log)
        # the read-ahead filled before the clock starts; no cyclic garbage collection while replaying (the
        # reader's records hold no cycles, and a full collection would stop every thread for milliseconds)
        t_fill = time.monotonic() + 2.0
        while q.qsize() < READ_AHEAD - 1 and th.is_alive() and time.monotonic() < t_fill:
            time.sleep(0.005)
        bar = _progress_bar(span_ns * 1e-9, log, show)
        gc_was = gc.isenabled()
        gc.disable()
        publish = node.publish
        mono = time.monotonic_ns
        t_start = mono() + 2_000_000
        last_draw = 0
        t_now_s = 0.0
        while not stop.is_set() and not quit_:
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:  # the reader is behind (or stuck on a slow disk): check stop and wait on
                continue
            if item is _END:
                if read_error:
                    raise ConfigError(read_error[0])
                loops += 1
                if not o.loop or not th.is_alive() and q.empty():
                    break
                t_start = mono() + 2_000_000
                continue
            key, data, t_log = item
            deadline = t_start + int((t_log - lo) / o.rate)
            while True:
                now = mono()
                rem = deadline - now
                if rem > 2_000_000 or paused:
                    if kb is not None:
                        for c in kb.keys():
                            if c == " ":
                                paused = not paused
                                if paused:
                                    t_pause = mono()
                                else:
                                    shift = mono() - t_pause
                                    t_start += shift
                                    deadline += shift
                            elif c in "qQ":
                                quit_ = True
                    if show and now - last_draw > 100_000_000:
                        last_draw = now
                        _draw(bar, t_now_s, o.rate, n, paused, loops)
                    if quit_ or stop.is_set():
                        break
                    if paused:
                        time.sleep(0.02)
                        continue
                    rem = deadline - mono()
                if rem > SPIN_NS:
                    time.sleep(min(rem - SPIN_NS, 20_000_000) * 1e-9)
                    continue
                while mono() < deadline:
                    pass
                break
            if quit_ or stop.is_set():
                break
            t_pub = mono()
            publish(topics[key], data)
            err = t_pub - deadline
            errs.add_ns(max(0, err))
            if err > 1_000_000:
                late += 1
            n += 1
            t_now_s = (t_log - lo) * 1e-9
            for s in list(sinks):
                try:
                    s(key, data, t_log)
                except Exception as exc:  # noqa: BLE001 - a sink (viewer) failing must not stop the replay
                    sinks.remove(s)
                    print(f"teleop replay: a sink failed and was dropped: {type(exc).__name__}: {exc}", file=log)
    finally:
        restore_thread_scheduling(saved_sched)
        if "gc_was" in locals() and gc_was:
            gc.enable()
        done.set()
        while True:  # unblock the reader
            try:
                q.get_nowait()
            except queue.Empty:
                break
        if kb is not None:
            kb.close()
        if bar is not None:
            bar.close()  # the last state stays on the terminal
        for s in sinks:
            close = getattr(s, "close", None)
            if callable(close):
                close()
        node.close()
    return {"path": plan.path, "published": dict(node.published), "messages": n, "loops": loops,
            "late_over_1ms": late, "timing_error_us": errs.summary(), "wall_s": time.monotonic() - t_wall0,
            "realtime": rt}


# ------------------------------------------------------------------ what-if replay

def _rms(v: list[float]) -> float:
    return math.sqrt(sum(x * x for x in v) / len(v)) if v else float("nan")


def _chain(first, rest):
    if first is not None:
        yield first
    yield from rest


def recorded_tracking(path: str | Path) -> dict:
    """The recorded run's figures as the session's :class:`~teleop.session.Monitor` computes them live.

    The file's raw messages go through a Monitor in their recorded order (its definitions: the plant's
    true tip, and the tracker, against the slave's target while FOLLOWING; master-to-command latency).
    Returns ``tracking_rms`` {position_m, angle_rad, bending_angle_rad, samples}, ``tracking_rms_tracker``
    {position_m, angle_rad, samples}, ``latency_us`` {p50, p99, n}, ``slave`` {states},
    ``master_span_s`` (s), ``robot_file`` (the recorded one, None if it is not here) and ``calibrated``.
    """
    plan = plan_replay(path, ReplayOptions())
    fh, sc = open_scanner(path)
    node = None
    m_first = m_last = None
    try:
        it = sc.messages()
        first = next(it, None)  # the metadata records come first: the recorded robot
        md = {m.name: dict(m.metadata) for m in sc.metadata}
        robot_file = md.get("robot", {}).get("file")
        robot_file = robot_file if robot_file and robots.resolve(robot_file).is_file() else None
        node = Node(open_session(make_config([], [])), plan.prefix, "recorded")
        mon = Monitor(node, cbr.load_description(robot_file or DEFAULT_ROBOT))
        for ch, m in _chain(first, it):
            if is_derived_topic(ch.topic):
                continue
            mon.on_message(ch.topic, m.data)
            if ch.topic.endswith("/master/pose"):
                m_first = m.log_time if m_first is None else m_first
                m_last = m.log_time
    finally:
        fh.close()
        if node is not None:
            node.close()
    if sc.stop_reason is not None and not sc.complete:
        raise ConfigError(f"{str(path)!r}: {sc.stop_reason}; `teleop recover` rewrites it")
    if m_first is None:
        raise ConfigError(f"{str(path)!r}: no master stream (.../master/pose) to resimulate")
    lat = np.asarray(mon.latency_ns, dtype=float) / 1e3
    return {"tracking_rms": {"position_m": _rms(mon.err_p), "angle_rad": _rms(mon.err_a),
                             "bending_angle_rad": _rms(mon.err_bend), "samples": len(mon.err_p)},
            "tracking_rms_tracker": {"position_m": _rms(mon.trk_p), "angle_rad": _rms(mon.trk_a),
                                     "samples": len(mon.trk_p)},
            "latency_us": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                           "p99": float(np.percentile(lat, 99)) if lat.size else None, "n": int(lat.size)},
            "slave": {"states": mon.states_seen}, "master_span_s": (m_last - m_first) * 1e-9,
            "robot_file": robot_file,
            "calibrated": md.get("session", {}).get("uncalibrated", "False") != "True"}


def resimulate(path: str | Path, stop: StopFlag, robot_file: str | None = None, uncalibrated: bool = False,
               record: str | None = None, log: TextIO = sys.stderr) -> dict:
    """Drive a live slave and plant with the recording's master stream; the new and the recorded figures.

    Returns ``{recorded, new, robot_file, uncalibrated}``: ``recorded`` from :func:`recorded_tracking`,
    ``new`` the session summary of the new run (:meth:`teleop.session.SessionSummary.to_dict`).
    """
    rec = recorded_tracking(path)
    robot = robot_file or rec["robot_file"] or DEFAULT_ROBOT
    if not robots.resolve(robot).is_file():
        raise ConfigError(f"--robot {robot!r}: no such robot description file")
    span = rec["master_span_s"]
    if not (0 < span <= 86400):
        raise ConfigError(f"{str(path)!r}: master stream of {span:.3f} s; expected 0 < span <= 1 day")
    # the master streams the recording once (--seconds: then it stops and the slave holds, which is not
    # counted as tracking); the session's clock starts before the master process is up, hence the allowance
    new = run_session(SessionOptions(seconds=span + RESIM_STARTUP_S, robot_file=robot, master=str(path),
                                     uncalibrated=uncalibrated, record=record,
                                     extra_master_args=["--seconds", f"{span + 0.002:.6f}"]), stop, log=log)
    bad = {n: c for n, c in new.exit_codes.items() if c != 0}
    if bad:
        raise TeleopError(f"the resimulated session's nodes failed: {bad}")
    return {"recorded": rec, "new": new.to_dict(), "robot_file": robot, "uncalibrated": uncalibrated}


def format_resimulation(r: dict) -> str:
    """Recorded and new run side by side (tracking RMS against the target while following, latency)."""
    rec, new = r["recorded"], r["new"]

    def f(v, scale=1.0, fmt="{:.3f}"):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v * scale)

    deg = 180 / math.pi
    rows = [
        ("", "recorded", "resimulated"),
        ("robot file", str(rec["robot_file"] or "?"), r["robot_file"]),
        ("controller", "calibrated" if rec["calibrated"] else "uncalibrated",
         "uncalibrated" if r["uncalibrated"] else "calibrated"),
        ("tracking RMS, true tip (mm)", f(rec["tracking_rms"]["position_m"], 1e3),
         f(new["tracking_rms"]["position_m"], 1e3)),
        ("orientation RMS (deg)", f(rec["tracking_rms"]["angle_rad"], deg, "{:.2f}"),
         f(new["tracking_rms"]["angle_rad"], deg, "{:.2f}")),
        ("bending angle RMS (deg)", f(rec["tracking_rms"]["bending_angle_rad"], deg, "{:.2f}"),
         f(new["tracking_rms"]["bending_angle_rad"], deg, "{:.2f}")),
        ("tracking RMS, tracker (mm)", f(rec["tracking_rms_tracker"]["position_m"], 1e3),
         f(new["tracking_rms_tracker"]["position_m"], 1e3)),
        ("samples (following)", str(rec["tracking_rms"]["samples"]), str(new["tracking_rms"]["samples"])),
        ("latency p50 / p99 (us)",
         f"{f(rec['latency_us']['p50'], fmt='{:.0f}')} / {f(rec['latency_us']['p99'], fmt='{:.0f}')}",
         f"{f(new['latency_us']['p50'], fmt='{:.0f}')} / {f(new['latency_us']['p99'], fmt='{:.0f}')}"),
        ("slave states", " -> ".join(rec["slave"]["states"]), " -> ".join(new["slave"]["states"])),
    ]
    a = max(len(x[0]) for x in rows)
    b = max(len(x[1]) for x in rows)
    out = [f"{x:<{a}}  {y:>{b}}  {z}" for x, y, z in rows]
    e0, e1 = rec["tracking_rms"]["position_m"], new["tracking_rms"]["position_m"]
    if e0 and e1 and math.isfinite(e0) and math.isfinite(e1):
        out.append(f"{'difference':<{a}}  {'':>{b}}  {f(e1 - e0, 1e3, '{:+.3f}')} mm "
                   f"({e1 / e0:.2f}x the recorded error)")
    return "\n".join(out)


def recorded_robot_file(path: str | Path) -> str:
    """The robot file named by the recording's ``robot`` metadata record if it exists here, else the default."""
    fh, sc = open_scanner(path)
    try:
        for _ in sc.messages():  # the metadata records come before the first message
            break
    finally:
        fh.close()
    f = next((dict(m.metadata).get("file") for m in sc.metadata if m.name == "robot"), None)
    return f if f and robots.resolve(f).is_file() else DEFAULT_ROBOT


def viz_process(robot_file: str | None, path: str | Path, replay_port: int):
    """``teleop viz`` as its own process (``--viz``), subscribed to the replay's listen port ``replay_port``:
    it draws at its own rate and never takes the replay's GIL.  ``stop()`` it after the replay."""
    return VizProcess(robot_file or recorded_robot_file(path), [loopback_endpoint(replay_port)], free_port())


def viz_sink(robot_file: str | None, path: str | Path) -> Sink:
    """A sink drawing the replayed messages in meshcat (``--viz``): teleop.viz's scene fed in-process.

    The scene draws at its own rate in its own thread (latest message per topic), so the replay thread
    only hands payloads over.  ``robot_file`` defaults to the recording's robot.  The sink's ``close()``
    stops the drawing thread and the meshcat server.
    """
    robot = robot_file or recorded_robot_file(path)
    server = viz.MeshcatServer(0)
    client = viz.MeshcatClient(server.zmq_url, viz.ZMQ_TIMEOUT_S, web_url=server.web_url)
    node = viz.VizNode(viz.RobotScene(cbr.load_description(robot), client))
    node.start()
    print(f"teleop replay: viewer at {server.web_url}", file=sys.stderr)

    def sink(key: str, payload: bytes, log_time_ns: int) -> None:
        node.submit_payload(key, payload)

    def close() -> None:
        node.stop()
        client.close()
        server.close()

    sink.close = close  # type: ignore[attr-defined]
    return sink
