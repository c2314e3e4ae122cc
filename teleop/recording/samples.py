"""Calibration samples from recorded trials (MCAP): desired and measured bends per segment.

Reads what ``teleop session --record`` / ``teleop record`` wrote (docs/messages.md) with the strict
decoders of :mod:`teleop.messages`; the fit itself is :mod:`cbr.model.calibration` (``cbr calibrate``).

One sample per **tracker** measurement (``plant/tracker``, 60 Hz), matched to the plant's state of
the same tick (the ``plant/state`` sent between the tick's start, the tracker's ``t_measure_ns``, and
the tracker's own send time: the plant sends the state first):

* **desired** bend of segment k: the Eq. (36) bend ``|pinv(J_q36,k) q_own,k|`` of the segment's own
  actuation (its q minus the geometric pass-through of the proximal bends): the paper's desired value
  (Fig. 12), whatever calibration the recording's controller used (:mod:`cbr.model.calibration`).  Which q:
  by default (``desired="applied"``) the actuation the actuators had **reached** at the measurement
  (the state's ``q_m``, what actuator encoders read), as the paper positioned the actuators and took
  a picture of the robot at rest.  ``desired="commanded"`` takes the slave's command that state
  applied (``slave/q_cmd`` with its ``command_seq``) instead; it differs by the actuators' lag (rate
  limits; a plant stalled on a loaded machine lags its commands by tens of ms), which is no
  calibration, so it suits recordings whose actuators were at rest;
* **measured** bend: the tracker's tip orientation brought into the robot's base disk frame (BDS),
  ``theta = acos(z_b . z_tip)``.  The BDS's orientation in the world at that tick is the base's
  forward kinematics at its recorded joints; it is taken from the same state as
  ``R_world_tip R_bds_tip(b)^T`` (identical to the base's kinematics; the identity without a base).

**Multi-segment robots**: the tracker sees only the tip, whose orientation mixes every segment's
bend, so it cannot give per-segment bends.  ``source="auto"`` then falls back to the plant's
**true** bends of ``plant/state`` (simulation only; flagged as ``source = "plant_state"`` in the
result and by ``cbr calibrate``); ``source="tracker"`` refuses.  The pass-through of the proximal
segments uses the same true bends.

Rejected and counted (``RecordingSamples.skipped``): payloads that do not decode (by reason),
tracker samples without a matching state or command (``unmatched``, e.g. lost by the logger).

Reading is a single pass over the file's records (:meth:`teleop.recording.reader.RecordScanner.collect`:
chunks are decompressed and only the topics used are sliced out, no per-message objects; a 60 s trial
has ~240 k messages); only the states (and commands) matched to a tracker sample are decoded.  A
truncated or corrupt file is read as far as it goes.  ``progress(path, fraction)`` is called as the
file is read.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import cbr
import teleop.messages as msg
from cbr.model.calibration import RecordingSamples, SegmentSamples
from teleop.errors import ConfigError, DecodeError
from teleop.geometry import matmul3, matrix_from_quat, transpose3
from teleop.recording.channels import is_derived_topic
from teleop.recording.reader import open_scanner
from teleop.transport import TOPIC_Q_CMD, TOPIC_STATE, TOPIC_TRACKER

__all__ = ["read_calibration_samples", "robot_from_recording", "SOURCES", "DESIRED"]

SOURCES = ("auto", "tracker", "plant_state")
#: "applied": the actuation the actuators had reached (the state's q_m); "commanded": the slave's q_cmd.
DESIRED = ("applied", "commanded")


@dataclass
class _Topics:
    """The raw messages of the wanted topics (suffixes after ``cbr/<robot>/``) of one recording."""

    wanted: tuple[str, ...]
    out: dict[str, list]  # topic -> [(sequence, log time, publish time, payload)] in file order
    metadata: dict[str, dict]
    prefixes: set[str]  # the key prefixes of the wanted topics (one per robot)
    start_ns: int | None  # first and last log time of any message
    end_ns: int | None


def _read_topics(path: Path, wanted: tuple[str, ...], progress: Callable[[float], None] | None) -> _Topics:
    """One pass over the recording (:meth:`~teleop.recording.reader.RecordScanner.collect`: only the wanted
    topics' messages are sliced out of the chunks); a truncated or corrupt file is read as far as it goes."""
    prefixes: set[str] = set()

    def select(channel) -> str | None:
        topic = channel.topic
        if is_derived_topic(topic):
            return None
        for t in wanted:
            if topic.endswith("/" + t):
                prefixes.add(topic[: -len(t) - 1])
                return t
        return None

    fh, sc = open_scanner(path, progress)
    try:
        found = sc.collect(select)
    except OSError as exc:
        raise ConfigError(f"{str(path)!r}: {exc.strerror}") from None
    finally:
        fh.close()
    if not sc.channels:
        raise ConfigError(f"{str(path)!r}: not a readable MCAP file (no channel found; {sc.stop_reason})")
    out = {t: found.get(t, []) for t in wanted}
    return _Topics(wanted, out, {m.name: dict(m.metadata) for m in sc.metadata}, prefixes, sc.start_ns, sc.end_ns)


def robot_from_recording(metadata: dict, path: str) -> cbr.description.RobotDescription:
    """The robot description stored in a recording's ``robot`` metadata (its ``[base]`` ignored:
    only the segments matter here)."""
    text = metadata.get("robot", {}).get("description_toml", "")
    if not text:
        raise ConfigError(f"{path!r}: the recording holds no robot description; pass --robot FILE")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path!r}: its robot description is not valid TOML ({exc})") from None
    if data.pop("base", None) is not None and isinstance(data.get("illustrative"), list):
        data["illustrative"] = [p for p in data["illustrative"] if not str(p).startswith("base")]
    return cbr.description.parse_robot(data, f"{path} (recorded robot description)")


def _skip(skipped: dict, key: str, n: int = 1) -> None:
    skipped[key] = skipped.get(key, 0) + n


def read_calibration_samples(paths, robot: cbr.description.RobotDescription | None = None, source: str = "auto",
                             desired: str = "applied", progress: Callable[[str, float], None] | None = None,
                             ) -> tuple[RecordingSamples, cbr.description.RobotDescription]:
    """Read every recording of ``paths`` (one robot) into per-segment samples (module docstring).

    ``robot``: the description giving each segment's pitch radius and angular positions (default: the
    one stored in the first recording).  ``progress(path, fraction)`` is called while reading.
    Returns ``(samples, robot)``.  Raises :class:`teleop.errors.ConfigError` (unreadable file, no
    tracker data, a tracker source for a multi-segment robot, recordings of different robots).
    """
    if source not in SOURCES:
        raise ConfigError(f"source {source!r}: expected one of {', '.join(SOURCES)}")
    if desired not in DESIRED:
        raise ConfigError(f"desired {desired!r}: expected one of {', '.join(DESIRED)}")
    paths = [str(p) for p in paths]
    if not paths:
        raise ConfigError("no recording given")
    skipped: dict[str, int] = {}
    per_seg: list[list[list[float]]] | None = None
    first_meta: dict = {}
    name = None
    used_source = None
    n_tracker = 0
    duration = 0.0
    t_offset = 0.0
    wanted = (TOPIC_TRACKER, TOPIC_STATE) + ((TOPIC_Q_CMD,) if desired == "commanded" else ())
    for path in paths:
        sc = _read_topics(Path(path), wanted, None if progress is None else (lambda f, p=path: progress(p, f)))
        if len(sc.prefixes) > 1:
            raise ConfigError(f"{path!r}: holds several robots ({', '.join(sorted(sc.prefixes))}); one per recording")
        if robot is None:
            robot = robot_from_recording(sc.metadata, path)
        if not first_meta:
            first_meta = sc.metadata
        K = len(robot.segments)
        rec_name = next(iter(sc.prefixes)) if sc.prefixes else None
        if name is None:
            name = rec_name
        elif rec_name is not None and rec_name != name:
            raise ConfigError(f"{path!r}: a recording of {rec_name}, the others are of {name}")
        src = source if source != "auto" else ("tracker" if K == 1 else "plant_state")
        if src == "tracker" and K > 1:
            raise ConfigError(f"{robot.name} has {K} segments and the tracker measures only the tip: use "
                              "--source plant_state (simulation truth) or a per-segment measurement")
        if used_source is not None and src != used_source:
            raise ConfigError("recordings need the same measurement source")
        used_source = src
        if not sc.out[TOPIC_TRACKER]:
            raise ConfigError(f"{path!r}: no tracker data (topic .../{TOPIC_TRACKER}): nothing measured to fit")
        for t in sc.wanted:
            if not sc.out[t]:
                raise ConfigError(f"{path!r}: no .../{t} messages: cannot match the tracker to the actuation")
        rows = _samples(sc, robot, src, desired, skipped)
        n_tracker += len(sc.out[TOPIC_TRACKER])
        if per_seg is None:
            per_seg = [[[], [], [], []] for _ in range(K)]
        elif len(per_seg) != K:
            raise ConfigError(f"{path!r}: {K} segments, the other recordings have {len(per_seg)}")
        t0 = rows[0][0] if rows else 0.0
        for t, des, mea, dirs in rows:
            for k in range(K):
                per_seg[k][0].append(t_offset + t - t0)
                per_seg[k][1].append(des[k])
                per_seg[k][2].append(mea[k])
                per_seg[k][3].append(dirs[k])
        span = (sc.end_ns - sc.start_ns) * 1e-9 if sc.start_ns is not None else 0.0
        duration += span
        t_offset += (rows[-1][0] - t0 if rows else 0.0) + 1.0
    segs = [SegmentSamples(np.asarray(d, dtype=float), np.asarray(m, dtype=float), np.asarray(t, dtype=float),
                           np.asarray(a, dtype=float)) for t, d, m, a in per_seg]
    return RecordingSamples(paths, name or robot.name, len(segs), used_source, segs, n_tracker, skipped,
                            first_meta, duration), robot


def _samples(sc: _Topics, robot, src: str, desired: str, skipped: dict) -> list[tuple]:
    """(t_s, desired bends (K,), measured bends (K,), desired directions delta (K,)) per matched tracker sample."""
    K = len(robot.segments)
    circ = robot.build("circular", plant=True)
    xy = [np.asarray(s.secondary_xy_m) for s in circ.segments]
    P = [np.linalg.pinv(np.stack([-x[:, 0], x[:, 1]], axis=1)) for x in xy]  # Eq. 36: b = P q
    states = sc.out[TOPIC_STATE]
    st_pub = np.fromiter((p for _, _, p, _ in states), dtype=np.int64, count=len(states))
    order = np.argsort(st_pub, kind="stable")
    st_pub = st_pub[order]
    cmd_by_seq = {seq: data for seq, _, _, data in sc.out.get(TOPIC_Q_CMD, ())}  # MCAP sequence = seq (low 32 bits)
    rows = []
    for _, _, _, data in sc.out[TOPIC_TRACKER]:
        try:
            m = msg.decode_tracker(data)
        except DecodeError as e:
            _skip(skipped, f"invalid_tracker_{e.reason}")
            continue
        # the state of the same tick: sent after the tick started (t_measure) and before this measurement
        i = int(np.searchsorted(st_pub, m.t_measure_ns, side="left"))
        if i >= len(st_pub) or st_pub[i] > m.t_send_ns:
            _skip(skipped, "unmatched")
            continue
        try:
            s = msg.decode_state(states[order[i]][3])
        except DecodeError as e:
            _skip(skipped, f"invalid_state_{e.reason}")
            continue
        if s.n_segments != K:
            raise ConfigError(f"the recording's plant has {s.n_segments} segments, the robot description {K}")
        if desired == "applied":
            q = s.q_m
        else:
            cdata = cmd_by_seq.get(s.command_seq & 0xFFFFFFFF)
            c = None
            if cdata is not None:
                try:
                    c = msg.decode_command(cdata)
                except DecodeError as e:
                    _skip(skipped, f"invalid_command_{e.reason}")
                    continue
            if c is None or len(c.values) != 3 * K or c.seq != s.command_seq:
                _skip(skipped, "unmatched")
                continue
            q = c.values
        b = s.bending_rad
        des, dirs = [], []
        for k in range(K):
            own = np.asarray(q[3 * k:3 * k + 3], dtype=float)
            for j in range(k):  # pass-through of the proximal segments' (true) bends
                own += xy[k][:, 0] * b[2 * j] - xy[k][:, 1] * b[2 * j + 1]
            u, v = P[k] @ own
            des.append(math.hypot(u, v))
            dirs.append(math.atan2(v, u))
        if src == "plant_state":
            mea = [math.hypot(b[2 * k], b[2 * k + 1]) for k in range(K)]
        else:
            _, R_tip_bds, _ = circ.tip_pose_and_jacobian_fast([(b[0], b[1])])
            R_world_bds = matmul3(matrix_from_quat(s.tip_quaternion), transpose3(R_tip_bds))
            R = matmul3(transpose3(R_world_bds), matrix_from_quat(m.quaternion))
            mea = [math.acos(max(-1.0, min(1.0, R[2][2])))]
        rows.append((m.t_measure_ns * 1e-9, des, mea, dirs))
    return rows
