"""The drawing loop (:class:`VizNode`) and the ``teleop viz`` node (:func:`run_viz`).

Rates.  The loop runs at ``rate_hz`` (default 30 Hz) in its own thread or process and draws only the newest
message of each topic (older ones are counted as superseded and never decoded): a slow viewer drops frames,
it never queues them.  A frame that changed nothing is not sent, and a frame is not sent either while the
server has not answered the previous one (a newer one is tried ``BUSY_RETRY_S`` later): the loop never waits
for the server.
"""

from __future__ import annotations

import collections
import math
import sys
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np

import cbr
from teleop import messages as msg
from teleop.errors import DecodeError, TeleopError
from teleop.transport import (
    TOPIC_BASE_CMD,
    TOPIC_Q_CMD,
    TOPIC_STATE,
    TOPIC_STATUS,
    TOPIC_TRACKER,
    Node,
    key_prefix,
    open_session,
)
from teleop.viz.client import MeshcatClient
from teleop.viz.errors import ViewerError
from teleop.viz.options import DEFAULT_RATE_HZ, READY_PREFIX, VizOptions
from teleop.viz.scene import Frame, RobotScene
from teleop.viz.screenshot import ScreenshotJob
from teleop.viz.server import MeshcatServer

__all__ = ["VizNode", "run_viz", "STATS_FRAMES", "BUSY_RETRY_S"]

#: Frames the statistics keep (an hour at 30 Hz).
STATS_FRAMES = 108_000
#: A frame refused because the server had not answered the previous one is retried after this (s).
BUSY_RETRY_S = 0.002


def _finite3(v: Any) -> tuple[float, float, float] | None:
    """Three finite floats from a status field, else None (a malformed status draws nothing)."""
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        return None
    return t if len(t) == 3 and all(math.isfinite(x) for x in t) else None


def _pct(v: Sequence[float], p: float) -> float | None:
    return float(np.percentile(np.asarray(v), p)) if len(v) else None


class VizNode:
    """Latest-only message slots and the drawing loop of a :class:`RobotScene`.

    Producers call :meth:`submit_payload` (raw payloads, decoded only when
    drawn) or :meth:`submit` (decoded :mod:`teleop.messages` objects) from any
    thread; a newer message of a topic replaces the older one (counted in
    ``superseded``).  :meth:`start` runs :meth:`run` in a daemon thread;
    :meth:`run` draws at ``rate_hz``.  Topics: ``plant/state``,
    ``slave/q_cmd``, ``plant/tracker``, ``slave/base_cmd`` (others ignored);
    a full key ``cbr/<robot>/<topic>`` is accepted too.
    """

    TOPICS = (TOPIC_STATE, TOPIC_Q_CMD, TOPIC_TRACKER, TOPIC_BASE_CMD, TOPIC_STATUS)

    def __init__(self, scene: RobotScene, rate_hz: float = DEFAULT_RATE_HZ):
        if not (0.0 < rate_hz <= 1000.0):
            raise TeleopError(f"viz rate {rate_hz!r} Hz: expected 0 < rate <= 1000")
        self.scene = scene
        self.rate_hz = float(rate_hz)
        self._lock = threading.Lock()
        self._slots: dict[str, Any] = {}
        self.received: dict[str, int] = {t: 0 for t in self.TOPICS}
        self.superseded = 0
        self.invalid: dict[str, int] = {}
        # per drawn frame, the most recent STATS_FRAMES: wall time (s), the drawing thread's CPU time (s), when
        self.update_s: collections.deque[float] = collections.deque(maxlen=STATS_FRAMES)
        self.update_cpu_s: collections.deque[float] = collections.deque(maxlen=STATS_FRAMES)
        self.draw_times: collections.deque[float] = collections.deque(maxlen=STATS_FRAMES)
        self.error: str | None = None
        #: set once a frame drawn from a plant state reached the server
        self.state_drawn = threading.Event()
        self._state_taken = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t_start = self._t_stop = None

    @staticmethod
    def _topic(key: str) -> str:
        for t in VizNode.TOPICS:
            if key == t or key.endswith("/" + t):
                return t
        return ""

    def submit_payload(self, topic: str, payload: bytes) -> None:
        """Offer a raw payload of ``topic`` (or a full key); only the newest per topic is decoded and drawn."""
        self.submit(topic, payload)

    def submit(self, topic: str, message: Any) -> None:
        """Offer a decoded message (``PlantState``, ``JointCommand``, ``TrackerMeasurement``) or raw bytes."""
        t = self._topic(topic)
        if not t:
            return
        with self._lock:
            if t in self._slots:
                self.superseded += 1
            self._slots[t] = message
            self.received[t] += 1

    def _decode(self, topic: str, m: Any) -> Any:
        if not isinstance(m, (bytes, bytearray, memoryview)):
            return m
        dec = {TOPIC_STATE: msg.decode_state, TOPIC_Q_CMD: msg.decode_command, TOPIC_TRACKER: msg.decode_tracker,
               TOPIC_BASE_CMD: msg.decode_command, TOPIC_STATUS: msg.decode_status}[topic]
        try:
            return dec(bytes(m))
        except DecodeError as e:
            self.invalid[e.reason] = self.invalid.get(e.reason, 0) + 1
            return None

    def take_frame(self) -> Frame:
        """Empty the slots into a :class:`Frame` (decoding the newest payloads)."""
        with self._lock:
            slots, self._slots = self._slots, {}
        f = Frame()
        st = self._decode(TOPIC_STATE, slots[TOPIC_STATE]) if TOPIC_STATE in slots else None
        if st is not None and st.n_segments == self.scene.K:
            f.bending_rad = np.asarray(st.bending_rad, dtype=float).reshape(-1, 2)
            f.tip = (tuple(st.tip_position_m), tuple(st.tip_quaternion))
            base_q = getattr(st, "base_q", ())  # applied base joints (states of older recordings have none)
            if len(base_q) and len(base_q) == self.scene.q_base.size:
                f.q_base = np.asarray(base_q, dtype=float)
        elif st is not None:
            self.invalid["size"] = self.invalid.get("size", 0) + 1
        c = self._decode(TOPIC_Q_CMD, slots[TOPIC_Q_CMD]) if TOPIC_Q_CMD in slots else None
        if c is not None:
            f.target = (tuple(c.target_position_m), tuple(c.target_quaternion))
        tr = self._decode(TOPIC_TRACKER, slots[TOPIC_TRACKER]) if TOPIC_TRACKER in slots else None
        if tr is not None:
            f.tracker = (tuple(tr.position_m), tuple(tr.quaternion))
        bc = self._decode(TOPIC_BASE_CMD, slots[TOPIC_BASE_CMD]) if TOPIC_BASE_CMD in slots else None
        if f.q_base is None and bc is not None and len(bc.values) == self.scene.q_base.size and bc.values:
            f.q_base = np.asarray(bc.values, dtype=float)
        status = self._decode(TOPIC_STATUS, slots[TOPIC_STATUS]) if TOPIC_STATUS in slots else None
        comp = status.body.get("compensation") if status is not None and isinstance(status.body, dict) else None
        if isinstance(comp, dict):
            f.force_bds_n = _finite3(comp.get("force_estimate_bds_n"))
            f.deflection_bds_m = _finite3(comp.get("uncompensated_deflection_bds_m"))
        return f

    def draw_once(self) -> int:
        """Draw the newest messages now; returns how many meshcat commands it sent."""
        t0, c0 = time.perf_counter(), time.thread_time()
        f = self.take_frame()
        self._state_taken = self._state_taken or f.bending_rad is not None
        n = self.scene.draw(f)
        if self._state_taken and not self.scene.unsent and not self.state_drawn.is_set():
            self.state_drawn.set()
        if n:
            self.update_s.append(time.perf_counter() - t0)
            self.update_cpu_s.append(time.thread_time() - c0)
            self.draw_times.append(time.monotonic())
        return n

    def run(self, stop: Callable[[], bool] | None = None, poll: Callable[[], None] | None = None) -> None:
        """Draw at ``rate_hz`` until :meth:`stop` (or ``stop()`` is true); ``poll()`` first on every tick.

        A :class:`ViewerError` ends the loop and is kept in ``error`` (and re-raised).
        """
        period = 1.0 / self.rate_hz
        self._t_start = time.monotonic()
        t_next = self._t_start
        try:
            while not self._stop.is_set() and not (stop is not None and stop()):
                if poll is not None:
                    poll()
                self.draw_once()
                if self.scene.unsent and time.monotonic() < t_next + 0.5 * period:
                    self._stop.wait(BUSY_RETRY_S)  # the server had not answered the last frame: retry soon
                    continue
                t_next += period
                delay = t_next - time.monotonic()
                if delay < -period:  # late by more than a frame: drop the missed ticks, do not catch up
                    t_next = time.monotonic()
                elif delay > 0:
                    self._stop.wait(delay)
        except ViewerError as exc:
            self.error = str(exc)
            raise
        finally:
            self._t_stop = time.monotonic()

    def start(self) -> "VizNode":
        """Run the drawing loop in a daemon thread (errors end up in ``error``)."""
        def body() -> None:
            try:
                self.run()
            except ViewerError:
                pass

        self._thread = threading.Thread(target=body, name="viz", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> dict:
        """Stop the loop (thread or :meth:`run`) and return :meth:`stats`."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.stats()

    def stats(self) -> dict:
        """Frames drawn; ``rate_hz``: 1 / the median interval between two drawn frames (the rate while the
        picture changes; a still robot sends no frames), ``mean_rate_hz`` over the whole span,
        ``frame_interval_ms`` {p50, p99, max}; update time per frame (ms, wall and CPU); answer times."""
        n = len(self.draw_times)
        span = self.draw_times[-1] - self.draw_times[0] if n >= 2 else 0.0
        gaps = np.diff(np.asarray(self.draw_times)) * 1e3 if n >= 2 else np.zeros(0)
        ms = [x * 1e3 for x in self.update_s]
        req = [x * 1e3 for x in self.scene.client.request_s]
        p50 = _pct(gaps, 50)
        return {"frames": n, "rate_hz": 1e3 / p50 if p50 else None,
                "mean_rate_hz": (n - 1) / span if span > 0 else None,
                "frame_interval_ms": {"p50": p50, "p99": _pct(gaps, 99),
                                      "max": float(gaps.max()) if gaps.size else None},
                "target_rate_hz": self.rate_hz,
                "update_ms": {"p50": _pct(ms, 50), "p99": _pct(ms, 99), "max": max(ms) if ms else None},
                "request_ms": {"p50": _pct(req, 50), "p99": _pct(req, 99)},
                "update_cpu_ms": {"p50": _pct([x * 1e3 for x in self.update_cpu_s], 50)},
                "received": dict(self.received), "superseded": self.superseded, "invalid": dict(self.invalid),
                "meshcat_requests": self.scene.client.requests, "server_busy": self.scene.client.busy,
                "error": self.error,
                "warnings": list(self.scene.warnings)}


def run_viz(config: Any, prefix: str | None, o: VizOptions, stop: Any, log: Any = sys.stdout) -> dict:
    """The ``teleop viz`` node: subscribe to the robot's state, command, tracker and base topics
    (``cbr/<robot>/...``), draw the newest messages at ``o.rate_hz``.

    Prints the viewer's URL on ``log`` once the page serves and the scene is
    loaded.  With ``o.screenshot``, a :class:`ScreenshotJob` pictures the live
    page once the first state is drawn (``teleop viz: screenshot FILE`` on
    ``log``); with ``o.seconds`` the node ends after both.  Returns the node's
    statistics (:meth:`VizNode.stats` plus ``url``, ``browsers`` from the
    server and ``screenshot``); raises :class:`ViewerError` when the meshcat
    server dies or stops answering, or the screenshot fails.
    """
    desc = cbr.load_description(o.robot_file)
    prefix = prefix or key_prefix(desc.name)
    server = MeshcatServer(o.web_port)
    node = shot = None
    try:
        client = MeshcatClient(server.zmq_url, o.zmq_timeout_s, web_url=server.web_url)
        scene = RobotScene(desc, client, base_geometry=o.base_geometry)
        for w in scene.warnings:
            print(f"teleop viz: warning: {w}", file=sys.stderr)
        print(f"{READY_PREFIX}{server.web_url}", file=log, flush=True)
        node = Node(open_session(config), prefix, "viz")
        # a ring of one sample per topic: zenoh itself keeps only the newest, so no stale sample ever
        # reaches Python (the 1 kHz topics cost nothing here between two frames)
        inboxes = {t: node.inbox(t, 1) for t in VizNode.TOPICS}
        viz = VizNode(scene, o.rate_hz)
        if o.screenshot:
            shot = ScreenshotJob(server.web_url, o.screenshot, viz.state_drawn)
        t_end = None if o.seconds is None else time.monotonic() + o.seconds
        reported = [False]

        def report_screenshot() -> None:
            if shot is not None and shot.done.is_set() and not reported[0]:
                reported[0] = True
                if shot.error is not None:
                    raise ViewerError(f"screenshot: {shot.error}")
                print(f"teleop viz: screenshot {shot.png}", file=log, flush=True)

        def poll() -> None:
            for topic, inbox in inboxes.items():
                for payload in inbox.drain():
                    viz.submit_payload(topic, payload)
            if not server.alive():
                raise ViewerError(f"the meshcat server exited with status {server.process.returncode}: "
                                  f"{server.stderr_tail()[-300:]}")
            report_screenshot()

        def done() -> bool:
            return stop.is_set() or (t_end is not None and time.monotonic() >= t_end
                                     and (shot is None or shot.done.is_set()))

        viz.run(done, poll)
        report_screenshot()
        out = viz.stats()
        out["url"] = server.web_url
        try:
            out["browsers"] = client.stats()
        except ViewerError:
            out["browsers"] = None
        if shot is not None:
            out["screenshot"] = shot.result()
        return out
    finally:
        if shot is not None:
            shot.cancel()
        if node is not None:
            node.close()
        server.close()
