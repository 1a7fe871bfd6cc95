"""A street built along the camera path: road with markings, curbs, sidewalks,
facades with steps and setbacks, poles, parked and moving cars, clutter."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from labelgen.core.geometry import make_T
from labelgen.synth.scene import MeshBuilder, MovingObject, Path, Scene, box, car_mesh, local_mesh, truck_mesh

ROAD_HALF = 6.0  # m, road from -6 to +6 around the camera path
CURB = 0.15  # m, sidewalk height
WALK = 3.0  # m, sidewalk width


def _ribbon(path: Path, inner: float, outer: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Strip between lateral offsets inner and outer (m, left positive) at height z above the road."""
    n = np.column_stack([-path.tangent[:, 1], path.tangent[:, 0], np.zeros(len(path.s))])
    a = path.ground + inner * n + [0.0, 0.0, z]
    b = path.ground + outer * n + [0.0, 0.0, z]
    v = np.concatenate([a, b])
    P = len(path.s)
    i = np.arange(P - 1)
    f = np.concatenate([np.stack([i, i + 1, P + i], 1), np.stack([i + 1, P + i + 1, P + i], 1)])
    return v, f


def _ground(path: Path, b: MeshBuilder) -> None:
    b.add(*_ribbon(path, -ROAD_HALF, ROAD_HALF, 0.0), "asphalt", 1)
    for side in (-1, 1):
        edge, walk = side * ROAD_HALF, side * (ROAD_HALF + WALK)
        b.add(*_curb(path, edge), "sidewalk", 2)
        b.add(*_ribbon(path, edge, walk, CURB), "sidewalk", 2)
        b.add(*_ribbon(path, walk, side * 45.0, CURB), "ground", 3)
    dash = (path.s % 6.0) < 3.0
    for lateral in (1.5, -1.5):
        v, f = _ribbon(path, lateral - 0.08, lateral + 0.08, 0.01)
        keep = np.concatenate([dash[:-1], dash[:-1]])
        b.add(v, f[keep], "marking", 4)


def _curb(path: Path, lateral: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical curb face of height CURB at a lateral offset."""
    v0, _ = _ribbon(path, lateral, lateral, 0.0)
    v1, f = _ribbon(path, lateral, lateral, CURB)
    P = len(path.s)
    return np.concatenate([v0[:P], v1[:P]]), f


def _clear_of_road(tree: cKDTree, corners: np.ndarray, margin: float) -> bool:
    return bool(np.all(tree.query(corners[:, :2])[0] > margin))


def _buildings(path: Path, b: MeshBuilder, rng: np.random.Generator, tree: cKDTree, next_id: int) -> int:
    """Facades on both sides: varied width, height, setback and a street-side step."""
    for side in (-1, 1):
        s = rng.uniform(0.0, 5.0)
        while s < path.s[-1]:
            width = rng.uniform(6.0, 16.0)
            setback = ROAD_HALF + WALK + rng.uniform(0.3, 4.0)
            depth, height = rng.uniform(8.0, 14.0), rng.uniform(5.0, 20.0)
            T = path.frame(s + width / 2, side * (setback + depth / 2))
            v, f = box((width, depth, height), T)
            if _clear_of_road(tree, v, ROAD_HALF + WALK):
                b.add(v, f, "facade" if rng.random() < 0.5 else "facade_b", next_id)
                step = rng.uniform(0.4, 1.5)
                if rng.random() < 0.6 and setback - step > ROAD_HALF + WALK:
                    Ts = T @ make_T(np.eye(3), [0.0, -side * (depth / 2), 0.0])
                    vs, fs = box((width * rng.uniform(0.3, 0.8), 2 * step, rng.uniform(2.5, 4.5)), Ts)
                    if _clear_of_road(tree, vs, ROAD_HALF + WALK - 0.01):
                        b.add(vs, fs, "facade_b", next_id)
                next_id += 1
            s += width + rng.uniform(0.0, 5.0)
    return next_id


def _street_furniture(path: Path, b: MeshBuilder, rng: np.random.Generator, tree: cKDTree, next_id: int):
    """Poles, parked cars and clutter; returns (next id, kinds of the ids made)."""
    kinds = {}
    for s in np.arange(rng.uniform(0, 10), path.s[-1], 18.0):
        for side in (-1, 1):
            if rng.random() < 0.7:
                T = path.frame(s + rng.uniform(-3, 3), side * (ROAD_HALF + 0.6)) @ make_T(np.eye(3), [0, 0, CURB])
                b.add(*box((0.18, 0.18, rng.uniform(4.0, 7.0)), T), "pole", next_id)
                kinds[next_id], next_id = "pole", next_id + 1
            if rng.random() < 0.45:
                T = path.frame(s + rng.uniform(-4, 4), side * (ROAD_HALF - 1.1), backwards=rng.random() < 0.5)
                car_mesh(b, T, "car" if rng.random() < 0.5 else "car_b", next_id)
                kinds[next_id], next_id = "car_parked", next_id + 1
            if rng.random() < 0.5:
                T = path.frame(s + rng.uniform(-8, 8), side * (ROAD_HALF + rng.uniform(1.0, WALK)))
                T = T @ make_T(np.eye(3), [0, 0, CURB])
                b.add(*box(tuple(rng.uniform(0.3, 1.1, 3)), T), "clutter", next_id)
                kinds[next_id], next_id = "clutter", next_id + 1
    return next_id, kinds


def _moving_cars(path: Path, n: int, speed: float, rng: np.random.Generator, next_id: int) -> list[MovingObject]:
    """n cars that keep appearing around the camera: even ones drive ahead in the right lane
    (8-45 m ahead, their distance oscillating), odd ones come towards it in the left lane and
    re-enter 100 m ahead once they are 25 m behind (out of view, so no flow spans the jump)."""
    movers = []
    for k in range(n):
        oncoming = k % 2 == 1
        vertices, triangles, material = local_mesh(car_mesh, "car" if k % 3 else "car_b", next_id + k)
        if oncoming:
            rel, phase = speed * rng.uniform(1.6, 2.0), rng.uniform(0.0, 125.0)

            def offset(t: float, rel=rel, phase=phase) -> float:
                return 100.0 - (rel * t + phase) % 125.0

        else:
            base, amp, w = rng.uniform(20.0, 30.0), rng.uniform(8.0, 14.0), rng.uniform(0.1, 0.25)

            def offset(t: float, base=base, amp=amp, w=w) -> float:
                return base + amp * np.sin(w * t)

        def pose(t: float, offset=offset, oncoming=oncoming) -> np.ndarray:
            return path.frame(path.camera_arc(t) + offset(t), 3.0 if oncoming else -3.0, backwards=oncoming)

        movers.append(MovingObject(next_id + k, vertices, triangles, material, pose))
    return movers


def _hard_movers(path: Path, next_id: int) -> tuple[list[MovingObject], dict[int, str]]:
    """Movers that a dynamic mask finds hard, placed relative to the camera so that any sequence shows them:
    a truck in the right lane 12-28 m ahead (at its nearest its side fills about a quarter of the image;
    its world speed is close to the camera's, so its true flow is small and its rigid flow is not), a
    car that drives out of a side street, stops at the road's edge, then crosses in front of the camera
    (again every 70 m, out of view when it jumps), and a car in the camera's lane that drops back from
    25 m to 7 m towards the camera and pulls away again."""
    truck = local_mesh(truck_mesh, "facade_b", next_id)

    def truck_pose(t: float) -> np.ndarray:
        return path.frame(path.camera_arc(t) + 20.0 + 8.0 * np.sin(0.12 * t - np.pi / 2 - 0.06), -3.1)

    crossing = local_mesh(car_mesh, "car", next_id + 1)
    turn = make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))  # faces left

    def crossing_pose(t: float) -> np.ndarray:
        arc = path.camera_arc(t)
        at = 35.0 + 70.0 * (np.floor((arc - 40.0) / 70.0) + 1.0)  # the next crossing, 5 m behind to 65 m ahead
        lateral = np.interp(at - arc, [6.0, 18.0, 30.0, 45.0], [16.0, -5.0, -5.0, -16.0])
        return path.frame(at, float(lateral)) @ turn

    ahead = local_mesh(car_mesh, "car_b", next_id + 2)

    def ahead_pose(t: float) -> np.ndarray:
        return path.frame(path.camera_arc(t) + 16.0 + 9.0 * np.sin(0.25 * t + np.pi - 0.125), 0.0)

    movers = [
        MovingObject(next_id, *truck, truck_pose),
        MovingObject(next_id + 1, *crossing, crossing_pose),
        MovingObject(next_id + 2, *ahead, ahead_pose),
    ]
    return movers, {next_id: "truck_moving", next_id + 1: "car_crossing", next_id + 2: "car_moving"}


def build_street(path: Path, n_moving: int, speed: float, seed: int, hard: bool = False) -> Scene:
    """The street scene for a camera path (see module docstring); hard adds :func:`_hard_movers`."""
    rng = np.random.default_rng(seed)
    b = MeshBuilder()
    kinds = {1: "road", 2: "sidewalk", 3: "ground", 4: "marking"}
    _ground(path, b)
    tree = cKDTree(path.ground[:, :2])
    first = 10
    next_id = _buildings(path, b, rng, tree, first)
    kinds.update({i: "facade" for i in range(first, next_id)})
    next_id, more = _street_furniture(path, b, rng, tree, next_id)
    kinds.update(more)
    movers = _moving_cars(path, n_moving, speed, rng, next_id)
    kinds.update({m.object_id: "car_moving" for m in movers})
    if hard:
        extra, extra_kinds = _hard_movers(path, next_id + n_moving)
        movers += extra
        kinds.update(extra_kinds)
    return Scene(b.arrays(), tuple(movers), kinds)
