"""Triangle meshes of the scene, in numpy: backbone tubes, cylinders, spheres, boxes, arrows, triads, and the
disk frames along a circular arc (the drawn backbones' cross-sections).

Lengths in m, colours 0xRRGGBB; a :class:`Mesh` is sent to meshcat by :mod:`teleop.viz.scene`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cbr.model.circular import circular_batch

__all__ = [
    "Mesh",
    "tube_faces",
    "tube_vertices",
    "cylinder_mesh",
    "sphere_mesh",
    "box_mesh",
    "arrow_mesh",
    "triad_mesh",
    "rotation_z_to",
    "arc_frames",
    "translation_matrix",
    "pose_matrix",
]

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


def tube_vertices(frames: np.ndarray, offsets_xy: np.ndarray, radius_m: float,
                  sides: int) -> tuple[np.ndarray, np.ndarray]:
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
    """Triangles: ``vertices`` and ``normals`` (n, 3) (m, unit), ``faces`` (m, 3) indices, ``colors`` (n, 3) RGB in
    [0, 1]."""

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
    th, ph = np.meshgrid(np.linspace(0.0, math.pi, n_lat + 1), np.linspace(0.0, 2.0 * math.pi, n_lon + 1),
                         indexing="ij")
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
    parts = [cylinder_mesh(3.0 * radius_m, head, color, 16).moved(translation_matrix((0.0, 0.0, shaft + head / 2)))]
    if shaft > 0.0:
        parts.append(cylinder_mesh(radius_m, shaft, color, 12).moved(translation_matrix((0.0, 0.0, shaft / 2))))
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
        axis = cylinder_mesh(radius_m, length_m, color, 12)
        parts.append(axis.moved(M @ translation_matrix((0.0, 0.0, length_m / 2))))
    return Mesh.merge(parts)


def arc_frames(b: Sequence[float], length_m: float, fractions: np.ndarray) -> np.ndarray:
    """(n, 4, 4) disk frames (segment BDS <- disk) of a circular segment of length ``length_m`` (m) at
    bending vector ``b`` (rad), at arc fractions ``fractions`` in [0, 1]."""
    f = np.asarray(fractions, dtype=float)
    _, _, p, R, _ = circular_batch(f * b[0], f * b[1], 1.0, np.zeros((3, 2)))
    T = np.zeros((f.size, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p * (f * length_m)[:, None]
    T[:, 3, 3] = 1.0
    return T


def translation_matrix(p: Sequence[float]) -> np.ndarray:
    """(4, 4) translation by ``p`` (3,) m."""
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
