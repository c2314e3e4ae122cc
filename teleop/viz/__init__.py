"""``teleop viz``: a meshcat scene of the robot, driven by the pipeline's messages.

What the scene shows (world = the base URDF's root, m):

* the rigid base from its URDF, through Pinocchio's meshcat visualiser
  (``pinocchio.visualize.MeshcatVisualizer``; the shipped stage is boxes and
  cylinders), at the plant's applied base joints (``base_q`` of
  ``plant/state``), else the slave's ``base_cmd`` when it carries the base's
  ``nq`` joint values, else its home (mid-range, where a session starts it);
* every backbone of the continuum robot as a tube of its outer diameter (the
  three secondaries of each segment magenta ``COLOR_SECONDARY``, the
  primaries yellow), the base, spacer and end disks (translucent), the true tip
  frame (a red/green/blue triad), all from the plant's ``plant/state``: the
  true bending vectors drawn with the circular model on the plant's geometry
  (the plant's tip is the primary's arc, so the drawn tip is the state's tip;
  secondaries of the exact model differ by tens of micrometres);
* the operator's scaled target pose carried by the slave's ``slave/q_cmd``
  (green sphere and triad) and the tracker's measurement ``plant/tracker``
  (cyan cube);
* with ``--compensate``, from the slave's ``slave/status``: the estimated tip
  force, an orange arrow from the tip (``FORCE_ARROW_M_PER_N``), and the
  uncompensated prediction, a red ball at the tip plus the predicted deflection
  (where the tip would be without compensation).

The continuum robot is placed at ``T_world_bds`` (the base's attach frame and
mount).  The camera looks at the robot's midpoint, which the scene is shifted to
put at the viewer's origin (meshcat 0.3's orbit controls orbit the origin).  The messages' poses are in the world (docs/messages.md); a state whose
tip matches the BDS-frame tip instead (older recordings, whose poses were in
segment 0's BDS) puts the markers in the BDS.

Rates.  The drawing loop runs at ``rate_hz`` (default 30 Hz) in its own thread
or process and draws only the newest message of each topic (older ones are
counted as superseded and never decoded): a slow viewer drops frames, it never
queues them.  A frame that changed nothing is not sent, and a frame is not sent
either while the server has not answered the previous one (a newer one is tried
2 ms later): the loop never waits for the server.  ``teleop session
--viz`` runs ``teleop viz`` as one more process that only subscribes, so the
control loop never waits for it; if it dies the session goes on.

The meshcat server (``MeshcatServer``) is meshcat's own ZMQ/WebSocket bridge
run as a child process whose web server and ZMQ socket both bind 127.0.0.1 only
(meshcat's ``meshcat-server`` listens on every interface: tornado's
``listen(port)`` without an address).  The child dies with its parent
(``PR_SET_PDEATHSIG`` and a parent poll).  Every ZMQ request has a send and an
answer timeout (``ZMQ_TIMEOUT_S``) and ``LINGER`` 0, so a dead or stuck server
raises :class:`ViewerError` instead of hanging the node.

For replay (or any in-process producer): build a :class:`RobotScene`, wrap it
in a :class:`VizNode`, ``start()`` it and hand it every message with
``submit_payload(topic, payload)`` (raw bytes as on zenoh) or ``submit(topic,
decoded)``; ``stop()`` returns the statistics.  To run the scene as its own
process instead, :class:`VizProcess` (what ``teleop session --viz`` uses).
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from cbr.robots import DEFAULT_ROBOT
from teleop.errors import DecodeError, TeleopError
from teleop.results import parse_result
from teleop.transport import LOOPBACK, TOPIC_BASE_CMD, TOPIC_Q_CMD, TOPIC_STATE, TOPIC_STATUS, TOPIC_TRACKER, key_prefix

if TYPE_CHECKING:  # heavy imports stay out of the server process
    import cbr

__all__ = [
    "ViewerError",
    "VizOptions",
    "MeshcatServer",
    "MeshcatClient",
    "RobotScene",
    "VizNode",
    "VizProcess",
    "run_viz",
    "add_viz_args",
    "options_from_args",
    "format_viz_summary",
    "chromium_screenshot",
    "COLOR_SECONDARY",
    "COLOR_PRIMARY",
    "ZMQ_TIMEOUT_S",
    "DEFAULT_RATE_HZ",
]

#: Drawing rate (Hz) of the scene's loop.
DEFAULT_RATE_HZ = 30.0
#: Frames the statistics keep (an hour at 30 Hz).
STATS_FRAMES = 108_000
#: A frame refused because the server had not answered the previous one is retried after this (s).
BUSY_RETRY_S = 0.002
#: Send and receive timeout of every ZMQ request to the meshcat server (s).
ZMQ_TIMEOUT_S = 2.0
#: How long the meshcat server may take to print its URLs (s).
SERVER_START_TIMEOUT_S = 20.0
#: The secondaries' colour (0xRRGGBB): magenta, a hue nothing else in the scene has.
COLOR_SECONDARY = 0xFF00FF
#: The primaries' colour.
COLOR_PRIMARY = 0xFFE000
COLOR_DISK = 0x80B0FF
COLOR_TARGET = 0x20C040
COLOR_TRACKER = 0x00E0FF
#: --compensate: the estimated tip force (an arrow from the tip) and the uncompensated prediction (a ball
#: where the tip would be without compensation: the drawn tip plus the predicted deflection).
COLOR_FORCE = 0xFF6000
COLOR_PREDICTION = 0xFF2020
#: The force arrow's length per newton (m/N), and the smallest force drawn (N).
FORCE_ARROW_M_PER_N = 0.02
FORCE_ARROW_MIN_N = 1e-3
#: The base is redrawn (one request per visual of its URDF) when a joint moved more than this (m or rad).
BASE_REDRAW_TOL = 1e-5
#: Sides of a backbone tube's cross-section.
TUBE_SIDES = 10
#: Points per subsegment along a drawn backbone.
POINTS_PER_SUBSEGMENT = 17
#: Disk thickness (m) and rim beyond the outermost hole's edge (m); illustrative.
DISK_THICKNESS_M = 0.8e-3
DISK_RIM_M = 0.4e-3
#: Scene nodes.
NODE_ROOT = "cbr"
NODE_BASE = "cbr/base"
#: the continuum robot and the markers: one three.js group, replaced every drawn frame
NODE_CONTINUUM = "cbr/continuum"

_PR_SET_PDEATHSIG = 1


class ViewerError(TeleopError, RuntimeError):
    """The meshcat server cannot be started, did not answer in time, or exited."""


# ====================================================================== server (child process)

def serve_main(argv: Sequence[str]) -> int:
    """Body of the meshcat server process: meshcat's bridge bound to 127.0.0.1 (web and ZMQ).

    Prints ``zmq_url=...`` and ``web_url=...`` on stdout, then serves until
    its parent (``--parent-pid``) is gone or it gets SIGINT/SIGTERM.
    """
    p = argparse.ArgumentParser(prog="teleop.viz server")
    p.add_argument("--web-port", type=int, default=0, help="0: the first free port from 7000")
    p.add_argument("--zmq-port", type=int, default=0, help="0: the first free port from 6000")
    p.add_argument("--parent-pid", type=int, default=0)
    a = p.parse_args(list(argv))
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if a.parent_pid and os.getppid() != a.parent_pid:
        return 0  # the parent died before the death signal was armed
    import tornado.ioloop
    import tornado.web
    from meshcat.servers import zmqserver

    class LoopbackBridge(zmqserver.ZMQWebSocketBridge):
        """meshcat's bridge whose tornado application listens on 127.0.0.1 only."""

        def make_app(self) -> tornado.web.Application:
            app = super().make_app()
            listen = app.listen

            def listen_loopback(port: int, address: str | None = None, **kw: Any):
                return listen(port, address=LOOPBACK, **kw)

            app.listen = listen_loopback
            return app

    zmq_url = f"tcp://{LOOPBACK}:{a.zmq_port}" if a.zmq_port else None
    try:
        bridge = LoopbackBridge(zmq_url=zmq_url, host=LOOPBACK, port=a.web_port or None)
    except OSError as exc:
        print(f"error=cannot listen on {LOOPBACK}:{a.web_port}: {exc}", flush=True)
        return 2
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)

    def _stop(*_: Any) -> None:
        tornado.ioloop.IOLoop.current().add_callback_from_signal(tornado.ioloop.IOLoop.current().stop)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if a.parent_pid:
        def _check_parent() -> None:
            if os.getppid() != a.parent_pid:
                tornado.ioloop.IOLoop.current().stop()

        tornado.ioloop.PeriodicCallback(_check_parent, 500).start()
    bridge.run()
    return 0


def _web_port_of(url: str) -> int:
    return int(url.rstrip("/").split(":")[-1].split("/")[0])


class MeshcatServer:
    """A meshcat server as a child process, bound to 127.0.0.1 (module docstring).

    ``web_port`` / ``zmq_port`` 0 take the first free port from 7000 / 6000.
    Attributes after start: ``web_url`` (``http://127.0.0.1:<port>/static/``),
    ``zmq_url``, ``web_port``, ``process``.
    """

    def __init__(self, web_port: int = 0, zmq_port: int = 0, start_timeout_s: float = SERVER_START_TIMEOUT_S):
        cmd = [sys.executable, "-u", "-m", "teleop.viz", "--web-port", str(int(web_port)),
               "--zmq-port", str(int(zmq_port)), "--parent-pid", str(os.getpid())]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=20)
        lines: dict[str, str] = {}
        t_end = time.monotonic() + start_timeout_s
        buf = b""
        out = self.process.stdout
        assert out is not None
        while "web_url" not in lines:
            left = t_end - time.monotonic()
            if left <= 0:
                self.close()
                raise ViewerError(f"the meshcat server printed no URL within {start_timeout_s:g} s")
            r, _, _ = select.select([out], [], [], min(left, 0.2))
            if r:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    err = self.process.stderr.read().decode(errors="replace").strip() if self.process.stderr else ""
                    self.process.wait()
                    raise ViewerError(f"the meshcat server exited with status {self.process.returncode} "
                                      f"before serving: {err[-400:]}")
                buf += chunk
                *done, buf = buf.split(b"\n")
                for ln in done:
                    k, _, v = ln.decode(errors="replace").strip().partition("=")
                    if k == "error":
                        self.close()
                        raise ViewerError(f"the meshcat server: {v}")
                    lines[k] = v
        self.zmq_url, self.web_url = lines["zmq_url"], lines["web_url"]
        self.web_port = _web_port_of(self.web_url)
        # drain both pipes so that the server never blocks on a full one
        for pipe, keep in ((out, None), (self.process.stderr, self._stderr_tail)):
            threading.Thread(target=self._drain, args=(pipe, keep), daemon=True).start()

    @staticmethod
    def _drain(pipe: Any, keep: collections.deque | None) -> None:
        for raw in iter(pipe.readline, b""):
            if keep is not None:
                keep.append(raw.decode(errors="replace").rstrip())

    def alive(self) -> bool:
        return self.process.poll() is None

    def stderr_tail(self) -> str:
        return " | ".join(self._stderr_tail)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the server (SIGTERM, then SIGKILL after ``timeout_s``)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


# ====================================================================== client

class MeshcatClient:
    """A client of meshcat's ZMQ protocol (``meshcat.visualizer.ViewerWindow``'s) with timeouts, usable as
    ``meshcat.Visualizer(window=client)``.

    A DEALER socket talks to the server's REP socket (an empty delimiter frame first), so that a drawing
    loop need not wait for the answer: :meth:`send` waits for it (and for any earlier one), at most
    ``timeout_s``; :meth:`send_nowait`, the per-frame path, keeps at most one request in flight and
    returns False (the caller drops that frame and draws a newer one later) while the server has not
    answered the previous one.  Any request unanswered after ``timeout_s`` raises :class:`ViewerError`,
    and the client stays failed (``failed``).  ``request_s``: send-to-answer times (s).
    """

    def __init__(self, zmq_url: str, timeout_s: float = ZMQ_TIMEOUT_S, web_url: str | None = None):
        import zmq
        self._zmq = zmq
        self.zmq_url = zmq_url
        self.timeout_s = float(timeout_s)
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.SNDTIMEO, int(self.timeout_s * 1000))
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.connect(zmq_url)
        self.failed: str | None = None
        self.requests = 0
        self.busy = 0  # send_nowait calls refused because the previous request was unanswered
        self._pending: float | None = None  # perf_counter time of the request in flight
        self.request_s: collections.deque[float] = collections.deque(maxlen=100_000)
        self.web_url = web_url if web_url is not None else self._request([b"url"]).decode()

    def _fail(self, why: str) -> None:
        self.failed = f"the meshcat server at {self.zmq_url} {why}"
        raise ViewerError(self.failed)

    def _collect(self, wait_s: float) -> bytes | None:
        """The answer to the request in flight, waiting at most ``wait_s``; None if it has not come yet."""
        assert self._pending is not None
        try:
            if not self._sock.poll(max(0, int(wait_s * 1000))):
                if time.perf_counter() - self._pending > self.timeout_s:
                    self._fail(f"did not answer within {self.timeout_s:g} s")
                return None
            reply = self._sock.recv_multipart()[-1]
        except self._zmq.ZMQError as exc:
            self._fail(f"failed: {exc}")
        self.request_s.append(time.perf_counter() - self._pending)
        self._pending = None
        return reply

    def _wait(self) -> bytes:
        reply = self._collect(self.timeout_s)
        if reply is None:
            self._fail(f"did not answer within {self.timeout_s:g} s")
        return reply

    def _send(self, frames: list[bytes]) -> None:
        try:
            self._sock.send_multipart([b""] + frames)
        except self._zmq.Again:
            self._fail(f"took no request within {self.timeout_s:g} s")
        except self._zmq.ZMQError as exc:
            self._fail(f"failed: {exc}")
        self._pending = time.perf_counter()
        self.requests += 1

    def _request(self, frames: list[bytes]) -> bytes:
        """Send and wait for the answer (after the answer of any request in flight)."""
        if self.failed:
            raise ViewerError(self.failed)
        self.flush()
        self._send(frames)
        return self._wait()

    @staticmethod
    def _frames(command: Any) -> list[bytes]:
        import umsgpack
        d = command.lower()
        return [d["type"].encode(), d["path"].encode(), umsgpack.packb(d)]

    @staticmethod
    def _check(reply: bytes) -> None:
        if reply != b"ok":
            raise ViewerError(f"the meshcat server refused a command: {reply[:200]!r}")

    def send(self, command: Any) -> None:
        """Send one meshcat command (``SetObject``, ``SetTransform``, ``SetProperty``, ``Delete`` ...) and wait."""
        self._check(self._request(self._frames(command)))

    def send_nowait(self, command: Any) -> bool:
        """Send a command unless the previous one is still unanswered (then False: nothing sent)."""
        if self.failed:
            raise ViewerError(self.failed)
        if self._pending is not None:
            reply = self._collect(0.0)
            if reply is None:
                self.busy += 1
                return False
            self._check(reply)
        self._send(self._frames(command))
        return True

    def flush(self) -> None:
        """Wait (at most ``timeout_s``) for the answer to the request in flight, if any."""
        if self._pending is not None:
            self._check(self._wait())

    def get_scene(self) -> str:
        """The scene as one static HTML page (meshcat's ``static_html``)."""
        return self._request([b"get_scene"]).decode()

    def close(self) -> None:
        self._sock.close(0)


# ====================================================================== geometry

def _meshcat_classes():
    """meshcat's geometry module and two element classes built on it (imported lazily: not in the server)."""
    import meshcat.geometry as mg

    class MeshData(mg.Geometry):
        """A triangle mesh with per-vertex normals and colours (meshcat's TriangularMeshGeometry has no normals)."""

        def __init__(self, mesh: "Mesh"):
            super().__init__()
            self.mesh = mesh

        def lower(self, object_data: Any) -> dict:
            m = self.mesh
            attrs = {"position": mg.pack_numpy_array(m.vertices.astype(np.float32).T),
                     "normal": mg.pack_numpy_array(m.normals.astype(np.float32).T),
                     "color": mg.pack_numpy_array(m.colors.astype(np.float32).T)}
            return {"uuid": self.uuid, "type": "BufferGeometry",
                    "data": {"attributes": attrs, "index": mg.pack_numpy_array(m.faces.astype(np.uint32).T)}}

    class Group(mg.Object):
        """A three.js Group of meshes ``(geometry, material, T (4, 4))``: a whole frame in one set_object."""

        def __init__(self, children: Sequence[tuple[Any, Any, np.ndarray]]):
            mg.SceneElement.__init__(self)
            self.children = list(children)

        def lower(self) -> dict:
            data: dict = {"metadata": {"version": 4.5, "type": "Object"}, "geometries": [], "materials": []}
            seen: set[str] = set()
            kids = []
            for i, (g, m, T) in enumerate(self.children):
                for el in (g, m):
                    if el.uuid not in seen:
                        seen.add(el.uuid)
                        el.lower_in_object(data)
                kids.append({"uuid": f"{self.uuid}-{i}", "type": "Mesh", "geometry": g.uuid, "material": m.uuid,
                             "matrix": np.asarray(T, dtype=float).T.reshape(-1).tolist()})
            data["object"] = {"uuid": self.uuid, "type": "Group", "matrix": np.eye(4).reshape(-1).tolist(),
                              "children": kids}
            return data

    return mg, MeshData, Group


#: Rotations taking z to x and z to y (a triad's axes from a cylinder along z).
_Z_TO_X = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
_Z_TO_Y = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


def tube_faces(n_tubes: int, n_points: int, sides: int) -> np.ndarray:
    """(n_tubes (n_points - 1) sides 2, 3) triangle indices of ``n_tubes`` tubes of ``n_points`` rings."""
    b, i, j = np.meshgrid(np.arange(n_tubes), np.arange(n_points - 1), np.arange(sides), indexing="ij")
    a = (b * n_points + i) * sides + j
    a1 = (b * n_points + i) * sides + (j + 1) % sides
    c = a + sides
    c1 = a1 + sides
    return np.stack([np.stack([a, c, a1], -1), np.stack([a1, c, c1], -1)], -2).reshape(-1, 3)


def tube_vertices(frames: np.ndarray, offsets_xy: np.ndarray, radius_m: float, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and normals of tubes around curves given by their disk frames.

    ``frames`` (n_points, 4, 4): the disk frames along the curve (the tube's
    cross-sections lie in their xy planes); ``offsets_xy`` (n_tubes, 2) m: each
    tube's centre in the disks.  Returns ``(vertices, normals)``, each
    (n_tubes n_points sides, 3), tube-major then point then side.
    """
    phi = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi)], -1)  # (S, 2)
    Rxy = frames[:, :3, :2]  # (N, 3, 2)
    centres = frames[None, :, :3, 3] + np.einsum("nij,bj->bni", Rxy, offsets_xy)  # (B, N, 3)
    normals = np.einsum("nij,sj->nsi", Rxy, ring)  # (N, S, 3)
    verts = centres[:, :, None, :] + radius_m * normals[None]
    nb = offsets_xy.shape[0]
    return verts.reshape(-1, 3), np.broadcast_to(normals[None], (nb,) + normals.shape).reshape(-1, 3)


@dataclass
class Mesh:
    """Triangles: ``vertices`` and ``normals`` (n, 3) (m, unit), ``faces`` (m, 3) indices, ``colors`` (n, 3) RGB in [0, 1]."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    @staticmethod
    def of(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, color: int) -> "Mesh":
        rgb = np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255], dtype=float) / 255.0
        return Mesh(vertices, normals, faces, np.broadcast_to(rgb, vertices.shape))

    def moved(self, T: np.ndarray) -> "Mesh":
        """The mesh moved by the rigid transform ``T`` (4, 4)."""
        R = T[:3, :3]
        return Mesh(self.vertices @ R.T + T[:3, 3], self.normals @ R.T, self.faces, self.colors)

    @staticmethod
    def merge(meshes: Sequence["Mesh"]) -> "Mesh":
        offsets = np.cumsum([0] + [m.vertices.shape[0] for m in meshes[:-1]])
        return Mesh(np.concatenate([m.vertices for m in meshes]), np.concatenate([m.normals for m in meshes]),
                    np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
                    np.concatenate([m.colors for m in meshes]))


def cylinder_mesh(radius_m: float, height_m: float, color: int, sides: int = 24) -> Mesh:
    """A closed cylinder along z from ``-height/2`` to ``+height/2`` (m)."""
    phi = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros(sides)], -1)
    h = height_m / 2
    side_v = np.concatenate([radius_m * ring + (0, 0, -h), radius_m * ring + (0, 0, h)])
    side_n = np.concatenate([ring, ring])
    j = np.arange(sides)
    j1 = (j + 1) % sides
    side_f = np.concatenate([np.stack([j, j1, j + sides], -1), np.stack([j1, j1 + sides, j + sides], -1)])
    caps_v, caps_n, caps_f = [], [], []
    base = 2 * sides
    for z, nz in ((-h, -1.0), (h, 1.0)):
        caps_v.append(np.concatenate([[(0.0, 0.0, z)], radius_m * ring + (0, 0, z)]))
        caps_n.append(np.broadcast_to((0.0, 0.0, nz), (sides + 1, 3)))
        caps_f.append(np.stack([np.full(sides, base), base + 1 + j, base + 1 + j1], -1))
        base += sides + 1
    return Mesh.of(np.concatenate([side_v] + caps_v), np.concatenate([side_n] + caps_n),
                   np.concatenate([side_f] + caps_f), color)


def sphere_mesh(radius_m: float, color: int, n_lat: int = 10, n_lon: int = 16) -> Mesh:
    """A UV sphere of radius ``radius_m`` (m) at the origin."""
    th, ph = np.meshgrid(np.linspace(0.0, math.pi, n_lat + 1), np.linspace(0.0, 2.0 * math.pi, n_lon + 1), indexing="ij")
    n = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    a = i * (n_lon + 1) + j
    f = np.concatenate([np.stack([a, a + n_lon + 1, a + 1], -1), np.stack([a + 1, a + n_lon + 1, a + n_lon + 2], -1)])
    return Mesh.of(radius_m * n, n, f.reshape(-1, 3), color)


def box_mesh(size_m: float, color: int) -> Mesh:
    """A cube of edge ``size_m`` (m) centred at the origin (flat-shaded)."""
    meshes = []
    for axis in range(3):
        for sgn in (-1.0, 1.0):
            nrm = np.zeros(3)
            nrm[axis] = sgn
            u, w = np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3]
            c = nrm * size_m / 2
            v = np.array([c + (du * u + dw * w) * size_m / 2 for du, dw in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            meshes.append(Mesh.of(v, np.broadcast_to(nrm, (4, 3)), np.array([[0, 1, 2], [0, 2, 3]]), color))
    return Mesh.merge(meshes)


def arrow_mesh(length_m: float, radius_m: float, color: int) -> Mesh:
    """An arrow along +z from the origin, ``length_m`` long (m): a shaft and a head 3 radii wide, the last
    fifth of the length (at least 4 radii when it fits)."""
    head = min(max(0.2 * length_m, 4.0 * radius_m), length_m)
    shaft = length_m - head
    parts = [cylinder_mesh(3.0 * radius_m, head, color, 16).moved(_translation((0.0, 0.0, shaft + head / 2)))]
    if shaft > 0.0:
        parts.append(cylinder_mesh(radius_m, shaft, color, 12).moved(_translation((0.0, 0.0, shaft / 2))))
    # the head tapers: its top ring shrinks to a point
    m = parts[0]
    top = m.vertices[:, 2] > shaft + head / 2 - 1e-12
    m.vertices[top, :2] = 0.0
    return Mesh.merge(parts)


def rotation_z_to(direction) -> np.ndarray:
    """(3, 3) rotation taking +z onto the unit vector along ``direction`` (3,) (the shortest one)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ d)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, d)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def triad_mesh(length_m: float, radius_m: float) -> Mesh:
    """Three cylinders from the origin along x (red), y (green), z (blue)."""
    parts = []
    for M, color in ((_Z_TO_X, 0xE02020), (_Z_TO_Y, 0x20B020), (np.eye(4), 0x2040E0)):
        parts.append(cylinder_mesh(radius_m, length_m, color, 12).moved(M @ _translation((0.0, 0.0, length_m / 2))))
    return Mesh.merge(parts)


def arc_frames(b: Sequence[float], length_m: float, fractions: np.ndarray) -> np.ndarray:
    """(n, 4, 4) disk frames (segment BDS <- disk) of a circular segment of length ``length_m`` (m) at
    bending vector ``b`` (rad), at arc fractions ``fractions`` in [0, 1]."""
    from cbr.model.circular import circular_batch
    f = np.asarray(fractions, dtype=float)
    _, _, p, R, _ = circular_batch(f * b[0], f * b[1], 1.0, np.zeros((3, 2)))
    T = np.zeros((f.size, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p * (f * length_m)[:, None]
    T[:, 3, 3] = 1.0
    return T


def _translation(p: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def pose_matrix(position_m: Sequence[float], quaternion: Sequence[float]) -> np.ndarray:
    """(4, 4) from a position (m) and a unit quaternion (w, x, y, z)."""
    w, x, y, z = quaternion
    T = np.eye(4)
    T[:3, :3] = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
                 (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
                 (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
    T[:3, 3] = position_m
    return T




# ====================================================================== the scene

Pose = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass
class Frame:
    """What one drawing shows: ``bending_rad`` (K, 2) the true bending vectors (rad), the true ``tip``, the
    operator's scaled ``target`` and the ``tracker``'s pose (position m, quaternion w, x, y, z; world, or BDS
    in older recordings), ``q_base`` the base joints.  ``None``: keep what was drawn last."""

    bending_rad: np.ndarray | None = None
    tip: Pose | None = None
    target: Pose | None = None
    tracker: Pose | None = None
    q_base: np.ndarray | None = None
    #: with compensation (the slave's status): the estimated tip force (3,) N and the predicted uncompensated
    #: deflection (3,) m, both in segment 0's BDS
    force_bds_n: tuple[float, float, float] | None = None
    deflection_bds_m: tuple[float, float, float] | None = None


class RobotScene:
    """The meshcat scene of one robot (module docstring); ``draw(frame)`` updates it.

    ``description``: a :class:`cbr.description.RobotDescription`; ``client``: a
    :class:`MeshcatClient`.  The base is loaded from the description's URDF
    (Pinocchio's meshcat visualiser) unless it has none; it is static scene
    content, moved only when the base joints change.  The continuum robot and
    the markers are one three.js group (``NODE_CONTINUUM``) replaced by one
    ``set_object`` per drawn frame: one request to the server per frame.
    Raises :class:`ViewerError` when the server stops answering.
    """

    def __init__(self, description: "cbr.description.RobotDescription", client: MeshcatClient, *,
                 q_base: Sequence[float] | None = None, camera: bool = True):
        with warnings.catch_warnings():  # meshcat imports pyzmq's deprecated zmq.eventloop.ioloop
            warnings.simplefilter("ignore", DeprecationWarning)
            import meshcat
        from cbr.kinematics.base import transform_from_position_rpy
        self.mg, self._MeshData, self._Group = _meshcat_classes()
        from meshcat.commands import SetObject
        self._SetObject = SetObject
        self.description = description
        self.client = client
        self.vis = meshcat.Visualizer(window=client)
        self.robot = description.build("circular", plant=True)
        self.K = self.robot.n_segments
        self.warnings: list[str] = []
        self.wholebody = None
        self.base_viz = None
        if description.base_urdf is not None:
            from cbr.kinematics.wholebody import WholeBodyRobot
            self.wholebody = WholeBodyRobot.from_description(description, plant=True)
            base = self.wholebody.base
            home = getattr(base, "home", base.neutral)  # a session starts the base at home (mid-range)
            self.q_base = np.array(q_base, dtype=float) if q_base is not None else home()
        else:
            self.q_base = np.zeros(0)
        self._T_no_base = transform_from_position_rpy(description.base_position_m, description.base_rpy_rad)
        self.vis[NODE_ROOT].delete()
        self._load_base()
        self.T_world_bds = self._world_from_bds(self.q_base)
        self._build_static()
        if camera:
            self.set_camera()
        self._now: dict[str, Any] = {"b": np.zeros((self.K, 2))}
        self._dirty = True
        self.frames_sent = 0
        #: whether the messages' poses are in the world (True) or, as in older recordings, the BDS (False)
        self.poses_in_world: bool | None = None

    # ------------------------------------------------------------------ static parts

    def _load_base(self) -> None:
        if self.wholebody is None:
            return
        from pinocchio.visualize import MeshcatVisualizer
        base = self.wholebody.base
        if base.visual_model is None:
            raise ViewerError(f"{base.urdf_path}: the base was loaded without its visual geometry")
        v = MeshcatVisualizer(base.model, None, base.visual_model)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            v.initViewer(viewer=self.vis)
            v.loadViewerModel(rootNodeName=NODE_BASE)
        self.warnings += [f"base URDF {base.urdf_path}: {w.message}" for w in caught]
        self.base_viz = v
        v.display(self.q_base)

    def _world_from_bds(self, q_base: np.ndarray) -> np.ndarray:
        if self.wholebody is None:
            return self._T_no_base
        wb = self.wholebody
        import pinocchio as pin
        pin.forwardKinematics(wb.model, wb.data, q_base)
        pin.updateFramePlacement(wb.model, wb.data, wb.base.attach_frame_id)
        return wb.data.oMf[wb.base.attach_frame_id].homogeneous @ wb.base.transform_attach_from_bds

    def _build_static(self) -> None:
        self.disks: list[tuple[int, float]] = []  # (segment, arc fraction from its base) of every disk
        self._layout: list[dict] = []
        for k, seg in enumerate(self.robot.segments):
            g = seg.geometry
            lens = list(reversed(g.subsegment_lengths_m))  # proximal first (the paper numbers distal first)
            cum = np.concatenate([[0.0], np.cumsum(lens)]) / g.length_m
            self.disks += [(k, float(f)) for j, f in enumerate(cum) if k == 0 or j > 0]  # k's base = k-1's end
            n_pts = g.n * (POINTS_PER_SUBSEGMENT - 1) + 1
            self._layout.append({"fractions": np.linspace(0.0, 1.0, n_pts), "length": g.length_m})
        # a disk of segment k holds its primary and the secondaries of segments k, k+1, ...
        self._disk_meshes = []
        for k, _ in self.disks:
            r = max(s.geometry.pitch_radius_m + s.geometry.tubes[0].outer_diameter_m / 2 for s in self.robot.segments[k:])
            self._disk_meshes.append(cylinder_mesh(r + DISK_RIM_M, DISK_THICKNESS_M, COLOR_DISK, 40))
        self._sec_radius = [s.geometry.tubes[0].outer_diameter_m / 2 for s in self.robot.segments]
        self._pri_radius = [s.geometry.tubes[3].outer_diameter_m / 2 for s in self.robot.segments]
        self._faces_cache: dict[tuple[int, int], np.ndarray] = {}
        #: marker size (m): a triad's axis length
        self.marker_size_m = r = max(2e-3, 0.12 * self.robot.segments[0].geometry.length_m)
        self._tip_triad = triad_mesh(r, r / 15)
        self._target_triad = triad_mesh(0.8 * r, r / 20)
        self._target_ball = sphere_mesh(r / 4, COLOR_TARGET)
        self._tracker_box = box_mesh(r / 3, COLOR_TRACKER)
        self._prediction_ball = sphere_mesh(r / 6, COLOR_PREDICTION)
        # opaque parts: colours per vertex; translucent ones (disks, the target's ball) share one material
        self._mat_opaque = self.mg.MeshPhongMaterial(color=0xFFFFFF, vertexColors=True)
        self._mat_glass = self.mg.MeshPhongMaterial(color=0xFFFFFF, vertexColors=True, opacity=0.45, transparent=True)

    def set_camera(self, distance_factor: float = 2.0, azimuth_deg: float = -60.0, elevation_deg: float = 20.0) -> None:
        """Look at the continuum robot (its straight midpoint) from ``distance_factor`` times its length.

        meshcat 0.3's orbit controls always orbit the viewer's origin, so the
        scene (``NODE_ROOT`` and the grid) is shifted to put the robot's
        midpoint there; ``camera_target_world`` keeps the point (m, world).
        """
        L = sum(s.geometry.length_m for s in self.robot.segments)
        target = (self.T_world_bds @ np.array([0.0, 0.0, 0.55 * L, 1.0]))[:3]
        d = max(distance_factor * L, 0.02)
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        off = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        shift = _translation(-target)
        self.vis[NODE_ROOT].set_transform(shift)
        self.vis["/Grid"].set_transform(shift)
        self.vis["/Axes"].set_property("visible", False)
        # the camera node is three.js' (y up): (x, z, -y) of the world offset
        self.vis["/Cameras/default/rotated/<object>"].set_property("position", [off[0], off[2], -off[1]])
        self.camera_target_world = target

    # ------------------------------------------------------------------ per frame

    def segment_frames(self, bending_rad: np.ndarray) -> list[np.ndarray]:
        """Per segment k, its disk frames along the primary (robot base frame), (n_k, 4, 4)."""
        from cbr.model.circular import circular_tip_pose
        out = []
        T0 = np.eye(4)
        for k, lay in enumerate(self._layout):
            b = bending_rad[k]
            out.append(T0 @ arc_frames(b, lay["length"], lay["fractions"]))
            T0 = T0 @ circular_tip_pose(float(b[0]), float(b[1]), lay["length"])
        return out

    def _faces(self, n_tubes: int, n_points: int) -> np.ndarray:
        key = (n_tubes, n_points)
        f = self._faces_cache.get(key)
        if f is None:
            f = self._faces_cache[key] = tube_faces(n_tubes, n_points, TUBE_SIDES)
        return f

    def continuum_meshes(self, bending_rad: np.ndarray) -> tuple[Mesh, Mesh]:
        """The tubes of all secondaries and of all primaries (robot base frame, m)."""
        frames = self.segment_frames(bending_rad)
        sec, pri = [], []
        for k, seg in enumerate(self.robot.segments):
            xy = np.asarray(seg.secondary_xy_m, dtype=float)
            # segment k's secondaries run through segments 0..k at the same (x, y) in their disks
            F = np.concatenate([frames[j] if j == 0 else frames[j][1:] for j in range(k + 1)])
            v, n = tube_vertices(F, xy, self._sec_radius[k], TUBE_SIDES)
            sec.append(Mesh.of(v, n, self._faces(3, F.shape[0]), COLOR_SECONDARY))
            v, n = tube_vertices(frames[k], np.zeros((1, 2)), self._pri_radius[k], TUBE_SIDES)
            pri.append(Mesh.of(v, n, self._faces(1, frames[k].shape[0]), COLOR_PRIMARY))
        return Mesh.merge(sec), Mesh.merge(pri)

    def disk_poses(self, bending_rad: np.ndarray) -> list[np.ndarray]:
        """(4, 4) robot base <- disk of every disk (base, spacers, ends), in ``self.disks`` order."""
        from cbr.model.circular import circular_tip_pose
        bases = [np.eye(4)]
        for k, lay in enumerate(self._layout):
            b = bending_rad[k]
            bases.append(bases[-1] @ circular_tip_pose(float(b[0]), float(b[1]), lay["length"]))
        out = []
        for k, f in self.disks:
            b, L = bending_rad[k], self._layout[k]["length"]
            out.append(bases[k] @ circular_tip_pose(f * float(b[0]), f * float(b[1]), f * L))
        return out

    def _marker_frame(self, disks: list[np.ndarray], tip_position_m: Sequence[float]) -> np.ndarray:
        """World <- frame of the messages' poses: the world, or the BDS when the state's tip is the BDS tip."""
        p = np.asarray(tip_position_m, dtype=float)
        T_bt = disks[-1]
        in_world = np.linalg.norm(p - (self.T_world_bds @ T_bt)[:3, 3]) <= np.linalg.norm(p - T_bt[:3, 3])
        self.poses_in_world = bool(in_world)
        return np.eye(4) if in_world else self.T_world_bds

    def draw(self, frame: Frame) -> int:
        """Send what changed since the last draw; returns the number of meshcat requests sent."""
        sent = 0
        if frame.q_base is not None and self.wholebody is not None and frame.q_base.shape == self.q_base.shape \
                and np.max(np.abs(frame.q_base - self.q_base), initial=0.0) > BASE_REDRAW_TOL:
            self.q_base = np.array(frame.q_base, dtype=float)
            self.base_viz.display(self.q_base)
            self.T_world_bds = self._world_from_bds(self.q_base)
            sent += len(self.base_viz.visual_model.geometryObjects)
            self._dirty = True
        now = self._now
        if frame.bending_rad is not None:
            b = np.asarray(frame.bending_rad, dtype=float).reshape(self.K, 2)
            if not np.array_equal(b, now["b"]):
                now["b"] = b.copy()
                self._dirty = True
        for name in ("tip", "target", "tracker", "force_bds_n", "deflection_bds_m"):
            v = getattr(frame, name)
            if v is not None and v != now.get(name):
                now[name] = v
                self._dirty = True
        if not self._dirty:
            return sent
        opaque, glass = self.frame_meshes()
        I = np.eye(4)
        group = self._Group([(self._MeshData(opaque), self._mat_opaque, I), (self._MeshData(glass), self._mat_glass, I)])
        if not self.client.send_nowait(self._SetObject(group, path=self.vis[NODE_CONTINUUM].path)):
            return sent  # the server is still busy with the last frame: this one is dropped, a newer one follows
        self._dirty = False
        self.frames_sent += 1
        return sent + 1

    def frame_meshes(self) -> tuple[Mesh, Mesh]:
        """The current frame as two meshes in the world: opaque (tubes, triads, tracker) and translucent (disks,
        the target's ball)."""
        now, Tw = self._now, self.T_world_bds
        b = now["b"]
        sec, pri = self.continuum_meshes(b)
        opaque = [sec.moved(Tw), pri.moved(Tw)]
        disks = self.disk_poses(b)
        glass = [m.moved(Tw @ T) for m, T in zip(self._disk_meshes, disks)]
        Tm = self._marker_frame(disks, now["tip"][0]) if "tip" in now else np.eye(4)
        if "tip" in now:
            opaque.append(self._tip_triad.moved(Tm @ pose_matrix(*now["tip"])))
        if "target" in now:
            T = Tm @ pose_matrix(*now["target"])
            opaque.append(self._target_triad.moved(T))
            glass.append(self._target_ball.moved(T))
        if "tracker" in now:
            opaque.append(self._tracker_box.moved(Tm @ pose_matrix(*now["tracker"])))
        if "tip" in now:
            p_tip = (Tm @ pose_matrix(*now["tip"]))[:3, 3]
            R_wb = Tw[:3, :3]
            f = np.asarray(now.get("force_bds_n") or (0.0, 0.0, 0.0), dtype=float)
            if float(np.linalg.norm(f)) >= FORCE_ARROW_MIN_N:
                f_w = R_wb @ f
                T = np.eye(4)
                T[:3, :3] = rotation_z_to(f_w)
                T[:3, 3] = p_tip
                length = FORCE_ARROW_M_PER_N * float(np.linalg.norm(f))
                opaque.append(arrow_mesh(length, self.marker_size_m / 30, COLOR_FORCE).moved(T))
            d = now.get("deflection_bds_m")
            if d is not None and any(d):
                opaque.append(self._prediction_ball.moved(_translation(p_tip + R_wb @ np.asarray(d, dtype=float))))
        return Mesh.merge(opaque), Mesh.merge(glass)

    @property
    def unsent(self) -> bool:
        """True when the scene changed since the last frame the server took."""
        return self._dirty

    def set_visible(self, node: str, visible: bool) -> None:
        """Show or hide a scene node (e.g. ``NODE_CONTINUUM``, ``NODE_BASE``)."""
        self.vis[node].set_property("visible", bool(visible))


# ====================================================================== the drawing loop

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
        from teleop import messages as msg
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
        n = self.scene.draw(self.take_frame())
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
        return {"frames": n, "rate_hz": 1e3 / p50 if p50 else None, "mean_rate_hz": (n - 1) / span if span > 0 else None,
                "frame_interval_ms": {"p50": p50, "p99": _pct(gaps, 99), "max": float(gaps.max()) if gaps.size else None},
                "target_rate_hz": self.rate_hz,
                "update_ms": {"p50": _pct(ms, 50), "p99": _pct(ms, 99), "max": max(ms) if ms else None},
                "request_ms": {"p50": _pct(req, 50), "p99": _pct(req, 99)},
                "update_cpu_ms": {"p50": _pct([x * 1e3 for x in self.update_cpu_s], 50)},
                "received": dict(self.received), "superseded": self.superseded, "invalid": dict(self.invalid),
                "meshcat_requests": self.scene.client.requests, "server_busy": self.scene.client.busy,
                "error": self.error,
                "warnings": list(self.scene.warnings)}


# ====================================================================== a browser, for pictures and tests

#: Headless Chromium's options for a software-WebGL screenshot (no GPU, no network but the page's).
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync")


def chromium_screenshot(url: str, png: str, size: tuple[int, int] = (800, 600), budget_ms: int = 8000,
                        chromium: str = "chromium", timeout_s: float = 90.0, live: bool = False) -> None:
    """Open ``url`` in headless Chromium (software WebGL) and write a ``size`` (px) PNG screenshot to ``png``.

    ``budget_ms``: the page's virtual time before the picture (the scene arrives over the websocket).  A
    scene being updated (``live``) never lets virtual time run out: then ``budget_ms`` is Chromium's
    ``--timeout`` in real time.  Raises :class:`ViewerError` when Chromium is missing or writes no picture.
    """
    import shutil
    import tempfile
    exe = shutil.which(chromium)
    if exe is None:
        raise ViewerError(f"{chromium} not found (the Debian package `chromium`)")
    if os.path.exists(png):
        os.remove(png)
    with tempfile.TemporaryDirectory() as prof:
        cmd = [exe, *CHROMIUM_ARGS, f"--user-data-dir={prof}", f"--window-size={size[0]},{size[1]}",
               (f"--timeout={int(budget_ms)}" if live else f"--virtual-time-budget={int(budget_ms)}"),
               f"--screenshot={png}", url]
        # its own process group, output to a file: on a timeout the whole group is killed (Chromium's zygote
        # and renderer children would otherwise keep a pipe open and a communicate() waiting forever)
        with tempfile.TemporaryFile(mode="w+") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
            try:
                rc = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                rc = None
            finally:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)  # leftovers too, after a normal exit
                except ProcessLookupError:
                    pass
                proc.wait()
            err.seek(0)
            stderr = err.read()
        if rc is None:
            raise ViewerError(f"chromium took more than {timeout_s:g} s for a screenshot of {url}")
    if not os.path.exists(png):
        raise ViewerError(f"chromium wrote no screenshot of {url} (status {rc}): {stderr.strip()[-300:]}")


# ====================================================================== the node

@dataclass
class VizOptions:
    """``teleop viz`` options: robot file, drawing rate (Hz), web port (0: first free from 7000), run time (s)."""

    robot_file: str = DEFAULT_ROBOT
    rate_hz: float = DEFAULT_RATE_HZ
    web_port: int = 0
    seconds: float | None = None
    zmq_timeout_s: float = ZMQ_TIMEOUT_S


def add_viz_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="drawing rate (default %(default)g Hz)")
    p.add_argument("--web-port", type=int, default=0, metavar="PORT",
                   help="meshcat's web port on 127.0.0.1 (default: the first free one from 7000)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until SIGINT)")


def options_from_args(a: argparse.Namespace) -> VizOptions:
    if not (0 < a.rate_hz <= 1000):
        raise TeleopError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 1000")
    if not (0 <= a.web_port <= 65535):
        raise TeleopError(f"--web-port {a.web_port}: expected 0 (any) or a TCP port")
    if a.seconds is not None and not (a.seconds > 0):
        raise TeleopError(f"--seconds {a.seconds}: expected > 0")
    return VizOptions(a.robot, a.rate_hz, a.web_port, a.seconds)


def run_viz(config: Any, prefix: str | None, o: VizOptions, stop: Any, log: Any = sys.stdout) -> dict:
    """The ``teleop viz`` node: subscribe to the robot's state, command, tracker and base topics
    (``cbr/<robot>/...``), draw the newest messages at ``o.rate_hz``.

    Prints the viewer's URL on ``log`` as soon as the scene is loaded.  Returns
    the node's statistics (:meth:`VizNode.stats` plus ``url``); raises
    :class:`ViewerError` when the meshcat server dies or stops answering.
    """
    import cbr
    from teleop.transport import Node, open_session
    desc = cbr.load_description(o.robot_file)
    prefix = prefix or key_prefix(desc.name)
    server = MeshcatServer(o.web_port)
    node = None
    try:
        client = MeshcatClient(server.zmq_url, o.zmq_timeout_s, web_url=server.web_url)
        scene = RobotScene(desc, client)
        for w in scene.warnings:
            print(f"teleop viz: warning: {w}", file=sys.stderr)
        print(f"teleop viz: viewer at {server.web_url}", file=log, flush=True)
        node = Node(open_session(config), prefix, "viz")
        # a ring of one sample per topic: zenoh itself keeps only the newest, so no stale sample ever
        # reaches Python (the 1 kHz topics cost nothing here between two frames)
        inboxes = {t: node.inbox(t, 1) for t in VizNode.TOPICS}
        viz = VizNode(scene, o.rate_hz)
        t_end = None if o.seconds is None else time.monotonic() + o.seconds

        def poll() -> None:
            for topic, inbox in inboxes.items():
                for payload in inbox.drain():
                    viz.submit_payload(topic, payload)
            if not server.alive():
                raise ViewerError(f"the meshcat server exited with status {server.process.returncode}: "
                                  f"{server.stderr_tail()[-300:]}")

        viz.run(lambda: stop.is_set() or (t_end is not None and time.monotonic() >= t_end), poll)
        out = viz.stats()
        out["url"] = server.web_url
        return out
    finally:
        if node is not None:
            node.close()
        server.close()


# ====================================================================== as a process of a session

class VizProcess:
    """``teleop viz`` as a child process (``teleop session --viz``; replay can use it the same way).

    ``connect``: the zenoh endpoints of the nodes to watch; ``web_port`` the
    viewer's port on 127.0.0.1 (the URL is known before the process is up).
    The process only subscribes; nothing waits for it.  :meth:`stop` returns
    a summary dict: ``exit_code``, ``url``, ``frames``, ``rate_hz``,
    ``update_ms``, ``error`` (its last stderr line when it failed).
    """

    def __init__(self, robot_file: str, connect: Sequence[str], web_port: int, rate_hz: float = DEFAULT_RATE_HZ,
                 env: dict | None = None):
        self.url = f"http://{LOOPBACK}:{int(web_port)}/static/"
        args = [sys.executable, "-m", "teleop.cli", "viz", "--robot", robot_file, "--web-port", str(int(web_port)),
                "--rate-hz", str(rate_hz)]
        for e in connect:
            args += ["--connect", e]
        self.process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self._out: list[str] = []
        self._err: collections.deque[str] = collections.deque(maxlen=50)
        self._threads = [threading.Thread(target=self._drain, args=(self.process.stdout, self._out), daemon=True),
                         threading.Thread(target=self._drain, args=(self.process.stderr, self._err), daemon=True)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _drain(pipe: Any, into: Any) -> None:
        for line in iter(pipe.readline, ""):
            into.append(line.rstrip("\n"))

    @property
    def pid(self) -> int:
        return self.process.pid

    def interrupt(self) -> None:
        """Send SIGINT (when still running) without waiting."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)

    def stop(self, timeout_s: float = 3.0) -> dict:
        """SIGINT, wait ``timeout_s`` (then SIGKILL); the summary dict (class docstring)."""
        p = self.process
        if p.poll() is None:
            self.interrupt()
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for t in self._threads:
            t.join(1.0)
        res = parse_result(self._out)
        err = [ln for ln in self._err if ln.strip()]
        out = {"exit_code": p.returncode, "url": self.url, "frames": res.get("frames"), "rate_hz": res.get("rate_hz"),
               "frame_interval_ms": res.get("frame_interval_ms"),
               "update_ms": res.get("update_ms"), "request_ms": res.get("request_ms"),
               "update_cpu_ms": res.get("update_cpu_ms"), "error": None}
        if p.returncode != 0:
            out["error"] = err[-1] if err else (f"killed by signal {-p.returncode}" if p.returncode < 0
                                                 else f"exit status {p.returncode}")
        return out


def format_viz_summary(v: dict) -> str:
    """One line of ``teleop session``'s summary for the viz process."""
    if v.get("exit_code") == 0:
        hz = v.get("rate_hz")
        upd = (v.get("update_ms") or {}).get("p50")
        return (f"{v.get('url')}  {v.get('frames')} frames, "
                f"{'n/a' if hz is None else f'{hz:.1f}'} Hz, update p50 {'n/a' if upd is None else f'{upd:.2f}'} ms")
    return f"{v.get('url')}  viz process ended with status {v.get('exit_code')} ({v.get('error')}); control went on"

