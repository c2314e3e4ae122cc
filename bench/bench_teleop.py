"""Benchmark of the telemanipulation loop: slave compute per tick, plant step, and a whole session.

    python bench/bench_teleop.py [--seconds 10] [--robot FILE]

Prints medians and percentiles next to the targets: slave loop at
1 kHz p99 |period error| <= 100 us and <= 0.01 % of periods over 2 ms;
master-to-command latency across processes p50 <= 0.3 ms, p99 <= 1 ms;
slave compute per tick <= 300 us.  ``--seconds 60`` gives the 60 s figure.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cbr  # noqa: E402
from teleop import messages as msg  # noqa: E402
from teleop.nodes.master import ScriptedDevice  # noqa: E402
from teleop.nodes.plant import PlantOptions, TruePlant  # noqa: E402
from teleop.nodes.slave import SlaveController, SlaveOptions, build_controller_robot  # noqa: E402

MS = 1_000_000


def _pct(a, p):
    return float(np.percentile(np.asarray(a), p))


def bench_compute(robot_file: str, n: int = 5000) -> dict:
    """Controller tick + command encoding (the command path), and that + the next tick's prefetch (the
    work), in-process (no transport), per tick (us)."""
    _, robot = build_controller_robot(robot_file, False)
    ctl = SlaveController(robot, SlaveOptions())
    dev = ScriptedDevice(robot, "circle")
    samples = []
    for i in range(n):
        d = dev.read(i * 1e-3)
        samples.append(msg.MasterSample(i, 0, 0, d.position_m, d.quaternion, True, False))
    dts, work = [], []
    for i, s in enumerate(samples):
        t0 = time.perf_counter_ns()
        out = ctl.tick(i * MS, s, i * MS)
        msg.encode_command(i, 0, s.seq, 0, int(out.state), out.flags, out.target_p, out.target_quat, out.q_m)
        t1 = time.perf_counter_ns()
        ctl.prefetch()
        dts.append((t1 - t0) / 1e3)
        work.append((time.perf_counter_ns() - t0) / 1e3)
    dts, work = dts[100:], work[100:]
    return {"p50_us": _pct(dts, 50), "p99_us": _pct(dts, 99), "max_us": max(dts),
            "work_p50_us": _pct(work, 50), "work_p99_us": _pct(work, 99),
            "fast_fraction": ctl.ik.fast_steps / n}


def bench_plant(robot_file: str, n: int = 5000) -> dict:
    desc = cbr.load_description(robot_file)
    t0 = time.perf_counter()
    plant = TruePlant(desc, PlantOptions(), log=open(os.devnull, "w"))
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    qs = rng.uniform(-2e-3, 2e-3, size=(n, 3 * plant.K)).tolist()
    dts = []
    for q in qs:
        t0 = time.perf_counter_ns()
        plant.step(q, 1e-3)
        dts.append((time.perf_counter_ns() - t0) / 1e3)
    inv = plant.inverses[0]
    # one exact solve, for comparison
    seg = desc.build("exact", plant=True).segments[0] if plant.K == 1 else None
    solve_ms = []
    if seg is not None:
        for th in (0.2, 0.6, 1.0):
            t0 = time.perf_counter()
            seg.q_m((th * math.cos(0.4), th * math.sin(0.4)))
            solve_ms.append((time.perf_counter() - t0) * 1e3)
    return {"step_p50_us": _pct(dts, 50), "step_p99_us": _pct(dts, 99), "table_s": build,
            "table_from_cache": bool(inv and inv.from_cache), "exact_solve_ms": solve_ms}


def _cpu_times() -> dict:
    """Per-CPU (busy, steal) clock ticks from /proc/stat (Linux; empty elsewhere)."""
    out = {}
    try:
        with open("/proc/stat") as fh:
            for line in fh:
                f = line.split()
                if f[0].startswith("cpu") and f[0] != "cpu":
                    v = [int(x) for x in f[1:]]
                    out[f[0]] = (v[0] + v[1] + v[2] + v[5] + v[6], v[7] if len(v) > 7 else 0)
    except OSError:
        pass
    return out


_REFERENCE = """
import json, sys, time
from teleop.clock import RateLoop, loop_thread_setup, realtime_setup
realtime_setup("slave")
rt = loop_thread_setup(realtime=True)
loop = RateLoop(1_000_000)
t_end = time.monotonic_ns() + int(float(sys.argv[1]) * 1e9)
while loop.wait() < t_end:
    loop.done()
print(json.dumps({"stats": loop.stats(), "realtime": rt}))
"""


def bench_reference(seconds: float) -> dict:
    """The machine's own noise floor: the slave's loop (same CPU, priority, spin margin) doing nothing,
    no transport, no other node, just before the session."""
    c0 = _cpu_times()
    r = subprocess.run([sys.executable, "-c", _REFERENCE, str(seconds)], capture_output=True, text=True,
                       cwd=os.path.join(os.path.dirname(__file__), ".."))
    c1 = _cpu_times()
    if r.returncode != 0:
        raise SystemExit(f"reference loop failed: {r.stderr[-2000:]}")
    d = json.loads(r.stdout.strip().splitlines()[-1])
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    d["steal_ms"] = {k: 1e3 * (c1[k][1] - c0[k][1]) / hz for k in c1 if k in c0}
    return d


def bench_session(robot_file: str, seconds: float) -> dict:
    """A whole ``teleop session``; also the machine's CPU busy and steal time (a virtual machine's
    host taking the CPU away shows as steal: ticks then start late whatever the loop does)."""
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "s.json")
        c0, t0 = _cpu_times(), time.monotonic()
        r = subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", str(seconds), "--robot",
                            robot_file, "--summary-json", path], capture_output=True, text=True)
        c1, t1 = _cpu_times(), time.monotonic()
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        if r.returncode != 0:
            raise SystemExit(f"session failed: {r.stderr[-2000:]}")
        with open(path) as fh:
            s = json.load(fh)
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    # (busy time is sampled at the scheduler tick, which aliases with a 1 kHz loop: only steal is shown)
    s["machine"] = {"load_1min": load, "seconds": t1 - t0,
                    "cpu": {k: {"steal_ms": 1e3 * (c1[k][1] - c0[k][1]) / hz} for k in c1 if k in c0}}
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--robot", default="xu-simaan-7.5mm")
    ap.add_argument("--reference-seconds", type=float, default=10.0,
                    help="length of the bare reference loop run before the session (0: none)")
    a = ap.parse_args()
    c = bench_compute(a.robot)
    p = bench_plant(a.robot)
    ref = bench_reference(a.reference_seconds) if a.reference_seconds > 0 else None
    s = bench_session(a.robot, a.seconds)
    pe, la = s["period_error_us"], s["latency_us"]
    br = s.get("latency_breakdown_us") or {}
    lp = s.get("loop") or {}
    rt = lp.get("realtime") or {}
    mach = s["machine"]
    rows = [
        ("slave tick to command, in-process (p50 / p99)", f"{c['p50_us']:.0f} / {c['p99_us']:.0f} us", ""),
        ("  with the next tick's prefetch (p50 / p99)", f"{c['work_p50_us']:.0f} / {c['work_p99_us']:.0f} us",
         f"IK fast path {100 * c['fast_fraction']:.1f} % of ticks"),
        ("slave compute per tick, in session (p50 / p99)",
         f"{s['compute_us']['p50']:.0f} / {s['compute_us']['p99']:.0f} us", "<= 300 us"),
        ("  all work per tick, bookkeeping incl. (p50 / p99)",
         f"{(s.get('work_us') or {}).get('p50', float('nan')):.0f} / "
         f"{(s.get('work_us') or {}).get('p99', float('nan')):.0f} us",
         "(commands out, then states, status, prefetch)"),
        ("plant step (p50 / p99)", f"{p['step_p50_us']:.1f} / {p['step_p99_us']:.1f} us", "< 1000 us"),
        ("plant exact table", f"{p['table_s']:.2f} s" + (" (cache)" if p["table_from_cache"] else " (built)"), ""),
        ("one exact solve", ", ".join(f"{v:.1f}" for v in p["exact_solve_ms"]) + " ms", "(why the table)"),
        (f"slave loop rate ({a.seconds:g} s session)", f"{s['loop_rate_hz']:.2f} Hz", "1000 Hz"),
        ("|period error| p50 / p99 / max", f"{pe['p50']:.0f} / {pe['p99']:.0f} / {pe['max']:.0f} us", "p99 <= 100 us"),
        ("  wake-up lateness p50 / p99 / max (before holds)", " / ".join(
            f"{(s.get('wake_lateness_us') or {}).get(k, float('nan')):.0f}"
            for k in ("p50", "p99", "max")) + " us", ""),
        ("periods over 2 ms", f"{100 * s['periods_over_2ms_fraction']:.3f} %", "<= 0.01 %"),
        ("master-to-command latency p50 / p99", f"{la['p50']:.0f} / {la['p99']:.0f} us", "300 / 1000 us"),
        ("  of which transport / wait for tick / tick (p50)",
         " / ".join(f"{br.get(k, {}).get('p50', float('nan')):.0f}"
                    for k in ("transport", "wait", "tick")) + " us", ""),
        ("ticks held for a due master sample / re-based", f"{lp.get('holds')} / {lp.get('rebases')}", ""),
        ("slave loop thread", f"CPU {rt.get('loop_cpu')}, {rt.get('loop_scheduler')}", ""),
        ("machine during the session", f"load {mach['load_1min']:.2f}; " + ", ".join(
            f"{k} steal {v['steal_ms']:.0f} ms" for k, v in mach["cpu"].items()), "(host took the CPU)"),
    ]
    if ref is not None:
        rs = ref["stats"]
        rows += [(f"reference: bare loop, same setup ({a.reference_seconds:g} s before)",
                  f"{rs['period_error_us']['p50']:.0f} / {rs['period_error_us']['p99']:.0f} / "
                  f"{rs['period_error_us']['max']:.0f} us, {100 * rs['periods_over_2ms_fraction']:.3f} % over 2 ms",
                  "steal " + ", ".join(f"{k} {v:.0f} ms" for k, v in ref["steal_ms"].items()))]
    rows += [
        ("tracking RMS (true tip vs target)", f"{s['tracking_rms']['position_m'] * 1e3:.3f} mm", ""),
        ("messages published / invalid / dropped",
         f"{s['messages']['published']} / {s['messages']['invalid']} / {s['messages']['dropped']}", ""),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'quantity':<{w0}}  {'measured':<{w1}}  target")
    for r in rows:
        print(f"{r[0]:<{w0}}  {r[1]:<{w1}}  {r[2]}")


if __name__ == "__main__":
    main()
