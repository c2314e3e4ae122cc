"""``teleop record``: a logger process writing every topic of ``cbr/<robot>/**`` to an MCAP file.

What the file holds and how it is written is :mod:`teleop.recording.writer` (docs/messages.md,
"Recording"); this is the process around it: the zenoh subscription, the metadata records
(:func:`recording_metadata`: robot description, calibration, software, session), the default path.

Threads: zenoh's callback only enqueues ``(key, payload, t_receive_ns)``; a writer thread encodes and
does the disk I/O, so neither the control loops (other processes) nor zenoh's threads wait for the disk.
A logger killed with SIGKILL leaves every message received more than ``FLUSH_INTERVAL_S`` (plus the
writer's lag, well under 1 ms) before the kill readable (``teleop recover``).  A clean stop
(SIGINT/SIGTERM) waits until the traffic has been quiet for ``LINGER_QUIET_S`` (at most
``LINGER_MAX_S``), so the last messages of nodes stopped at the same moment are recorded, then writes
the summary section.
"""

from __future__ import annotations

import gc
import importlib.metadata
import math
import platform
import queue
import select
import threading
import time
from datetime import datetime
from pathlib import Path

import numpy

import cbr
import cbr.robots as robots
import teleop.messages as msg
from teleop.clock import Histogram, StopFlag
from teleop.errors import ConfigError
from teleop.recording.channels import BINARY_ENCODING
from teleop.recording.writer import DERIVED_MAX_HZ, FLUSH_INTERVAL_S, RecordingWriter
from teleop.transport import Node, key_prefix, open_session

__all__ = ["run_recorder", "recording_metadata", "default_recording_path", "LINGER_QUIET_S", "LINGER_MAX_S",
           "READY_LINE", "wait_ready"]

#: A clean stop records until no message arrived for this long (s) ...
LINGER_QUIET_S = 0.15
#: ... but for at most this long after the stop signal (s).
LINGER_MAX_S = 1.0
#: ``teleop record`` prints this line on stdout once it is subscribed (``teleop session`` waits for it
#: before starting the other nodes, so their first messages are recorded).
READY_LINE = "TELEOP_RECORDER_READY"


# ------------------------------------------------------------------ metadata, paths

def _dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def recording_metadata(desc, robot_file: str,
                       session_params: dict[str, str] | None = None) -> dict[str, dict[str, str]]:
    """The metadata records of a recording: robot description, calibration, software, session parameters."""
    try:
        toml_text = robots.resolve(robot_file).read_text()
    except OSError:
        toml_text = ""
    cal = {}
    # the controller's calibration as used: an --uncalibrated session ran kappa = 1, theta_Lc = 0 whatever
    # the description says (the description's values stay in description_toml)
    uncal = str((session_params or {}).get("uncalibrated", "")).lower() in ("true", "1", "yes")
    if uncal:
        cal["controller"] = "uncalibrated (--uncalibrated: Eq. 36, kappa = 1, theta_Lc = 0)"
    for k, s in enumerate(desc.segments):
        cal[f"segments[{k}].kappa"] = repr(1.0 if uncal else s.calibration.kappa)
        cal[f"segments[{k}].theta_lc_deg"] = repr(0.0 if uncal else math.degrees(s.calibration.theta_lc_rad))
        cal[f"segments[{k}].plant_kappa"] = repr(s.plant_calibration.kappa)
        cal[f"segments[{k}].plant_theta_lc_deg"] = repr(math.degrees(s.plant_calibration.theta_lc_rad))
    return {
        "robot": {"name": desc.name, "file": str(robot_file), "description_toml": toml_text},
        "calibration": cal,
        "software": {"cbr": cbr.__version__, "python": platform.python_version(), "numpy": numpy.__version__,
                     "eclipse-zenoh": _dist_version("eclipse-zenoh"), "mcap": _dist_version("mcap"),
                     "message_schema_version": str(msg.SCHEMA_VERSION),
                     "recording_format": f"raw {BINARY_ENCODING} + derived json (max {DERIVED_MAX_HZ:g} Hz)"},
        "session": {str(k): str(v) for k, v in (session_params or {}).items()},
    }


def default_recording_path(robot_name: str, directory: str | Path = "recordings",
                           now: datetime | None = None) -> Path:
    """``recordings/<YYYYmmdd-HHMMSS>_<robot>.mcap`` (robot name with characters outside ``[A-Za-z0-9_.-]``
    as ``_``)."""
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    return Path(directory) / f"{stamp}_{key_prefix(robot_name)[4:]}.mcap"


# ------------------------------------------------------------------ the logger node

def wait_ready(proc, timeout_s: float) -> bool:
    """Wait (at most ``timeout_s``, s) until the ``teleop record`` process ``proc`` (stdout a text pipe)
    prints :data:`READY_LINE`; False on timeout or when it exits first (the caller sees its exit status)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if select.select([proc.stdout], [], [], 0.05)[0]:
            line = proc.stdout.readline()
            if not line:
                return False
            if line.strip() == READY_LINE:
                return True
        elif proc.poll() is not None:
            return False
    return False


def run_recorder(config, prefix: str | None, robot_file: str, out: str | None, stop: StopFlag,
                 session_params: dict[str, str] | None = None, derived_max_hz: float = DERIVED_MAX_HZ,
                 on_ready=None) -> dict:
    """Record ``<prefix>/**`` to ``out`` (default :func:`default_recording_path`) until ``stop``.

    ``on_ready()`` is called once the subscription is declared (``teleop record`` prints :data:`READY_LINE`).

    Returns ``{path, messages (per topic), derived, undecodable, flushes, callback_us, writer_lag_us,
    write_us, max_queue, cpu_s}``: ``callback_us`` is the time zenoh's thread spends in the logger's
    callback (receive stamp to enqueued), ``writer_lag_us`` receive-to-written, ``write_us`` the
    writer's time per message, each {n, p50, p99, max} in microseconds (1-us bins).
    """
    desc = cbr.load_description(robot_file)
    prefix = prefix or key_prefix(desc.name)
    path = Path(out) if out else default_recording_path(desc.name)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = path.open("wb")
    except OSError as exc:
        raise ConfigError(f"cannot write the recording {str(path)!r}: {exc.strerror}") from None
    q: queue.SimpleQueue = queue.SimpleQueue()
    rec = RecordingWriter(fh, prefix, recording_metadata(desc, robot_file, session_params), derived_max_hz)
    last_rx = [time.monotonic_ns()]
    # 1-us histograms: constant memory however long the recording
    cb_hist, lag_hist, write_hist = Histogram(10_000), Histogram(200_000), Histogram(100_000)
    mono = time.monotonic_ns

    def on_sample(key: str, payload: bytes, t_rx: int) -> None:
        q.put((key, payload, t_rx))
        last_rx[0] = t_rx
        cb_hist.add_ns(mono() - t_rx)  # zenoh's thread in this callback: receive stamp to enqueued

    node = Node(open_session(config), prefix, "logger")
    node.subscribe_keys("**", on_sample)
    if on_ready is not None:
        on_ready()
    done = threading.Event()
    max_q = [0]
    errors: list[BaseException] = []
    flush_s = FLUSH_INTERVAL_S

    def writer() -> None:
        try:
            while not (done.is_set() and q.empty()):
                try:
                    key, payload, t_rx = q.get(timeout=flush_s / 2)
                except queue.Empty:
                    rec.maybe_flush()
                    continue
                t0 = time.monotonic_ns()
                rec.write(key, payload, t_rx)
                t1 = time.monotonic_ns()
                lag_hist.add_ns(t1 - t_rx)
                write_hist.add_ns(t1 - t0)
                n = q.qsize()
                if n > max_q[0]:
                    max_q[0] = n
                rec.maybe_flush(t1)
        except (OSError, ValueError) as exc:  # disk full, closed file: stop recording, report it
            errors.append(exc)

    gc.collect()
    gc.freeze()  # start-up's objects (cbr, numpy, zenoh) out of the collector's way: no 100 ms full collections
    th = threading.Thread(target=writer, name="mcap-writer", daemon=True)
    th.start()
    try:
        while not stop.wait(0.1):
            if errors:
                break
        t_stop = time.monotonic_ns()
        while time.monotonic_ns() - t_stop < LINGER_MAX_S * 1e9:
            if time.monotonic_ns() - last_rx[0] >= LINGER_QUIET_S * 1e9:
                break
            time.sleep(0.02)
    finally:
        node.close()
        done.set()
        th.join(timeout=5.0)
        if not errors:
            rec.finish()
        fh.close()
    if errors:
        raise ConfigError(f"recording {str(path)!r} stopped: {errors[0]}")
    return {"path": str(path), "messages": dict(rec.counts), "derived": dict(rec.derived_counts),
            "undecodable": dict(rec.undecodable), "flushes": rec.flushes, "max_queue": max_q[0],
            "callback_us": cb_hist.summary(), "writer_lag_us": lag_hist.summary(), "write_us": write_hist.summary(),
            "cpu_s": time.process_time(), "published": {}}
