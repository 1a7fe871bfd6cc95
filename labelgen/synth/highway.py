"""A highway along the camera path: a wide open road with lane markings, guard rails on posts,
a concrete median barrier and the opposite carriageway, then open grass with sparse trees and a few
far buildings and hills. Few features lie near the camera; most of the structure is far.

This is the scene where stereo depth of far points decides the scale of the labels (issue: the
highway scale bias), so it keeps what makes real highways hard: the road and the rails are
translation-invariant along the driving direction, and the textured structure is 20-300 m away.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from labelgen.core.geometry import make_T
from labelgen.synth.scene import MeshBuilder, MovingObject, Path, Scene, box, car_mesh, local_mesh
from labelgen.synth.street import _ribbon

# Lateral offsets in metres, left of the camera path positive. The camera drives in the rightmost lane.
LANE = 3.7
ROAD_RIGHT, ROAD_LEFT = -1.85 - 2.5, 1.85 + 2 * LANE + 0.8  # shoulder on the right, median strip on the left
RAIL_RIGHT = ROAD_RIGHT - 0.6
MEDIAN = ROAD_LEFT + 0.6
FAR_ROAD = (MEDIAN + 0.6, MEDIAN + 0.6 + 3 * LANE + 1.0)  # the opposite carriageway
GRASS = 160.0  # m, open ground on either side


def _ground(path: Path, b: MeshBuilder) -> None:
    b.add(*_ribbon(path, ROAD_RIGHT, ROAD_LEFT, 0.0), "open_asphalt", 1)
    b.add(*_ribbon(path, FAR_ROAD[0], FAR_ROAD[1], 0.0), "open_asphalt", 1)
    b.add(*_ribbon(path, ROAD_LEFT, FAR_ROAD[0], -0.02), "grass", 3)
    b.add(*_ribbon(path, ROAD_RIGHT, -GRASS, -0.05), "grass", 3)
    b.add(*_ribbon(path, FAR_ROAD[1], GRASS, -0.05), "grass", 3)
    dash = (path.s % 12.0) < 3.0  # 3 m dashes every 12 m, as on motorways
    lines = [(-1.85, None), (1.85, dash), (1.85 + LANE, dash), (ROAD_LEFT - 0.5, None)]
    for lateral, pattern in lines:
        v, f = _ribbon(path, lateral - 0.08, lateral + 0.08, 0.01)
        if pattern is not None:
            f = f[np.concatenate([pattern[:-1], pattern[:-1]])]
        b.add(v, f, "marking", 4)


def _wall(path: Path, lateral: float, bottom: float, top: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical strip along the path at a lateral offset, from height bottom to top (m)."""
    low, _ = _ribbon(path, lateral, lateral, bottom)
    high, f = _ribbon(path, lateral, lateral, top)
    P = len(path.s)
    return np.concatenate([low[:P], high[:P]]), f


def _rails(path: Path, b: MeshBuilder, next_id: int) -> int:
    """A guard rail on posts every 4 m on the right and a concrete barrier on the median."""
    b.add(*_wall(path, RAIL_RIGHT, 0.45, 0.8), "rail", next_id)
    for s in np.arange(2.0, path.s[-1], 4.0):
        b.add(*box((0.12, 0.12, 0.75), path.frame(s, RAIL_RIGHT - 0.1)), "rail", next_id + 1)
    b.add(*_wall(path, MEDIAN, 0.0, 0.9), "concrete", next_id + 2)
    return next_id + 3


def _scenery(path: Path, b: MeshBuilder, rng: np.random.Generator, tree: cKDTree, next_id: int):
    """Sparse trees 12-90 m from the road, a few far buildings, hills on the horizon."""
    kinds = {}
    for side in (-1, 1):
        s = rng.uniform(0.0, 30.0)
        while s < path.s[-1]:
            cluster = rng.integers(1, 5)
            for _ in range(cluster):
                lateral = side * rng.uniform(12.0, 90.0) + (FAR_ROAD[1] if side > 0 else ROAD_RIGHT)
                T = path.frame(s + rng.uniform(-6, 6), lateral) @ make_T(np.eye(3), [0, 0, -0.05])
                if tree.query(T[:2, 3])[0] < 10.0:
                    continue
                height = rng.uniform(2.0, 4.0)
                b.add(*box((0.35, 0.35, height), T), "clutter", next_id)
                crown = rng.uniform(2.5, 6.0)
                b.add(*box((crown, crown, crown), T @ make_T(np.eye(3), [0, 0, height])), "vegetation", next_id)
                kinds[next_id], next_id = "tree", next_id + 1
            s += rng.uniform(25.0, 70.0)
        s = rng.uniform(0.0, 80.0)
        while s < path.s[-1]:
            lateral = side * rng.uniform(60.0, 200.0)
            T = path.frame(s, lateral)
            if tree.query(T[:2, 3])[0] > 40.0:
                size = (rng.uniform(15, 50), rng.uniform(10, 30), rng.uniform(6, 25))
                b.add(*box(size, T), "facade" if rng.random() < 0.5 else "facade_b", next_id)
                kinds[next_id], next_id = "building", next_id + 1
            s += rng.uniform(80.0, 200.0)
        for s in np.arange(rng.uniform(0, 150), path.s[-1] + 300.0, 250.0):
            T = path.frame(min(s, path.s[-1]), side * rng.uniform(300.0, 450.0))
            if tree.query(T[:2, 3])[0] > 200.0:
                b.add(
                    *box((rng.uniform(150, 300), rng.uniform(80, 150), rng.uniform(20, 60)), T), "vegetation", next_id
                )
                kinds[next_id], next_id = "hill", next_id + 1
    return next_id, kinds


def _traffic(path: Path, n: int, speed: float, rng: np.random.Generator, next_id: int) -> list[MovingObject]:
    """n cars: even ones in the lanes to the left, a little faster or slower than the camera;
    odd ones on the opposite carriageway at the same speed towards it, re-entering 200 m ahead
    once they are 30 m behind (out of view, so no flow spans the jump)."""
    movers = []
    for k in range(n):
        oncoming = k % 2 == 1
        vertices, triangles, material = local_mesh(car_mesh, "car" if k % 3 else "car_b", next_id + k)
        if oncoming:
            rel, phase = 2.0 * speed, rng.uniform(0.0, 230.0)
            lateral = FAR_ROAD[0] + LANE * (0.5 + rng.integers(0, 3))

            def offset(t: float, rel=rel, phase=phase) -> float:
                return 200.0 - (rel * t + phase) % 230.0

        else:
            base, amp, w = rng.uniform(15.0, 40.0), rng.uniform(5.0, 15.0), rng.uniform(0.05, 0.15)
            lateral = LANE * (1 + k // 2 % 2)

            def offset(t: float, base=base, amp=amp, w=w) -> float:
                return base + amp * np.sin(w * t)

        def pose(t: float, offset=offset, oncoming=oncoming, lateral=lateral) -> np.ndarray:
            return path.frame(path.camera_arc(t) + offset(t), lateral, backwards=oncoming)

        movers.append(MovingObject(next_id + k, vertices, triangles, material, pose))
    return movers


def build_highway(path: Path, n_moving: int, speed: float, seed: int) -> Scene:
    """The highway scene for a camera path (see module docstring)."""
    rng = np.random.default_rng(seed)
    b = MeshBuilder()
    kinds = {1: "road", 3: "ground", 4: "marking"}
    _ground(path, b)
    first = 10
    next_id = _rails(path, b, first)
    kinds.update({first: "rail", first + 1: "rail_post", first + 2: "barrier"})
    tree = cKDTree(path.ground[:, :2])
    next_id, more = _scenery(path, b, rng, tree, next_id)
    kinds.update(more)
    movers = _traffic(path, n_moving, speed, rng, next_id)
    kinds.update({m.object_id: "car_moving" for m in movers})
    return Scene(b.arrays(), tuple(movers), kinds)
