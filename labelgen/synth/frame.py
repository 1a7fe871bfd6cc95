"""Render and write one synthetic frame; a worker pool renders frames in parallel.

Frames are independent given the config, so each worker process rebuilds
the trajectory, scene and renderer from the config once and then renders
the frames it is handed. Output is identical for any number of workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from labelgen.synth import writers
from labelgen.synth.render import Renderer, flow_to_next, right_camera
from labelgen.synth.world import frame_time, make_scene, make_trajectory


@dataclass(frozen=True)
class RenderedFrame:
    """One frame: uint8 images (RGB (H, W, 3), grey (H, W)) and its exact ground truth (H x W)."""

    rgb: tuple[np.ndarray, np.ndarray]  # left, right
    grey: tuple[np.ndarray, np.ndarray]
    depth: np.ndarray  # float32 m, inf for sky
    disparity: np.ndarray  # float32 px, 0 for sky
    flow: np.ndarray  # (H, W, 2) float32 px to the next frame
    dynamic: np.ndarray  # bool
    object_id: np.ndarray  # int32


def _to_uint8(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Linear RGB in [0, 1] -> uint8 with Gaussian sensor noise of sigma grey levels."""
    noisy = image * 255.0 + (rng.normal(0.0, sigma, image.shape) if sigma > 0 else 0.0)
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)


def _moving_ids(poses: dict[int, np.ndarray], poses_next: dict[int, np.ndarray]) -> list[int]:
    return [oid for oid, T in poses.items() if not np.allclose(T, poses_next[oid], atol=1e-9)]


class FrameRenderer:
    """Renders frames of one synthetic config (see :mod:`labelgen.synth.config`)."""

    def __init__(self, cfg, traj, renderer: Renderer):
        self.cfg, self.traj, self.renderer = cfg, traj, renderer

    @classmethod
    def from_config(cls, cfg) -> FrameRenderer:
        traj = make_trajectory(cfg)
        return cls(cfg, traj, Renderer(make_scene(cfg, traj), cfg.K, (cfg.width, cfg.height), cfg.seed))

    def render(self, k: int) -> RenderedFrame:
        """Left and right images of frame k with depth, disparity, flow to frame k+1, dynamic mask, ids."""
        cfg, r = self.cfg, self.renderer
        t = frame_time(cfg.rate_hz, k)
        t_next = frame_time(cfg.rate_hz, k + 1)
        T_wc = self.traj.pose(t)
        poses, poses_next = r.mover_poses(t), r.mover_poses(t_next)
        rs = r.raycasting_scene(poses)
        left = r.view(rs, T_wc, poses)
        right = r.view(rs, right_camera(T_wc, cfg.baseline), poses)
        flow = flow_to_next(left.depth, left.object_id, r.dirs, cfg.K, T_wc, self.traj.pose(t_next), poses, poses_next)
        finite = np.isfinite(left.depth)
        with np.errstate(divide="ignore"):
            disparity = np.where(finite, cfg.fx * cfg.baseline / left.depth.astype(np.float64), 0.0)
        rng = np.random.default_rng([cfg.seed, k])
        rgb = tuple(_to_uint8(v.image, cfg.image_noise, rng) for v in (left, right))
        return RenderedFrame(
            rgb=rgb,
            grey=tuple(cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) for c in rgb),
            depth=left.depth,
            disparity=disparity.astype(np.float32),
            flow=flow,
            dynamic=np.isin(left.object_id, _moving_ids(poses, poses_next)),
            object_id=left.object_id,
        )

    def write(self, out: Path, k: int, frame: RenderedFrame) -> dict[str, int]:
        """Write frame k's images in the layout and its truth file; returns pixel counts."""
        cfg = self.cfg
        if cfg.layout == "kitti":
            seq = out / "sequences" / "00"
            cams = [("image_0", "image_1", frame.grey)] + ([("image_2", "image_3", frame.rgb)] if cfg.colour else [])
            for left_dir, right_dir, (left, right) in cams:
                writers.write_png(seq / left_dir / f"{k:06d}.png", left)
                writers.write_png(seq / right_dir / f"{k:06d}.png", right)
        elif cfg.layout == "kitti-raw":
            sync = out / writers.SYNTH_DATE / f"{writers.SYNTH_DRIVE}_sync"
            pairs = [(0, 1, frame.grey)] + ([(2, 3, frame.rgb)] if cfg.colour else [])
            for i, j, images in pairs:
                for cam, image in zip((i, j), images, strict=True):
                    writers.write_png(sync / f"image_0{cam}" / "data" / f"{k:010d}.png", image)
        else:
            name = f"{writers.EUROC_EPOCH_NS + round(frame_time(cfg.rate_hz, k) * 1e9)}.png"
            for cam, image in zip(("cam0", "cam1"), frame.grey, strict=True):
                writers.write_png(out / "mav0" / cam / "data" / name, image)
        writers.write_truth(out / "truth", k, frame.depth, frame.disparity, frame.flow, frame.dynamic, frame.object_id)
        return {
            "pixels": frame.depth.size,
            "dynamic_pixels": int(frame.dynamic.sum()),
            "sky_pixels": int((~np.isfinite(frame.depth)).sum()),
        }


_WORKER: FrameRenderer | None = None


def _init_worker(cfg) -> None:
    global _WORKER
    import open3d as o3d

    o3d.utility.set_max_threads(1)  # one core per worker process
    _WORKER = FrameRenderer.from_config(cfg)


def _render_and_write(args: tuple[Path, int]) -> dict[str, int]:
    out, k = args
    assert _WORKER is not None
    return _WORKER.write(out, k, _WORKER.render(k))


def render_frames(cfg, frames: FrameRenderer, out: Path, workers: int, progress=None) -> dict[str, int]:
    """Render and write every frame of cfg, in `workers` processes when > 1; returns summed counts."""
    totals = {"pixels": 0, "dynamic_pixels": 0, "sky_pixels": 0}

    def add(stats: dict[str, int]) -> None:
        for key, value in stats.items():
            totals[key] += value
        if progress is not None:
            progress(1)

    if workers <= 1:
        for k in range(cfg.frames):
            add(frames.write(out, k, frames.render(k)))
        return totals
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(cfg,)) as pool:
        for stats in pool.imap_unordered(_render_and_write, [(out, k) for k in range(cfg.frames)]):
            add(stats)
    return totals
