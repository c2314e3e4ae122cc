"""teleop viz: a real meshcat server (bound to 127.0.0.1), a real Pinocchio base, real headless Chromium, real
zenoh on loopback (multicast scouting off).

The screenshot tests need the Debian ``chromium`` package (``.ci/run`` installs it); without it they fail,
they do not skip.  Every process a test starts runs in a session of its own and is killed as a whole process
group when the test ends, failed or not (the ``procs`` fixture; Chromium through ``chromium_screenshot``).
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from matplotlib import image as mpimg

import cbr
import teleop.messages as msg
from teleop.transport import TOPIC_Q_CMD, TOPIC_STATE, TOPIC_TRACKER
from teleop.viz import MeshcatClient, MeshcatServer, RobotScene, ViewerError, VizNode, VizProcess, chromium_screenshot
from teleop.viz.bridge import Outbox
from teleop.viz.meshes import pose_matrix
from teleop.viz.scene import NODE_BASE, NODE_CONTINUUM, NODE_ROOT, Frame
from teleop.viz.screenshot import CHROMIUM_ARGS, DRAWN_PATH

ROOT = os.path.join(os.path.dirname(__file__), "..")
ROBOT = "xu-simaan-7.5mm"
TWO = "two-segment-4.2mm"


# ---------------------------------------------------------------- helpers

def screenshot(url: str, png: str) -> np.ndarray:
    """The library's picture of the live page (:func:`chromium_screenshot`: once the robot is drawn) as (H, W, 3)
    floats in [0, 1]; no Chromium is a failure."""
    if shutil.which("chromium") is None:
        pytest.fail("chromium is not installed (Debian package `chromium`; .ci/run installs it)")
    chromium_screenshot(url, png)
    return mpimg.imread(png)[:, :, :3]


def magenta_mask(img: np.ndarray) -> np.ndarray:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 0.3) & (b > 0.3) & (g < 0.5 * np.minimum(r, b)) & (np.abs(r - b) < 0.3)


def magenta_pixels(img: np.ndarray) -> int:
    """Pixels of the secondaries' magenta (any shading): red and blue alike, green far below both."""
    return int(np.count_nonzero(magenta_mask(img)))


def cyan_pixels(img: np.ndarray) -> int:
    """Pixels of the tracker's cyan cube (0x00E0FF, any shading); the sky's blues have far more red."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((b > 0.3) & (r < 0.15 * b) & (g > 0.6 * b)))


def green_pixels(img: np.ndarray) -> int:
    """Pixels where green dominates: the target's translucent ball over sky or floor, the triads' y axes."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((g > r + 0.15) & (g > b + 0.05)))


def orange_pixels(img: np.ndarray) -> int:
    """Pixels of the base's orange insertion slide (URDF colour 0.9 0.5 0.1, any shading)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((r > 0.3) & (g > 0.4 * r) & (g < 0.7 * r) & (b < 0.3 * r)))


def listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp{,6}) of the TCP sockets listening on ``port``."""
    out = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(f):
            continue
        for line in open(f).read().splitlines()[1:]:
            parts = line.split()
            addr, hport = parts[1].rsplit(":", 1)
            if parts[3] == "0A" and int(hport, 16) == port:  # 0A = LISTEN
                out.append(addr)
    return out


LOOPBACK_HEX = {"0100007F", "0000000000000000FFFF00000100007F"}  # 127.0.0.1 (IPv4, IPv4-mapped IPv6)


def across(scene: RobotScene, theta_deg: float) -> np.ndarray:
    """(K, 2) bending vectors of every segment bent ``theta_deg`` across the camera's view, towards the picture's
    right (a segment's tip moves along (b_x, -b_y) in its BDS)."""
    d = scene.T_world_bds[:3, :3].T @ scene.camera_right_world
    u = np.array([d[0], -d[1]]) / math.hypot(d[0], d[1])
    return np.tile(math.radians(theta_deg) * u, (scene.K, 1))


def bent(scene: RobotScene, theta_deg: float = 40.0) -> Frame:
    """A frame with every segment bent ``theta_deg`` across the default view, markers near the tip (world poses)."""
    b = across(scene, theta_deg)
    T = scene.T_world_bds @ scene.disk_poses(b)[-1]
    tip = (tuple(T[:3, 3]), (1.0, 0.0, 0.0, 0.0))
    near = tuple(T[:3, 3] + (0.002, 0.0, 0.0))
    return Frame(bending_rad=b, tip=tip, target=(near, (1.0, 0.0, 0.0, 0.0)), tracker=(near, (1.0, 0.0, 0.0, 0.0)))


@pytest.fixture()
def server():
    s = MeshcatServer(0)
    yield s
    s.close()


@pytest.fixture()
def procs():
    """``spawn(args, **popen)``: a process in a session of its own, killed as a whole group at the end."""
    started: list[subprocess.Popen] = []

    def spawn(args: list[str], **kw) -> subprocess.Popen:
        kw.setdefault("cwd", ROOT)
        p = subprocess.Popen(args, start_new_session=True, **kw)
        started.append(p)
        return p

    yield spawn
    for p in started:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def browser(spawn, url: str, profile: str) -> subprocess.Popen:
    """A headless Chromium showing ``url`` (its websocket takes the frames) until the test ends."""
    return spawn(["chromium", *CHROMIUM_ARGS, f"--user-data-dir={profile}", "--window-size=800,600", url],
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out


def cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline").read().replace("\0", " ")
    except OSError:
        return ""


def alive(pid: int) -> bool:
    try:
        st = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return st != "Z"


# ---------------------------------------------------------------- the screenshot

def test_screenshot_shows_robot_and_base(server, tmp_path):
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url))
    assert scene.warnings == []
    assert scene.draw(bent(scene)) == 1  # one request per frame
    shown = screenshot(server.web_url, str(tmp_path / "shown.png"))
    n_robot, n_base = magenta_pixels(shown), orange_pixels(shown)
    assert n_robot > 1000, f"{n_robot} magenta pixels: the continuum robot is not drawn"
    assert n_base > 500, f"{n_base} orange pixels: the base's insertion slide is not drawn"
    scene.set_visible(NODE_CONTINUUM, False)
    scene.set_visible(NODE_BASE, False)
    hidden = screenshot(server.web_url, str(tmp_path / "hidden.png"))
    assert magenta_pixels(hidden) < 20 and orange_pixels(hidden) < 20, (magenta_pixels(hidden), orange_pixels(hidden))


def test_screenshot_follows_the_state(server, tmp_path):
    """Bending the robot the other way moves its pixels: the picture is the state's, not a fixed drawing."""
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url))
    scene.draw(bent(scene, 40.0))
    a = screenshot(server.web_url, str(tmp_path / "a.png"))
    scene.draw(bent(scene, -40.0))
    b = screenshot(server.web_url, str(tmp_path / "b.png"))

    def centre_x(img):
        r, g, bl = img[..., 0], img[..., 1], img[..., 2]
        m = (r > 0.3) & (bl > 0.3) & (g < 0.5 * np.minimum(r, bl)) & (np.abs(r - bl) < 0.3)
        return float(np.nonzero(m)[1].mean())

    assert centre_x(b) < centre_x(a) - 40, (centre_x(a), centre_x(b))


# ---------------------------------------------------------------- geometry

def test_tubes_follow_the_backbones_and_disks_the_tip():
    """Tube centres are cbr's backbone curves (both segments, every backbone); the end disk is the robot tip."""
    desc = cbr.load_description(TWO)
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(desc, MeshcatClient(srv.zmq_url, web_url=srv.web_url), camera=False)
        rng = np.random.default_rng(7)
        b = rng.uniform(-0.6, 0.6, (2, 2))
        frames = scene.segment_frames(b)
        curves = scene.robot.backbone_curves(b, 17)
        from teleop.viz.meshes import tube_vertices
        from teleop.viz.scene import TUBE_SIDES
        for k, seg in enumerate(scene.robot.segments):
            own = frames[k]
            v, _ = tube_vertices(own, np.zeros((1, 2)), 1e-4, TUBE_SIDES)
            centres = v.reshape(own.shape[0], TUBE_SIDES, 3).mean(axis=1)
            np.testing.assert_allclose(centres, curves[k][3], atol=1e-12)
            for i, xy in enumerate(seg.secondary_xy_m):
                v, _ = tube_vertices(own, np.array([xy]), 1e-4, TUBE_SIDES)
                c = v.reshape(own.shape[0], TUBE_SIDES, 3).mean(axis=1)
                np.testing.assert_allclose(c, curves[k][i][-own.shape[0]:], atol=1e-12)
        tip = scene.robot.tip_pose(b)
        np.testing.assert_allclose(scene.disk_poses(b)[-1], tip, atol=1e-12)
        assert len(scene.disks) == 1 + 4 + 3  # base disk, 4 + 3 subsegment ends
        # poses in the world put the markers in the world; BDS poses (older recordings) in the BDS
        T = scene.T_world_bds @ tip
        scene.draw(Frame(bending_rad=b, tip=(tuple(T[:3, 3]), (1.0, 0, 0, 0))))
        assert scene.poses_in_world is True
        scene.draw(Frame(bending_rad=b, tip=(tuple(tip[:3, 3]), (1.0, 0, 0, 0))))
        assert scene.poses_in_world is False
    finally:
        srv.close()


def test_pose_matrix_is_the_quaternion_rotation():
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    import pinocchio as pin
    R = pin.Quaternion(q[0], q[1], q[2], q[3]).toRotationMatrix()  # pinocchio's constructor is (w, x, y, z)
    np.testing.assert_allclose(pose_matrix((1, 2, 3), q)[:3, :3], R, atol=1e-12)


# ---------------------------------------------------------------- the node: newest only, rate

def _state(seq: int, b: tuple[float, float]) -> bytes:
    return msg.encode_state(seq, time.monotonic_ns(), seq, (0.0, 0.0, 0.0), b, (0.0, 0.0, 0.03), (1.0, 0.0, 0.0, 0.0))


def test_viz_node_draws_only_the_newest_and_counts_bad_payloads(server):
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url), camera=False)
    node = VizNode(scene, 30.0)
    for i in range(100):
        node.submit_payload("cbr/xu-simaan-7.5mm/" + TOPIC_STATE, _state(i, (0.001 * i, 0.0)))
    req = scene.client.requests
    assert node.draw_once() == 1
    assert scene.client.requests == req + 1
    assert node.superseded == 99
    np.testing.assert_array_equal(scene._now["b"], [[0.099, 0.0]])
    assert node.draw_once() == 0  # nothing new: nothing sent
    node.submit(TOPIC_STATE, b"\x01\x03" + b"\x00" * 30)
    node.submit(TOPIC_TRACKER, b"garbage")
    assert node.draw_once() == 0
    assert node.invalid == {"size": 2}


def test_viz_node_thread_keeps_its_rate_under_a_1khz_producer(server):
    """A 1 kHz producer (like plant/state) and the drawing thread at 30 Hz: >= 25 frames per second are drawn
    (30 on a quiet machine; this one is shared), and the producer never waits (submit is a slot write)."""
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url), camera=False)
    node = VizNode(scene, 30.0).start()
    t_end = time.monotonic() + 3.0
    i, worst = 0, 0.0
    while time.monotonic() < t_end:
        p = _state(i, (0.3 * math.cos(i * 1e-3), 0.3 * math.sin(i * 1e-3)))
        t0 = time.perf_counter()
        node.submit_payload(TOPIC_STATE, p)
        node.submit_payload(TOPIC_Q_CMD, msg.encode_command(i, 0, i, 0, 2, 0, (0.0, 0.0, 0.03), (1.0, 0, 0, 0),
                                                            (0.0, 0.0, 0.0)))
        worst = max(worst, time.perf_counter() - t0)
        i += 1
        time.sleep(1e-3)
    st = node.stop()
    assert st["error"] is None
    assert st["rate_hz"] is not None and st["rate_hz"] >= 25.0, st
    assert st["superseded"] > 0.8 * (2 * i - 2 * st["frames"]), st
    assert worst < 0.01, f"a submit took {worst * 1e3:.1f} ms"


# ---------------------------------------------------------------- the server: loopback only, never a hang

def test_server_binds_loopback_only(server):
    ports = [server.web_port, int(server.zmq_url.rsplit(":", 1)[1])]
    for port in ports:
        addrs = listening(port)
        assert addrs, f"nothing listens on port {port}"
        assert set(addrs) <= LOOPBACK_HEX, f"port {port} listens on {addrs}, not only 127.0.0.1"
    # the check itself: a socket on every interface is seen as such
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        assert set(listening(s.getsockname()[1])) - LOOPBACK_HEX
    # and from a non-loopback address of this machine, if it has one, the viewer does not answer
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            u.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            ip = u.getsockname()[0]
    except OSError:
        ip = None
    if ip and not ip.startswith("127."):
        with pytest.raises(OSError):
            socket.create_connection((ip, server.web_port), timeout=2).close()


def test_stuck_server_raises_instead_of_hanging(server):
    client = MeshcatClient(server.zmq_url, timeout_s=0.5, web_url=server.web_url)
    os.kill(server.process.pid, signal.SIGSTOP)
    try:
        scene_t0 = time.monotonic()
        with pytest.raises(ViewerError, match="did not answer within 0.5 s"):
            RobotScene(cbr.load_description(ROBOT), client)
        assert time.monotonic() - scene_t0 < 3.0
        with pytest.raises(ViewerError):  # a failed client stays failed, at once
            client.get_scene()
    finally:
        os.kill(server.process.pid, signal.SIGCONT)


def test_viz_node_exits_with_one_line_when_its_server_dies(procs):
    p = procs([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--seconds", "60"],
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert "viewer at http://127.0.0.1:" in line, line
    servers = [c for c in children(p.pid) if "-m teleop.viz" in cmdline(c)]
    assert len(servers) == 1
    os.kill(servers[0], signal.SIGKILL)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("teleop viz: error: the meshcat server exited"), err


def test_bad_viz_options_are_one_line_and_status_2(procs, tmp_path):
    for bad, word in ((["--rate-hz", "0"], "--rate-hz"), (["--screenshot", str(tmp_path / "x.jpg")], "--screenshot"),
                      (["--screenshot", str(tmp_path / "no" / "x.png")], "no directory")):
        p = procs([sys.executable, "-m", "teleop.cli", "viz", *bad], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                  text=True)
        _, err = p.communicate(timeout=60)
        assert p.returncode == 2 and err.strip().count("\n") == 0 and word in err, (bad, err)


# ---------------------------------------------------------------- a session whose viewer dies

def test_session_goes_on_when_the_viz_process_is_killed(tmp_path, procs):
    from teleop.viz.server import page_serves
    summary = tmp_path / "s.json"
    p = procs([sys.executable, "-m", "teleop.cli", "session", "--seconds", "6", "--viz",
               "--summary-json", str(summary)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []  # stderr as it comes (the URL line), stdout at the end
    outs: list[str] = []
    readers = [threading.Thread(target=lambda: lines.extend(iter(p.stderr.readline, "")), daemon=True),
               threading.Thread(target=lambda: outs.append(p.stdout.read()), daemon=True)]
    for t in readers:
        t.start()
    viz = server = None
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and server is None:
        if viz is None:
            viz = next((c for c in children(p.pid) if " viz " in cmdline(c)), None)
        if viz is not None:
            server = next((c for c in children(viz) if "-m teleop.viz" in cmdline(c)), None)
        time.sleep(0.05)
    assert server is not None, "the session started no viz process with a meshcat server"
    web_port = int(cmdline(viz).split("--web-port ")[1].split()[0])
    url = f"http://127.0.0.1:{web_port}/static/"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not (any("viewer at" in ln for ln in lines) and page_serves(url, 0.5)):
        time.sleep(0.05)
    assert listening(web_port) and page_serves(url), "the viewer never served"
    time.sleep(1.0)  # let it draw while the session runs
    os.kill(viz, signal.SIGKILL)
    p.wait(timeout=40)
    for t in readers:
        t.join(5)
    out, err = "".join(outs), "".join(lines)
    assert p.returncode == 0, err[-2000:]
    s = json.loads(summary.read_text())
    assert s["exit_codes"] and all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert "viz" not in s["exit_codes"]
    assert abs(s["loop_rate_hz"] - 1000.0) < 20.0, (s["loop_rate_hz"], s["loop"], s["period_error_us"], s["machine"]
                                                    if "machine" in s else None)
    assert "following" in s["slave"]["states"]
    assert s["tracking_rms"]["samples"] > 1000
    assert s["viz"]["exit_code"] == -signal.SIGKILL
    assert "killed by signal 9" in s["viz"]["error"]
    assert f"viewer at http://127.0.0.1:{web_port}/static/" in err
    assert "viz process ended with status -9" in out and "control went on" in out
    # the viewer's meshcat server died with it (no orphan holding the port)
    t_end = time.monotonic() + 5
    while time.monotonic() < t_end and (alive(server) or listening(web_port)):
        time.sleep(0.05)
    assert not alive(server) and not listening(web_port)


# ---------------------------------------------------------------- the node over zenoh, end to end

class Publisher:
    """A test-side zenoh peer listening on a loopback port that publishes plant states bent ``b`` (rad, every
    segment) at 1 kHz in a thread, like a session's plant."""

    def __init__(self, robot_name: str, k: int, b: tuple[float, float]):
        from teleop.transport import Node, free_port, key_prefix, loopback_endpoint, make_config, open_session
        self.port = free_port()
        self.endpoint = loopback_endpoint(self.port)
        self.node = Node(open_session(make_config([self.endpoint], [])), key_prefix(robot_name), "test")
        self.node.declare(TOPIC_STATE)
        self.k, self.b, self.sent = k, b, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            i = self.sent
            self.node.publish(TOPIC_STATE, msg.encode_state(i, time.monotonic_ns(), i, (0.0,) * (3 * self.k),
                                                            self.b * self.k, (0.0, 0.0, 0.03), (1.0, 0.0, 0.0, 0.0)))
            self.sent += 1
            time.sleep(1e-3)

    def __enter__(self) -> "Publisher":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)
        self.node.close()


def _bent_across_default_view(robot: str, theta_deg: float = 40.0) -> tuple[float, float]:
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(cbr.load_description(robot), MeshcatClient(srv.zmq_url, web_url=srv.web_url))
        return tuple(float(x) for x in across(scene, theta_deg)[0])
    finally:
        srv.close()


def _result(out: str) -> dict:
    return json.loads(out.split("TELEOP_RESULT ", 1)[1])


def test_viz_node_draws_what_zenoh_brings(tmp_path, procs):
    """`teleop viz` fed over zenoh by a test publisher (states bent one way at 1 kHz): the live page shows
    the robot, and SIGINT ends the node with its figures."""
    from teleop.transport import free_port
    web = free_port()
    with Publisher("xu-simaan-7.5mm", 1, _bent_across_default_view(ROBOT)) as pub:
        p = procs([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--web-port", str(web),
                   "--connect", pub.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert f"viewer at http://127.0.0.1:{web}/static/" in p.stdout.readline()
        time.sleep(1.5)  # 1.5 s of states, then the picture (Chromium runs beside)
        chromium_screenshot(f"http://127.0.0.1:{web}/static/", str(tmp_path / "live.png"))
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=15)
    assert p.returncode == 0, err
    res = _result(out)
    assert res["frames"] >= 1 and res["received"]["plant/state"] >= 1 and res["error"] is None
    img = mpimg.imread(str(tmp_path / "live.png"))[:, :, :3]
    assert magenta_pixels(img) > 1000, magenta_pixels(img)
    xs = np.nonzero(magenta_mask(img))[1]
    # bent 40 deg across the view the secondaries span about 125 px; straight about 55
    assert xs.max() - xs.min() > 90, (xs.min(), xs.max())


# ---------------------------------------------------------------- compensation: the force arrow, the prediction

def test_force_arrow_and_uncompensated_prediction_come_from_the_status(server):
    """The slave's status (--compensate) carries the estimated force and the predicted uncompensated deflection
    (BDS): the arrow starts at the drawn tip, points along the force in the world and is FORCE_ARROW_M_PER_N
    long per newton; the prediction's ball sits at the tip plus the deflection; a malformed field draws nothing."""
    from teleop.transport import TOPIC_STATUS
    from teleop.viz.meshes import Mesh
    from teleop.viz.scene import COLOR_FORCE, COLOR_PREDICTION, FORCE_ARROW_M_PER_N
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url), camera=False)
    node = VizNode(scene, 30.0)
    b = (0.3, -0.2)
    tip_bds = scene.disk_poses(np.array([b]))[-1]
    T_tip = scene.T_world_bds @ tip_bds
    st = msg.encode_state(1, time.monotonic_ns(), 1, (0.0, 0.0, 0.0), b, tuple(T_tip[:3, 3]), (1.0, 0.0, 0.0, 0.0))
    f_bds, d_bds = (0.3, -0.4, 0.0), (1e-3, 0.5e-3, -0.2e-3)
    body = {"compensation": {"force_estimate_bds_n": list(f_bds), "uncompensated_deflection_bds_m": list(d_bds)}}
    node.submit_payload(TOPIC_STATE, st)
    node.submit_payload(TOPIC_STATUS, msg.encode_status(1, time.monotonic_ns(), "following", body))
    assert node.draw_once() == 1
    opaque, _ = scene.frame_meshes()

    def of_color(m: Mesh, color: int) -> np.ndarray:
        rgb = np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255]) / 255.0
        return m.vertices[np.all(np.abs(m.colors - rgb) < 1e-9, axis=1)]

    R_wb = scene.T_world_bds[:3, :3]
    u = R_wb @ np.array(f_bds) / np.linalg.norm(f_bds)
    arrow = of_color(opaque, COLOR_FORCE) - T_tip[:3, 3]
    along = arrow @ u
    assert along.min() == pytest.approx(0.0, abs=1e-12)
    assert along.max() == pytest.approx(FORCE_ARROW_M_PER_N * np.linalg.norm(f_bds), rel=1e-9)
    assert np.abs(arrow - np.outer(along, u)).max() < 3 * scene.marker_size_m / 30 + 1e-12  # a thin arrow along u
    ball = of_color(opaque, COLOR_PREDICTION)
    centre = (ball.min(axis=0) + ball.max(axis=0)) / 2
    np.testing.assert_allclose(centre, T_tip[:3, 3] + R_wb @ np.array(d_bds), atol=1e-9)
    # a malformed status field: no arrow, no ball (and nothing raises)
    bad = {"compensation": {"force_estimate_bds_n": ["x", 1, 2], "uncompensated_deflection_bds_m": [1e-3, 0.0]}}
    node.submit_payload(TOPIC_STATUS, msg.encode_status(2, time.monotonic_ns(), "following", bad))
    scene._now.pop("force_bds_n"), scene._now.pop("deflection_bds_m")
    node.draw_once()
    opaque, _ = scene.frame_meshes()
    assert of_color(opaque, COLOR_FORCE).size == 0 and of_color(opaque, COLOR_PREDICTION).size == 0


# ---------------------------------------------------------------- the page is served before its URL is given

def test_url_is_given_only_once_the_page_serves(procs):
    """`teleop viz` prints its URL, and VizProcess reports ready, only when a GET of the page answers 200: the
    first GET after either, without a retry, gets the page."""
    p = procs([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--seconds", "60"],
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    url = line.split("viewer at ", 1)[1].strip()
    with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(url, timeout=5) as r:
        assert r.status == 200 and b"meshcat" in r.read().lower()
    from teleop.transport import free_port
    v = VizProcess(ROBOT, [], free_port(), base_geometry=False)
    try:
        seen = []
        v.when_ready(seen.append)
        assert v.wait_ready(60), v.stop()
        with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(v.url, timeout=5) as r:
            assert r.status == 200
        assert seen == [v.url]
        later = []
        v.when_ready(later.append)  # already ready: at once
        assert later == [v.url]
        assert "--no-base-geometry" in cmdline(v.pid)
    finally:
        summary = v.stop()
    assert summary["exit_code"] == 0 and summary["ready"] is True, summary


def test_server_returns_once_its_page_serves():
    from teleop.viz.server import page_serves
    srv = MeshcatServer(0)
    try:
        assert page_serves(srv.web_url, 2.0)
    finally:
        srv.close()
    assert not page_serves(srv.web_url, 0.5)


# ---------------------------------------------------------------- the bridge: flow control per browser

def test_outbox_keeps_the_newest_per_path_without_reordering():
    o = Outbox()
    o.put("set_object", ("meshcat", "cbr", "continuum"), b"f1")
    o.put("set_transform", ("meshcat", "cbr", "base", "a"), b"t1")
    o.put("set_object", ("meshcat", "cbr", "continuum"), b"f2")  # replaces f1 (in f1's place)
    o.put("set_transform", ("meshcat", "cbr", "base", "a"), b"t2")
    assert len(o) == 2 and o.superseded == 2
    o.put("set_property", ("meshcat", "cbr", "continuum"), b"p")  # a property of the path: f3 may not jump it
    o.put("set_object", ("meshcat", "cbr", "continuum"), b"f3")
    o.put("delete", ("meshcat", "cbr"), b"d")  # a parent deleted: f4 comes after it, f3 is kept
    o.put("set_object", ("meshcat", "cbr", "continuum"), b"f4")
    o.put("set_property", ("meshcat", "cbr", "continuum"), b"q")  # properties are never merged
    o.put("set_property", ("meshcat", "cbr", "continuum"), b"q")
    assert [o.take() for _ in range(len(o))] == [b"f2", b"t2", b"p", b"f3", b"d", b"f4", b"q", b"q"]
    assert o.take() is None and o.superseded == 2


def _ws_connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    """A raw websocket client of the bridge (the handshake read, nothing else)."""
    s = socket.socket()
    if rcvbuf is not None:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert b" 101 " in head.split(b"\r\n", 1)[0], head
    return s


def _ws_reader(s: socket.socket, counts: list[int], stop: threading.Event) -> None:
    """Read websocket frames (binary, unmasked from the server) and count them."""
    s.settimeout(0.2)
    buf = b""

    def need(n: int) -> bool:
        nonlocal buf
        while len(buf) < n:
            if stop.is_set():
                return False
            try:
                chunk = s.recv(1 << 20)
            except socket.timeout:
                continue
            except OSError:
                return False
            if not chunk:
                return False
            buf += chunk
        return True

    while need(2):
        n, off = buf[1] & 0x7F, 2
        if n == 126:
            if not need(4):
                return
            n, off = int.from_bytes(buf[2:4], "big"), 4
        elif n == 127:
            if not need(10):
                return
            n, off = int.from_bytes(buf[2:10], "big"), 10
        if not need(off + n):
            return
        buf = buf[off + n:]
        counts[0] += 1


def test_a_stuck_and_a_closing_browser_never_stall_the_others_or_the_answer(server):
    """Three raw websocket clients while 150 frames of the two-segment robot (about 230 kB each) are drawn, each
    waiting for the server's answer: one never reads (a stuck tab), one closes mid-stream without closing its
    socket, one reads everything.  No request goes unanswered (a ViewerError would be raised), the stuck one
    holds at most one waiting frame (newer ones supersede it), the reader gets frames throughout."""
    scene = RobotScene(cbr.load_description(TWO), MeshcatClient(server.zmq_url, web_url=server.web_url))
    stuck = _ws_connect(server.web_port, rcvbuf=4096)
    closing = _ws_connect(server.web_port)
    reader = _ws_connect(server.web_port)
    counts, stop = [0], threading.Event()
    t = threading.Thread(target=_ws_reader, args=(reader, counts, stop), daemon=True)
    t.start()
    try:
        for i in range(150):
            scene.draw(Frame(bending_rad=np.tile([0.4 * math.cos(i / 10), 0.4 * math.sin(i / 10)], (scene.K, 1))))
            scene.client.flush()
            if i == 20:  # a masked close frame, the socket left open
                mask = os.urandom(4)
                code = (1000).to_bytes(2, "big")
                closing.sendall(bytes([0x88, 0x80 | 2]) + mask + bytes(c ^ mask[j] for j, c in enumerate(code)))
        st = scene.client.stats()
        time.sleep(1.0)
        got = counts[0]
    finally:
        stop.set()
        t.join(5)
        for s in (stuck, closing, reader):
            s.close()
    assert st["browsers_seen"] == 3 and st["browsers"] == 2, st  # the closing one is gone
    per = st["per_browser"]
    stuck_stats = min(per[:2], key=lambda b: b["written"])
    assert stuck_stats["waiting"] <= 2 and stuck_stats["superseded"] >= 100, per
    assert got >= 30, f"the reading client got {got} messages of 150 frames"


def test_a_bad_request_is_answered_and_the_server_goes_on(server):
    import zmq
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 5000)
    sock.connect(server.zmq_url)
    try:
        sock.send_multipart([b"", b"set_object", b"\xff\xfe", b"x"])  # a path that is not UTF-8
        assert sock.recv_multipart()[-1].startswith(b"error")
        sock.send_multipart([b"", b"url"])
        assert sock.recv_multipart()[-1] == server.web_url.encode()
    finally:
        sock.close(0)
    scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(server.zmq_url, web_url=server.web_url))
    assert scene.draw(bent(scene)) == 1
    scene.client.flush()


# ---------------------------------------------------------------- any number of browsers on a live viewer

class Rotating(Publisher):
    """States whose bend turns once in 3 s: every drawn frame differs."""

    def _run(self) -> None:
        while not self._stop.is_set():
            i = self.sent
            a = 2.0 * math.pi * i / 3000.0
            b = (0.5 * math.cos(a), 0.5 * math.sin(a)) * self.k
            self.node.publish(TOPIC_STATE, msg.encode_state(i, time.monotonic_ns(), i, (0.0,) * (3 * self.k), b,
                                                            (0.0, 0.0, 0.03), (1.0, 0.0, 0.0, 0.0)))
            self.sent += 1
            time.sleep(1e-3)


def test_three_browsers_on_a_live_viewer(procs, tmp_path):
    """`teleop viz` of the two-segment robot fed at 1 kHz with a turning bend, three headless Chromium clients
    for 12 s: the viewer stays up, keeps drawing, every browser keeps getting frames, and a fourth page (a
    screenshot) shows the robot.  Figures (no timing asserted): bench/bench_viz.py --clients 3."""
    from teleop.transport import free_port
    web, seconds = free_port(), 12.0
    with Rotating(cbr.load_description(TWO).name, 2, (0.0, 0.0)) as pub:
        p = procs([sys.executable, "-m", "teleop.cli", "viz", "--robot", TWO, "--web-port", str(web),
                   "--connect", pub.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        url = p.stdout.readline().split("viewer at ", 1)[1].strip()
        for i in range(3):
            browser(procs, url, str(tmp_path / f"profile{i}"))
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            assert p.poll() is None, p.communicate(timeout=10)[1][-1000:]
            time.sleep(0.2)
        chromium_screenshot(url, str(tmp_path / "fourth.png"))
        assert p.poll() is None, p.communicate(timeout=10)[1][-1000:]
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err[-1000:]
    res = _result(out)
    assert res["error"] is None, res["error"]
    assert res["frames"] >= 3 * seconds, res["frames"]  # 30 Hz on a quiet machine
    br = res["browsers"]
    assert br["browsers_seen"] == 4, br  # three clients and the screenshot's page
    clients = br["per_browser"][:3]
    assert all(b["written"] >= 15 for b in clients), clients
    assert magenta_pixels(mpimg.imread(str(tmp_path / "fourth.png"))[:, :, :3]) > 300


# ---------------------------------------------------------------- teleop viz --screenshot

def test_viz_screenshot_pictures_the_live_page_after_the_first_state(procs, tmp_path):
    """`teleop viz --screenshot F --seconds 1`: the picture shows the published (bent) state, the node prints the
    file and ends after it, its figures say the picture came after a state."""
    png = tmp_path / "live.png"
    with Publisher("xu-simaan-7.5mm", 1, _bent_across_default_view(ROBOT)) as pub:
        p = procs([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--seconds", "1", "--screenshot",
                   str(png), "--connect", pub.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err[-1000:]
    assert f"teleop viz: screenshot {png}" in out
    res = _result(out)
    assert res["screenshot"] == {"file": str(png), "error": None, "with_state": True}, res["screenshot"]
    img = mpimg.imread(str(png))[:, :, :3]
    xs = np.nonzero(magenta_mask(img))[1]
    assert xs.size > 1000 and xs.max() - xs.min() > 90, (xs.size, xs.min(), xs.max())  # bent: 125 px, straight 55


# ---------------------------------------------------------------- the default camera, the markers, the stage

def test_default_camera_frames_the_robot_with_visible_markers(tmp_path):
    """At the default camera the robot spans a good part of the picture's height and the stage does not fill
    it, the target's ball and the tracker's cube (sized on the robot's length) show, and without the base's
    geometry no stage is drawn."""
    from teleop.viz.scene import MARKER_SIZE_PER_LENGTH
    assert DRAWN_PATH == f"/meshcat/{NODE_CONTINUUM}" and NODE_CONTINUUM.startswith(NODE_ROOT)
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(srv.zmq_url, web_url=srv.web_url))
        assert scene.marker_size_m == pytest.approx(MARKER_SIZE_PER_LENGTH * scene.length_m)
        f = bent(scene, 30.0)
        scene.draw(Frame(bending_rad=f.bending_rad, tip=f.tip))
        scene.client.flush()
        bare = screenshot(srv.web_url, str(tmp_path / "bare.png"))
        scene.draw(f)
        scene.client.flush()
        marked = screenshot(srv.web_url, str(tmp_path / "marked.png"))
    finally:
        srv.close()
    # the robot: about 0.41 of the height and 5400 pixels (meshcat's default framing of the stage: 0.32, 2500);
    # the stage's grey: about 0.28 of the picture (0.65, its wall behind the robot)
    h = marked.shape[0]
    ys = np.nonzero(magenta_mask(marked))[0]
    assert ys.max() - ys.min() > 0.37 * h and ys.size > 4000, (ys.min(), ys.max(), h, ys.size)
    r, g, b = marked[..., 0], marked[..., 1], marked[..., 2]
    grey = float(np.mean((np.abs(r - g) < 0.05) & (np.abs(g - b) < 0.05) & (r > 0.25)))
    assert grey < 0.45, grey
    assert cyan_pixels(marked) > 150 and cyan_pixels(bare) < 20, (cyan_pixels(marked), cyan_pixels(bare))
    assert green_pixels(marked) > green_pixels(bare) + 300, (green_pixels(marked), green_pixels(bare))
    srv = MeshcatServer(0)
    try:
        scene = RobotScene(cbr.load_description(ROBOT), MeshcatClient(srv.zmq_url, web_url=srv.web_url),
                           base_geometry=False)
        assert scene.base_viz is None
        scene.draw(bent(scene))
        nobase = screenshot(srv.web_url, str(tmp_path / "nobase.png"))
    finally:
        srv.close()
    assert magenta_pixels(nobase) > 1000 and orange_pixels(nobase) < 20, (magenta_pixels(nobase),
                                                                           orange_pixels(nobase))
