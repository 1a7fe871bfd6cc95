"""Render a synthetic stereo + IMU sequence with exact ground truth, in a real layout.

``render_sequence(SynthConfig(...), out)`` (labelgen.synth.config) writes either the KITTI layout
(odometry ``sequences/00`` + ``poses/00.txt``, raw ``raw/`` with 100 Hz oxts)
or the EuRoC ASL layout (``mav0/``, 200 Hz IMU), plus ``truth/`` (per-frame
depth, disparity, flow to the next frame, dynamic mask, object ids; IMU
states with the true biases) and ``meta.json``; the layouts are in
labelgen.synth.layouts, the trajectory and scene of a config in labelgen.synth.world.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np

from labelgen import __version__
from labelgen.core import configtree
from labelgen.errors import ConfigError
from labelgen.synth import draws, writers
from labelgen.synth import imu as imu_model
from labelgen.synth.config import LAYOUTS, SynthConfig
from labelgen.synth.frame import FrameRenderer, render_frames
from labelgen.synth.layouts import write_layout
from labelgen.synth.world import frame_time

log = logging.getLogger(__name__)

IMU_OFFSET_S = 0.0037  # s, IMU clock phase against the camera (exercises interpolation)


def render_sequence(
    cfg: SynthConfig, out: Path, workers: int = 1, progress: Callable[[int], None] | None = None
) -> dict:
    """Render cfg into folder out with `workers` processes; returns a summary (also in meta.json)."""
    cfg.validate()
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, found {workers}")
    out = Path(out)
    clear_previous(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / IN_PROGRESS).write_text(
        "an unfinished 'labelgen synth' rendering; the next one into this folder replaces it\n"
    )
    started = time.perf_counter()
    frames = FrameRenderer.from_config(cfg)
    traj, scene = frames.traj, frames.renderer.scene
    frame_t = frame_time(cfg.rate_hz, np.arange(cfg.frames))
    T_world_cam = traj.pose(frame_t)
    T_cam_imu = draws.T_cam_imu(cfg)
    noise = draws.imu_noise(cfg)
    stream = imu_model.synthesize(
        traj, T_cam_imu, cfg.imu_rate_hz, frame_t[-1] + 0.2, noise, cfg.seed + 1, t_start=IMU_OFFSET_S
    )
    stats = render_frames(cfg, frames, out, workers, progress)
    layout_info = write_layout(cfg, out, traj, frame_t, T_world_cam, T_cam_imu, stream)
    speeds = np.linalg.norm(traj.velocity(frame_t), axis=1)
    summary = {
        "code_version": __version__,
        "config": asdict(cfg),
        "layout": cfg.layout,
        "frames": cfg.frames,
        "path_length_m": float(np.sum(np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1))),
        "mean_speed_m_per_frame": float(np.mean(np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1))),
        "max_rotation_rate_deg_s": float(np.degrees(np.linalg.norm(traj.angular_rate(frame_t), axis=1).max())),
        "moving_objects": len(scene.movers),
        "triangles": int(len(scene.static[1]) + sum(len(m.triangles) for m in scene.movers)),
        "dynamic_pixel_fraction": stats["dynamic_pixels"] / stats["pixels"],
        "sky_pixel_fraction": stats["sky_pixels"] / stats["pixels"],
        "imu_samples": len(stream.t_s),
        "objects": {str(k): v for k, v in sorted(scene.kinds.items())},
        "K": cfg.K.tolist(),
        "baseline": cfg.baseline,
        "T_cam_imu": T_cam_imu.tolist(),
        "gyro_bias0": list(noise.gyro_bias0),
        "accel_bias0": list(noise.accel_bias0),
        "speed_m_s": {  # drawn: the speed setting of the 'car' drive (from speed_range where given)
            "drawn": draws.speed(cfg) if cfg.trajectory == "car" else None,
            "min": float(speeds.min()),
            "max": float(speeds.max()),
        },
        "seconds": time.perf_counter() - started,
        **layout_info,
    }
    writers.write_json(out / "meta.json", summary)
    (out / IN_PROGRESS).unlink()
    return summary


# What a rendering writes at the top of its folder, by layout (labelgen.synth.layouts, .frame), and the
# marker it holds until meta.json is written.
IN_PROGRESS = "rendering.unfinished"
WRITTEN = {"kitti": ("sequences", "poses", "raw"), "kitti-raw": (writers.SYNTH_DATE,), "euroc": ("mav0",)}
RENDERED = ("meta.json", "truth", IN_PROGRESS, *(name for names in WRITTEN.values() for name in names))


def clear_previous(out: Path) -> None:
    """Make out ready for a new rendering: remove what an earlier rendering wrote there (a shorter
    sequence rendered over a longer one would otherwise keep the longer one's images, and readers
    would then refuse the folder). Only a rendering's own folder is cleared: one with a valid
    meta.json (or the unfinished marker) and nothing its layout does not write. Anything else, a
    dataset's sequences/, poses/ or mav0/ among them, is left alone: ConfigError naming the folder."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"{out}: expected a folder to render into, found a file")
    entries = sorted(out.iterdir())
    if not entries:
        return
    layout = _rendered_layout(out)
    allowed = RENDERED if layout is None else ("meta.json", "truth", IN_PROGRESS, *WRITTEN[layout])
    others = [e.name for e in entries if e.name not in allowed]
    if others:
        writer = "no rendering" if layout is None else f"a {layout} rendering"
        raise ConfigError(
            f"{out}: holds {', '.join(others[:5])}{' ...' if len(others) > 5 else ''}, which {writer} writes; "
            "nothing was removed: render into an empty or new folder, or into one that holds only an earlier "
            "rendering"
        )
    if layout is None and not (out / IN_PROGRESS).is_file():
        raise ConfigError(
            f"{out}: holds {', '.join(e.name for e in entries)} but no valid meta.json, so it is not an earlier "
            "rendering (a dataset?); nothing was removed: render into an empty or new folder"
        )
    for entry in entries:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _rendered_layout(out: Path) -> str | None:
    """The layout named by out/meta.json when it is a rendering's (a JSON object with a config and a
    known layout); None otherwise."""
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if isinstance(meta, dict) and isinstance(meta.get("config"), dict) and meta.get("layout") in LAYOUTS:
        return meta["layout"]
    return None


def already_rendered(out: Path, cfg: SynthConfig) -> bool:
    """Whether out already holds the sequence of cfg: its meta.json has this config, settings it does not
    name (fields added since it was made) taking their defaults, which reproduce the earlier output."""
    meta = out / "meta.json"
    try:
        stored = json.loads(meta.read_text()).get("config") if meta.is_file() else None
        return isinstance(stored, dict) and configtree.to_dict(configtree.build(SynthConfig, stored)) == (
            configtree.to_dict(cfg)
        )
    except (json.JSONDecodeError, ConfigError, AttributeError):
        return False


_PRINT_NOW = partial(print, flush=True)


def render_once(cfg: SynthConfig, out: Path, workers: int = 1, say: Callable[[str], None] = _PRINT_NOW) -> bool:
    """Render cfg into out unless out already holds it (already_rendered), saying so first (default: on
    standard output at once); whether it did."""
    if already_rendered(out, cfg):
        return False
    say(f"rendering {out.name}: {cfg.frames} frames ({cfg.layout}) ...")
    render_sequence(cfg, out, workers=workers)
    return True


def format_summary(s: dict, out: Path) -> str:
    """The summary of render_sequence as aligned lines for the console."""
    c = s["config"]
    kinds: dict[str, int] = {}
    for kind in s["objects"].values():
        kinds[kind] = kinds.get(kind, 0) + 1
    rows = [
        ("folder", str(out)),
        ("layout", f"{s['layout']} ({c['trajectory']} trajectory)"),
        ("frames", f"{s['frames']} at {c['width']}x{c['height']}, {c['rate_hz']:g} Hz"),
        ("path", f"{s['path_length_m']:.1f} m, {s['mean_speed_m_per_frame']:.2f} m/frame"),
        ("speed", _speed_row(s)),
        ("max rotation rate", f"{s['max_rotation_rate_deg_s']:.1f} deg/s"),
        (
            "camera",
            "fx = {:.2f}, fy = {:.2f}, cx = {:.2f}, cy = {:.2f} px".format(*(c[k] for k in ("fx", "fy", "cx", "cy"))),
        ),
        ("stereo", f"f = {c['fx']:.1f} px, baseline = {c['baseline']:.4f} m"),
        ("IMU", f"{s['imu_samples']} samples at {c['imu_rate_hz']:g} Hz, noise {'on' if c['imu_noise'] else 'off'}"),
        ("IMU biases", _bias_row(s)),
        ("T_cam_imu", _extrinsic_row(s)),
        ("scene", f"{s['triangles']} triangles; " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))),
        ("moving objects", f"{s['moving_objects']} ({100 * s['dynamic_pixel_fraction']:.1f} % of pixels)"),
        ("sky", f"{100 * s['sky_pixel_fraction']:.1f} % of pixels"),
        ("time", f"{s['seconds']:.1f} s ({s['seconds'] / s['frames']:.2f} s/frame)"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _speed_row(s: dict) -> str:
    c, speed = s["config"], s.get("speed_m_s")
    if speed is None:  # a rendering made before the summary recorded its speed
        return f"{c['speed']:g} m/s"
    if speed["drawn"] is None:
        return f"{speed['min']:.2f}-{speed['max']:.2f} m/s over the frames"
    drawn = f", drawn from {c['speed_range'][0]:g}-{c['speed_range'][1]:g}" if c.get("speed_range") else ""
    return (
        f"{c.get('speed_profile', 'cruise')} at {speed['drawn']:.2f} m/s{drawn} "
        f"({speed['min']:.2f}-{speed['max']:.2f} m/s over the frames)"
    )


def _bias_row(s: dict) -> str:
    if "gyro_bias0" not in s:
        return "not recorded"
    gyro, accel = (", ".join(f"{x:+.5f}" for x in s[k]) for k in ("gyro_bias0", "accel_bias0"))
    return f"gyro ({gyro}) rad/s, accel ({accel}) m/s^2 at the start"


def _extrinsic_row(s: dict) -> str:
    T = np.array(s["T_cam_imu"])
    jitter = s["config"].get("extrinsic_jitter", (0.0, 0.0))
    note = f", jittered by up to {jitter[0]:g} deg, {jitter[1]:g} m" if any(jitter) else ""
    return f"IMU at ({', '.join(f'{x:.4f}' for x in T[:3, 3])}) m in the camera frame{note}"
