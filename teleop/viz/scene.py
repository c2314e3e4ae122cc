"""The meshcat scene of one robot (:class:`RobotScene`) and what one drawing shows (:class:`Frame`).

What the scene shows (world = the base URDF's root, m):

* the rigid base from its URDF, through Pinocchio's meshcat visualiser (``pinocchio.visualize.MeshcatVisualizer``;
  the shipped stage is boxes and cylinders), at the frame's base joints (its home, mid-range, where a session
  starts it, until a frame brings them);
* every backbone of the continuum robot as a tube of its outer diameter (the three secondaries of each segment
  magenta ``COLOR_SECONDARY``, the primaries yellow), the base, spacer and end disks (translucent), the true tip
  frame (a red/green/blue triad), from the true bending vectors drawn with the circular model on the plant's
  geometry (the plant's tip is the primary's arc, so the drawn tip is the state's tip; secondaries of the exact
  model differ by tens of micrometres);
* the operator's scaled target pose (green sphere and triad) and the tracker's measurement (cyan cube);
* with compensation: the estimated tip force, an orange arrow from the tip (``FORCE_ARROW_M_PER_N``), and the
  uncompensated prediction, a red ball at the tip plus the predicted deflection (where the tip would be without
  compensation).

The continuum robot is placed at ``T_world_bds`` (the base's attach frame and mount).  The camera frames the
robot and the base's mount (:meth:`RobotScene.set_camera`), the scene shifted to put the framed point at the
viewer's origin (meshcat 0.3's orbit controls orbit the origin); the markers are sized relative to the robot's
length (``MARKER_SIZE_PER_LENGTH``) so that they show at that distance; ``base_geometry=False`` leaves the
base's visuals out.  The poses of a frame are in the world (docs/messages.md); a tip that matches the BDS-frame
tip instead (older recordings, whose poses were in segment 0's BDS) puts the markers in the BDS.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import pinocchio as pin
import umsgpack

from cbr.description import RobotDescription
from cbr.kinematics.base import transform_from_position_rpy
from cbr.kinematics.wholebody import WholeBodyRobot
from cbr.model.circular import circular_tip_pose
from teleop.viz.client import MeshcatClient
from teleop.viz.errors import ViewerError
from teleop.viz.meshes import (
    Mesh,
    arc_frames,
    arrow_mesh,
    box_mesh,
    cylinder_mesh,
    pose_matrix,
    rotation_z_to,
    sphere_mesh,
    translation_matrix,
    triad_mesh,
    tube_faces,
    tube_vertices,
)

with warnings.catch_warnings():  # meshcat imports pyzmq's deprecated zmq.eventloop.ioloop
    warnings.simplefilter("ignore", DeprecationWarning)
    import meshcat
    import meshcat.geometry as mg
    from meshcat.commands import SetObject
    from pinocchio.visualize import MeshcatVisualizer

__all__ = [
    "RobotScene",
    "Frame",
    "Pose",
    "MeshData",
    "Group",
    "COLOR_SECONDARY",
    "COLOR_PRIMARY",
    "NODE_ROOT",
    "NODE_BASE",
    "NODE_CONTINUUM",
]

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
#: Marker size (a triad's axis length) per metre of the continuum robot's length: the target's ball, the tracker's
#: cube and the prediction's ball are fractions of it (``MARKER_*_FRACTION``), so that they show at the default
#: camera distance (``CAMERA_DISTANCE_FACTOR`` robot lengths) whatever the robot's size.
MARKER_SIZE_PER_LENGTH = 0.25
MARKER_TARGET_FRACTION = 0.4  # the target's ball radius (translucent: the tip and the tracker show through)
MARKER_TRACKER_FRACTION = 0.3  # the tracker's cube edge
MARKER_PREDICTION_FRACTION = 0.2  # the prediction's ball radius
#: Default camera: distance (robot lengths) from the framed point, azimuth and elevation (deg, world), and the
#: framed span along the robot's axis from the mount (robot lengths, BDS z: negative is into the base).
CAMERA_DISTANCE_FACTOR = 1.4
CAMERA_AZIMUTH_DEG = 120.0
CAMERA_ELEVATION_DEG = 15.0
CAMERA_SPAN = (-0.7, 1.0)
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


def _packed(x: np.ndarray, code: int, type_name: str, normalized: bool = False) -> dict:
    """A (n, k) array as meshcat's packed typed array (a msgpack extension its viewer decodes)."""
    return {"itemSize": int(x.shape[1]), "type": type_name, "normalized": normalized,
            "array": umsgpack.Ext(code, np.ascontiguousarray(x).tobytes())}


class MeshData(mg.Geometry):
    """A triangle mesh with per-vertex normals and colours (meshcat's TriangularMeshGeometry has no normals),
    packed small: positions float32, normals int8 and colours uint8 (both normalized by the viewer), indices
    uint16 when the mesh has fewer than 65536 vertices, so that a frame is about half the float32 size."""

    def __init__(self, mesh: Mesh):
        super().__init__()
        self.mesh = mesh

    def lower(self, object_data: Any) -> dict:
        m = self.mesh
        normals = np.clip(np.rint(m.normals * 127.0), -127, 127).astype(np.int8)
        colors = np.clip(np.rint(m.colors * 255.0), 0, 255).astype(np.uint8)
        attrs = {"position": _packed(m.vertices.astype(np.float32), 0x17, "Float32Array"),
                 "normal": _packed(normals, 0x11, "Int8Array", normalized=True),
                 "color": _packed(colors, 0x12, "Uint8Array", normalized=True)}
        if m.vertices.shape[0] < 65536:
            index = _packed(m.faces.astype(np.uint16).reshape(-1, 1), 0x14, "Uint16Array")
        else:
            index = _packed(m.faces.astype(np.uint32).reshape(-1, 1), 0x16, "Uint32Array")
        return {"uuid": self.uuid, "type": "BufferGeometry", "data": {"attributes": attrs, "index": index}}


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


#: A pose: position (m) and unit quaternion (w, x, y, z).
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
    ``base_geometry`` False: the base's visuals are not loaded (the robot is still placed by its joints).
    Raises :class:`ViewerError` when the server stops answering.
    """

    def __init__(self, description: RobotDescription, client: MeshcatClient, *,
                 q_base: Sequence[float] | None = None, camera: bool = True, base_geometry: bool = True):
        self.description = description
        self.client = client
        self.vis = meshcat.Visualizer(window=client)
        self.robot = description.build("circular", plant=True)
        self.K = self.robot.n_segments
        self.warnings: list[str] = []
        self.wholebody = None
        self.base_viz = None
        if description.base_urdf is not None:
            self.wholebody = WholeBodyRobot.from_description(description, plant=True)
            base = self.wholebody.base
            home = getattr(base, "home", base.neutral)  # a session starts the base at home (mid-range)
            self.q_base = np.array(q_base, dtype=float) if q_base is not None else home()
        else:
            self.q_base = np.zeros(0)
        self._T_no_base = transform_from_position_rpy(description.base_position_m, description.base_rpy_rad)
        self.vis[NODE_ROOT].delete()
        if base_geometry:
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
            r = max(s.geometry.pitch_radius_m + s.geometry.tubes[0].outer_diameter_m / 2
                    for s in self.robot.segments[k:])
            self._disk_meshes.append(cylinder_mesh(r + DISK_RIM_M, DISK_THICKNESS_M, COLOR_DISK, 40))
        self._sec_radius = [s.geometry.tubes[0].outer_diameter_m / 2 for s in self.robot.segments]
        self._pri_radius = [s.geometry.tubes[3].outer_diameter_m / 2 for s in self.robot.segments]
        self._faces_cache: dict[tuple[int, int], np.ndarray] = {}
        #: the continuum robot's length (m) and the marker size (m): a triad's axis length
        self.length_m = sum(s.geometry.length_m for s in self.robot.segments)
        self.marker_size_m = r = MARKER_SIZE_PER_LENGTH * self.length_m
        self._tip_triad = triad_mesh(r, r / 15)
        self._target_triad = triad_mesh(0.8 * r, r / 20)
        self._target_ball = sphere_mesh(MARKER_TARGET_FRACTION * r, COLOR_TARGET)
        self._tracker_box = box_mesh(MARKER_TRACKER_FRACTION * r, COLOR_TRACKER)
        self._prediction_ball = sphere_mesh(MARKER_PREDICTION_FRACTION * r, COLOR_PREDICTION)
        # opaque parts: colours per vertex; translucent ones (disks, the target's ball) share one material
        self._mat_opaque = mg.MeshPhongMaterial(color=0xFFFFFF, vertexColors=True)
        self._mat_glass = mg.MeshPhongMaterial(color=0xFFFFFF, vertexColors=True, opacity=0.45, transparent=True)

    def set_camera(self, distance_factor: float = CAMERA_DISTANCE_FACTOR, azimuth_deg: float = CAMERA_AZIMUTH_DEG,
                   elevation_deg: float = CAMERA_ELEVATION_DEG, span: tuple[float, float] = CAMERA_SPAN) -> None:
        """Frame the continuum robot and the base's mount: look at the middle of ``span`` (robot lengths along
        its straight axis from the mount, BDS z) from ``distance_factor`` robot lengths, at ``azimuth_deg`` and
        ``elevation_deg`` in the world.  The defaults put the shipped stage's wall behind the camera and keep
        the tip's region, the markers and the mount in the picture, not the whole stage.

        meshcat 0.3's orbit controls always orbit the viewer's origin, so the
        scene (``NODE_ROOT`` and the grid) is shifted to put the framed point
        there; ``camera_target_world`` keeps the point (m, world).  The camera's
        near plane is a tenth of its distance (meshcat's 10 mm would cut a small robot).
        """
        L = self.length_m
        target = (self.T_world_bds @ np.array([0.0, 0.0, 0.5 * (span[0] + span[1]) * L, 1.0]))[:3]
        d = max(distance_factor * L, 0.01)
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        off = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        shift = translation_matrix(-target)
        self.vis[NODE_ROOT].set_transform(shift)
        self.vis["/Grid"].set_transform(shift)
        self.vis["/Grid"].set_property("visible", False)  # meshcat's 0.5 m cells: a line at the horizon here
        self.vis["/Axes"].set_property("visible", False)
        # the camera node is three.js' (y up): (x, z, -y) of the world offset
        camera = self.vis["/Cameras/default/rotated/<object>"]
        camera.set_property("position", [off[0], off[2], -off[1]])
        camera.set_property("near", d / 10)
        self.camera_target_world = target
        #: the picture's right and up directions in the world (unit)
        self.camera_right_world = np.array([-math.sin(az), math.cos(az), 0.0])
        self.camera_up_world = np.cross(self.camera_right_world, -off / d)

    # ------------------------------------------------------------------ per frame

    def segment_frames(self, bending_rad: np.ndarray) -> list[np.ndarray]:
        """Per segment k, its disk frames along the primary (robot base frame), (n_k, 4, 4)."""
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
            if self.base_viz is not None:
                self.base_viz.display(self.q_base)
                sent += len(self.base_viz.visual_model.geometryObjects)
            self.T_world_bds = self._world_from_bds(self.q_base)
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
        group = Group([(MeshData(opaque), self._mat_opaque, I), (MeshData(glass), self._mat_glass, I)])
        if not self.client.send_nowait(SetObject(group, path=self.vis[NODE_CONTINUUM].path)):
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
                p_uncompensated = p_tip + R_wb @ np.asarray(d, dtype=float)
                opaque.append(self._prediction_ball.moved(translation_matrix(p_uncompensated)))
        return Mesh.merge(opaque), Mesh.merge(glass)

    @property
    def unsent(self) -> bool:
        """True when the scene changed since the last frame the server took."""
        return self._dirty

    def set_visible(self, node: str, visible: bool) -> None:
        """Show or hide a scene node (e.g. ``NODE_CONTINUUM``, ``NODE_BASE``)."""
        self.vis[node].set_property("visible", bool(visible))
