"""Benchmark of recording and replay against their speed targets; prints medians.

    python bench/bench_recorder.py [--runs 3] [--seconds 10] [--messages 200000] [--skip-session]

* **writer** offline: session-like traffic (1 kHz state and command, 500 Hz master, 60 Hz tracker, 20 Hz
  status) through :class:`teleop.recording.RecordingWriter` into a file, raw messages per second of wall
  time, with the derived channels (the default, 100 Hz) and without; mcap's own ``Writer`` for reference.
  Target: >= 100 k messages/s.
* **control ticks** with and without recording: whole ``teleop session`` runs alternately with and
  without ``--record``, the slave's period error (p50 / p99 / max) and master-to-command latency from
  their summaries; the logger's own figures (receive-to-written lag, time per message, queue depth,
  CPU).  Target: no control tick delayed by more than 0.5 ms by recording.
* **replay** at rate 1 of a session recording to a subscriber in this process: the replay's own
  scheduling error (publish time - deadline) and the subscriber's error (receive times against the
  recorded log times, after removing the median offset).  Target: p99 <= 1 ms.

The machine's load average is printed with every figure: on a shared 2-core machine other processes
take the CPUs away, and the tails then measure them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from replay_helpers import PREFIX, synthetic_stream  # noqa: E402

from teleop.recording import RecordingWriter  # noqa: E402
from teleop.transport import Node, free_port, loopback_endpoint, make_config, open_session  # noqa: E402

ROBOT = "xu-simaan-7.5mm"


def _load() -> float:
    return os.getloadavg()[0]


def bench_writer(n_messages: int, runs: int) -> dict:
    """Raw messages/s through RecordingWriter (derived on / off) and mcap's Writer, to a real file."""
    from mcap.writer import CompressionType, Writer

    stream = synthetic_stream(n_messages / 2700.0, seed=0)[:n_messages]
    out = {}
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "w.mcap")
        for name, hz in (("derived 100 Hz", 100.0), ("raw only", 0.0)):
            rates = []
            for _ in range(runs):
                with open(path, "wb") as fh:
                    t0 = time.perf_counter()
                    w = RecordingWriter(fh, PREFIX, {}, derived_max_hz=hz)
                    for key, payload, t in stream:
                        w.write(key, payload, t)
                        w.maybe_flush()
                    w.finish()
                    rates.append(len(stream) / (time.perf_counter() - t0))
            out[name] = statistics.median(rates)
        rates = []
        for _ in range(runs):
            with open(path, "wb") as fh:
                t0 = time.perf_counter()
                w = Writer(fh, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
                w.start()
                cid = w.register_channel("x", "cbr-binary-v1", w.register_schema("x", "", b""))
                for _key, payload, t in stream:
                    w.add_message(cid, log_time=t, data=payload, publish_time=t)
                w.finish()
                rates.append(len(stream) / (time.perf_counter() - t0))
        out["mcap Writer (reference, raw only)"] = statistics.median(rates)
    out["messages"] = len(stream)
    return out


def _session(seconds: float, record: str | None) -> dict:
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "s.json")
        cmd = [sys.executable, "-m", "teleop.cli", "session", "--seconds", str(seconds), "--robot", ROBOT,
               "--summary-json", path] + (["--record", record] if record else [])
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"session failed: {r.stderr[-1000:]}")
        with open(path) as fh:
            return json.load(fh)


def bench_control(seconds: float, runs: int, record_path: str) -> dict:
    """Sessions alternately without and with recording: the slave's period error and latency."""
    rows = {"without recording": [], "with recording": []}
    logger = []
    for _ in range(runs):
        for name in rows:
            load = _load()
            s = _session(seconds, record_path if name == "with recording" else None)
            rows[name].append({"p50": s["period_error_us"]["p50"], "p99": s["period_error_us"]["p99"],
                               "max": s["period_error_us"]["max"], "lat_p99": s["latency_us"]["p99"],
                               "over_2ms": s["periods_over_2ms_fraction"], "load": load,
                               "tick_p99": ((s.get("latency_breakdown_us") or {}).get("tick") or {}).get("p99"),
                               "compute_p99": (s.get("compute_us") or {}).get("p99"),
                               "compute_max": (s.get("compute_us") or {}).get("max"),
                               "sched": (s["loop"].get("realtime") or {}).get("loop_scheduler")})
            if "record" in s:
                logger.append(s["record"])
    return {"rows": rows, "logger": logger}


_BARE = """
import sys, time
from teleop.tools.replay import _replay_thread_setup, SPIN_NS
from teleop.clock import realtime_setup
realtime_setup("replay")
_replay_thread_setup()
mono = time.monotonic_ns
errs = []
t0 = mono() + 1_000_000
for i in range(int(sys.argv[1])):
    dl = t0 + i * 370_000
    while True:
        rem = dl - mono()
        if rem > SPIN_NS:
            time.sleep((rem - SPIN_NS) * 1e-9)
            continue
        while mono() < dl:
            pass
        break
    errs.append(mono() - dl)
errs.sort()
print(errs[len(errs) // 2] / 1e3, errs[int(len(errs) * 0.99)] / 1e3, errs[-1] / 1e3)
"""


def bench_bare(n: int) -> dict:
    """The machine's floor: the replay thread's placement and sleep-then-spin to a deadline every 0.37 ms
    (a session's mean message interval), nothing else; error (us)."""
    r = subprocess.run([sys.executable, "-c", _BARE, str(n)], capture_output=True, text=True)
    p50, p99, mx = map(float, r.stdout.split())
    return {"p50": p50, "p99": p99, "max": mx}


def bench_replay(path: str, runs: int) -> list[dict]:
    """Replay ``path`` at rate 1 (a process) to a callback subscriber here; both timing errors (us)."""
    from teleop.recording.reader import open_scanner

    fh, sc = open_scanner(path)
    log = {}
    for ch, m in sc.messages():
        if not ch.topic.startswith("/"):
            log.setdefault((ch.topic, m.data), m.log_time)
    fh.close()
    from teleop.clock import _set_fifo, realtime_setup

    realtime_setup("bench")  # the GIL switch interval and timer slack of the nodes
    out = []
    for _ in range(runs):
        port = free_port()
        # the subscriber's zenoh threads (started by open) inherit SCHED_FIFO 20: a real-time receiver, so
        # that its own scheduling on this shared machine stays out of the measurement (as far as it can)
        policy = os.sched_getscheduler(0), os.sched_getparam(0)
        _set_fifo(20)
        node = Node(open_session(make_config([loopback_endpoint(port)], [])), PREFIX, "bench")
        try:
            os.sched_setscheduler(0, policy[0], policy[1])
        except OSError:
            pass
        got = []
        lock = threading.Lock()

        def cb(key, payload, t_rx):
            with lock:
                got.append((key, payload, t_rx))

        node.subscribe_keys("**", cb)
        with tempfile.TemporaryDirectory() as d:
            res = os.path.join(d, "r.json")
            load = _load()
            bare = bench_bare(10_000)
            r = subprocess.run([sys.executable, "-m", "teleop.cli", "replay", path, "--listen",
                                loopback_endpoint(free_port()), "--connect", loopback_endpoint(port), "--no-progress",
                                "--json", res], capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"replay failed: {r.stderr[-1000:]}")
            with open(res) as f:
                rr = json.load(f)
        time.sleep(0.2)
        node.close()
        rel = np.array([t_rx - log[(k, p)] for k, p, t_rx in got], dtype=float)
        err = np.abs(rel - np.median(rel)) / 1e3
        out.append({"sched": rr["timing_error_us"], "late_over_1ms": rr["late_over_1ms"], "received": len(got),
                    "messages": rr["messages"], "rx_p50": float(np.percentile(err, 50)),
                    "rx_p99": float(np.percentile(err, 99)), "rx_max": float(err.max()), "load": load, "bare": bare,
                    "realtime": rr.get("realtime")})
    return out


def _med(rows, key):
    v = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(v) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each session (s)")
    ap.add_argument("--messages", type=int, default=200_000, help="messages of the offline writer benchmark")
    ap.add_argument("--skip-session", action="store_true", help="writer only (no sessions, no replay)")
    ap.add_argument("--replay", metavar="FILE.mcap", help="only the replay figures, of this recording")
    a = ap.parse_args()
    os.chdir(os.path.join(os.path.dirname(__file__), ".."))
    print(f"machine: {os.cpu_count()} CPUs, load average {_load():.2f}")
    if a.replay:
        _print_replay(bench_replay(a.replay, a.runs), a.replay, a.runs)
        return
    w = bench_writer(a.messages, a.runs)
    print(f"\nwriter, offline ({w.pop('messages')} session-like messages, median of {a.runs}; target >= 100k/s)")
    for k, v in w.items():
        print(f"  {k:<36} {v / 1e3:8.0f} k messages/s")
    if a.skip_session:
        return
    with tempfile.TemporaryDirectory() as d:
        rec = os.path.join(d, "rec.mcap")
        c = bench_control(a.seconds, a.runs, rec)
        print(f"\nslave loop, {a.runs} sessions of {a.seconds:g} s each way, alternating (median over runs; "
              f"target: recording delays no tick by > 0.5 ms)")
        print("  period error (us), share of periods over 2 ms, master-to-command latency p99 (us), slave tick")
        print("  compute incl. publishing the command (us), load average")
        print(f"  {'':<20}{'p50':>6}{'p99':>6}{'max':>7}{'>2 ms':>9}{'lat p99':>9}{'tick p99':>9}{'tick max':>9}"
              f"{'load':>6}  scheduler")
        for name, rows in c["rows"].items():
            print(f"  {name:<20}{_med(rows, 'p50'):>6.0f}{_med(rows, 'p99'):>6.0f}{_med(rows, 'max'):>7.0f}"
                  f"{100 * _med(rows, 'over_2ms'):>8.3f}%{_med(rows, 'lat_p99'):>9.0f}{_med(rows, 'compute_p99'):>9.0f}"
                  f"{_med(rows, 'compute_max'):>9.0f}{_med(rows, 'load'):>6.2f}"
                  f"  {rows[0]['sched']}")
            print(f"  {'':<20}max per run: " + ", ".join(f"{r['max']:.0f}" for r in rows) + " us")
        dmax = _med(c["rows"]["with recording"], "max") - _med(c["rows"]["without recording"], "max")
        dp99 = _med(c["rows"]["with recording"], "p99") - _med(c["rows"]["without recording"], "p99")
        dtk = _med(c["rows"]["with recording"], "compute_p99") - _med(c["rows"]["without recording"], "compute_p99")
        print(f"  with - without: period error p99 {dp99:+.0f} us, max {dmax:+.0f} us; tick compute p99 {dtk:+.0f} us")
        lg = c["logger"]
        print(f"  logger: zenoh callback (receive to enqueued) p50 / p99 / max "
              f"{_med([x['callback_us'] for x in lg], 'p50'):.1f} / {_med([x['callback_us'] for x in lg], 'p99'):.1f}"
              f" / {_med([x['callback_us'] for x in lg], 'max'):.0f} us")
        print(f"  logger: receive-to-written p50 / p99 {_med([x['writer_lag_us'] for x in lg], 'p50'):.0f} / "
              f"{_med([x['writer_lag_us'] for x in lg], 'p99'):.0f} us, per message "
              f"{_med([x['write_us'] for x in lg], 'p50'):.1f} us, queue max {_med(lg, 'max_queue'):.0f}, "
              f"CPU {_med(lg, 'cpu_s') / a.seconds * 100:.0f} % of one core (incl. start-up)")
        _print_replay(bench_replay(rec, a.runs), f"a {a.seconds:g} s session recording", a.runs)


def _print_replay(rp: list[dict], what: str, runs: int) -> None:
    print(f"\nreplay at rate 1 of {what} (median of {runs}; target p99 <= 1 ms)")
    print(f"  scheduling (publish - deadline) p50 / p99 / max  {_med([r['sched'] for r in rp], 'p50'):.0f} / "
          f"{_med([r['sched'] for r in rp], 'p99'):.0f} / {_med([r['sched'] for r in rp], 'max'):.0f} us, "
          f"over 1 ms {_med(rp, 'late_over_1ms'):.0f} of {_med(rp, 'messages'):.0f}")
    print(f"  at the subscriber (vs recorded times)            {_med(rp, 'rx_p50'):.0f} / {_med(rp, 'rx_p99'):.0f}"
          f" / {_med(rp, 'rx_max'):.0f} us, received {_med(rp, 'received'):.0f}; load {_med(rp, 'load'):.2f}; "
          f"replay thread {rp[0]['realtime'].get('loop_scheduler')} on CPU {rp[0]['realtime'].get('loop_cpu')}")
    print(f"  the machine's floor (an empty deadline loop, same thread setup, before each run) p50 / p99 / max "
          f"{_med([r['bare'] for r in rp], 'p50'):.0f} / {_med([r['bare'] for r in rp], 'p99'):.0f} / "
          f"{_med([r['bare'] for r in rp], 'max'):.0f} us; per run p99: "
          + ", ".join(f"{r['bare']['p99']:.0f}" for r in rp) + " us (replay: "
          + ", ".join(f"{r['sched']['p99']:.0f}" for r in rp) + ")")


if __name__ == "__main__":
    main()
