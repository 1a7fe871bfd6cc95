"""The labelgen configuration tree: dataclasses with defaults in code, files on top, one validation.

``load_config(path, overrides)`` reads YAML or TOML, applies dotted
overrides (``{"registration.backend": "kiss-icp"}``) and builds a
:class:`RunConfig`; unknown keys and badly typed values raise ConfigError
naming the key. ``config_hash`` identifies the label-affecting part. It loads
without open3d: the stages' configs are dataclasses apart from the code that runs them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from labelgen.core import configtree
from labelgen.core.configtree import to_dict
from labelgen.shards.manifest import config_digest
from labelgen.stages.depth import DEPTH_BANDS, DepthBand, band_problems
from labelgen.stages.disparity import DisparityConfig
from labelgen.stages.flow import FlowConfig
from labelgen.stages.registration_config import RegistrationConfig

FORMATS = ("mcap", "npz")
IMAGE_CODECS = ("raw", "png", "jpeg")


@dataclass(frozen=True)
class LabelConfig:
    """The whole label pipeline (labelgen.pipeline); ``band`` None takes the dataset's default from DEPTH_BANDS."""

    disparity: DisparityConfig = field(default_factory=DisparityConfig)
    band: tuple[float, float] | None = None
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = self.disparity.problems() + self.registration.problems() + self.flow.problems()
        if self.band is not None and (len(self.band) != 2 or band_problems(*self.band)):
            out.append(f"band: expected (d_min, d_max) with 0 <= d_min < d_max m, found {self.band}")
        return out

    def depth_band(self, dataset: str) -> DepthBand:
        if self.band is not None:
            return DepthBand(*self.band)
        key = "euroc" if dataset == "euroc" else "kitti"
        return DepthBand(*DEPTH_BANDS[key])


@dataclass(frozen=True)
class RunConfig:
    """A labelling run: the label pipeline plus how records are cut into shards and stored.

    imu_samples: IMU samples per pair after resampling each interval onto a
    uniform grid with both ends (11 = KITTI 10 Hz frames with 100 Hz IMU).
    image_codec: 'raw' (default: inside zstd MCAP chunks it is both smaller
    and 2.5x faster to read than PNG, bench/throughput.py), 'png' or 'jpeg'.
    """

    labels: LabelConfig = field(default_factory=LabelConfig)
    format: str = "mcap"
    shard_size: int = 100
    image_codec: str = "raw"
    colour: bool = False
    imu_samples: int = 11

    def problems(self) -> list[str]:
        """What is wrong with this config, the label pipeline's included (empty list: nothing)."""
        out = []
        if self.format not in FORMATS:
            out.append(f"format: expected one of {', '.join(FORMATS)}, found '{self.format}'")
        if self.image_codec not in IMAGE_CODECS:
            out.append(f"image_codec: expected one of {', '.join(IMAGE_CODECS)}, found '{self.image_codec}'")
        if self.shard_size < 1:
            out.append(f"shard_size: expected >= 1 pairs, found {self.shard_size}")
        if self.imu_samples < 2:
            out.append(f"imu_samples: expected >= 2, found {self.imu_samples}")
        return out + self.labels.problems()

    def validate(self) -> None:
        configtree.validate(self)


def config_hash(cfg: RunConfig) -> str:
    """sha256 (16 hex digits) of everything that changes a shard's content: the torch device only with
    PSMNet (labelgen.shards.manifest.config_digest, which reads it from a shard's config too)."""
    return config_digest(to_dict(cfg))


def load_config(path: Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Defaults, then the file, then dotted overrides; validated once."""
    return configtree.load(path, overrides, _make)


def _make(data: dict) -> RunConfig:
    cfg = configtree.build(RunConfig, data)
    cfg.validate()
    return cfg
