"""Long run: master, slave, plant and logger for ten minutes at 1 kHz (memory growth, deadline misses).

    python bench/bench_longrun.py [--seconds 600] [--robot FILE] [--json PATH]

Starts the nodes as separate processes on loopback (free ports, multicast scouting off), with a
bench-side zenoh peer that timestamps every command the slave publishes.  Per minute it prints the
slave's command-period figures (from the commands' send stamps: p99 |period - 1 ms| and the fraction
of periods over 2 ms, i.e. deadline misses) and every node's resident memory (VmRSS).  At the end:
memory growth per node from the end of the first minute to the end (target < 20 MB) and the last
minute's miss rate against the first minute's (target: no worse).  Not part of the tests (it runs
for ten minutes); docs/benchmarks.md gives its figures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cbr  # noqa: E402
from cbr.robots import DEFAULT_ROBOT  # noqa: E402
from teleop import messages as msg  # noqa: E402
from teleop.transport import TOPIC_Q_CMD, Node, free_port, key_prefix, loopback_endpoint, make_config, open_session  # noqa: E402

PERIOD_NS = 1_000_000
MISS_NS = 2_000_000
MEMORY_GROWTH_TARGET_MB = 20.0
NODES = ("plant", "slave", "master", "record")


def _rss_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class CommandClock:
    """Send stamps of every command, bucketed per minute (the bench's own zenoh peer)."""

    def __init__(self, node: Node):
        self.lock = threading.Lock()
        self.stamps: list[int] = []
        node.subscribe(TOPIC_Q_CMD, self._on)

    def _on(self, payload: bytes, t_rx: int) -> None:
        c = msg.decode_command(payload)
        with self.lock:
            self.stamps.append(c.t_send_ns)

    def take(self) -> np.ndarray:
        with self.lock:
            out, self.stamps = self.stamps, []
        return np.sort(np.asarray(out, dtype=np.int64))


def _period_figures(stamps: np.ndarray, last: int | None) -> dict:
    if last is not None and len(stamps):
        stamps = np.concatenate([[last], stamps])
    d = np.diff(stamps)
    if not len(d):
        return {"n": 0, "p99_period_error_us": float("nan"), "miss_fraction": float("nan")}
    err = np.abs(d - PERIOD_NS) / 1e3
    return {"n": int(len(d)), "p50_period_error_us": float(np.percentile(err, 50)),
            "p99_period_error_us": float(np.percentile(err, 99)), "max_period_error_us": float(err.max()),
            "miss_fraction": float(np.mean(d > MISS_NS))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--robot", default=DEFAULT_ROBOT)
    ap.add_argument("--json", metavar="PATH")
    a = ap.parse_args()
    desc = cbr.load_description(a.robot)
    names = ("bench",) + NODES
    ports = {n: free_port() for n in names}

    def args(me):
        out = ["--listen", loopback_endpoint(ports[me])]
        for n in names:
            if n != me:
                out += ["--connect", loopback_endpoint(ports[n])]
        return out

    tmp = tempfile.mkdtemp(prefix="cbr-longrun-")
    node = Node(open_session(make_config([loopback_endpoint(ports["bench"])],
                                         [loopback_endpoint(ports[n]) for n in NODES])), key_prefix(desc.name), "bench")
    clock = CommandClock(node)
    extra = {"record": ["--out", os.path.join(tmp, "longrun.mcap")], "master": ["--master", "figure8"]}
    procs = {}
    for n in NODES:
        procs[n] = subprocess.Popen(
            [sys.executable, "-m", "teleop.cli", n, "--robot", a.robot, *extra.get(n, []), *args(n)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        if n == "plant":
            time.sleep(3.0)  # its exact tables (cached after the first run)
    time.sleep(3.0)
    clock.take()
    minutes = []
    last = None
    t0 = time.monotonic()
    n_min = max(1, int(round(a.seconds / 60.0)))
    window = a.seconds / n_min
    try:
        for k in range(n_min):
            time.sleep(max(0.0, t0 + (k + 1) * window - time.monotonic()))
            st = clock.take()
            fig = _period_figures(st, last)
            last = int(st[-1]) if len(st) else last
            fig["rss_mb"] = {n: _rss_mb(p.pid) for n, p in procs.items()}
            fig["minute"] = k + 1
            minutes.append(fig)
            print(f"minute {k + 1:2d}: {fig['n']:6d} periods, p99 |err| {fig['p99_period_error_us']:7.1f} us, "
                  f"over 2 ms {100 * fig['miss_fraction']:.4f} %, RSS MB "
                  + " ".join(f"{n} {v:.1f}" for n, v in fig["rss_mb"].items()), flush=True)
    finally:
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        node.close()
    first, end = minutes[0], minutes[-1]
    growth = {n: end["rss_mb"][n] - first["rss_mb"][n] for n in NODES}
    result = {"seconds": a.seconds, "minutes": minutes, "rss_growth_mb": growth,
              "miss_fraction_first_minute": first["miss_fraction"], "miss_fraction_last_minute": end["miss_fraction"],
              "exit_codes": {n: p.returncode for n, p in procs.items()}}
    print("memory growth after the first minute: " + ", ".join(f"{n} {v:+.1f} MB" for n, v in growth.items())
          + f" (target < {MEMORY_GROWTH_TARGET_MB:.0f} MB each)")
    print(f"deadline misses (periods over 2 ms): first minute {100 * first['miss_fraction']:.4f} %, "
          f"last minute {100 * end['miss_fraction']:.4f} %, all minutes "
          f"{100 * float(np.mean([m['miss_fraction'] for m in minutes])):.4f} %")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
