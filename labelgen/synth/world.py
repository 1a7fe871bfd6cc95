"""The synthetic world of one config: frame times, the camera trajectory and the scene it moves through."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labelgen.errors import ConfigError
from labelgen.synth import draws
from labelgen.synth import trajectory as traj_mod
from labelgen.synth.config import SynthConfig
from labelgen.synth.highway import build_highway
from labelgen.synth.room import ROOM, build_room
from labelgen.synth.scene import Scene, camera_path
from labelgen.synth.street import build_street

T0_S = 0.5  # s, trajectory time of frame 0 (the IMU starts earlier)


def frame_time(rate_hz: float, k: int) -> float:
    """Trajectory time of frame k in seconds."""
    return T0_S + k / rate_hz


def make_trajectory(cfg: SynthConfig) -> traj_mod.Trajectory:
    duration = frame_time(cfg.rate_hz, cfg.frames) + 1.0
    turns = {"turn_deg": 12.0, "turn_s": 4.0} if cfg.scene == "highway" else {}
    if cfg.trajectory == "car" and cfg.speed_profile != "cruise":
        return traj_mod.car_profiled(duration, draws.speed(cfg), cfg.speed_profile, cfg.seed, **turns)
    if cfg.trajectory == "car":
        return traj_mod.car_like(duration, draws.speed(cfg), cfg.seed, **turns)
    if cfg.trajectory == "handheld":
        return traj_mod.handheld(duration, cfg.seed, ROOM)
    path = Path(cfg.trajectory)
    if not path.is_file():
        raise ConfigError(f"trajectory must be 'car', 'handheld' or a KITTI pose file; no file '{path}'")
    from labelgen.readers.kitti import read_kitti_poses

    poses = read_kitti_poses(path)
    need = int(np.ceil(duration * 10.0)) + 2
    if len(poses) < need:
        raise ConfigError(f"{path}: {len(poses)} poses cover less than the {duration:.1f} s needed at 10 Hz")
    return traj_mod.from_kitti_poses(poses[:need], 10.0)


def make_scene(cfg: SynthConfig, traj: traj_mod.Trajectory) -> Scene:
    hard = cfg.movers == "hard"
    if cfg.layout == "euroc":
        return build_room(cfg.moving, cfg.seed, traj.pose if hard else None)
    if cfg.scene == "highway":
        return build_highway(camera_path(traj, 1.65), cfg.moving, draws.speed(cfg), cfg.seed)
    return build_street(camera_path(traj, 1.65), cfg.moving, draws.speed(cfg), cfg.seed, hard=hard)
