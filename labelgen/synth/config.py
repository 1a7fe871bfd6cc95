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
SPEED_PROFILES = ("cruise", "stop-and-go", "ramp", "varied")  # labelgen.synth.trajectory.speed_curve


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
    # What varies between rigs and drives; the defaults are the values every sequence had before these fields.
    # A range or a maximum is drawn per sequence from the seed (labelgen.synth.draws) in place of the value.
    # 'car': 'cruise' (speed +-20 %), 'stop-and-go' (stops, peaks at speed), 'ramp', 'varied' (0 to speed)
    speed_profile: str = "cruise"
    speed_range: tuple[float, float] | None = None  # m/s, (lo, hi): speed drawn uniformly from it
    gyro_bias: tuple[float, float, float] = (0.002, -0.001, 0.0015)  # rad/s, the gyro's initial bias (IMU frame)
    gyro_bias_max: float | None = None  # rad/s: bias of a uniformly random direction, |b| uniform in [0, max]
    accel_bias: tuple[float, float, float] = (0.05, -0.03, 0.04)  # m/s^2, the accelerometer's initial bias
    accel_bias_max: float | None = None  # m/s^2, drawn as gyro_bias_max
    extrinsic_jitter: tuple[float, float] = (0.0, 0.0)  # (deg, m): T_cam_imu turned and moved by up to these

    @classmethod
    def preset(cls, layout: str, **overrides) -> SynthConfig:
        """KITTI-like (1241x376, 10 Hz, car), KITTI raw-like (1242x375, ~9.7 Hz, car) or EuRoC-like
        (752x480, 20 Hz, hand-held) defaults; a highway scene drives at 25 m/s unless speed is given.

        A width or height given without any of fx, fy, cx, cy scales the preset's intrinsics with it (the
        same view at another resolution, pixel centres at integer coordinates)."""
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
        given = {k: v for k, v in overrides.items() if v is not None}
        if not {"fx", "fy", "cx", "cy"} & set(given):
            base = base.resized(given.get("width", base.width), given.get("height", base.height))
        return replace(base, **given)

    def resized(self, width: int, height: int) -> SynthConfig:
        """This config at width x height with the intrinsics scaled to the same view (pixel centres at
        integer coordinates: c' = (c + 0.5) s - 0.5); itself when the size is unchanged."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        checks = [
            (self.frames >= 2, "frames must be at least 2"),
            (self.width >= 16 and self.height >= 16, "image size must be at least 16x16"),
            (self.fx > 0 and self.fy > 0, "focal lengths must be positive"),
            (
                0 <= self.cx <= self.width - 1 and 0 <= self.cy <= self.height - 1,
                f"the principal point (cx, cy) = ({self.cx:g}, {self.cy:g}) lies outside the "
                f"{self.width}x{self.height} image: give --cx/--cy inside it, or leave out --fx/--fy/--cx/--cy "
                "to scale the preset's with the size",
            ),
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
            *self._variation_checks(),
        ]
        return [message for ok, message in checks if not ok]

    def _variation_checks(self) -> list[tuple[bool, str]]:
        """The checks of the speed profile, speed range, IMU biases and extrinsic jitter."""
        lo, hi = self.speed_range or (self.speed, self.speed)
        car = self.trajectory == "car"
        return [
            (
                self.speed_profile in SPEED_PROFILES,
                f"speed profile: expected one of {', '.join(SPEED_PROFILES)}, found '{self.speed_profile}'",
            ),
            (car or self.speed_profile == "cruise", "a speed profile needs the 'car' trajectory"),
            (car or self.speed_range is None, "a speed range needs the 'car' trajectory"),
            (
                self.speed_range is None or 0 <= lo <= hi,
                f"speed range: expected LO-HI with 0 <= LO <= HI m/s, found {lo:g}-{hi:g}",
            ),
            (self.speed_profile == "cruise" or lo > 0, "a stop-and-go, ramp or varied drive needs a speed above 0 m/s"),
            (
                all(m is None or m >= 0 for m in (self.gyro_bias_max, self.accel_bias_max)),
                "a random bias needs a maximum >= 0",
            ),
            (
                self.imu_noise or self._default_biases(),
                "a perfect IMU (--no-imu-noise) has no bias: leave out --gyro-bias/--accel-bias or the flag",
            ),
            (
                len(self.extrinsic_jitter) == 2 and min(self.extrinsic_jitter) >= 0,
                f"extrinsic jitter: expected DEG,M >= 0, found {self.extrinsic_jitter}",
            ),
        ]

    def _default_biases(self) -> bool:
        default = SynthConfig()
        return (
            tuple(self.gyro_bias) == default.gyro_bias
            and tuple(self.accel_bias) == default.accel_bias
            and self.gyro_bias_max is None
            and self.accel_bias_max is None
        )

    def validate(self) -> None:
        configtree.validate(self)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
