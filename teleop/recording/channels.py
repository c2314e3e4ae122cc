"""What a recording's channels hold: encodings, schemas, derived topics (docs/messages.md, "Recording").

* **Raw channels** carry the published payloads unchanged.  Binary topics have message encoding
  :data:`BINARY_ENCODING` and a schema of encoding :data:`LAYOUT_SCHEMA_ENCODING` whose data is JSON
  giving the byte layout of the message (:func:`layout_schema`); the slave's status is ``json`` with a
  JSON Schema (:data:`STATUS_SCHEMA`).
* **Derived channels** (topics starting with ``/``, :func:`is_derived_topic`; channel metadata
  :data:`DERIVED_META_KEY`) are JSON with JSON Schemas, for generic MCAP readers and Foxglove:
  ``/decoded/<topic>`` (:data:`DECODED_SCHEMAS`, :func:`decoded_message`) and Foxglove's well-known
  ``foxglove.PoseInFrame`` (:data:`FOXGLOVE_POSES`, :func:`pose_in_frame_json`) and
  ``foxglove.FrameTransforms`` (:data:`TF_TOPIC`, :func:`frame_transforms_json`).

The writer (:mod:`teleop.recording.writer`) registers and fills these channels; readers use
:func:`is_derived_topic` and the encodings to tell raw from derived data.
"""

from __future__ import annotations

import json
import struct

import teleop.messages as msg
from teleop.transport import TOPIC_MASTER, TOPIC_Q_CMD, TOPIC_STATE, TOPIC_TRACKER

__all__ = ["BINARY_ENCODING", "LAYOUT_SCHEMA_ENCODING", "DERIVED_META_KEY", "JSON_SCHEMA_DIALECT", "FRAME_BASE",
           "FRAME_DEVICE", "TF_TOPIC", "is_derived_topic", "layout_schema", "LAYOUT_KINDS", "DECODERS",
           "DECODED_SCHEMAS", "STATUS_SCHEMA", "FOXGLOVE_POSE_IN_FRAME", "FOXGLOVE_FRAME_TRANSFORMS",
           "FOXGLOVE_POSES", "decoded_message", "pose_in_frame_json", "frame_transforms_json", "compact_json"]

#: Message encoding of the raw binary channels.
BINARY_ENCODING = "cbr-binary-v1"
#: Schema encoding of the raw binary channels: JSON describing the byte layout (see :func:`layout_schema`).
LAYOUT_SCHEMA_ENCODING = "cbr-layout-v1"
#: Channel metadata key of a derived channel: the key expression it is derived from.
DERIVED_META_KEY = "cbr.derived_from"
#: Frame of the poses (docs/messages.md: the world, i.e. the base URDF's root) and of the master's device.
FRAME_BASE = "world"
FRAME_DEVICE = "device"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
TF_TOPIC = "/foxglove/tf"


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
#: The binary kinds whose layout :func:`layout_schema` knows (any other gets the header only).
LAYOUT_KINDS = frozenset(_BODIES)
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

def _vec(n: int, unit: str, doc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
            "description": f"{doc} ({unit})" if unit else doc}


def _int(doc: str) -> dict:
    return {"type": "integer", "description": doc}


def _obj(title: str, description: str, props: dict, required: list[str] | None = None) -> dict:
    return {"$schema": JSON_SCHEMA_DIALECT, "title": title, "description": description, "type": "object",
            "properties": props, "required": list(props) if required is None else required}


_HDR_PROPS = {"seq": _int("per publisher and topic, from 0"), "t_send_ns": _int("sender's CLOCK_MONOTONIC, ns")}
#: JSON Schemas of the ``/decoded/<topic>`` channels, by binary kind.
DECODED_SCHEMAS = {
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
STATUS_SCHEMA = _obj("cbr.teleop.SlaveStatus", "slave status (docs/messages.md); further keys allowed", {
    "version": {"const": msg.SCHEMA_VERSION}, "kind": {"const": "status"}, **_HDR_PROPS,
    "state": {"type": "string", "description": "controller state name"}})
STATUS_SCHEMA["additionalProperties"] = True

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
    "$schema": JSON_SCHEMA_DIALECT, "title": "foxglove.PoseInFrame", "type": "object",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "properties": {"timestamp": _FG_TIME, "frame_id": {"type": "string"},
                   "pose": {"title": "foxglove.Pose", "type": "object",
                            "properties": {"position": _FG_VEC3, "orientation": _FG_QUAT},
                            "required": ["position", "orientation"]}},
    "required": ["timestamp", "frame_id", "pose"]}
FOXGLOVE_FRAME_TRANSFORMS = {
    "$schema": JSON_SCHEMA_DIALECT, "title": "foxglove.FrameTransforms", "type": "object",
    "description": "An array of FrameTransform messages",
    "properties": {"transforms": {"type": "array", "items": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _FG_TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _FG_VEC3, "rotation": _FG_QUAT},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}}},
    "required": ["transforms"]}

#: Foxglove poses: source topic -> (pose topic, frame, child frame in :data:`TF_TOPIC` or None)
FOXGLOVE_POSES = {
    TOPIC_STATE: ("/foxglove/tip_pose", FRAME_BASE, "tip"),
    TOPIC_Q_CMD: ("/foxglove/target_pose", FRAME_BASE, "target"),
    TOPIC_TRACKER: ("/foxglove/tracker_pose", FRAME_BASE, "tracker"),
    TOPIC_MASTER: ("/foxglove/master_pose", FRAME_DEVICE, None),
}
#: The strict decoder of each binary kind that has derived channels.
DECODERS = {msg.MessageKind.MASTER: msg.decode_master, msg.MessageKind.COMMAND: msg.decode_command,
            msg.MessageKind.STATE: msg.decode_state, msg.MessageKind.TRACKER: msg.decode_tracker}


# foxglove.PoseInFrame / foxglove.FrameTransforms as JSON text, formatted in one call (repr of a finite
# float is a JSON number); a test parses them against the schemas above
_POSE_JSON = ('{{"timestamp":{{"sec":{},"nsec":{}}},"frame_id":"{}","pose":{{"position":{{"x":{!r},"y":{!r},'
              '"z":{!r}}},"orientation":{{"x":{!r},"y":{!r},"z":{!r},"w":{!r}}}}}}}')
_TF_JSON = ('{{"transforms":[{{"timestamp":{{"sec":{},"nsec":{}}},"parent_frame_id":"{}","child_frame_id":"{}",'
            '"translation":{{"x":{!r},"y":{!r},"z":{!r}}},"rotation":{{"x":{!r},"y":{!r},"z":{!r},"w":{!r}}}}}]}}')


def pose_in_frame_json(stamp_ns: int, frame: str, position, quaternion) -> bytes:
    """A ``foxglove.PoseInFrame`` message (JSON) of a finite pose; ``quaternion`` (w, x, y, z), ``stamp_ns``
    clamped at 0."""
    sec, nsec = divmod(max(0, int(stamp_ns)), 1_000_000_000)
    (x, y, z), (qw, qx, qy, qz) = position, quaternion
    return _POSE_JSON.format(sec, nsec, frame, x, y, z, qx, qy, qz, qw).encode()


def frame_transforms_json(stamp_ns: int, parent: str, child: str, position, quaternion) -> bytes:
    """A ``foxglove.FrameTransforms`` message (JSON) of one transform ``parent`` -> ``child`` (as
    :func:`pose_in_frame_json`)."""
    sec, nsec = divmod(max(0, int(stamp_ns)), 1_000_000_000)
    (x, y, z), (qw, qx, qy, qz) = position, quaternion
    return _TF_JSON.format(sec, nsec, parent, child, x, y, z, qx, qy, qz, qw).encode()


def decoded_message(kind: int, m) -> tuple[dict, tuple, int]:
    """The decoded message ``m`` of ``kind`` (a key of :data:`DECODERS`) as a dict (``/decoded/<topic>``),
    the pose it carries ``(position, quaternion)`` and its time stamp (ns)."""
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


def compact_json(d: dict) -> bytes:
    """``d`` as JSON without spaces (the derived messages and schema records)."""
    return json.dumps(d, separators=(",", ":")).encode()
