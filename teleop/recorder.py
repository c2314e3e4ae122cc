"""``teleop record``: a logger process writing every topic of ``cbr/<robot>/**`` to an MCAP file.

Minimal recording for issue 6 (issue 7 adds Foxglove schemas, metadata,
recovery, replay): one channel per key expression, registered when its first
message arrives, payloads written **unchanged** (byte-identical to what was
published), ``message_encoding`` ``cbr-binary-v1`` (docs/messages.md) or
``json`` (status), ``log_time`` the logger's receive time and
``publish_time`` the sender's ``t_send_ns`` (both CLOCK_MONOTONIC, ns),
``sequence`` the message's seq.  zstd chunks of ``CHUNK_BYTES`` (small, so a
killed logger loses little).  zenoh's callback only enqueues; a writer
thread does the disk I/O, so neither the control loops (other processes) nor
zenoh's threads wait for the disk.
"""

from __future__ import annotations

import math
import queue
import struct
import threading
from pathlib import Path

import cbr
from mcap.writer import CompressionType, Writer

from . import messages as msg
from .clock import StopFlag
from .errors import ConfigError
from .transport import Node, key_prefix, open_session

__all__ = ["CHUNK_BYTES", "run_recorder", "recording_metadata", "BINARY_ENCODING"]

CHUNK_BYTES = 64 * 1024
BINARY_ENCODING = "cbr-binary-v1"
_T_SEND = struct.Struct("<q")


def _dist_version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


def recording_metadata(desc, robot_file: str, session_params: dict[str, str] | None = None) -> dict[str, dict[str, str]]:
    """The metadata records of a recording: robot description, calibration, software, session parameters."""
    import platform

    import numpy

    try:
        toml_text = Path(robot_file).read_text()
    except OSError:
        toml_text = ""
    cal = {}
    for k, s in enumerate(desc.segments):
        cal[f"segments[{k}].kappa"] = repr(s.calibration.kappa)
        cal[f"segments[{k}].theta_lc_deg"] = repr(math.degrees(s.calibration.theta_lc_rad))
        cal[f"segments[{k}].plant_kappa"] = repr(s.plant_calibration.kappa)
        cal[f"segments[{k}].plant_theta_lc_deg"] = repr(math.degrees(s.plant_calibration.theta_lc_rad))
    return {
        "robot": {"name": desc.name, "file": str(robot_file), "description_toml": toml_text},
        "calibration": cal,
        "software": {"cbr": cbr.__version__, "python": platform.python_version(), "numpy": numpy.__version__,
                     "eclipse-zenoh": _dist_version("eclipse-zenoh"), "mcap": _dist_version("mcap"),
                     "message_schema_version": str(msg.SCHEMA_VERSION)},
        "session": {str(k): str(v) for k, v in (session_params or {}).items()},
    }


def run_recorder(config, prefix: str | None, robot_file: str, out: str, stop: StopFlag,
                 session_params: dict[str, str] | None = None) -> dict:
    desc = cbr.load_robot(robot_file)
    prefix = prefix or key_prefix(desc.name)
    path = Path(out)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = path.open("wb")
    except OSError as exc:
        raise ConfigError(f"cannot write the recording {str(path)!r}: {exc.strerror}") from None
    q: queue.SimpleQueue = queue.SimpleQueue()
    node = Node(open_session(config), prefix, "logger")
    node.subscribe_keys("**", lambda key, payload, t_rx: q.put((key, payload, t_rx)))
    w = Writer(fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
    w.start(profile="", library="cbr-teleop")
    for name, record in recording_metadata(desc, robot_file, session_params).items():
        w.add_metadata(name, record)
    schema_bin = w.register_schema("cbr.teleop.binary", "", b"")  # documented in docs/messages.md
    channels: dict[str, int] = {}
    counts: dict[str, int] = {}
    done = threading.Event()

    def writer() -> None:
        while not (done.is_set() and q.empty()):
            try:
                key, payload, t_rx = q.get(timeout=0.05)
            except queue.Empty:
                continue
            topic = key[len(prefix) + 1:] if key.startswith(prefix + "/") else key
            is_json = payload[:1] == b"{"
            cid = channels.get(key)
            if cid is None:
                cid = w.register_channel(key, "json" if is_json else BINARY_ENCODING, 0 if is_json else schema_bin)
                channels[key] = cid
            seq, t_send = 0, t_rx
            if not is_json and len(payload) >= msg.HEADER.size:
                _, _, _, seq, t_send = msg.HEADER.unpack_from(payload, 0)
            w.add_message(cid, log_time=t_rx, data=payload, publish_time=t_send, sequence=seq & 0xFFFFFFFF)
            counts[topic] = counts.get(topic, 0) + 1

    th = threading.Thread(target=writer, name="mcap-writer", daemon=True)
    th.start()
    try:
        while not stop.wait(0.1):
            pass
    finally:
        node.close()
        done.set()
        th.join(timeout=5.0)
        w.finish()
        fh.close()
    return {"path": str(path), "messages": counts, "published": {}}
