"""Shared by the recording / replay / recovery tests: synthetic recordings made with the real writer,
an independent reader (mcap's own), a test-side zenoh subscriber on loopback and the CLI."""

import math
import subprocess
import sys
import threading
import time

import numpy as np
from mcap.reader import make_reader

import teleop.messages as msg
from teleop.recording import RecordingWriter, is_derived_topic
from teleop.transport import Node, free_port, key_prefix, loopback_endpoint, make_config, open_session

ROBOT = "xu-simaan-7.5mm"
PREFIX = key_prefix("xu-simaan-7.5mm")


def synthetic_stream(seconds: float, seed: int = 0, t0_ns: int = 10**12):
    """Session-like traffic (key, payload, log_time_ns): plant/state and slave/q_cmd at 1 kHz, master at
    500 Hz, tracker at 60 Hz, status at 20 Hz (seeded poses on a circle, a few us of jitter)."""
    rng = np.random.default_rng(seed)
    out = []
    seq = {}

    def nxt(topic):
        seq[topic] = seq.get(topic, -1) + 1
        return seq[topic]

    n = int(seconds * 1000)
    for k in range(n):
        t = t0_ns + k * 1_000_000 + int(rng.integers(0, 20_000))
        a = 2 * math.pi * k / 4000
        p = (0.003 * math.cos(a), 0.003 * math.sin(a), 0.03)
        q = (math.cos(0.1 * math.sin(a)), 0.1 * math.sin(a), 0.0, 0.0)
        if k % 2 == 0:
            out.append((PREFIX + "/master/pose", msg.encode_master(nxt("m"), t, t, p, q, True, False), t))
        out.append((PREFIX + "/slave/q_cmd", msg.encode_command(nxt("c"), t + 50_000, k // 2, t, 2, 0, p, q,
                                                                [1e-4 * math.sin(a)] * 3), t + 50_000))
        out.append((PREFIX + "/plant/state", msg.encode_state(nxt("s"), t + 90_000, k, [1e-4] * 3, [0.1, 0.2], p, q),
                    t + 90_000))
        if k % 17 == 0:
            out.append((PREFIX + "/plant/tracker", msg.encode_tracker(nxt("t"), t + 95_000, t, p, q), t + 95_000))
        if k % 50 == 0:
            out.append((PREFIX + "/slave/status", msg.encode_status(nxt("st"), t + 60_000, "following", {"x": k}),
                        t + 60_000))
    return out


def write_synthetic(path, seconds: float = 1.0, seed: int = 0, finish: bool = True, **kw):
    """A recording of :func:`synthetic_stream` by :class:`RecordingWriter`; returns the stream."""
    stream = synthetic_stream(seconds, seed)
    fh = open(path, "wb")
    w = RecordingWriter(fh, PREFIX, {"robot": {"name": "xu-simaan-7.5mm", "file": ROBOT}}, **kw)
    for key, payload, t in stream:
        w.write(key, payload, t)
    if finish:
        w.finish()
        fh.close()
        return stream
    return stream, w, fh


def raw_messages(path):
    """(key, payload, log_time) of the raw channels in file order, read by mcap's own reader (CRCs checked)."""
    with open(path, "rb") as fh:
        return [(c.topic, m.data, m.log_time) for _, c, m in
                make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False)
                if not is_derived_topic(c.topic)]


class Subscriber:
    """A test-side zenoh peer listening on a free loopback port, collecting every sample of ``<prefix>/**``
    (key, payload, receive time ns) in arrival order from a ring drained every millisecond."""

    def __init__(self, prefix: str = PREFIX):
        self.port = free_port()
        self.node = Node(open_session(make_config([loopback_endpoint(self.port)], [])), prefix, "test")
        self._inbox = self.node.inbox("**", 1 << 17, with_keys=True)
        self.got = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop.is_set():
            batch = self._inbox.drain()
            if batch:
                t = time.monotonic_ns()
                with self.lock:
                    self.got.extend((k, p, t) for k, p in batch)
            time.sleep(0.001)

    def count(self) -> int:
        with self.lock:
            return len(self.got)

    def close(self):
        time.sleep(0.1)
        self._stop.set()
        self._th.join()
        self.got.extend((k, p, time.monotonic_ns()) for k, p in self._inbox.drain())
        self.node.close()

    @property
    def endpoint(self) -> str:
        return loopback_endpoint(self.port)


def cli(*args, timeout: float = 120.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


def replay_args(sub: Subscriber, *extra):
    """``teleop replay`` options for a replay that reaches ``sub`` only (its own listen port, no progress)."""
    return ["--listen", loopback_endpoint(free_port()), "--connect", sub.endpoint, "--no-progress", *extra]


def one_line_error(r: subprocess.CompletedProcess, command: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith(f"teleop {command}: error:"), r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    return lines[0]
