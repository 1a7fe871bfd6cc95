"""Ray-cast stereo rendering with exact depth, flow, dynamic mask and object ids.

Rays of pixel (u, v) have camera-frame direction K^-1 [u, v, 1] (pixel
centres at integer coordinates), so open3d's ``t_hit`` is the z-depth.
Surfaces carry view-independent (Lambertian) procedural texture sampled in
the object's own frame, so left and right images agree and texture moves
with moving objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from labelgen.core.geometry import inv_T, linear, make_T, transform_points
from labelgen.synth.scene import APERIODIC, MATERIALS, Scene

TEXTURE_SIZE = 512
SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
_MAT = np.array(
    [(*rgb, tex, tile, contrast, name in APERIODIC) for name, (rgb, tex, tile, contrast) in MATERIALS.items()],
    dtype=np.float64,
)
GOLDEN = (1.0 + 5.0**0.5) / 2  # tile ratio of the second texture layer of an APERIODIC material


def noise_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(size, size) float32 tileable multi-octave value noise in [0, 1]."""
    out = np.zeros((size, size), np.float32)
    for octave, cells in enumerate((4, 8, 16, 32, 64, 128, 256)):
        grid = np.tile(rng.random((cells, cells), dtype=np.float32), (3, 3))
        big = cv2.resize(grid, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        out += big[size : 2 * size, size : 2 * size] * 0.9**octave
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / (hi - lo), 0.0, 1.0)


def mip_pyramid(texture: np.ndarray, levels: int = 7) -> list[np.ndarray]:
    """Box-filtered mip levels of a tileable texture (level 0 = full size)."""
    out = [texture]
    for _ in range(levels - 1):
        t = out[-1]
        out.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return out


@dataclass(frozen=True)
class CameraView:
    """Per-pixel result of casting the rays of one camera (H x W arrays)."""

    depth: np.ndarray  # float32 z-depth in m; inf where the ray hits nothing (sky)
    object_id: np.ndarray  # int32; 0 for sky
    image: np.ndarray  # (H, W, 3) float32 linear RGB in [0, 1]


class Renderer:
    """Renders a :class:`Scene` for pinhole cameras of one intrinsic matrix.

    K: (3, 3) intrinsics, size: (width, height). Textures are drawn from seed.
    """

    def __init__(self, scene: Scene, K: np.ndarray, size: tuple[int, int], seed: int):
        self.scene, self.K, self.size = scene, np.asarray(K, np.float64), size
        rng = np.random.default_rng(seed)
        self.textures = [mip_pyramid(noise_texture(rng)) for _ in range(4)]
        w, h = size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # (H, W, 3)
        self.dirs = linear(np.linalg.inv(self.K), pix)  # (H, W, 3), z = 1
        vs, fs, mat, obj = scene.static
        self._static = (o3d.core.Tensor(vs), o3d.core.Tensor(fs))
        self._tri_material = [mat] + [m.material for m in scene.movers]
        self._tri_object = [obj] + [np.full(len(m.triangles), m.object_id, np.int32) for m in scene.movers]
        self._mover_ids = {m.object_id: m for m in scene.movers}

    def mover_poses(self, t: float) -> dict[int, np.ndarray]:
        """T_world_obj of every moving object at time t."""
        return {m.object_id: m.pose(t) for m in self.scene.movers}

    def raycasting_scene(self, poses: dict[int, np.ndarray]) -> o3d.t.geometry.RaycastingScene:
        """The static mesh plus every mover at the given poses (geometry id = 0, 1, ...)."""
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(*self._static)
        for m in self.scene.movers:
            T = poses[m.object_id]
            v = transform_points(T, m.vertices.astype(np.float64)).astype(np.float32)
            rs.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(m.triangles))
        return rs

    def view(self, rs, T_world_cam: np.ndarray, poses: dict[int, np.ndarray]) -> CameraView:
        """Cast the rays of a camera at T_world_cam into a prepared raycasting scene."""
        h, w = self.size[1], self.size[0]
        d_world = linear(T_world_cam[:3, :3], self.dirs).astype(np.float32)  # (H, W, 3)
        origin = np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), d_world.shape)
        hit = rs.cast_rays(o3d.core.Tensor(np.concatenate([origin, d_world], axis=-1)))
        depth = hit["t_hit"].numpy()
        hit_px = np.flatnonzero(np.isfinite(depth))  # (N,) flat indices of surface pixels
        geom = hit["geometry_ids"].numpy().reshape(-1)[hit_px]
        prim = hit["primitive_ids"].numpy().reshape(-1)[hit_px].astype(np.int64)
        object_id = np.zeros(h * w, np.int32)
        material = np.zeros(len(hit_px), np.int32)
        for g in np.unique(geom):
            sel = geom == g
            object_id[hit_px[sel]] = self._tri_object[g][prim[sel]]
            material[sel] = self._tri_material[g][prim[sel]]
        image = np.empty((h * w, 3), np.float32)
        d = d_world.reshape(-1, 3)
        elevation = d[:, 2] / np.linalg.norm(d, axis=1)
        image[:] = np.array([0.55, 0.7, 0.95], np.float32) + np.clip(elevation, 0, 1)[:, None] * [-0.25, -0.2, -0.05]
        normal = hit["primitive_normals"].numpy().reshape(-1, 3)[hit_px]
        z = depth.reshape(-1)[hit_px]
        points = T_world_cam[:3, 3] + z[:, None].astype(np.float64) * d[hit_px]
        image[hit_px] = self._shade(points, normal, d[hit_px], z, object_id[hit_px], material, poses)
        return CameraView(depth.astype(np.float32), object_id.reshape(h, w), np.clip(image, 0, 1).reshape(h, w, 3))

    def _shade(self, points, normal, d, z, object_id, material, poses) -> np.ndarray:
        """(N, 3) Lambertian-shaded texture colour of N surface points (world frame inputs)."""
        n = np.where((np.einsum("nk,nk->n", normal, d) > 0)[:, None], -normal, normal)
        local_p, local_n = points, n
        for oid, T in poses.items():
            sel = object_id == oid
            if sel.any():
                if local_p is points:
                    local_p, local_n = points.copy(), n.copy()
                Ti = inv_T(T)
                local_p[sel] = transform_points(Ti, points[sel])
                local_n[sel] = linear(Ti[:3, :3], n[sel])
        props = _MAT[material]  # (N, 7): rgb, texture, tile, contrast, aperiodic
        tex = self._texture(local_p, local_n, z, props)
        albedo = props[:, :3] * np.clip(1.0 + props[:, 5:6] * (tex[:, None] - 0.5) * 1.6, 0.05, 2.0)
        shade = 0.35 + 0.65 * np.clip(n @ SUN, 0.0, 1.0)
        return (albedo * shade[:, None]).astype(np.float32)

    def _texture(self, p, n, z, props) -> np.ndarray:
        """(N,) texture value in [0, 1]; APERIODIC materials add a second layer (see labelgen.synth.scene)."""
        tex = self._lookup(p, n, z, props[:, 3], props[:, 4])
        second = props[:, 6] > 0
        if second.any():
            other = self._lookup(p[second], n[second], z[second], (props[second, 3] + 1) % 4, props[second, 4] * GOLDEN)
            tex[second] = np.clip(0.5 + (tex[second] + other - 1.0) / np.sqrt(2.0), 0.0, 1.0)
        return tex

    def _lookup(self, p, n, z, texture, tile) -> np.ndarray:
        """(N,) triplanar lookup of texture index (N,) with tile (N,) m, mip level from the pixel footprint."""
        axis = np.argmax(np.abs(n), axis=1)
        uv = np.take_along_axis(p, np.array([[1, 2], [0, 2], [0, 1]])[axis], axis=1)  # (N, 2) metres
        texel = uv / tile[:, None] * TEXTURE_SIZE
        footprint = z / self.K[0, 0] / tile * TEXTURE_SIZE  # texels per pixel
        level = np.clip(np.floor(np.log2(np.maximum(footprint, 1.0))), 0, 6).astype(np.int64)
        key = texture.astype(np.int64) * 7 + level
        order = np.argsort(key, kind="stable")
        bounds = np.searchsorted(key[order], np.arange(len(self.textures) * 7 + 1))
        out = np.empty(len(z), np.float32)
        for k in range(len(bounds) - 1):
            idx = order[bounds[k] : bounds[k + 1]]
            if len(idx):
                t, lv = divmod(k, 7)
                out[idx] = _sample_wrapped(self.textures[t][lv], texel[idx] / 2**lv)
        return out


def _sample_wrapped(texture: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Bilinear samples (N,) of a tileable texture at (N, 2) texel coordinates (x, y)."""
    n = len(coords)
    width = 1024  # cv2.remap needs both map sides below 32767
    padded = np.zeros((-(-n // width) * width, 2), np.float32)
    padded[:n] = np.mod(coords, texture.shape[0])
    maps = padded.reshape(-1, width, 2)  # (rows, width, 2)
    sampled = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return sampled.reshape(-1)[:n]


def flow_to_next(
    depth: np.ndarray,
    object_id: np.ndarray,
    dirs: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    T_world_cam_next: np.ndarray,
    poses: dict[int, np.ndarray],
    poses_next: dict[int, np.ndarray],
) -> np.ndarray:
    """Exact optical flow (H, W, 2) float32 from this frame's left image to the next one.

    Each pixel's 3D point X_c = depth * K^-1 [u, v, 1] moves with the camera
    (static points) or with its object (T_world_obj at both times); sky
    pixels (depth inf) move as directions. NaN where the point lies behind
    the next camera.
    """
    T_next_cur = inv_T(T_world_cam_next) @ T_world_cam
    finite = np.isfinite(depth)
    X = np.where(finite, depth, 1.0)[..., None].astype(np.float64) * dirs  # sky: the direction itself
    rotated = linear(T_next_cur[:3, :3], X)
    moved = np.where(finite[..., None], rotated + T_next_cur[:3, 3], rotated)
    for oid, T0 in poses.items():
        sel = (object_id == oid) & finite
        if sel.any():
            T = inv_T(T_world_cam_next) @ poses_next[oid] @ inv_T(T0) @ T_world_cam
            moved[sel] = transform_points(T, X[sel])
    z = moved[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = linear(K, moved)[..., :2] / z[..., None]
    h, w = depth.shape
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1)
    flow = (uv - grid).astype(np.float32)
    flow[z <= 1e-6] = np.nan
    return flow


def right_camera(T_world_left: np.ndarray, baseline: float) -> np.ndarray:
    """Pose of the right camera, `baseline` m along the left camera's x axis."""
    return T_world_left @ make_T(np.eye(3), [baseline, 0.0, 0.0])
