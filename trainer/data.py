"""Stream label shards into training windows (DESIGN: the trainer reads shards, it never computes labels).

A *window* is T consecutive pairs of one sequence (the LSTM state and the
bias state S are carried along it). :class:`ShardWindows` is an
IterableDataset over a list of shards: shards are divided among distributed
ranks and DataLoader workers, windows pass through a seeded shuffle buffer,
and each window becomes a dict of tensors (:func:`window_tensors`):

  frames:     [T x 2C x H x W] float32, the pair (previous, current) stacked on channels, normalised
  imu:        [T x N x 6] float32, [accel m/s^2, gyro rad/s] in the IMU frame (NaN where absent: LSTM-IMU
              reads a missing interval as the mean training reading and the status update skips it)
  imu_valid:  [T] bool, the interval has IMU readings without a gap
  flow:       [T x 2 x h x w] float32, label px at the label resolution (h, w)
  flow_valid: [T x h x w] bool (labelgen's valid mask already excludes dynamic pixels)
  se3:        [T x 6] float32 Stereo-se3 [omega, rho]; valid_pair: [T] bool
  gt:         [T x 4 x 4] float64 ground-truth relative pose (NaN where the dataset has none)
  index_cur:  [T] int64; sequence: str

Images are resized to the model's input size when the labels were made at
another resolution; flows stay at the label resolution (the loss pools them
onto each prediction grid). Training windows are augmented (:class:`Augmentation`:
a horizontal flip with the matching sign changes of flow, pose and IMU, and
intensity jitter). Before a run, :func:`check_shards` and
:func:`check_supervision` refuse shards the model cannot train on.
"""

from __future__ import annotations

import random
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from labelgen.shards import PairLabel, iter_records, read_info
from labelgen.shards.codec import float16_to_float32
from labelgen.shards.manifest import read_manifest
from trainer.errors import DataError


@dataclass(frozen=True)
class DataConfig:
    """How windows are cut, split, shuffled and augmented.

    window: pairs per window (T); val_fraction: share of windows held out for validation, chosen by
    blocks of ``val_block`` consecutive windows so that validation windows do not overlap training ones;
    shuffle_buffer: windows held for shuffling; flip: probability of a horizontal flip (with the matching
    sign changes of flow, pose and IMU); jitter: brightness/contrast jitter amplitude (0: off);
    mean, std: image normalisation of [0, 1] intensities; workers: loader processes per training process
    (-1: 2 on a CPU, the cores less one on CUDA, at most 16; trainer.train.resolve_workers); carry_state:
    consecutive training windows of a stream carry the LSTM state and S (detached), as evaluation does
    over a whole sequence; imu_bias: (accelerometer m/s^2, gyroscope rad/s) half-ranges of a constant
    bias added to a window's (a stream's) IMU readings, each component drawn uniformly (0: off), so that
    the IMU's own bias is not a constant the network can learn and vision has to correct it.
    """

    window: int = 4
    val_fraction: float = 0.05
    val_block: int = 10
    shuffle_buffer: int = 64
    flip: float = 0.0
    jitter: float = 0.0
    mean: float = 0.45
    std: float = 0.25
    workers: int = -1
    carry_state: bool = False
    stream_windows: int = 50
    imu_bias: tuple[float, float] = (0.0, 0.0)

    def problems(self) -> list[str]:
        out = []
        if self.window < 1:
            out.append(f"data.window must be >= 1 pairs, found {self.window}")
        if not 0.0 <= self.val_fraction < 1.0:
            out.append(f"data.val_fraction must be in [0, 1), found {self.val_fraction}")
        if not 0.0 <= self.flip <= 1.0 or self.jitter < 0 or self.std <= 0:
            out.append(f"data.flip in [0, 1], jitter >= 0, std > 0; found {self.flip}, {self.jitter}, {self.std}")
        if self.stream_windows < 1:
            out.append(f"data.stream_windows must be >= 1, found {self.stream_windows}")
        if self.shuffle_buffer < 1 or self.val_block < 1 or self.workers < -1:
            out.append("data.shuffle_buffer and val_block must be >= 1 and workers >= 0 (or -1: auto)")
        if len(self.imu_bias) != 2 or any(not b >= 0 for b in self.imu_bias):
            out.append(f"data.imu_bias must be 2 non-negative half-ranges (accel, gyro), found {self.imu_bias}")
        return out


@dataclass(frozen=True)
class Augmentation:
    """One window's augmentation: a horizontal flip, intensity gain and offset (on [0, 1] images), and
    an IMU bias [accel (3), gyro (3)] added to the readings."""

    flip: bool = False
    gain: float = 1.0
    offset: float = 0.0
    imu_bias: tuple[float, ...] = (0.0,) * 6


def draw_augmentation(config: DataConfig, rng: random.Random) -> Augmentation:
    """Always two draws for flip and jitter, so that their stream does not depend on the settings' values;
    six more for the IMU bias when it is on."""
    flip, jitter = rng.random() < config.flip, rng.uniform(-1.0, 1.0)
    bias = (0.0,) * 6
    if any(config.imu_bias):
        a, g = config.imu_bias
        bias = tuple(rng.uniform(-m, m) for m in (a, a, a, g, g, g))
    return Augmentation(flip, 1.0 + config.jitter * jitter, config.jitter * jitter / 2, bias)


# A horizontal flip mirrors the camera frame with M = diag(-1, 1, 1): T -> M T M. For se3 = [omega, rho]
# the rotation vector is a pseudo-vector (omega -> det(M) M omega) and rho a vector (rho -> M rho).
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
FLIP_SE3 = np.array([1, -1, -1, -1, 1, 1], dtype=np.float32)


def flip_imu(imu: np.ndarray, T_cam_imu: np.ndarray | None) -> np.ndarray:
    """[N x 6] [accel, gyro] in the IMU frame under the camera mirror M: the mirror in IMU coordinates is
    M_i = R^T M R (R = rotation of T_cam_imu); accel -> M_i accel, gyro (pseudo-vector) -> -M_i gyro.
    The lever arm between camera and IMU is ignored (exact for accelerations of a rigid body only
    without rotation)."""
    if T_cam_imu is None:
        return imu
    R = T_cam_imu[:3, :3]
    M_i = R.T @ MIRROR[:3, :3] @ R
    return np.concatenate([imu[:, :3] @ M_i.T, -(imu[:, 3:] @ M_i.T)], axis=1)


def shard_channels(shards: Sequence[Path]) -> int:
    """Input channels of a pair in the first shard that holds a record: 2 (grey pair) or 6 (RGB pair);
    what ``model.in_channels = 0`` (the default) becomes at train time."""
    for path in shards:
        first = next(iter_records(path), None)
        if first is not None:
            return 2 * (1 if first.image_prev.ndim == 2 else 3)
    raise DataError("no label shard selected holds a record")


def check_shards(shards: Sequence[Path], use_imu: bool, in_channels: int) -> None:
    """Fail early, naming the shard, when the model cannot train on it: VIO without IMU, images with
    other channels than the model's input (2: grey pair, 6: RGB pair), or labels at another resolution
    than the first shard's (the flows of one batch are stacked at the label resolution)."""
    if not shards:
        raise DataError("no label shards selected")
    size = read_info(shards[0]).calibration["training_size"]
    for path in shards:
        info = read_info(path)
        if info.calibration["training_size"] != size:
            raise DataError(
                f"{path}: labels at width, height {info.calibration['training_size']} px, {shards[0]} at {size} px; "
                "one run trains on labels of one resolution: label every sequence at the same --width/--height"
            )
        first = next(iter_records(path), None)
        if first is None:
            continue
        if use_imu and not first.has_imu:
            raise DataError(
                f"{path}: sequence {info.dataset}/{info.sequence} has no IMU; VIO needs it. "
                "Train vision only (model.use_imu=false, the paper's VO-F) or label a sequence with IMU"
            )
        channels = 2 * (1 if first.image_prev.ndim == 2 else 3)
        if channels != in_channels:
            kind, option = ("grey", "--colour") if channels == 2 else ("RGB", "--grey")
            raise DataError(
                f"{path}: the shards hold {kind} images ({channels} channels per pair), the model takes "
                f"{in_channels}; set model.in_channels={channels} or label with {option}"
            )


def check_supervision(shards: Sequence[Path]) -> None:
    """DataError unless some pair of the shards is valid (labelgen rejects a pair with its flow and pose):
    a run on labels rejected throughout would train on a loss of exactly zero.

    Counts come from each folder's manifest where it lists the shard, else from reading the shard.
    """
    pairs, valid, pixels, reasons = 0, 0, 0.0, {}
    for path in shards:
        n, ok, px, why = _shard_counts(Path(path))
        pairs, valid, pixels = pairs + n, valid + ok, pixels + px
        for reason, count in why.items():
            reasons[reason] = reasons.get(reason, 0) + count
    if valid == 0:
        top = ", ".join(f"{reason} x{count}" for reason, count in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
        raise DataError(
            f"nothing to train on: 0 of {pairs} label pairs are valid and {round(pixels)} flow pixels are valid "
            f"(labelgen rejected every pair: {top or 'no reason given'}); see `labelgen inspect` on the labels"
        )


def _shard_counts(path: Path) -> tuple[int, int, float, dict[str, int]]:
    """(pairs, valid pairs, valid flow pixels, rejections by reason) of one shard."""
    entry = manifest_entry(path)
    if entry is not None and "stats" in entry:
        stats, size = entry["stats"], read_info(path).calibration["training_size"]
        rejected = sum(stats["rejected"].values())
        return stats["pairs"], stats["pairs"] - rejected, stats["coverage_sum"] * size[0] * size[1], stats["rejected"]
    pairs, valid, pixels, reasons = 0, 0, 0.0, {}
    for r in iter_records(path):
        pairs += 1
        if r.valid_pair:
            valid, pixels = valid + 1, pixels + float(r.valid.sum())
        else:
            reasons[r.reject_reason or "rejected"] = reasons.get(r.reject_reason or "rejected", 0) + 1
    return pairs, valid, pixels, reasons


def manifest_entry(path: Path) -> dict | None:
    """The entry of the shard at path in its folder's manifest (labelgen's per-shard stats), None when unlisted."""
    manifest = read_manifest(Path(path).parent)
    return None if manifest is None else manifest["shards"].get(Path(path).name)


def windows_of(records: Iterator[PairLabel], size: int) -> Iterator[list[PairLabel]]:
    """Non-overlapping windows of `size` consecutive pairs; a break in index_cur starts a new window."""
    window: list[PairLabel] = []
    for r in records:
        if window and r.index_prev != window[-1].index_cur:
            window = []
        window.append(r)
        if len(window) == size:
            yield window
            window = []


def is_validation(sequence: str, first_index: int, config: DataConfig) -> bool:
    """Deterministic split by blocks of ``val_block`` windows: every (1 / val_fraction)-th block of a
    sequence is held out, from a per-sequence offset (a hash of its name), so each sequence with at
    least 1 / val_fraction blocks gives its share and held-out blocks spread along the sequence."""
    if config.val_fraction == 0:
        return False
    period = max(1, round(1 / config.val_fraction))
    block = first_index // (config.window * config.val_block)
    return (block + zlib.crc32(sequence.encode())) % period == 0


class ShardWindows(IterableDataset):
    """Windows of consecutive pairs streamed from shards.

    split: 'train', 'val' or 'all'; shuffle: shard order, a shuffle buffer and augmentation, seeded per
    (seed, epoch, slot); repeat: cycle epochs forever (training is counted in steps, so every distributed
    rank draws the same number of batches). Shards are divided among rank x worker slots; with fewer
    shards than slots every slot reads all shards and keeps every slots-th window instead.
    """

    def __init__(
        self,
        shards: Sequence[Path],
        config: DataConfig,
        size: tuple[int, int],
        split: str = "train",
        shuffle: bool = True,
        repeat: bool = False,
        seed: int = 0,
        rank: int = 0,
        world: int = 1,
        skip_batches: int = 0,
        batch_size: int = 1,
    ) -> None:
        """skip_batches, batch_size: resume a repeating stream after this many batches of this rank's
        DataLoader (which takes batches from its workers in turn), reproducing it exactly."""
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be train, val or all, found {split!r}")
        if skip_batches and not repeat:
            raise ValueError("skip_batches needs a repeating stream")
        self.shards, self.config, self.size = list(shards), config, size
        self.split, self.shuffle, self.repeat, self.seed = split, shuffle, repeat, seed
        self.rank, self.world = rank, world
        self.skip_batches, self.batch_size = skip_batches, batch_size

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        # A new DataLoader asks worker 0 first; after `skip_batches` the next batch belongs to worker
        # skip_batches % workers of the original order, so the workers take over each other's streams.
        worker = (worker + self.skip_batches) % workers
        slots, slot = self.world * workers, self.rank * workers + worker
        mine = -(-(self.skip_batches - worker) // workers) if self.skip_batches > worker else 0
        skip, epoch = mine * self.batch_size, 0
        while True:
            rng = random.Random(f"{self.seed}:{epoch}:{slot}")
            for window in self._epoch(slots, slot, rng, epoch):
                augment = draw_augmentation(self.config, rng) if self.shuffle else Augmentation()
                if skip:  # skipped windows still draw their augmentation: the stream stays the same
                    skip -= 1
                    continue
                yield window_tensors(window, self.config, self.size, augment)
            if not self.repeat:
                return
            epoch += 1

    def _epoch(self, slots: int, slot: int, rng: random.Random, epoch: int) -> Iterator[list[PairLabel]]:
        shards = list(self.shards)
        if self.shuffle:
            random.Random(f"{self.seed}:{epoch}").shuffle(shards)  # the same order in every slot
        by_shard = len(shards) >= slots
        mine = shards[slot::slots] if by_shard else shards
        windows = (w for path in mine for w in self._windows(path))
        if not by_shard:
            windows = (w for k, w in enumerate(windows) if k % slots == slot)
        return shuffled(windows, self.config.shuffle_buffer, rng) if self.shuffle else windows

    def _windows(self, path: Path) -> Iterator[list[PairLabel]]:
        for w in windows_of(iter_records(path), self.config.window):
            if self.split == "all" or is_validation(w[0].sequence, w[0].index_cur, self.config) == (
                self.split == "val"
            ):
                yield w

    def count(self) -> int:
        """Windows one pass yields over all slots (reads every shard once)."""
        return sum(1 for path in self.shards for _ in self._windows(path))


def shuffled(items: Iterator, buffer: int, rng: random.Random) -> Iterator:
    """A shuffle buffer: hold `buffer` items, yield a random one as each new item arrives."""
    held = []
    for item in items:
        if len(held) < buffer:
            held.append(item)
            continue
        k = rng.randrange(buffer)
        yield held[k]
        held[k] = item
    rng.shuffle(held)
    yield from held


def window_tensors(
    window: Sequence[PairLabel], config: DataConfig, size: tuple[int, int], augment: Augmentation = Augmentation()
) -> dict:
    """One window -> the dict of tensors described in the module docstring; size: (width, height) of the
    model input."""
    pairs = [pair_arrays(r, size, augment.flip, augment.imu_bias) for r in window]
    if len(pairs) == 1:  # the pair's own fresh arrays, viewed with the window axis: no copy
        out = {k: torch.from_numpy(v[None]) for k, v in pairs[0].items()}
    else:
        out = {k: torch.from_numpy(np.stack([p[k] for p in pairs])) for k in pairs[0]}
    frames = out["frames"]
    if augment.gain != 1.0 or augment.offset != 0.0:
        frames = (frames * augment.gain + augment.offset).clamp(0, 1)
    out["frames"] = frames.sub_(config.mean).div_(config.std)  # in place: frames is this window's own tensor
    out["sequence"] = window[0].sequence
    return out


def pair_arrays(
    r: PairLabel, size: tuple[int, int], flip: bool, imu_bias: Sequence[float] = (0.0,) * 6
) -> dict[str, np.ndarray]:
    """Arrays of one pair (see the module docstring), flipped left-right when asked, imu_bias [accel, gyro]
    added to the (flipped) IMU readings."""
    frames = _pair_channels(r.image_prev, r.image_cur, size)  # [2C x H x W]
    flow = float16_to_float32(np.ascontiguousarray(r.flow.transpose(2, 0, 1)))  # [2 x h x w]
    imu, imu_valid = imu_array(r)
    se3 = r.se3.astype(np.float32)
    valid = r.valid
    if flip:
        frames, flow, valid = (
            frames[..., ::-1],
            flow[..., ::-1] * np.array([-1, 1], np.float32)[:, None, None],
            valid[:, ::-1],
        )
        se3 = se3 * FLIP_SE3
        imu = flip_imu(imu, r.T_cam_imu)
    if any(imu_bias):
        imu = imu + np.asarray(imu_bias, dtype=imu.dtype)
    gt = np.full((4, 4), np.nan) if r.gt_T_prev_cur is None else r.gt_T_prev_cur.astype(np.float64)
    if flip and r.gt_T_prev_cur is not None:
        gt = MIRROR @ gt @ MIRROR
    return dict(
        frames=np.ascontiguousarray(frames, dtype=np.float32),
        imu=np.ascontiguousarray(imu, dtype=np.float32),
        imu_valid=np.array(imu_valid),
        flow=np.ascontiguousarray(flow),
        flow_valid=np.ascontiguousarray(valid),
        se3=se3,
        valid_pair=np.array(bool(r.valid_pair)),
        gt=gt,
        index_cur=np.array(r.index_cur, dtype=np.int64),
    )


def imu_array(r: PairLabel) -> tuple[np.ndarray, bool]:
    """[N x 6] [accel, gyro] and whether it is usable; NaN (and False) without IMU or across a gap, never
    zeros (a zero accelerometer reading is a free fall the network would take at its word)."""
    if not r.has_imu:
        return np.full((1, 6), np.nan), False
    imu = np.concatenate([r.imu_accel, r.imu_gyro], axis=1)
    ok = bool(r.imu_valid) and bool(np.isfinite(imu).all())
    return (imu if ok else np.full_like(imu, np.nan)), ok


# uint8 -> float32 in [0, 1]: the values of image.astype(np.float32) / 255.0, read from a table
UNIT = np.arange(256, dtype=np.float32) / np.float32(255.0)


def _pair_channels(prev: np.ndarray, cur: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 (h, w) or (h, w, 3) images of a pair -> float32 [2C x H x W] in [0, 1] at size (W, H),
    written in one pass per image into the stacked array."""
    images = [_resized(prev, size), _resized(cur, size)]
    c = 1 if images[0].ndim == 2 else 3
    out = np.empty((2 * c, size[1], size[0]), dtype=np.float32)
    for k, image in enumerate(images):
        chw = image[None] if image.ndim == 2 else image.transpose(2, 0, 1)
        np.take(UNIT, chw, out=out[k * c : (k + 1) * c], mode="clip")  # uint8 indices: clip never applies
    return out


def _resized(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (image.shape[1], image.shape[0]) != size:
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image
