"""Procedural scenes: a street along the camera path, or a cluttered room.

A scene is static triangles (one merged mesh with a material and an object
id per triangle) plus moving objects, each a local mesh and a pose function.
Object ids: 0 is sky (no hit); every physical object has its own id, and
``Scene.kinds`` names its kind ('road', 'facade', 'car_parked', 'car_moving', ...).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from labelgen.core.geometry import make_T
from labelgen.synth.trajectory import Trajectory

# name -> (RGB base colour in [0, 1], texture index, metres per texture tile, contrast)
MATERIALS: dict[str, tuple[tuple[float, float, float], int, float, float]] = {
    "asphalt": ((0.33, 0.33, 0.35), 0, 3.0, 0.9),
    "marking": ((0.92, 0.92, 0.88), 1, 4.0, 0.2),
    "sidewalk": ((0.62, 0.6, 0.56), 1, 2.5, 0.7),
    "ground": ((0.35, 0.42, 0.25), 2, 4.0, 0.9),
    "facade": ((0.72, 0.62, 0.5), 2, 6.0, 0.8),
    "facade_b": ((0.55, 0.58, 0.65), 3, 5.0, 0.8),
    "pole": ((0.45, 0.45, 0.48), 1, 1.0, 0.6),
    "car": ((0.6, 0.12, 0.1), 3, 2.0, 0.7),
    "car_b": ((0.15, 0.25, 0.55), 0, 2.0, 0.7),
    "glass": ((0.12, 0.14, 0.18), 1, 1.5, 0.4),
    "clutter": ((0.5, 0.38, 0.2), 0, 1.0, 0.9),
    "wall": ((0.78, 0.76, 0.7), 2, 3.0, 0.9),
    "floor": ((0.45, 0.4, 0.35), 0, 2.0, 0.9),
    "rail": ((0.62, 0.63, 0.66), 1, 3.0, 0.3),
    "concrete": ((0.7, 0.69, 0.66), 2, 4.0, 0.5),
    "vegetation": ((0.2, 0.34, 0.16), 3, 3.0, 1.0),
    "open_asphalt": ((0.33, 0.33, 0.35), 0, 3.0, 0.9),
    "grass": ((0.35, 0.42, 0.25), 2, 4.0, 0.9),
}
MATERIAL_IDS = {name: i for i, name in enumerate(MATERIALS)}
# Materials whose texture is the sum of two layers with incommensurate tiles (tile and tile x 1.618),
# so it never repeats within a view. A single tileable layer repeats every tile: at highway speeds
# (2-3 m per frame against 3-4 m tiles) feature tracking then locks onto the repeat and sees a
# fraction of the true motion, which real asphalt and grass never cause.
APERIODIC = frozenset({"rail", "concrete", "vegetation", "open_asphalt", "grass"})


@dataclass
class MeshBuilder:
    """Accumulates triangles with a material and an object id each."""

    vertices: list = field(default_factory=list)
    triangles: list = field(default_factory=list)
    material: list = field(default_factory=list)
    object_id: list = field(default_factory=list)
    count: int = 0

    def add(self, v: np.ndarray, f: np.ndarray, material: str, object_id: int) -> None:
        self.triangles.append(f + self.count)
        self.vertices.append(v)
        self.material.append(np.full(len(f), MATERIAL_IDS[material], np.int32))
        self.object_id.append(np.full(len(f), object_id, np.int32))
        self.count += len(v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(V, 3) float32 vertices, (F, 3) uint32 triangles, (F,) material, (F,) object id."""
        return (
            np.concatenate(self.vertices).astype(np.float32),
            np.concatenate(self.triangles).astype(np.uint32),
            np.concatenate(self.material),
            np.concatenate(self.object_id),
        )


@dataclass(frozen=True)
class MovingObject:
    """A rigid mesh in its own frame and its pose T_world_obj(t)."""

    object_id: int
    vertices: np.ndarray  # (V, 3) float32, object frame
    triangles: np.ndarray  # (F, 3) uint32
    material: np.ndarray  # (F,) int32
    pose: Callable[[float], np.ndarray]


@dataclass(frozen=True)
class Scene:
    static: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # MeshBuilder.arrays()
    movers: tuple[MovingObject, ...]
    kinds: dict[int, str]


_BOX_F = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ],
    dtype=np.int64,
)


def box(size: tuple[float, float, float], T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box of size (x, y, z), centred in x and y, standing on z = 0 of frame T."""
    sx, sy, sz = size
    x, y = sx / 2, sy / 2
    v = np.array(
        [[-x, -y, 0], [x, -y, 0], [x, y, 0], [-x, y, 0], [-x, -y, sz], [x, -y, sz], [x, y, sz], [-x, y, sz]],
        dtype=np.float64,
    )
    return v @ T[:3, :3].T + T[:3, 3], _BOX_F


def car_mesh(builder: MeshBuilder, T: np.ndarray, paint: str, object_id: int) -> None:
    """A car (body, cabin, dark wheel slab) about 4.2 x 1.8 x 1.5 m in frame T (x forward)."""
    for size, lift, material in (
        ((3.6, 1.7, 0.35), 0.0, "glass"),
        ((4.2, 1.8, 0.8), 0.3, paint),
        ((2.2, 1.6, 0.5), 1.1, "glass"),
    ):
        v, f = box(size, T @ make_T(np.eye(3), [0.0, 0.0, lift]))
        builder.add(v, f, material, object_id)


def local_mesh(make, paint: str, object_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, triangles, material) of a moving object's mesh in its own frame; make: car_mesh or truck_mesh."""
    local = MeshBuilder()
    make(local, np.eye(4), paint, object_id)
    vertices, triangles, material, _ = local.arrays()
    return vertices, triangles, material


def truck_mesh(builder: MeshBuilder, T: np.ndarray, paint: str, object_id: int) -> None:
    """A truck (box body, cabin, dark chassis) about 11.6 x 2.5 x 3.4 m in frame T (x forward)."""
    for size, at, material in (
        ((11.0, 2.3, 0.5), (0.0, 0.0, 0.0), "glass"),
        ((8.8, 2.5, 2.9), (-1.4, 0.0, 0.5), paint),
        ((2.4, 2.5, 2.5), (4.6, 0.0, 0.5), "car_b"),
    ):
        v, f = box(size, T @ make_T(np.eye(3), at))
        builder.add(v, f, material, object_id)


@dataclass(frozen=True)
class Path:
    """The camera path resampled every metre of arc length, on the ground."""

    s: np.ndarray  # (P,) arc length, m
    ground: np.ndarray  # (P, 3) point on the road below the camera
    tangent: np.ndarray  # (P, 2) unit heading in the xy plane
    camera_t: np.ndarray  # (Q,) s, times at which the camera's arc length is sampled
    camera_s: np.ndarray  # (Q,) m, the camera's arc length at those times

    def camera_arc(self, t: float) -> float:
        """Arc length travelled by the camera at time t (s), m."""
        return float(np.interp(t, self.camera_t, self.camera_s))

    def frame(self, s: float, lateral: float, backwards: bool = False) -> np.ndarray:
        """T_world_obj of an object at arc length s, `lateral` m to the left, facing along the path."""
        s = float(np.clip(s, self.s[0], self.s[-1]))
        p = np.array([np.interp(s, self.s, self.ground[:, k]) for k in range(3)])
        tx, ty = (np.interp(s, self.s, self.tangent[:, k]) for k in range(2))
        yaw = np.arctan2(ty, tx) + (np.pi if backwards else 0.0)
        n = np.array([-ty, tx]) / np.hypot(tx, ty)  # left of the heading
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        return make_T(R, p + lateral * np.array([n[0], n[1], 0.0]))


def camera_path(traj: Trajectory, camera_height: float) -> Path:
    """Arc-length resampling of the camera path, lowered by camera_height onto the road."""
    t = np.linspace(0.0, traj.duration, max(200, int(traj.duration * 50)))
    p = traj.position(t)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
    grid = np.arange(0.0, s[-1], 1.0)
    ground = np.stack([np.interp(grid, s, p[:, k]) for k in range(3)], axis=1)
    ground[:, 2] -= camera_height
    d = np.gradient(ground[:, :2], axis=0)
    return Path(grid, ground, d / np.linalg.norm(d, axis=1, keepdims=True), t, s)
