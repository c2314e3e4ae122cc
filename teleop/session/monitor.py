"""The session's monitor: every topic of the robot, and what the summary computes from them.

:class:`Monitor` subscribes to ``cbr/<robot>/**`` into a ring buffer that the session's main thread drains
every ``MONITOR_POLL_S`` (:meth:`Monitor.poll`: no wake-up per message), or is fed messages one by one
(:meth:`Monitor.on_message`, e.g. a recording's, by ``teleop replay --resimulate``).  It accumulates:
master-to-command latency (the slave's send stamp of the first command that used a master sample minus
the master's send stamp of the sample, both CLOCK_MONOTONIC of this machine), tip tracking error of the
plant's true tip and of the tracker against the operator's scaled target while FOLLOWING, the tip-load
error (true tip against the unloaded tip of the uncompensated command), the slave's states and final
status, invalid messages and sequence ranges (dropped messages).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pinocchio as pin

import teleop.messages as msg
from cbr.kinematics.wholebody import WholeBodyRobot
from teleop.errors import DecodeError
from teleop.geometry import matmul3, matrix_from_quat, rotation_angle, transpose3
from teleop.nodes.slave_controller import State
from teleop.transport import (
    TOPIC_LOAD,
    TOPIC_MASTER,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    TOPIC_TRACKER,
    TOPICS,
    Node,
)

__all__ = ["Monitor", "MONITOR_POLL_S", "MONITOR_INBOX_CAPACITY"]

#: The monitor drains its ring this often (s), in the session's main thread: no per-message wake-ups.
MONITOR_POLL_S = 0.02
#: Samples the monitor's ring holds (all topics: ~2.7 k/s, so several seconds between polls).
MONITOR_INBOX_CAPACITY = 32768


def _tilt(R, z_bds) -> float:
    """Bending angle (rad) of a tip orientation ``R`` (world): the angle of its z axis from the BDS's ``z_bds``."""
    c = R[0][2] * z_bds[0] + R[1][2] * z_bds[1] + R[2][2] * z_bds[2]
    return math.acos(max(-1.0, min(1.0, c)))


class _BdsAxis:
    """The BDS's z axis in the world at the plant's applied base joints (recomputed only when they move)."""

    def __init__(self, desc):
        self.whole = WholeBodyRobot.from_description(desc, geometry=False)
        self._key, self._z = None, None

    def z(self, base_q) -> tuple[float, float, float]:
        key = tuple(base_q)
        if key != self._key:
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
        on = self.on_message
        for key, payload in batch:
            on(key, payload)
        return len(batch)

    def _seq(self, topic: str, seq: int) -> None:
        r = self.seq_range.get(topic)
        if r is None:
            self.seq_range[topic] = [seq, seq]
        else:
            r[0], r[1] = min(r[0], seq), max(r[1], seq)

    def on_message(self, key: str, payload: bytes) -> None:
        """Account one message published on ``key`` (``cbr/<robot>/<topic>``); an invalid one is counted."""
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
                        whole = self.bds.whole
                        z = self.bds.z(s.base_q if len(s.base_q) == whole.nq_base else whole.base.home())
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
                        R_ref = matrix_from_quat(ld.reference_quaternion)
                        self.load_a.append(rotation_angle(matmul3(matrix_from_quat(ld.tip_quaternion),
                                                                  transpose3(R_ref))))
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
