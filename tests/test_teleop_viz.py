"""teleop viz: a real meshcat server (bound to 127.0.0.1), a real Pinocchio base, real headless Chromium.

The screenshot tests need the Debian ``chromium`` package (``.ci/run`` installs it); without it they fail,
they do not skip.
"""

from __future__ import annotations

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

import numpy as np
import pytest
from matplotlib import image as mpimg

import cbr
import teleop.messages as msg
from teleop.transport import TOPIC_Q_CMD, TOPIC_STATE, TOPIC_TRACKER
from teleop.viz import MeshcatClient, MeshcatServer, RobotScene, ViewerError, VizNode, chromium_screenshot
from teleop.viz.meshes import pose_matrix
from teleop.viz.scene import NODE_BASE, NODE_CONTINUUM, Frame

ROOT = os.path.join(os.path.dirname(__file__), "..")
ROBOT = "xu-simaan-7.5mm"
TWO = "two-segment-4.2mm"


# ---------------------------------------------------------------- helpers

def screenshot(url: str, png: str) -> np.ndarray:
    """Headless Chromium's picture of ``url`` as (H, W, 3) floats in [0, 1]; no Chromium is a failure."""
    if shutil.which("chromium") is None:
        pytest.fail("chromium is not installed (Debian package `chromium`; .ci/run installs it)")
    chromium_screenshot(url, png)
    return mpimg.imread(png)[:, :, :3]


def magenta_pixels(img: np.ndarray) -> int:
    """Pixels of the secondaries' magenta (any shading): red and blue alike, green far below both."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(np.count_nonzero((r > 0.3) & (b > 0.3) & (g < 0.5 * np.minimum(r, b)) & (np.abs(r - b) < 0.3)))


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


def bent(scene: RobotScene, theta_deg: float = 40.0) -> Frame:
    """A frame with every segment bent ``theta_deg`` across the default view, markers near the tip (world poses)."""
    b = np.tile([math.radians(theta_deg) * 0.87, math.radians(theta_deg) * 0.5], (scene.K, 1))
    T = scene.T_world_bds @ scene.disk_poses(b)[-1]
    tip = (tuple(T[:3, 3]), (1.0, 0.0, 0.0, 0.0))
    near = tuple(T[:3, 3] + (0.002, 0.0, 0.0))
    return Frame(bending_rad=b, tip=tip, target=(near, (1.0, 0.0, 0.0, 0.0)), tracker=(near, (1.0, 0.0, 0.0, 0.0)))


@pytest.fixture()
def server():
    s = MeshcatServer(0)
    yield s
    s.close()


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


def test_viz_node_exits_with_one_line_when_its_server_dies():
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--seconds", "60"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    try:
        line = p.stdout.readline()
        assert "viewer at http://127.0.0.1:" in line, line
        servers = [c for c in children(p.pid) if "-m teleop.viz" in cmdline(c)]
        assert len(servers) == 1
        os.kill(servers[0], signal.SIGKILL)
        out, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("teleop viz: error: the meshcat server exited"), err


def test_bad_viz_options_are_one_line_and_status_2():
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "viz", "--rate-hz", "0"], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--rate-hz" in r.stderr


# ---------------------------------------------------------------- a session whose viewer dies

def test_session_goes_on_when_the_viz_process_is_killed(tmp_path):
    summary = tmp_path / "s.json"
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "session", "--seconds", "6", "--viz",
                          "--summary-json", str(summary)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    try:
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
        while time.monotonic() < t_end and not listening(web_port):
            time.sleep(0.05)
        assert listening(web_port), "the viewer never listened"
        time.sleep(1.0)  # let it draw while the session runs
        os.kill(viz, signal.SIGKILL)
        out, err = p.communicate(timeout=40)
    finally:
        if p.poll() is None:
            p.kill()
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

def test_viz_node_draws_what_zenoh_brings(tmp_path):
    """`teleop viz` fed over zenoh by a test publisher (states bent one way at 1 kHz): the live page shows
    the robot, and SIGINT ends the node with its figures."""
    from teleop.transport import Node, free_port, key_prefix, loopback_endpoint, make_config, open_session
    port, web = free_port(), free_port()
    pub = Node(open_session(make_config([loopback_endpoint(port)], [])), key_prefix("xu-simaan-7.5mm"), "test")
    pub.declare(TOPIC_STATE)
    p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "viz", "--robot", ROBOT, "--web-port", str(web),
                          "--connect", loopback_endpoint(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT)
    try:
        assert f"viewer at http://127.0.0.1:{web}/static/" in p.stdout.readline()
        b = (math.radians(40) * 0.87, math.radians(40) * 0.5)
        stop = threading.Event()

        def publish() -> None:
            i = 0
            while not stop.is_set():
                pub.publish(TOPIC_STATE, _state(i, b))
                i += 1
                time.sleep(1e-3)

        feeder = threading.Thread(target=publish, daemon=True)
        feeder.start()
        try:
            time.sleep(1.5)  # 1.5 s of states, then the picture (Chromium runs beside)
            # the page needs seconds to load and draw (software WebGL); on a busy machine (late in a CI run)
            # the first picture may still show the empty scene: one more try, the states still coming
            for attempt in range(2):
                chromium_screenshot(f"http://127.0.0.1:{web}/static/", str(tmp_path / "live.png"), live=True,
                                    budget_ms=7000 + 5000 * attempt)
                if magenta_pixels(mpimg.imread(str(tmp_path / "live.png"))[:, :, :3]) > 1000:
                    break
        finally:
            stop.set()
            feeder.join(5)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
        pub.close()
    assert p.returncode == 0, err
    res = json.loads(out.split("TELEOP_RESULT ", 1)[1])
    assert res["frames"] >= 1 and res["received"]["plant/state"] >= 1 and res["error"] is None
    img = mpimg.imread(str(tmp_path / "live.png"))[:, :, :3]
    assert magenta_pixels(img) > 1000, magenta_pixels(img)
    r, g, bl = img[..., 0], img[..., 1], img[..., 2]
    xs = np.nonzero((r > 0.3) & (bl > 0.3) & (g < 0.5 * np.minimum(r, bl)) & (np.abs(r - bl) < 0.3))[1]
    # bent 40 deg across the view the secondaries span about 100 px; straight (not the states') about 45
    assert xs.max() - xs.min() > 80, (xs.min(), xs.max())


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
