"""``teleop record``: a logger process writing every topic of ``cbr/<robot>/**`` to an MCAP file.

What a recording holds (docs/messages.md, "Recording"):

* **Raw channels**, one per key expression (``cbr/<robot>/<topic>``), registered when the key's first
  message arrives: the payloads **unchanged** (byte-identical to what was published, which is what
  ``teleop replay`` republishes).  Binary topics have ``message_encoding`` ``cbr-binary-v1`` and a
  schema record of encoding ``cbr-layout-v1`` (``LAYOUT_SCHEMA_ENCODING``) whose data is a JSON
  document giving the byte layout of the message (every field's name, type, offset, count and unit,
  the trailing vector, the total size); the slave's status is ``json`` with a JSON Schema.
  ``log_time`` is the logger's receive time, ``publish_time`` the sender's ``t_send_ns`` (both
  CLOCK_MONOTONIC, ns), ``sequence`` the message's seq (low 32 bits).
* **Derived channels** (topics starting with ``/``, which no zenoh key does, and channel metadata
  ``cbr.derived_from``), JSON with JSON Schemas, so that generic MCAP readers and Foxglove show the
  data: ``/decoded/<topic>`` (every field of a binary message, decoded) and Foxglove's well-known
  ``foxglove.PoseInFrame`` (``/foxglove/tip_pose``, ``/foxglove/target_pose``,
  ``/foxglove/tracker_pose``, ``/foxglove/master_pose``) and ``foxglove.FrameTransforms``
  (``/foxglove/tf``: world -> tip, world -> target, world -> tracker).  They are **decimated** to at most
  ``DERIVED_MAX_HZ`` per source key (the 1 kHz topics would otherwise triple the file and the
  logger's CPU); the raw channels keep every message.

Chunks are zstd-compressed, closed when they reach ``CHUNK_BYTES`` or ``FLUSH_INTERVAL_S`` after the
last flush, whichever comes first, and handed to the OS at once: a logger killed with SIGKILL leaves
every message received more than ``FLUSH_INTERVAL_S`` (plus the writer's lag, well under 1 ms)
before the kill readable (``teleop recover`` rewrites such a file into a complete one).  A clean
stop (SIGINT/SIGTERM) waits until the traffic has been quiet for ``LINGER_QUIET_S`` (at most
``LINGER_MAX_S``), so the last messages of nodes stopped at the same moment are recorded, then
writes the summary section.

Threads: zenoh's callback only enqueues ``(key, payload, t_receive_ns)``; a writer thread encodes and
does the disk I/O, so neither the control loops (other processes) nor zenoh's threads wait for the disk.
"""

from __future__ import annotations

import json
import math
import queue
import struct
import threading
import time
import zlib
from datetime import datetime
from pathlib import Path
from typing import BinaryIO

import cbr
import cbr.robots as robots
import teleop.messages as msg
from teleop.clock import Histogram, StopFlag
from teleop.errors import ConfigError, DecodeError
from teleop.transport import (
    TOPIC_BASE_CMD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    TOPIC_TRACKER,
    Node,
    key_prefix,
    open_session,
)

__all__ = ["CHUNK_BYTES", "FLUSH_INTERVAL_S", "DERIVED_MAX_HZ", "BINARY_ENCODING", "LAYOUT_SCHEMA_ENCODING",
           "DERIVED_META_KEY", "RecordingWriter", "run_recorder", "recording_metadata", "default_recording_path",
           "layout_schema", "is_derived_topic", "LINGER_QUIET_S", "LINGER_MAX_S", "READY_LINE", "wait_ready"]

#: A chunk is closed when its uncompressed records exceed this many bytes ...
CHUNK_BYTES = 64 * 1024
#: ... or this long (s) after the last flush, whichever comes first (a SIGKILL loses at most this much).
FLUSH_INTERVAL_S = 0.05
#: Derived (decoded / Foxglove) messages per source key, at most this rate (Hz); 0 turns them off.
DERIVED_MAX_HZ = 100.0
#: A clean stop records until no message arrived for this long (s) ...
LINGER_QUIET_S = 0.15
#: ... but for at most this long after the stop signal (s).
LINGER_MAX_S = 1.0
BINARY_ENCODING = "cbr-binary-v1"
#: ``teleop record`` prints this line on stdout once it is subscribed (``teleop session`` waits for it
#: before starting the other nodes, so their first messages are recorded).
READY_LINE = "TELEOP_RECORDER_READY"
#: Schema encoding of the raw binary channels: JSON describing the byte layout (see :func:`layout_schema`).
LAYOUT_SCHEMA_ENCODING = "cbr-layout-v1"
#: Channel metadata key of a derived channel: the key expression it is derived from.
DERIVED_META_KEY = "cbr.derived_from"
#: Frame of the poses (docs/messages.md: the world, i.e. the base URDF's root) and of the master's device.
FRAME_BASE = "world"
FRAME_DEVICE = "device"
_JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def is_derived_topic(topic: str) -> bool:
    """A derived channel's topic starts with ``/`` (no zenoh key expression does)."""
    return topic.startswith("/")


# ------------------------------------------------------------------ layouts of the binary messages

# (name, struct code, count, unit, meaning); pad bytes as ("", "x", n, "", "")
_HEADER_FIELDS = (
    ("version", "B", 1, "", "schema version, 1"),
    ("kind", "B", 1, "", "1 master, 2 command, 3 state, 4 tracker, 6 load"),
    ("count", "H", 1, "", "number of trailing float64 values"),
    ("seq", "Q", 1, "", "per publisher and topic, from 0"),
    ("t_send_ns", "q", 1, "ns", "sender's CLOCK_MONOTONIC at encoding"),
)
_BODIES = {
    msg.MessageKind.MASTER: ("MasterSample", (
        ("t_sample_ns", "q", 1, "ns", "device sample time, CLOCK_MONOTONIC"),
        ("position_m", "d", 3, "m", "handle position in the device frame"),
        ("quaternion", "d", 4, "", "handle orientation (w, x, y, z), unit norm"),
        ("buttons", "B", 1, "", "bit 0 operator present, bit 1 clutch"),
        ("", "x", 7, "", "padding"),
    ), None),
    msg.MessageKind.COMMAND: ("JointCommand", (
        ("master_seq", "Q", 1, "", "seq of the master sample answered"),
        ("master_t_send_ns", "q", 1, "ns", "t_send_ns of the master sample answered"),
        ("state", "B", 1, "", "0 idle, 1 aligning, 2 following, 3 clutched, 4 hold"),
        ("", "x", 3, "", "padding"),
        ("limit_flags", "I", 1, "", "1 velocity, 2 acceleration, 4 bending, 8 stroke, 16 non-finite, 32 watchdog, "
                                   "64 plant lost, 128 base joint limit, 256 IK error (docs/messages.md)"),
        ("target_position_m", "d", 3, "m", "operator's scaled target position, world frame"),
        ("target_quaternion", "d", 4, "", "target orientation (w, x, y, z)"),
    ), ("values", "m", "q in m, segment-major (or base joints)")),
    msg.MessageKind.STATE: ("PlantState", (
        ("command_seq", "Q", 1, "", "seq of the command applied"),
        ("n_segments", "H", 1, "", "K"),
        ("n_base", "H", 1, "", "B, base joints"),
        ("", "x", 4, "", "padding"),
        ("tip_position_m", "d", 3, "m", "true tip position, world frame"),
        ("tip_quaternion", "d", 4, "", "true tip orientation (w, x, y, z)"),
    ), ("values", "m, rad", "q_m[3K] applied, bending_rad[2K], then base_q[B] (m or rad); count = 5K + B")),
    msg.MessageKind.TRACKER: ("TrackerMeasurement", (
        ("t_measure_ns", "q", 1, "ns", "measurement time, CLOCK_MONOTONIC"),
        ("position_m", "d", 3, "m", "measured tip position, world frame"),
        ("quaternion", "d", 4, "", "measured tip orientation (w, x, y, z)"),
    ), None),
    msg.MessageKind.LOAD: ("LoadSample", (
        ("command_seq", "Q", 1, "", "seq of the command applied"),
        ("tip_position_m", "d", 3, "m", "true (loaded) tip position, world frame"),
        ("tip_quaternion", "d", 4, "", "true tip orientation (w, x, y, z)"),
        ("reference_position_m", "d", 3, "m", "unloaded tip for the uncompensated command, world frame"),
        ("reference_quaternion", "d", 4, "", "its orientation (w, x, y, z)"),
    ), ("values", "N, m, N", "tau_measured_n[3K], q_of_tau_m[3K], force_true_bds_n[3]; count = 6K + 3")),
}
_TYPE_NAMES = {"B": "uint8", "H": "uint16", "I": "uint32", "Q": "uint64", "q": "int64", "d": "float64"}


def layout_schema(kind: int) -> tuple[str, bytes]:
    """``(schema name, schema data)`` of a binary message kind: its byte layout as JSON (docs/messages.md).

    ``fields`` lists every field with ``offset`` (bytes), ``type`` (``uint8`` ... ``float64``), ``count``
    and ``unit``; ``trailing`` (or null) is the float64 vector of ``count`` values after ``fixed_size``
    bytes; ``struct`` is the fixed part as a Python :mod:`struct` format.  Unknown kinds get the header only.
    """
    name, body, trailing = _BODIES.get(kind, (f"Kind{int(kind)}", (), None))  # unknown here: the header only
    fields, fmt, off = [], "<", 0
    for fname, code, n, unit, doc in _HEADER_FIELDS + body:
        size = struct.calcsize("<" + code) * n
        fmt += (f"{n}{code}" if n > 1 else code)
        if code != "x":
            fields.append({"name": fname, "type": _TYPE_NAMES[code], "offset": off, "count": n, "unit": unit,
                           "description": doc})
        off += size
    doc = {
        "$comment": "cbr teleop binary message layout (docs/messages.md); payloads are the published bytes",
        "name": f"cbr.teleop.{name}",
        "message_encoding": BINARY_ENCODING,
        "byte_order": "little",
        "kind": int(kind),
        "struct": fmt,
        "fixed_size": off,
        "fields": fields,
        "trailing": None if trailing is None else {"name": trailing[0], "type": "float64", "count_field": "count",
                                                   "offset": off, "unit": trailing[1], "description": trailing[2]},
    }
    return f"cbr.teleop.{name}", json.dumps(doc, indent=1).encode()


# ------------------------------------------------------------------ JSON Schemas (decoded, Foxglove)

def _num(unit: str = "", doc: str = "") -> dict:
    return {"type": "number", "description": f"{doc} ({unit})" if unit else doc}


def _vec(n: int, unit: str, doc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
            "description": f"{doc} ({unit})" if unit else doc}


def _int(doc: str) -> dict:
    return {"type": "integer", "description": doc}


def _obj(title: str, description: str, props: dict, required: list[str] | None = None) -> dict:
    return {"$schema": _JSON_SCHEMA_DIALECT, "title": title, "description": description, "type": "object",
            "properties": props, "required": list(props) if required is None else required}


_HDR_PROPS = {"seq": _int("per publisher and topic, from 0"), "t_send_ns": _int("sender's CLOCK_MONOTONIC, ns")}
_DECODED_SCHEMAS = {
    msg.MessageKind.MASTER: _obj("cbr.teleop.MasterSample.json", "master device sample, decoded", {
        **_HDR_PROPS, "t_sample_ns": _int("device sample time, ns"),
        "position_m": _vec(3, "m", "handle position, device frame"),
        "quaternion": _vec(4, "", "handle orientation w, x, y, z"),
        "operator_present": {"type": "boolean"}, "clutch": {"type": "boolean"}}),
    msg.MessageKind.COMMAND: _obj("cbr.teleop.JointCommand.json", "slave command, decoded", {
        **_HDR_PROPS, "master_seq": _int("master sample answered"), "master_t_send_ns": _int("its t_send_ns, ns"),
        "state": _int("0 idle, 1 aligning, 2 following, 3 clutched, 4 hold"),
        "limit_flags": _int("bit field, docs/messages.md"),
        "target_position_m": _vec(3, "m", "target position, world frame"),
        "target_quaternion": _vec(4, "", "target orientation w, x, y, z"),
        "values": {"type": "array", "items": {"type": "number"}, "description": "q (m) or base joints"}}),
    msg.MessageKind.STATE: _obj("cbr.teleop.PlantState.json", "plant state, decoded", {
        **_HDR_PROPS, "command_seq": _int("command applied"), "n_segments": _int("K"),
        "q_m": {"type": "array", "items": {"type": "number"}, "description": "applied q, 3K values (m)"},
        "bending_rad": {"type": "array", "items": {"type": "number"}, "description": "true bending, 2K (rad)"},
        "base_q": {"type": "array", "items": {"type": "number"}, "description": "applied base joints (m or rad)"},
        "tip_position_m": _vec(3, "m", "true tip position, world frame"),
        "tip_quaternion": _vec(4, "", "true tip orientation w, x, y, z")}),
    msg.MessageKind.TRACKER: _obj("cbr.teleop.TrackerMeasurement.json", "tracker measurement, decoded", {
        **_HDR_PROPS, "t_measure_ns": _int("measurement time, ns"),
        "position_m": _vec(3, "m", "measured tip position, world frame"),
        "quaternion": _vec(4, "", "measured orientation w, x, y, z")}),
}
_STATUS_SCHEMA = _obj("cbr.teleop.SlaveStatus", "slave status (docs/messages.md); further keys allowed", {
    "version": {"const": msg.SCHEMA_VERSION}, "kind": {"const": "status"}, **_HDR_PROPS,
    "state": {"type": "string", "description": "controller state name"}})
_STATUS_SCHEMA["additionalProperties"] = True

# Foxglove's well-known schemas (field names and structure as Foxglove defines them; the optional
# message_id / lineage fields are not used here)
_FG_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"]}
_FG_VEC3 = {"title": "foxglove.Vector3", "type": "object",
            "properties": {a: {"type": "number"} for a in "xyz"}, "required": list("xyz")}
_FG_QUAT = {"title": "foxglove.Quaternion", "type": "object",
            "properties": {a: {"type": "number"} for a in "xyzw"}, "required": list("xyzw")}
FOXGLOVE_POSE_IN_FRAME = {
    "$schema": _JSON_SCHEMA_DIALECT, "title": "foxglove.PoseInFrame", "type": "object",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "properties": {"timestamp": _FG_TIME, "frame_id": {"type": "string"},
                   "pose": {"title": "foxglove.Pose", "type": "object",
                            "properties": {"position": _FG_VEC3, "orientation": _FG_QUAT},
                            "required": ["position", "orientation"]}},
    "required": ["timestamp", "frame_id", "pose"]}
FOXGLOVE_FRAME_TRANSFORMS = {
    "$schema": _JSON_SCHEMA_DIALECT, "title": "foxglove.FrameTransforms", "type": "object",
    "description": "An array of FrameTransform messages",
    "properties": {"transforms": {"type": "array", "items": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _FG_TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _FG_VEC3, "rotation": _FG_QUAT},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}}},
    "required": ["transforms"]}

#: Foxglove topics: source topic -> (pose topic, frame, child frame in /foxglove/tf or None)
_FOXGLOVE_POSES = {
    TOPIC_STATE: ("/foxglove/tip_pose", FRAME_BASE, "tip"),
    TOPIC_Q_CMD: ("/foxglove/target_pose", FRAME_BASE, "target"),
    TOPIC_TRACKER: ("/foxglove/tracker_pose", FRAME_BASE, "tracker"),
    TOPIC_MASTER: ("/foxglove/master_pose", FRAME_DEVICE, None),
}
TF_TOPIC = "/foxglove/tf"
_KNOWN_BINARY = {TOPIC_MASTER: msg.MessageKind.MASTER, TOPIC_Q_CMD: msg.MessageKind.COMMAND,
                 TOPIC_BASE_CMD: msg.MessageKind.COMMAND, TOPIC_STATE: msg.MessageKind.STATE,
                 TOPIC_TRACKER: msg.MessageKind.TRACKER}
_DECODERS = {msg.MessageKind.MASTER: msg.decode_master, msg.MessageKind.COMMAND: msg.decode_command,
             msg.MessageKind.STATE: msg.decode_state, msg.MessageKind.TRACKER: msg.decode_tracker}


# foxglove.PoseInFrame / foxglove.FrameTransforms as JSON text, formatted in one call (repr of a finite
# float is a JSON number); a test parses them against the schemas above
_POSE_JSON = ('{{"timestamp":{{"sec":{},"nsec":{}}},"frame_id":"{}","pose":{{"position":{{"x":{!r},"y":{!r},'
              '"z":{!r}}},"orientation":{{"x":{!r},"y":{!r},"z":{!r},"w":{!r}}}}}}}')
_TF_JSON = ('{{"transforms":[{{"timestamp":{{"sec":{},"nsec":{}}},"parent_frame_id":"{}","child_frame_id":"{}",'
            '"translation":{{"x":{!r},"y":{!r},"z":{!r}}},"rotation":{{"x":{!r},"y":{!r},"z":{!r},"w":{!r}}}}}]}}')


def _decoded(kind: int, m) -> tuple[dict, tuple | None, int]:
    """The decoded message as a dict, the pose it carries (position, quaternion) and its time stamp (ns)."""
    if kind == msg.MessageKind.MASTER:
        return ({"seq": m.seq, "t_send_ns": m.t_send_ns, "t_sample_ns": m.t_sample_ns, "position_m": m.position_m,
                 "quaternion": m.quaternion, "operator_present": m.operator_present, "clutch": m.clutch},
                (m.position_m, m.quaternion), m.t_sample_ns)
    if kind == msg.MessageKind.COMMAND:
        return ({"seq": m.seq, "t_send_ns": m.t_send_ns, "master_seq": m.master_seq,
                 "master_t_send_ns": m.master_t_send_ns, "state": m.state, "limit_flags": m.limit_flags,
                 "target_position_m": m.target_position_m, "target_quaternion": m.target_quaternion,
                 "values": m.values}, (m.target_position_m, m.target_quaternion), m.t_send_ns)
    if kind == msg.MessageKind.STATE:
        return ({"seq": m.seq, "t_send_ns": m.t_send_ns, "command_seq": m.command_seq, "n_segments": m.n_segments,
                 "q_m": m.q_m, "bending_rad": m.bending_rad, "base_q": m.base_q, "tip_position_m": m.tip_position_m,
                 "tip_quaternion": m.tip_quaternion}, (m.tip_position_m, m.tip_quaternion), m.t_send_ns)
    return ({"seq": m.seq, "t_send_ns": m.t_send_ns, "t_measure_ns": m.t_measure_ns, "position_m": m.position_m,
             "quaternion": m.quaternion}, (m.position_m, m.quaternion), m.t_measure_ns)


def _dumps(d: dict) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode()


# ------------------------------------------------------------------ metadata, paths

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


def default_recording_path(robot_name: str, directory: str | Path = "recordings", now: datetime | None = None) -> Path:
    """``recordings/<YYYYmmdd-HHMMSS>_<robot>.mcap`` (robot name with characters outside ``[A-Za-z0-9_.-]`` as ``_``)."""
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    return Path(directory) / f"{stamp}_{key_prefix(robot_name)[4:]}.mcap"


# ------------------------------------------------------------------ MCAP records (a lean chunked writer)

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
_OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0D, 0x0E, 0x0F
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _map(d: dict[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


class _ChunkedMcapWriter:
    """MCAP (spec v0) with zstd chunks, message indexes and a full summary section, in few Python calls
    per message: a message is one ``struct.pack`` appended to the open chunk (mcap's own ``Writer``
    builds each record field by field: 3.5 us a message, which with the derived channels would not
    reach 100 k raw messages/s).  The output is read by ``mcap.reader`` (tests check it with CRCs on)."""

    def __init__(self, fh: BinaryIO, library: str, chunk_bytes: int):
        import zstandard

        self._fh = fh
        self._zstd = zstandard.ZstdCompressor(level=3)
        self._chunk_bytes = chunk_bytes
        self._pos = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._meta_index: list[bytes] = []
        self._chunk_index: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._n = self._n_meta = self._n_chunks = 0
        self._t_min = self._t_max = None
        self._buf = bytearray()
        self._index: dict[int, list[int]] = {}
        self._c_min = self._c_max = 0
        self._c_msgs = 0
        self._out(_MAGIC + _record(_OP_HEADER, _str("") + _str(library)))

    def _out(self, b: bytes) -> None:
        self._fh.write(b)
        self._pos += len(b)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = _record(_OP_METADATA, _str(name) + _map(data))
        self._meta_index.append(_record(_OP_METADATA_INDEX, struct.pack("<QQ", self._pos, len(rec)) + _str(name)))
        self._n_meta += 1
        self._out(rec)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = _record(_OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(encoding) + struct.pack("<I", len(data)) + data)
        self._schemas.append(rec)
        self._buf += rec  # in the chunk, before the messages that use it
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        cid = len(self._channels) + 1
        rec = _record(_OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _str(topic) + _str(message_encoding)
                      + _map(metadata))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._buf += rec
        return cid

    def add_message(self, cid: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        buf = self._buf
        idx = self._index.get(cid)
        if idx is None:
            idx = self._index[cid] = []
        idx.append(log_time)
        idx.append(len(buf))
        buf += _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, sequence, log_time, publish_time)
        buf += data
        self._counts[cid] += 1
        if self._c_msgs == 0:
            self._c_min = self._c_max = log_time
        elif log_time < self._c_min:
            self._c_min = log_time
        elif log_time > self._c_max:
            self._c_max = log_time
        self._c_msgs += 1
        if len(buf) > self._chunk_bytes:
            self.end_chunk()

    def end_chunk(self) -> None:
        """Write the open chunk (if it holds a message) and its message indexes."""
        if self._c_msgs == 0:
            return
        raw = bytes(self._buf)
        comp = self._zstd.compress(raw)
        body = (struct.pack("<QQQI", self._c_min, self._c_max, len(raw), zlib.crc32(raw)) + _str("zstd")
                + struct.pack("<Q", len(comp)))
        start = self._pos
        self._out(struct.pack("<BQ", _OP_CHUNK, len(body) + len(comp)) + body)
        self._out(comp)
        chunk_len = self._pos - start
        offsets, parts, off = [], [], self._pos
        for cid, idx in self._index.items():
            rec = _record(_OP_MESSAGE_INDEX, struct.pack(f"<HI{len(idx)}Q", cid, 8 * len(idx), *idx))
            offsets.append(struct.pack("<HQ", cid, off))
            off += len(rec)
            parts.append(rec)
        mi = b"".join(parts)
        self._out(mi)
        self._chunk_index.append(_record(_OP_CHUNK_INDEX, struct.pack("<QQQQI", self._c_min, self._c_max, start,
                                                                       chunk_len, 10 * len(offsets))
                                         + b"".join(offsets) + struct.pack("<Q", len(mi)) + _str("zstd")
                                         + struct.pack("<QQ", len(comp), len(raw))))
        self._n += self._c_msgs
        self._t_min = self._c_min if self._t_min is None else min(self._t_min, self._c_min)
        self._t_max = self._c_max if self._t_max is None else max(self._t_max, self._c_max)
        self._n_chunks += 1
        self._buf = bytearray()
        self._index = {}
        self._c_msgs = 0

    def flush(self) -> None:
        """End the open chunk and hand everything written to the OS (no fsync: a killed process keeps it)."""
        self.end_chunk()
        self._fh.flush()

    def finish(self) -> None:
        """Data end, the summary section (schemas, channels, statistics, chunk and metadata indexes, offsets), footer."""
        self.end_chunk()
        self._out(_record(_OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        groups = []
        stats = (struct.pack("<QHIIIIQQI", self._n, len(self._schemas), len(self._channels), 0, self._n_meta,
                             self._n_chunks, self._t_min or 0, self._t_max or 0, 10 * len(self._counts))
                 + b"".join(struct.pack("<HQ", c, n) for c, n in self._counts.items()))
        off = summary_start
        for op, recs in ((_OP_SCHEMA, self._schemas), (_OP_CHANNEL, self._channels),
                         (_OP_STATISTICS, [_record(_OP_STATISTICS, stats)]), (_OP_CHUNK_INDEX, self._chunk_index),
                         (_OP_METADATA_INDEX, self._meta_index)):
            if recs:
                b = b"".join(recs)
                groups.append((op, off, b))
                off += len(b)
        summary = b"".join(g[2] for g in groups)
        offsets = b"".join(_record(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, start, len(b))) for op, start, b in groups)
        offset_start = summary_start + len(summary)
        summary += offsets
        head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(head, zlib.crc32(summary))
        self._out(summary + head + struct.pack("<I", crc) + _MAGIC)
        self._fh.flush()


# ------------------------------------------------------------------ the writer

class RecordingWriter:
    """Raw and derived channels into an MCAP stream (see the module docstring); not thread-safe.

    ``write(key, payload, log_time_ns)`` records one message; ``maybe_flush(now_ns)`` closes the chunk
    when ``flush_interval_s`` has passed since the last flush; ``finish()`` writes the summary section.
    ``counts`` holds the raw messages written per topic (the key without the prefix).
    """

    def __init__(self, fh: BinaryIO, prefix: str, metadata: dict[str, dict[str, str]] | None = None,
                 derived_max_hz: float = DERIVED_MAX_HZ, flush_interval_s: float = FLUSH_INTERVAL_S,
                 chunk_bytes: int = CHUNK_BYTES):
        if not (derived_max_hz >= 0 and math.isfinite(derived_max_hz)):
            raise ConfigError(f"derived_max_hz = {derived_max_hz!r}: expected a finite rate >= 0 Hz")
        self.prefix = prefix
        self._w = _ChunkedMcapWriter(fh, f"cbr-teleop {cbr.__version__}", chunk_bytes)
        for name, record in (metadata or {}).items():
            self._w.add_metadata(name, record)
        self._w.flush()  # header and metadata on disk before the first message
        self._schemas: dict[tuple, int] = {}
        self._channels: dict[str, tuple] = {}
        self._derived: dict[str, int] = {}
        self._last_derived: dict[str, int] = {}
        self._period_ns = int(1e9 / derived_max_hz) if derived_max_hz > 0 else 0
        self._flush_ns = int(flush_interval_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self._dirty = False
        self.counts: dict[str, int] = {}
        self.derived_counts: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self.flushes = 0

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        k = (name, encoding)
        sid = self._schemas.get(k)
        if sid is None:
            sid = self._schemas[k] = self._w.register_schema(name, encoding, data)
        return sid

    def _register(self, key: str, payload: bytes) -> tuple:
        topic = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else key
        kind = _KNOWN_BINARY.get(topic)
        if kind is None and topic != TOPIC_STATUS and payload[:1] != b"{" and len(payload) >= msg.HEADER.size:
            kind = payload[1] if payload[1] in _BODIES else None
        if topic == TOPIC_STATUS or (kind is None and payload[:1] == b"{"):
            sid = self._schema(_STATUS_SCHEMA["title"] if topic == TOPIC_STATUS else "json", "jsonschema",
                               _dumps(_STATUS_SCHEMA if topic == TOPIC_STATUS else {"$schema": _JSON_SCHEMA_DIALECT}))
            cid = self._w.register_channel(key, "json", sid, {"cbr.topic": topic})
            ch = (cid, None, topic, False)
        else:
            name, data = layout_schema(kind if kind is not None else (payload[1] if len(payload) > 1 else 0))
            sid = self._schema(name, LAYOUT_SCHEMA_ENCODING, data)
            cid = self._w.register_channel(key, BINARY_ENCODING, sid, {"cbr.topic": topic, "cbr.docs": "docs/messages.md"})
            ch = (cid, kind, topic, True)
        self._channels[key] = ch
        self.counts.setdefault(topic, 0)
        return ch

    def _derived_channel(self, topic: str, schema: dict, source: str) -> int:
        cid = self._derived.get(topic)
        if cid is None:
            sid = self._schema(schema["title"], "jsonschema", _dumps(schema))
            cid = self._derived[topic] = self._w.register_channel(
                topic, "json", sid, {DERIVED_META_KEY: source, "cbr.max_rate_hz": f"{1e9 / self._period_ns:g}"})
            self.derived_counts[topic] = 0
        return cid

    def _derive(self, key: str, kind: int, topic: str, payload: bytes, t: int) -> None:
        try:
            m = _DECODERS[kind](payload)
        except DecodeError:
            self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
            return
        d, pose, stamp = _decoded(kind, m)
        add = self._w.add_message
        dtopic = "/decoded/" + topic
        add(self._derived_channel(dtopic, _DECODED_SCHEMAS[kind], key), t, _dumps(d), t, 0)
        self.derived_counts[dtopic] += 1
        fg = _FOXGLOVE_POSES.get(topic)
        if fg is None:
            return
        ptopic, frame, child = fg
        st = max(0, int(stamp))
        sec, nsec = divmod(st, 1_000_000_000)
        (x, y, z), (qw, qx, qy, qz) = pose  # finite: the decoders reject anything else
        add(self._derived_channel(ptopic, FOXGLOVE_POSE_IN_FRAME, key), t,
            _POSE_JSON.format(sec, nsec, frame, x, y, z, qx, qy, qz, qw).encode(), t, 0)
        self.derived_counts[ptopic] += 1
        if child is not None:
            add(self._derived_channel(TF_TOPIC, FOXGLOVE_FRAME_TRANSFORMS, key), t,
                _TF_JSON.format(sec, nsec, frame, child, x, y, z, qx, qy, qz, qw).encode(), t, 0)
            self.derived_counts[TF_TOPIC] += 1

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one message received at ``log_time_ns`` (CLOCK_MONOTONIC ns) on ``key``, payload unchanged."""
        ch = self._channels.get(key)
        if ch is None:
            ch = self._register(key, payload)
        cid, kind, topic, binary = ch
        seq, t_send = 0, log_time_ns
        if binary:  # any binary message (a kind this version does not know too) has the common header
            if len(payload) >= 20:
                _, _, _, seq, t_send = msg.HEADER.unpack_from(payload, 0)
        elif topic == TOPIC_STATUS:
            try:
                st = msg.decode_status(payload)
                seq, t_send = st.seq, st.t_send_ns
            except DecodeError:
                self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
        self._w.add_message(cid, log_time_ns, payload, t_send, seq & 0xFFFFFFFF)
        self.counts[topic] += 1
        self._dirty = True
        if kind is not None and self._period_ns and kind in _DECODERS:
            last = self._last_derived.get(key)
            if last is None or log_time_ns - last >= self._period_ns:
                self._last_derived[key] = log_time_ns
                self._derive(key, kind, topic, payload, log_time_ns)

    def maybe_flush(self, now_ns: int | None = None) -> bool:
        """Close the open chunk and hand it to the OS if ``flush_interval_s`` has passed; True if it did."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        if not self._dirty or now - self._last_flush < self._flush_ns:
            return False
        self.flush(now)
        return True

    def flush(self, now_ns: int | None = None) -> None:
        self._w.flush()
        self._last_flush = time.monotonic_ns() if now_ns is None else now_ns
        self._dirty = False
        self.flushes += 1

    def finish(self) -> None:
        """Close the last chunk and write the summary section (statistics, indexes) and the footer."""
        self._w.finish()


# ------------------------------------------------------------------ the logger node

def wait_ready(proc, timeout_s: float) -> bool:
    """Wait (at most ``timeout_s``, s) until the ``teleop record`` process ``proc`` (stdout a text pipe)
    prints :data:`READY_LINE`; False on timeout or when it exits first (the caller sees its exit status)."""
    import select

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

    import gc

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
