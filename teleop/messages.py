"""Message schemas of the telemanipulation pipeline: encoders and strict decoders.

Every message is compact little-endian binary (:mod:`struct`) except the
slave's status, which is low-rate JSON.  The schemas, key expressions and the
rules of the decoders are documented in one place, ``docs/messages.md``.

Common binary header (``HEADER``, 20 bytes)::

    u8  version      SCHEMA_VERSION (1); anything else is rejected ("version")
    u8  kind         MessageKind; a decoder accepts only its own kind ("kind")
    u16 count        number of trailing float64 values (vector messages) or 0
    u64 seq          per-publisher, per-topic sequence number, from 0
    i64 t_send_ns    sender's CLOCK_MONOTONIC (time.monotonic_ns()) at encoding

Decoders raise :class:`DecodeError` with a ``reason`` in ``REASONS``;
:class:`InvalidCounter` counts them.  Every float is checked finite and within
a physical range (``MAX_ABS_POSITION_M``, ``MAX_ABS_JOINT``), quaternions
within ``QUATERNION_NORM_TOL`` of unit norm, so a decoded message never
carries NaN, Inf or an absurd value into a controller.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Sequence

from teleop.errors import DecodeError

__all__ = [
    "SCHEMA_VERSION",
    "HEADER",
    "REASONS",
    "QUATERNION_NORM_TOL",
    "MAX_ABS_POSITION_M",
    "MAX_ABS_JOINT",
    "MAX_ABS_FORCE_N",
    "LoadSample",
    "encode_load",
    "decode_load",
    "MessageKind",
    "Header",
    "MasterSample",
    "JointCommand",
    "PlantState",
    "TrackerMeasurement",
    "SlaveStatus",
    "InvalidCounter",
    "encode_master",
    "decode_master",
    "encode_command",
    "decode_command",
    "encode_state",
    "decode_state",
    "encode_tracker",
    "decode_tracker",
    "encode_status",
    "decode_status",
    "peek_header",
    "BUTTON_OPERATOR_PRESENT",
    "BUTTON_CLUTCH",
]

SCHEMA_VERSION = 1
HEADER = struct.Struct("<BBHQq")
#: Rejection reasons, in the order they are checked.
REASONS = ("size", "version", "kind", "non_finite", "range", "quaternion", "json")
#: | |q| - 1 | above this rejects a quaternion (encoders normalise; float64 round trips stay < 1e-15).
QUATERNION_NORM_TOL = 1e-6
#: Positions beyond 10 m are not a continuum robot's (rejected as "range").
MAX_ABS_POSITION_M = 10.0
#: Joint values (m of actuation, rad of bending) beyond this are rejected as "range".
MAX_ABS_JOINT = 10.0
#: Largest vector length (entries) accepted; a 3-segment robot has 9 actuators.
MAX_COUNT = 64

BUTTON_OPERATOR_PRESENT = 1
BUTTON_CLUTCH = 2


class MessageKind(IntEnum):
    MASTER = 1
    COMMAND = 2
    STATE = 3
    TRACKER = 4
    STATUS = 5
    LOAD = 6


@dataclass(frozen=True)
class Header:
    version: int
    kind: int
    count: int
    seq: int
    t_send_ns: int


@dataclass(frozen=True)
class MasterSample:
    """Operator device sample: pose of the device handle in the device frame (m, unit quaternion w, x, y, z)."""

    seq: int
    t_send_ns: int
    t_sample_ns: int
    position_m: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    operator_present: bool
    clutch: bool


@dataclass(frozen=True)
class JointCommand:
    """Slave command: ``values`` (q in m, or base joints), the master sample it answers, target pose, flags."""

    seq: int
    t_send_ns: int
    master_seq: int
    master_t_send_ns: int
    state: int
    limit_flags: int
    target_position_m: tuple[float, float, float]
    target_quaternion: tuple[float, float, float, float]
    values: tuple[float, ...]


@dataclass(frozen=True)
class PlantState:
    """Simulated robot state: applied q (m), true bending vectors (rad), true tip pose, command it applied."""

    seq: int
    t_send_ns: int
    command_seq: int
    n_segments: int
    q_m: tuple[float, ...]  # 3K
    bending_rad: tuple[float, ...]  # 2K
    tip_position_m: tuple[float, float, float]
    tip_quaternion: tuple[float, float, float, float]
    base_q: tuple[float, ...] = ()  # applied base joints (Pinocchio's q), m or rad


@dataclass(frozen=True)
class TrackerMeasurement:
    """Noisy tracker measurement of the tip pose (robot base frame)."""

    seq: int
    t_send_ns: int
    t_measure_ns: int
    position_m: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclass(frozen=True)
class LoadSample:
    """The plant's tip load (when one is simulated): measured actuation forces and the truth to score against.

    ``tau_measured_n`` (3K) N, load cells with noise (Eq. 34, positive pulling) and ``q_of_tau_m`` (3K) m, the
    applied actuation they belong to; ``force_true_bds_n`` (3,) the load's true force in segment 0's BDS; the
    true tip pose and the **reference** pose (world): the unloaded tip for the uncompensated command (the
    command minus the slave's compensation), what compensation aims for.
    """

    seq: int
    t_send_ns: int
    command_seq: int
    tip_position_m: tuple[float, float, float]
    tip_quaternion: tuple[float, float, float, float]
    reference_position_m: tuple[float, float, float]
    reference_quaternion: tuple[float, float, float, float]
    tau_measured_n: tuple[float, ...]
    q_of_tau_m: tuple[float, ...]
    force_true_bds_n: tuple[float, float, float]


@dataclass(frozen=True)
class SlaveStatus:
    """JSON status of the slave controller (see docs/messages.md); ``body`` holds everything else."""

    seq: int
    t_send_ns: int
    state: str
    body: dict = field(default_factory=dict)


class InvalidCounter:
    """Counts rejected payloads by reason (and by topic); thread-safe enough for GIL-held increments."""

    def __init__(self):
        self.by_reason: dict[str, int] = {r: 0 for r in REASONS}

    def add(self, err: DecodeError) -> None:
        self.by_reason[err.reason] = self.by_reason.get(err.reason, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())


# ------------------------------------------------------------------ helpers

_MASTER_BODY = struct.Struct("<q3d4dB7x")
_CMD_BODY = struct.Struct("<QqBxxxI3d4d")
_STATE_BODY = struct.Struct("<QHHxxxx3d4d")
_TRACKER_BODY = struct.Struct("<q3d4d")


def _normalise(qt: Sequence[float]) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in qt)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0.0 and math.isfinite(n)):
        raise DecodeError("quaternion", f"cannot encode quaternion {qt!r}")
    return w / n, x / n, y / n, z / n


def _header(kind: MessageKind, count: int, seq: int, t_send_ns: int) -> bytes:
    return HEADER.pack(SCHEMA_VERSION, int(kind), count, seq, t_send_ns)


def peek_header(payload: bytes) -> Header:
    """Parse and check the common header (size, version); the kind is checked by each decoder."""
    if len(payload) < HEADER.size:
        raise DecodeError("size", f"{len(payload)} bytes, shorter than the {HEADER.size}-byte header")
    v, k, n, seq, t = HEADER.unpack_from(payload, 0)
    if v != SCHEMA_VERSION:
        raise DecodeError("version", f"schema version {v}, expected {SCHEMA_VERSION}")
    return Header(v, k, n, seq, t)


def _check_kind(h: Header, kind: MessageKind) -> None:
    if h.kind != kind:
        raise DecodeError("kind", f"message kind {h.kind}, expected {int(kind)} ({kind.name})")


def _check_size(payload: bytes, expected: int) -> None:
    if len(payload) != expected:
        raise DecodeError("size", f"{len(payload)} bytes, expected {expected}")


def _finite(values: Sequence[float], what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise DecodeError("non_finite", f"{what} contains {v!r}")


def _range(values: Sequence[float], limit: float, what: str) -> None:
    for v in values:
        if abs(v) > limit:
            raise DecodeError("range", f"{what} = {v!r} beyond +-{limit:g}")


def _unit(qt: Sequence[float], what: str) -> None:
    n = math.sqrt(sum(v * v for v in qt))
    if abs(n - 1.0) > QUATERNION_NORM_TOL:
        raise DecodeError("quaternion", f"{what} has norm {n!r}, expected 1 within {QUATERNION_NORM_TOL:g}")


# ------------------------------------------------------------------ master

def encode_master(seq: int, t_send_ns: int, t_sample_ns: int, position_m, quaternion,
                  operator_present: bool, clutch: bool) -> bytes:
    p = tuple(float(v) for v in position_m)
    qt = _normalise(quaternion)
    buttons = (BUTTON_OPERATOR_PRESENT if operator_present else 0) | (BUTTON_CLUTCH if clutch else 0)
    return _header(MessageKind.MASTER, 0, seq, t_send_ns) + _MASTER_BODY.pack(t_sample_ns, *p, *qt, buttons)


def decode_master(payload: bytes) -> MasterSample:
    h = peek_header(payload)
    _check_kind(h, MessageKind.MASTER)
    _check_size(payload, HEADER.size + _MASTER_BODY.size)
    t_sample, x, y, z, qw, qx, qy, qz, buttons = _MASTER_BODY.unpack_from(payload, HEADER.size)
    p, qt = (x, y, z), (qw, qx, qy, qz)
    _finite(p + qt, "master pose")
    _range(p, MAX_ABS_POSITION_M, "master position (m)")
    _unit(qt, "master quaternion")
    if buttons & ~(BUTTON_OPERATOR_PRESENT | BUTTON_CLUTCH):
        raise DecodeError("range", f"unknown master button bits {buttons:#x}")
    return MasterSample(h.seq, h.t_send_ns, t_sample, p, qt, bool(buttons & BUTTON_OPERATOR_PRESENT),
                        bool(buttons & BUTTON_CLUTCH))


# ------------------------------------------------------------------ command

_CMD_STRUCTS: dict[int, struct.Struct] = {}


def _cmd_struct(n: int) -> struct.Struct:
    """Header + COMMAND body + n values as one precompiled struct (one pack call per command)."""
    st = _CMD_STRUCTS.get(n)
    if st is None:
        st = _CMD_STRUCTS[n] = struct.Struct(HEADER.format + _CMD_BODY.format[1:] + f"{n}d")
    return st


def encode_command(seq: int, t_send_ns: int, master_seq: int, master_t_send_ns: int, state: int, limit_flags: int,
                   target_position_m, target_quaternion, values: Sequence[float]) -> bytes:
    vals = [float(v) for v in values]
    if len(vals) > MAX_COUNT:
        raise DecodeError("size", f"{len(vals)} values, at most {MAX_COUNT}")
    _finite(vals, "command values")  # NaN never leaves an encoder of commands
    x, y, z = target_position_m
    qt = _normalise(target_quaternion)
    return _cmd_struct(len(vals)).pack(SCHEMA_VERSION, MessageKind.COMMAND, len(vals), seq, t_send_ns, master_seq,
                                       master_t_send_ns, state, limit_flags, float(x), float(y), float(z), *qt, *vals)


def _variable_header(payload: bytes, kind: int, body: struct.Struct) -> Header:
    """The header of a message of ``kind`` with ``body`` and then ``count`` doubles, size checked."""
    h = peek_header(payload)
    _check_kind(h, kind)
    if h.count > MAX_COUNT:
        raise DecodeError("size", f"count {h.count} beyond {MAX_COUNT}")
    _check_size(payload, HEADER.size + body.size + 8 * h.count)
    return h


def decode_command(payload: bytes) -> JointCommand:
    h = _variable_header(payload, MessageKind.COMMAND, _CMD_BODY)
    mseq, mt, state, flags, x, y, z, qw, qx, qy, qz = _CMD_BODY.unpack_from(payload, HEADER.size)
    vals = struct.unpack_from(f"<{h.count}d", payload, HEADER.size + _CMD_BODY.size)
    p, qt = (x, y, z), (qw, qx, qy, qz)
    _finite(p + qt + vals, "command")
    _range(p, MAX_ABS_POSITION_M, "command target position (m)")
    _range(vals, MAX_ABS_JOINT, "command values")
    _unit(qt, "command target quaternion")
    return JointCommand(h.seq, h.t_send_ns, mseq, mt, state, flags, p, qt, vals)


# ------------------------------------------------------------------ plant state

_STATE_STRUCTS: dict[int, struct.Struct] = {}


def encode_state(seq: int, t_send_ns: int, command_seq: int, q_m: Sequence[float], bending_rad: Sequence[float],
                 tip_position_m, tip_quaternion, base_q: Sequence[float] = ()) -> bytes:
    q = tuple(float(v) for v in q_m)
    b = tuple(float(v) for v in bending_rad)
    qb = tuple(float(v) for v in base_q)
    K = len(b) // 2
    if len(q) != 3 * K or len(b) != 2 * K or K < 1:
        raise DecodeError("size", f"q has {len(q)} and bending {len(b)} values; expected 3K and 2K, K >= 1")
    vals = q + b + qb
    st = _STATE_STRUCTS.get(len(vals))
    if st is None:
        st = _STATE_STRUCTS[len(vals)] = struct.Struct(HEADER.format + _STATE_BODY.format[1:] + f"{len(vals)}d")
    x, y, z = tip_position_m
    return st.pack(SCHEMA_VERSION, MessageKind.STATE, len(vals), seq, t_send_ns, command_seq, K, len(qb), float(x),
                   float(y), float(z), *_normalise(tip_quaternion), *vals)


def decode_state(payload: bytes) -> PlantState:
    h = _variable_header(payload, MessageKind.STATE, _STATE_BODY)
    cseq, K, nb, x, y, z, qw, qx, qy, qz = _STATE_BODY.unpack_from(payload, HEADER.size)
    if K < 1 or h.count != 5 * K + nb:
        raise DecodeError("size", f"count {h.count} for {K} segments and {nb} base joints, expected 5K + {nb}")
    vals = struct.unpack_from(f"<{h.count}d", payload, HEADER.size + _STATE_BODY.size)
    p, qt = (x, y, z), (qw, qx, qy, qz)
    _finite(p + qt + vals, "plant state")
    _range(p, MAX_ABS_POSITION_M, "tip position (m)")
    _range(vals, MAX_ABS_JOINT, "plant q/bending")
    _unit(qt, "tip quaternion")
    return PlantState(h.seq, h.t_send_ns, cseq, K, vals[:3 * K], vals[3 * K:5 * K], p, qt, vals[5 * K:])


# ------------------------------------------------------------------ tracker

def encode_tracker(seq: int, t_send_ns: int, t_measure_ns: int, position_m, quaternion) -> bytes:
    return _header(MessageKind.TRACKER, 0, seq, t_send_ns) + _TRACKER_BODY.pack(
        t_measure_ns, *(float(v) for v in position_m), *_normalise(quaternion))


def decode_tracker(payload: bytes) -> TrackerMeasurement:
    h = peek_header(payload)
    _check_kind(h, MessageKind.TRACKER)
    _check_size(payload, HEADER.size + _TRACKER_BODY.size)
    t, x, y, z, qw, qx, qy, qz = _TRACKER_BODY.unpack_from(payload, HEADER.size)
    p, qt = (x, y, z), (qw, qx, qy, qz)
    _finite(p + qt, "tracker pose")
    _range(p, MAX_ABS_POSITION_M, "tracker position (m)")
    _unit(qt, "tracker quaternion")
    return TrackerMeasurement(h.seq, h.t_send_ns, t, p, qt)


# ------------------------------------------------------------------ tip load

_LOAD_BODY = struct.Struct("<Q3d4d3d4d")
_LOAD_STRUCTS: dict[int, struct.Struct] = {}
#: Largest accepted actuation force (N) in a load message.
MAX_ABS_FORCE_N = 1000.0


def encode_load(seq: int, t_send_ns: int, command_seq: int, tip_position_m, tip_quaternion, reference_position_m,
                reference_quaternion, tau_measured_n: Sequence[float], q_of_tau_m: Sequence[float],
                force_true_bds_n: Sequence[float]) -> bytes:
    tau = tuple(float(v) for v in tau_measured_n)
    qt = tuple(float(v) for v in q_of_tau_m)
    f = tuple(float(v) for v in force_true_bds_n)
    if len(tau) != len(qt) or len(tau) % 3 or not tau or len(f) != 3:
        raise DecodeError("size", f"{len(tau)} forces, {len(qt)} lengths, {len(f)} force components; "
                                  "expected 3K, 3K, 3")
    vals = tau + qt + f
    _finite(vals, "load values")
    st = _LOAD_STRUCTS.get(len(vals))
    if st is None:
        st = _LOAD_STRUCTS[len(vals)] = struct.Struct(HEADER.format + _LOAD_BODY.format[1:] + f"{len(vals)}d")
    return st.pack(SCHEMA_VERSION, MessageKind.LOAD, len(vals), seq, t_send_ns, command_seq,
                   *(float(v) for v in tip_position_m), *_normalise(tip_quaternion),
                   *(float(v) for v in reference_position_m), *_normalise(reference_quaternion), *vals)


def decode_load(payload: bytes) -> LoadSample:
    h = _variable_header(payload, MessageKind.LOAD, _LOAD_BODY)
    if h.count < 9 or (h.count - 3) % 6:
        raise DecodeError("size", f"count {h.count}: expected 6K + 3 (K >= 1)")
    b = _LOAD_BODY.unpack_from(payload, HEADER.size)
    cseq, p, q, pr, qr = b[0], b[1:4], b[4:8], b[8:11], b[11:15]
    vals = struct.unpack_from(f"<{h.count}d", payload, HEADER.size + _LOAD_BODY.size)
    _finite(p + q + pr + qr + vals, "load")
    _range(p + pr, MAX_ABS_POSITION_M, "load poses (m)")
    n = (h.count - 3) // 2
    _range(vals[:n] + vals[2 * n:], MAX_ABS_FORCE_N, "load forces (N)")
    _range(vals[n:2 * n], MAX_ABS_JOINT, "load q (m)")
    _unit(q, "load tip quaternion")
    _unit(qr, "load reference quaternion")
    return LoadSample(h.seq, h.t_send_ns, cseq, p, q, pr, qr, vals[:n], vals[n:2 * n], vals[2 * n:])


# ------------------------------------------------------------------ status (JSON)

#: Largest accepted status payload (bytes).
MAX_STATUS_BYTES = 65536


def encode_status(seq: int, t_send_ns: int, state: str, body: dict) -> bytes:
    d = {"version": SCHEMA_VERSION, "kind": "status", "seq": seq, "t_send_ns": t_send_ns, "state": state}
    d.update(body)
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def _reject_constant(name: str):
    raise DecodeError("non_finite", f"status contains {name}")


def decode_status(payload: bytes) -> SlaveStatus:
    if len(payload) > MAX_STATUS_BYTES:
        raise DecodeError("size", f"{len(payload)} bytes beyond {MAX_STATUS_BYTES}")
    try:
        d = json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("json", f"not JSON ({exc})") from None
    if not isinstance(d, dict):
        raise DecodeError("json", "status is not a JSON object")
    if d.get("version") != SCHEMA_VERSION:
        raise DecodeError("version", f"schema version {d.get('version')!r}, expected {SCHEMA_VERSION}")
    if d.get("kind") != "status":
        raise DecodeError("kind", f"kind {d.get('kind')!r}, expected 'status'")
    seq, t, state = d.get("seq"), d.get("t_send_ns"), d.get("state")
    if not (isinstance(seq, int) and isinstance(t, int) and isinstance(state, str)):
        raise DecodeError("json", "status needs integer seq, t_send_ns and a string state")
    body = {k: v for k, v in d.items() if k not in ("version", "kind", "seq", "t_send_ns", "state")}
    return SlaveStatus(seq, t, state, body)
