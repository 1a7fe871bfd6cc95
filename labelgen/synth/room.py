"""An EuRoC-like room: textured walls, floor and ceiling, pillars, crates, and moving boxes."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from labelgen.core.geometry import make_T
from labelgen.synth.scene import MeshBuilder, MovingObject, Scene, box

ROOM = (12.0, 10.0, 4.0)  # m, x, y, z extent; floor at z = 0, centred in x and y


def _shell(b: MeshBuilder) -> None:
    x, y, z = ROOM
    b.add(*box((x, y, 0.05), make_T(np.eye(3), [0, 0, -0.05])), "floor", 1)
    b.add(*box((x, y, 0.05), make_T(np.eye(3), [0, 0, z])), "wall", 2)
    for sx, sy, cx, cy in ((x, 0.1, 0, y / 2), (x, 0.1, 0, -y / 2), (0.1, y, x / 2, 0), (0.1, y, -x / 2, 0)):
        b.add(*box((sx, sy, z), make_T(np.eye(3), [cx, cy, 0])), "wall", 3)


def _yaw(angle: float, p) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), p)


def _clutter(b: MeshBuilder, rng: np.random.Generator, next_id: int) -> tuple[int, dict]:
    """Crates and shelves along the walls, and a few pillars; keeps the centre free."""
    kinds = {}
    for _ in range(24):
        side = rng.integers(4)
        u = rng.uniform(-0.45, 0.45)
        along = ROOM[0] * u if side < 2 else ROOM[1] * u
        inset = rng.uniform(0.5, 1.3)
        p = (
            [along, (ROOM[1] / 2 - inset) * (1 if side == 0 else -1), 0]
            if side < 2
            else [(ROOM[0] / 2 - inset) * (1 if side == 2 else -1), along, 0]
        )
        size = (rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.2), rng.uniform(0.3, 2.2))
        b.add(*box(size, _yaw(rng.uniform(0, np.pi), p)), "clutter", next_id)
        kinds[next_id], next_id = "crate", next_id + 1
    for px, py in ((3.5, 2.8), (-3.5, -2.8), (3.5, -2.8), (-3.5, 2.8)):
        b.add(*box((0.4, 0.4, ROOM[2]), make_T(np.eye(3), [px, py, 0])), "pole", next_id)
        kinds[next_id], next_id = "pillar", next_id + 1
    return next_id, kinds


def _movers(n: int, rng: np.random.Generator, next_id: int) -> list[MovingObject]:
    """Boxes swinging back and forth near the walls at about 0.5-1 m/s."""
    out = []
    for k in range(n):
        local = MeshBuilder()
        local.add(*box(tuple(rng.uniform(0.4, 0.9, 3)), np.eye(4)), "car_b", next_id + k)
        v, f, m, _ = local.arrays()
        centre = np.array([rng.uniform(-3, 3), rng.choice([-1, 1]) * rng.uniform(3.0, 3.8), rng.uniform(0.0, 1.5)])
        amp, w, phase = rng.uniform(1.0, 2.0), rng.uniform(0.4, 0.8), rng.uniform(0, 2 * np.pi)

        def pose(t: float, centre=centre, amp=amp, w=w, phase=phase) -> np.ndarray:
            return _yaw(0.3 * np.sin(w * t + phase), centre + [amp * np.sin(w * t + phase), 0.0, 0.0])

        out.append(MovingObject(next_id + k, v, f, m, pose))
    return out


def _hard_movers(camera_pose: Callable[[float], np.ndarray], next_id: int) -> list[MovingObject]:
    """Boxes placed relative to the camera (camera_pose(t): T_world_cam, z forward, y down), so any
    trajectory shows them: a 1.6 m box sweeping across 2.2 m in front (about a quarter of the image when
    centred) and a 0.6 m box coming towards the camera from 5.6 m to 1.6 m and back."""
    out = []
    for k, (size, paint) in enumerate((((1.6, 1.6, 0.5), "car"), ((0.6, 0.6, 0.6), "car_b"))):
        local = MeshBuilder()
        local.add(*box(size, np.eye(4)), paint, next_id + k)
        v, f, m, _ = local.arrays()
        out.append((next_id + k, v, f, m))

    def sweep(t: float) -> np.ndarray:
        return camera_pose(t) @ make_T(np.eye(3), [2.6 * np.sin(0.45 * t), 0.0, 2.2])

    def towards(t: float) -> np.ndarray:
        return camera_pose(t) @ make_T(np.eye(3), [0.9, 0.4, 3.6 + 2.0 * np.sin(0.6 * t + 1.0)])

    return [MovingObject(*parts, pose) for parts, pose in zip(out, (sweep, towards), strict=True)]


def build_room(n_moving: int, seed: int, camera_pose: Callable[[float], np.ndarray] | None = None) -> Scene:
    """The room with n_moving swinging boxes; with camera_pose (T_world_cam(t)) also :func:`_hard_movers`."""
    rng = np.random.default_rng(seed)
    b = MeshBuilder()
    _shell(b)
    next_id, kinds = _clutter(b, rng, 10)
    kinds.update({1: "floor", 2: "ceiling", 3: "wall"})
    movers = _movers(n_moving, rng, next_id)
    if camera_pose is not None:
        movers += _hard_movers(camera_pose, next_id + n_moving)
    kinds.update({m.object_id: "box_moving" for m in movers})
    return Scene(b.arrays(), tuple(movers), kinds)
