"""Stereo disparity behind a registry of backends.

Every backend maps a rectified pair to a (H, W) float32 disparity in pixels
at the input resolution (x_right = x_left - d); invalid pixels are NaN.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.errors import ConfigError


@dataclass(frozen=True)
class DisparityConfig:
    """backend: a DISPARITY key. scale: 1.0 full or 0.5 half resolution (SGBM).
    num_disparities: search range at full resolution (multiple of 16 after scaling).
    checkpoint / device: PSMNet weights file and torch device (auto: cuda where there is one, else cpu)."""

    backend: str = "sgbm"
    scale: float = 0.5
    num_disparities: int = 128
    block_size: int = 5
    uniqueness: int = 10
    checkpoint: str | None = None
    device: str = "auto"
    max_disparity: int = 192

    def problems(self) -> list[str]:
        """What is wrong with this config (empty list: nothing)."""
        out = []
        if self.backend not in DISPARITY:
            out.append(f"unknown disparity backend '{self.backend}'; expected one of: {', '.join(DISPARITY)}")
        if not 0 < self.scale <= 1 or self.num_disparities < 1 or self.block_size < 1 or self.block_size % 2 == 0:
            out.append(
                "disparity needs 0 < scale <= 1, num_disparities >= 1 and an odd block_size; found "
                f"{self.scale}, {self.num_disparities}, {self.block_size}"
            )
        if self.uniqueness < 0 or self.max_disparity <= 0 or self.max_disparity % 16:
            out.append(
                "disparity needs uniqueness >= 0 and max_disparity a positive multiple of 16; found "
                f"{self.uniqueness}, {self.max_disparity}"
            )
        return out


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def sgbm(left: np.ndarray, right: np.ndarray, cfg: DisparityConfig) -> np.ndarray:
    """OpenCV semi-global matching (MODE_SGBM_3WAY), optionally at reduced resolution.

    left, right: (H, W) or (H, W, 3) uint8. Returns (H, W) float32 px at the
    input resolution; NaN where SGBM gives no match (incl. the leftmost
    num_disparities columns).
    """
    h, w = left.shape[:2]
    a, b = _grey(left), _grey(right)
    if cfg.scale != 1.0:
        size = (round(w * cfg.scale), round(h * cfg.scale))
        a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
        b = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
    nd = max(16, int(round(cfg.num_disparities * cfg.scale / 16)) * 16)
    bs = cfg.block_size
    matcher = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=cfg.uniqueness,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(a, b)  # int16, disparity * 16, invalid < 0
    disp = raw.astype(np.float32) / 16.0
    disp[raw < 0] = np.nan
    disp[:, :nd] = np.nan
    if cfg.scale != 1.0:  # nearest-neighbour resizing copies values: dividing first is the same, on fewer pixels
        disp /= cfg.scale
        disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST)
    return disp


def psmnet(left: np.ndarray, right: np.ndarray, cfg: DisparityConfig) -> np.ndarray:
    """PSMNet (Chang & Chen 2018) from a checkpoint the user gives (see labelgen.stages.psmnet)."""
    from labelgen.stages.psmnet import PsmnetMatcher

    if cfg.checkpoint is None:
        raise ConfigError("the psmnet disparity backend needs a checkpoint file (disparity.checkpoint)")
    return PsmnetMatcher.cached(cfg.checkpoint, cfg.device, cfg.max_disparity)(left, right)


DISPARITY: dict[str, Callable[[np.ndarray, np.ndarray, DisparityConfig], np.ndarray]] = {
    "sgbm": sgbm,
    "psmnet": psmnet,
}


def compute_disparity(left: np.ndarray, right: np.ndarray, cfg: DisparityConfig) -> np.ndarray:
    """Disparity (H, W) float32 px of a rectified pair with the configured backend."""
    try:
        backend = DISPARITY[cfg.backend]
    except KeyError:
        raise ConfigError(
            f"unknown disparity backend '{cfg.backend}'; expected one of: {', '.join(DISPARITY)}"
        ) from None
    return backend(left, right, cfg)
