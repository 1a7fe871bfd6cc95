"""The config of a synthetic sequence: everything that determines it (equal configs give equal output)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from labelgen.core import configtree
from labelgen.errors import ConfigError

LAYOUTS = ("kitti", "kitti-raw", "euroc")
RAW_RATE_HZ = 1.0 / 0.10315  # mean image step of the KITTI raw sync folders (2011_09_26_drive_0001: 103.15 ms)
SCENES = ("street", "highway")
MOVERS = ("default", "hard")


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a synthetic sequence; equal configs give equal output."""

    layout: str = "kitti"  # 'kitti' (street, car), 'kitti-raw' (the same, raw _sync layout) or 'euroc' (room)
    frames: int = 200
    width: int = 1241
    height: int = 376
    fx: float = 718.856
    fy: float = 718.856
    cx: float = 607.1928
    cy: float = 185.2157
    baseline: float = 0.5371657  # m
    rate_hz: float = 10.0
    imu_rate_hz: float = 100.0
    trajectory: str = "car"  # 'car', 'handheld', or a KITTI pose file to follow
    speed: float = 10.0  # m/s for 'car'
    moving: int = 3  # independently moving objects
    movers: str = "default"  # 'hard' adds movers that challenge the dynamic mask (labelgen.synth.street/room)
    seed: int = 0
    imu_noise: bool = True
    image_noise: float = 1.0  # grey levels, std
    colour: bool = False  # also write the colour pair (KITTI image_2/3)
    scene: str = "street"  # KITTI layout: 'street' (town, ~10 m/s) or 'highway' (open road, ~25 m/s)

    @classmethod
    def preset(cls, layout: str, **overrides) -> SynthConfig:
        """KITTI-like (1241x376, 10 Hz, car), KITTI raw-like (1242x375, ~9.7 Hz, car) or EuRoC-like
        (752x480, 20 Hz, hand-held) defaults; a highway scene drives at 25 m/s unless speed is given."""
        if layout == "kitti":
            base = cls()
        elif layout == "kitti-raw":  # the raw release's camera runs at ~9.7 Hz (0.1032 s steps), not 10 Hz
            base = cls(
                layout="kitti-raw",
                width=1242,
                height=375,
                fx=721.5377,
                fy=721.5377,
                cx=609.5593,
                cy=172.854,
                rate_hz=RAW_RATE_HZ,
            )
        elif layout == "euroc":
            base = cls(
                layout="euroc",
                width=752,
                height=480,
                fx=435.2,
                fy=435.2,
                cx=367.5,
                cy=252.2,
                baseline=0.110,
                rate_hz=20.0,
                imu_rate_hz=200.0,
                trajectory="handheld",
                moving=2,
            )
        else:
            raise ConfigError(f"unknown layout '{layout}'; expected one of: {', '.join(LAYOUTS)}")
        if overrides.get("scene") == "highway":
            base = replace(base, speed=25.0)
        return replace(base, **{k: v for k, v in overrides.items() if v is not None})

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        checks = [
            (self.frames >= 2, "frames must be at least 2"),
            (self.width >= 16 and self.height >= 16, "image size must be at least 16x16"),
            (self.fx > 0 and self.fy > 0, "focal lengths must be positive"),
            (self.baseline > 0, "baseline must be positive"),
            (self.rate_hz > 0 and self.imu_rate_hz >= self.rate_hz, "IMU rate must be >= frame rate > 0"),
            (self.moving >= 0, "moving must be >= 0"),
            (self.image_noise >= 0, "image_noise must be >= 0"),
            (self.layout in LAYOUTS, f"unknown layout '{self.layout}'"),
            (self.scene in SCENES, f"unknown scene '{self.scene}'; expected one of: {', '.join(SCENES)}"),
            (
                self.layout != "euroc" or self.scene == "street",
                "the euroc layout renders a room; scene must be 'street'",
            ),
            (self.movers in MOVERS, f"movers: expected one of {', '.join(MOVERS)}, found '{self.movers}'"),
            (self.movers == "default" or self.scene == "street", "movers 'hard' needs the street (or the room)"),
        ]
        return [message for ok, message in checks if not ok]

    def validate(self) -> None:
        configtree.validate(self)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
