"""Benchmark of ``teleop viz``: time per drawn frame, the rate it keeps, and what browsers cost.

    python bench/bench_viz.py [--seconds 10] [--robot FILE] [--browser] [--clients N] [--session]
                              [--screenshot docs/viz.png]

Cases (medians; a real meshcat server on 127.0.0.1, a real Pinocchio base):

* ``frame``: one frame alone (meshes of every backbone, disks, markers, and the one request to the
  server), drawn back to back: wall and CPU time per frame, and the rate this allows;
* ``30 Hz``: the drawing thread at its default 30 Hz while a producer offers plant states and commands
  at 1 kHz (like the session's topics): achieved rate, update time per frame (wall, CPU), request time;
* ``--browser``: the same with headless Chromium showing the page (the server then forwards every
  frame over the websocket and the browser renders it, in software, on this machine);
* ``--clients N``: the back-to-back frame (the server's answer included) and the 30 Hz thread, first with no
  browser (the machine's floor, this minute), then with N headless Chromium pages open: answer time, rate,
  and the frames each browser got (a slow one gets fewer, newer frames: ``superseded``);
* ``--session``: ``teleop session`` for ``--seconds`` without, then with ``--viz``: the slave loop's figures
  of both and the viz process's own from the session's summary (it shares a CPU with master, plant and
  monitor); with ``--clients N`` also ``--viz`` with N Chromium pages on its viewer, beside the ``--viz`` run
  without a browser (the floor).

``--screenshot PNG`` writes a picture of the two-segment robot bent, with its markers, at the default camera
(docs/viz.png).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cbr  # noqa: E402
from teleop import messages as msg  # noqa: E402
from teleop.transport import TOPIC_Q_CMD, TOPIC_STATE  # noqa: E402
from teleop.viz import MeshcatClient, MeshcatServer, RobotScene, VizNode, chromium_screenshot  # noqa: E402
from teleop.viz.scene import Frame  # noqa: E402
from teleop.viz.screenshot import CHROMIUM_ARGS  # noqa: E402
from teleop.viz.server import page_serves  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _bend(i: int, K: int) -> np.ndarray:
    a = 2.0 * math.pi * i / 3000.0  # one turn in 3 s at 1 kHz
    return np.tile([0.4 * math.cos(a), 0.4 * math.sin(a)], (K, 1))


def bench_frame(scene: RobotScene, n: int = 300) -> dict:
    """Frames drawn back to back (each one a new state, each waiting for the server's answer): wall and
    CPU ms per frame."""
    wall, cpu = [], []
    for i in range(n):
        f = Frame(bending_rad=_bend(10 * i, scene.K), tip=((0.0, 0.0, 0.03 + 1e-6 * i), (1.0, 0.0, 0.0, 0.0)))
        t0, c0 = time.perf_counter(), time.thread_time()
        scene.draw(f)
        scene.client.flush()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return {"wall_ms": 1e3 * float(np.median(wall)), "cpu_ms": 1e3 * float(np.median(cpu))}


def bench_rate(scene: RobotScene, seconds: float) -> dict:
    """The drawing thread at 30 Hz under a 1 kHz producer of states and commands."""
    node = VizNode(scene, 30.0).start()
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end:
        b = _bend(i, scene.K).reshape(-1)
        node.submit_payload(TOPIC_STATE, msg.encode_state(i, time.monotonic_ns(), i, (0.0,) * (3 * scene.K), b,
                                                          (0.0, 0.0, 0.03), (1.0, 0.0, 0.0, 0.0)))
        node.submit_payload(TOPIC_Q_CMD, msg.encode_command(i, 0, i, 0, 2, 0, (0.001, 0.0, 0.03), (1.0, 0.0, 0.0, 0.0),
                                                            (0.0,) * (3 * scene.K)))
        i += 1
        time.sleep(1e-3)
    return node.stop()


class Browsers:
    """``n`` headless Chromium pages showing ``url`` until closed (their websockets take the frames), each in a
    process group of its own; with ``client``, waits until the server counts them connected."""

    def __init__(self, url: str, n: int = 1, client: MeshcatClient | None = None, timeout_s: float = 60.0):
        if shutil.which("chromium") is None:
            raise SystemExit("bench_viz: browsers need chromium (Debian package `chromium`)")
        self._dir = tempfile.TemporaryDirectory(ignore_cleanup_errors=True)
        self.procs = [subprocess.Popen(["chromium", *CHROMIUM_ARGS, f"--user-data-dir={self._dir.name}/{i}",
                                        "--window-size=800,600", url], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL, start_new_session=True) for i in range(n)]
        t_end = time.monotonic() + timeout_s
        if client is None:
            time.sleep(min(timeout_s, 5.0))  # page, scripts, websocket
            return
        while client.stats()["browsers"] < n:
            if time.monotonic() > t_end:
                self.close()
                raise SystemExit(f"bench_viz: {n} browsers did not connect within {timeout_s:g} s")
            time.sleep(0.2)
        time.sleep(1.0)  # the scene reaches them

    def close(self) -> None:
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        self._dir.cleanup()


def bench_clients(scene: RobotScene, n: int, seconds: float) -> list[tuple[str, str]]:
    """The back-to-back frame and the 30 Hz thread with no browser (the floor), then with ``n`` pages open."""
    rows = []

    def run(label: str, n: int) -> None:
        before = {i: b["written"] for i, b in enumerate(scene.client.stats()["per_browser"])}
        f = bench_frame(scene)
        scene.client.request_s.clear()
        st = bench_rate(scene, seconds)
        fi = st["frame_interval_ms"]
        got = scene.client.stats()["per_browser"]
        per = ", ".join(f"{(b['written'] - before.get(i, 0)) / seconds:.1f}" for i, b in enumerate(got[:n]))
        rows.append((label, f"answer {f['wall_ms']:.2f} ms per frame back to back; 30 Hz thread: "
                            f"{st['rate_hz']:.1f} Hz (frame interval p50 / p99 {fi['p50']:.1f} / {fi['p99']:.1f} ms), "
                            f"{st['server_busy']} ticks the server was busy"
                            + (f"; per browser {per} messages/s, superseded "
                               f"{', '.join(str(b['superseded']) for b in got[:n])}" if n and got else "")
                            + f" (load {os.getloadavg()[0]:.1f})"))

    run("no browser (floor)", 0)
    br = Browsers(scene.client.web_url, n, scene.client)
    try:
        run(f"{n} browsers", n)
    finally:
        br.close()
    return rows


def bench_session(seconds: float, robot: str, viz: bool = True, clients: int = 0) -> dict:
    """``teleop session`` (``--viz``; ``clients`` Chromium pages on its viewer once the page serves): its
    summary's figures."""
    with tempfile.TemporaryDirectory() as d:
        js = os.path.join(d, "s.json")
        p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "session", "--seconds", str(seconds), "--robot",
                              robot, "--summary-json", js] + (["--viz"] if viz else []), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        err: list[str] = []
        url = threading.Event()
        urls: list[str] = []

        def read() -> None:
            for line in iter(p.stderr.readline, ""):
                err.append(line)
                if "viewer at " in line and not urls:
                    urls.append(line.split("viewer at ", 1)[1].strip())
                    url.set()

        t = threading.Thread(target=read, daemon=True)
        t.start()
        br = None
        try:
            if clients and url.wait(60):
                t_end = time.monotonic() + 60
                while not page_serves(urls[0]) and time.monotonic() < t_end:
                    time.sleep(0.1)
                br = Browsers(urls[0], clients)
            p.stdout.read()
            p.wait(seconds + 120)
        finally:
            if br is not None:
                br.close()
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        t.join(5)
        if p.returncode != 0:
            raise SystemExit(f"bench_viz: the session ended with status {p.returncode}: {''.join(err)[-800:]}")
        with open(js) as fh:
            s = json.load(fh)
    return {"viz": s.get("viz"), "loop_rate_hz": s["loop_rate_hz"], "period_error_us": s["period_error_us"],
            "latency_us": s["latency_us"], "over_2ms": s.get("periods_over_2ms_fraction"),
            "wake_lateness_us": s.get("wake_lateness_us"), "load": os.getloadavg()[0]}


def loop_figures(s: dict) -> str:
    """The slave loop's figures of a session summary."""
    wl = s.get("wake_lateness_us") or {}
    over = s.get("over_2ms")
    return (f"slave loop {s['loop_rate_hz']:.2f} Hz, period error p99 / max {s['period_error_us']['p99']:.0f} / "
            f"{s['period_error_us']['max']:.0f} us, periods > 2 ms {0 if over is None else 100 * over:.3f} %, "
            f"wake lateness p99 {wl.get('p99', float('nan')):.0f} us, latency p99 {s['latency_us']['p99']:.0f} us "
            f"(load {s['load']:.1f})")


def write_screenshot(png: str) -> None:
    desc = cbr.load_description("two-segment-4.2mm")
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(desc, MeshcatClient(srv.zmq_url, web_url=srv.web_url))
        d = scene.T_world_bds[:3, :3].T @ scene.camera_right_world  # across the view: a tip moves along (bx, -by)
        u = np.array([d[0], -d[1]]) / math.hypot(d[0], d[1])
        b = np.array([math.radians(35) * u, math.radians(-50) * u])
        T = scene.T_world_bds @ scene.disk_poses(b)[-1]
        q = (1.0, 0.0, 0.0, 0.0)
        tip = tuple(T[:3, 3])
        target = tuple(T[:3, 3] + T[:3, :3] @ np.array([0.0015, 0.0, 0.001]))
        tracker = tuple(T[:3, 3] + np.array([0.0004, -0.0003, 0.0002]))
        scene.draw(Frame(bending_rad=b, tip=(tip, q), target=(target, q), tracker=(tracker, q)))
        chromium_screenshot(srv.web_url, png, size=(640, 480))  # without meshcat's control panel
        print(f"wrote {png} ({os.path.getsize(png) / 1024:.0f} kB)")
    finally:
        srv.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--robot", default="xu-simaan-7.5mm")
    ap.add_argument("--browser", action="store_true", help="also with headless Chromium showing the page")
    ap.add_argument("--clients", type=int, default=0, metavar="N",
                    help="also with N headless Chromium pages, beside the same without (and with --session)")
    ap.add_argument("--session", action="store_true", help="also a teleop session --viz of --seconds")
    ap.add_argument("--screenshot", metavar="PNG", help="write a picture of the scene and exit")
    a = ap.parse_args()
    if a.screenshot:
        write_screenshot(a.screenshot)
        return
    desc = cbr.load_description(a.robot)
    srv = MeshcatServer(0)
    rows = []
    try:
        scene = RobotScene(desc, MeshcatClient(srv.zmq_url, web_url=srv.web_url))
        f = bench_frame(scene)
        rows.append(("one frame back to back (no browser)", f"{f['wall_ms']:.2f} ms wall, {f['cpu_ms']:.2f} ms CPU "
                     f"-> up to {1e3 / f['wall_ms']:.0f} Hz"))

        def rate_row(label: str, st: dict) -> tuple[str, str]:
            fi = st["frame_interval_ms"]
            return (label, f"{st['rate_hz']:.1f} Hz (frame interval p50 / p99 {fi['p50']:.1f} / {fi['p99']:.1f} ms; "
                           f"target 30 Hz), update {st['update_ms']['p50']:.2f} ms "
                           f"wall / {st['update_cpu_ms']['p50']:.2f} ms CPU, "
                           f"server answer {st['request_ms']['p50']:.2f} ms (p50), "
                           f"{st['frames']} frames, {st['superseded']} superseded, "
                           f"{st['server_busy']} ticks the server was busy")

        rows.append(rate_row("30 Hz thread, 1 kHz producer", bench_rate(scene, a.seconds)))
        if a.browser:
            br = Browsers(srv.web_url, 1, scene.client)
            try:
                scene.client.request_s.clear()
                rows.append(rate_row("30 Hz thread, 1 kHz producer, browser", bench_rate(scene, a.seconds)))
            finally:
                br.close()
        if a.clients:
            rows += bench_clients(scene, a.clients, a.seconds)
    finally:
        srv.close()
    if a.session:
        ref = bench_session(a.seconds, a.robot, viz=False)
        rows.append((f"teleop session, no viz ({a.seconds:g} s)", loop_figures(ref)))

        def viz_row(label: str, s: dict) -> tuple[str, str]:
            v = s["viz"]
            fi = v["frame_interval_ms"] or {}
            br = v.get("browsers") or {}
            per = ", ".join(str(b["written"]) for b in br.get("per_browser", []))
            return (label, f"viz {v['rate_hz'] or float('nan'):.1f} Hz (frame interval p50 / p99 "
                           f"{fi.get('p50') or float('nan'):.1f} / {fi.get('p99') or float('nan'):.1f} ms), "
                           f"{v['frames']} frames, update {v['update_ms']['p50']:.2f} ms wall / "
                           f"{v['update_cpu_ms']['p50']:.2f} ms CPU (p50)"
                           + (f", messages written per browser {per}" if per else "") + "; " + loop_figures(s))

        rows.append(viz_row(f"teleop session --viz ({a.seconds:g} s; the floor)", bench_session(a.seconds, a.robot)))
        if a.clients:
            rows.append(viz_row(f"teleop session --viz, {a.clients} browsers ({a.seconds:g} s)",
                                bench_session(a.seconds, a.robot, clients=a.clients)))
    w = max(len(r[0]) for r in rows)
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]}")


if __name__ == "__main__":
    main()
