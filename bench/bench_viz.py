"""Benchmark of ``teleop viz``: time per drawn frame and the rate it keeps.

    python bench/bench_viz.py [--seconds 10] [--robot FILE] [--browser] [--session] [--screenshot docs/viz.png]

Cases (medians; a real meshcat server on 127.0.0.1, a real Pinocchio base):

* ``frame``: one frame alone (meshes of every backbone, disks, markers, and the one request to the
  server), drawn back to back: wall and CPU time per frame, and the rate this allows;
* ``30 Hz``: the drawing thread at its default 30 Hz while a producer offers plant states and commands
  at 1 kHz (like the session's topics): achieved rate, update time per frame (wall, CPU), request time;
* ``--browser``: the same with headless Chromium showing the page (the server then forwards every
  frame over the websocket and the browser renders it, in software, on this machine);
* ``--session``: ``teleop session`` for ``--seconds`` without, then with ``--viz``: the slave loop's figures
  of both and the viz process's own from the session's summary (it shares a CPU with master, plant and
  monitor).

``--screenshot PNG`` writes a picture of the two-segment robot bent, with its markers (docs/viz.png).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cbr  # noqa: E402
from teleop import messages as msg  # noqa: E402
from teleop.transport import TOPIC_Q_CMD, TOPIC_STATE  # noqa: E402
from teleop.viz import MeshcatClient, MeshcatServer, RobotScene, VizNode, chromium_screenshot  # noqa: E402
from teleop.viz.scene import Frame  # noqa: E402
from teleop.viz.screenshot import CHROMIUM_ARGS  # noqa: E402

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


class Browser:
    """Headless Chromium showing the viewer until closed (its websocket takes every frame)."""

    def __init__(self, url: str):
        if shutil.which("chromium") is None:
            raise SystemExit("bench_viz: --browser needs chromium (Debian package `chromium`)")
        self._dir = tempfile.TemporaryDirectory()
        self.p = subprocess.Popen(["chromium", *CHROMIUM_ARGS, f"--user-data-dir={self._dir.name}",
                                   "--window-size=800,600", "--remote-debugging-port=0", url],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(4.0)  # page, scripts, websocket

    def close(self) -> None:
        self.p.terminate()
        self.p.wait(10)
        self._dir.cleanup()


def bench_session(seconds: float, robot: str, viz: bool = True) -> dict:
    with tempfile.TemporaryDirectory() as d:
        js = os.path.join(d, "s.json")
        subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", str(seconds), "--robot", robot,
                        "--summary-json", js] + (["--viz"] if viz else []), cwd=ROOT, check=True, capture_output=True)
        with open(js) as fh:
            s = json.load(fh)
    return {"viz": s.get("viz"), "loop_rate_hz": s["loop_rate_hz"], "period_error_us": s["period_error_us"],
            "latency_us": s["latency_us"]}


def write_screenshot(png: str) -> None:
    desc = cbr.load_description("two-segment-4.2mm")
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(desc, MeshcatClient(srv.zmq_url, web_url=srv.web_url))
        scene.set_camera(distance_factor=1.0, azimuth_deg=-60.0, elevation_deg=15.0)
        b = np.array([[math.radians(35) * 0.87, math.radians(35) * 0.5],
                      [math.radians(-50) * 0.87, math.radians(-50) * 0.5]])
        T = scene.T_world_bds @ scene.disk_poses(b)[-1]
        q = (1.0, 0.0, 0.0, 0.0)
        tip = tuple(T[:3, 3])
        target = tuple(T[:3, 3] + T[:3, :3] @ np.array([0.0015, 0.0, 0.001]))
        tracker = tuple(T[:3, 3] + np.array([0.0004, -0.0003, 0.0002]))
        scene.draw(Frame(bending_rad=b, tip=(tip, q), target=(target, q), tracker=(tracker, q)))
        with tempfile.TemporaryDirectory() as d:
            raw = os.path.join(d, "raw.png")
            chromium_screenshot(srv.web_url, raw, size=(640, 480))
            from matplotlib import image as mpimg
            img = mpimg.imread(raw)
            mpimg.imsave(png, img[22:, :, :3])  # without meshcat's "Open Controls" bar
        print(f"wrote {png} ({os.path.getsize(png) / 1024:.0f} kB)")
    finally:
        srv.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--robot", default="xu-simaan-7.5mm")
    ap.add_argument("--browser", action="store_true", help="also with headless Chromium showing the page")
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
            br = Browser(srv.web_url)
            try:
                scene.client.request_s.clear()
                rows.append(rate_row("30 Hz thread, 1 kHz producer, browser", bench_rate(scene, a.seconds)))
            finally:
                br.close()
    finally:
        srv.close()
    if a.session:
        ref = bench_session(a.seconds, a.robot, viz=False)
        rows.append((f"teleop session, no viz ({a.seconds:g} s)",
                     f"slave loop {ref['loop_rate_hz']:.2f} Hz, period error p99 {ref['period_error_us']['p99']} us, "
                     f"latency p99 {ref['latency_us']['p99']:.0f} us"))
        s = bench_session(a.seconds, a.robot)
        v = s["viz"]
        fi = v["frame_interval_ms"]
        rows.append((f"teleop session --viz ({a.seconds:g} s)",
                     f"{v['rate_hz']:.1f} Hz (frame interval p50 / p99 {fi['p50']:.1f} / {fi['p99']:.1f} ms), "
                     f"{v['frames']} frames, update {v['update_ms']['p50']:.2f} ms wall / "
                     f"{v['update_cpu_ms']['p50']:.2f} ms CPU (p50); slave loop {s['loop_rate_hz']:.2f} Hz, "
                     f"period error p99 {s['period_error_us']['p99']} us, latency p99 {s['latency_us']['p99']:.0f} us"))
    w = max(len(r[0]) for r in rows)
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]}")


if __name__ == "__main__":
    main()
