"""The shard contract: one :class:`PairLabel` per consecutive frame pair, one :class:`ShardInfo` per shard.

Both formats (MCAP and npz) store exactly these fields and read them back
with the same dtypes: matrices float64, IMU timestamps int64 and readings
float64, flow float16, masks bool, images uint8.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from numbers import Integral, Real
from pathlib import Path

import numpy as np

from labelgen.errors import ShardFormatError

SCHEMA_VERSION = 2  # 2: plain-string MCAP metadata and start_pose; 1: JSON-quoted metadata, no start_pose
# Where a start_pose comes from (ShardInfo.start_pose_source); an optional schema-2 field that older readers skip.
START_POSE_SOURCES = ("ground_truth", "labels")
READABLE_SCHEMA_VERSIONS = (1, 2)
FORMATS = ("mcap", "npz")
IMAGE_CODECS = ("raw", "png", "jpeg")
CALIBRATION_KEYS = ("K", "baseline", "source_size", "training_size")
IMU_FIELDS = ("imu_t_ns", "imu_gyro", "imu_accel", "imu_valid")


@dataclass(frozen=True, eq=False)
class PairLabel:
    """Labels of the frame pair (index_prev, index_cur) of one sequence; None where absent.

    T_prev_cur: (4, 4) float64, pose of the current left-rectified camera in
    the previous one; se3: (6,) float64, its log in [omega, rho] order
    (labelgen.core.se3). valid_pair is False exactly when reject_reason says why.
    flow: (h, w, 2) float16, pixels at the training resolution (h, w);
    valid, dynamic: (h, w) bool. image_prev, image_cur: (h, w) or (h, w, 3)
    uint8 RGB, the left images at the training resolution.
    imu_t_ns (N,) int64, imu_gyro (N, 3) rad/s, imu_accel (N, 3) m/s^2 and
    imu_valid are all None (no IMU) or all given. T_cam_imu: (4, 4), maps IMU
    to camera coordinates. gt_T_prev_cur: (4, 4) ground truth, for evaluation.
    ``eq=False``: records hold arrays, so compare them field by field.
    """

    dataset: str
    sequence: str
    index_prev: int
    index_cur: int
    t_prev_ns: int
    t_cur_ns: int
    T_prev_cur: np.ndarray
    se3: np.ndarray
    valid_pair: bool
    reject_reason: str | None
    fitness: float
    inlier_rmse: float
    inliers: int
    flow: np.ndarray
    valid: np.ndarray
    dynamic: np.ndarray
    image_prev: np.ndarray
    image_cur: np.ndarray
    imu_t_ns: np.ndarray | None
    imu_gyro: np.ndarray | None
    imu_accel: np.ndarray | None
    imu_valid: bool | None
    T_cam_imu: np.ndarray | None
    gt_T_prev_cur: np.ndarray | None

    @property
    def has_imu(self) -> bool:
        return self.imu_t_ns is not None

    @property
    def seconds(self) -> float:
        """The pair's duration, from the previous to the current frame (s)."""
        return (self.t_cur_ns - self.t_prev_ns) * 1e-9

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the training resolution."""
        return int(self.flow.shape[1]), int(self.flow.shape[0])


@dataclass(frozen=True)
class ShardInfo:
    """What a shard says about itself.

    config: the full labelgen config (JSON types). calibration: K (3x3 list,
    at the training resolution), baseline (m), source_size and training_size
    ([w, h] px). first, last: index_cur of the first and last record (a pair
    is named by its current frame); records: how many records; format:
    'mcap' or 'npz'. start_pose: the pose (4x4 nested list, translation in m)
    of the shard's first frame (index first - 1) in the camera frame of the
    sequence's frame 0, so that a viewer can place every shard of a sequence
    in one world frame. start_pose_source says where it comes from:
    'ground_truth' (the dataset's pose of that frame) or 'labels' (the start
    pose of the shard before with that shard's label poses T_prev_cur chained
    on, rejected pairs included, as a shard chains its own; without any ground
    truth, the label chain over every earlier pair from frame 0, the identity
    for the first shard). start_pose None: not known when the shard was
    written (schema-1 shards, and a shard written before its predecessor was
    finished, which labelgen.run gives its start once that is, in the same
    run or the next). start_pose_source None with a start_pose: ground truth
    (shards written before the field existed). Values read back
    are JSON types (lists, not tuples).
    """

    schema_version: int
    code_version: str
    config: dict
    calibration: dict
    dataset: str
    sequence: str
    first: int
    last: int
    records: int
    format: str
    start_pose: list | None = None
    start_pose_source: str | None = None

    def to_strings(self) -> dict[str, str]:
        """Each field as a string, keys in field order (MCAP metadata is str -> str): text as is, integers
        in decimal, config, calibration and start_pose as JSON; a None start_pose or start_pose_source is left
        out."""
        out = {}
        for k, v in asdict(self).items():
            if k in _OPTIONAL_FIELDS and v is None:
                continue
            if k in _TEXT_FIELDS:
                out[k] = str(v)
            elif k in _INT_FIELDS:
                out[k] = str(int(v))
            elif v is not None:
                out[k] = _dumps(v)
        return out

    def to_json(self) -> str:
        """All fields as one JSON object, keys sorted (deterministic bytes)."""
        return _dumps(asdict(self))

    @classmethod
    def from_strings(cls, data: Mapping[str, str], path: Path) -> ShardInfo:
        """Parse :meth:`to_strings` output, or a schema-1 shard's metadata (every value JSON); keys that are
        no field (such as the MCAP shard's labels_proto) are ignored."""
        if "schema_version" not in data:
            raise ShardFormatError("shard metadata has no schema_version (not a labelgen shard?)", path)
        version = _parse_int("schema_version", data["schema_version"], path)
        if version == 1:
            try:
                names = {f.name for f in fields(cls)}
                return cls.from_values({k: json.loads(v) for k, v in data.items() if k in names}, path)
            except (ValueError, RecursionError) as exc:
                raise ShardFormatError(f"shard metadata is not valid JSON: {exc}", path) from exc
        values: dict = {"schema_version": version}
        for k, v in data.items():
            if k in _TEXT_FIELDS:
                values[k] = v
            elif k in _INT_FIELDS:
                values[k] = _parse_int(k, v, path)
            elif k in _JSON_FIELDS:
                try:
                    values[k] = json.loads(v)
                except (ValueError, RecursionError) as exc:
                    raise ShardFormatError(f"shard metadata {k} is not valid JSON: {exc}", path) from exc
        return cls.from_values(values, path)

    @classmethod
    def from_json(cls, text: str, path: Path) -> ShardInfo:
        """Parse :meth:`to_json` output."""
        try:
            values = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise ShardFormatError(f"shard metadata is not valid JSON: {exc}", path) from exc
        if not isinstance(values, dict):
            raise ShardFormatError(f"shard metadata must be a JSON object, found {type(values).__name__}", path)
        return cls.from_values(values, path)

    @classmethod
    def from_values(cls, values: Mapping, path: Path) -> ShardInfo:
        """Field values -> ShardInfo; the schema version is checked before anything else."""
        if "schema_version" not in values:
            raise ShardFormatError("shard metadata has no schema_version (not a labelgen shard?)", path)
        if values["schema_version"] not in READABLE_SCHEMA_VERSIONS:
            readable = " or ".join(map(str, READABLE_SCHEMA_VERSIONS))
            raise ShardFormatError(
                f"expected shard schema version {readable}, found {values['schema_version']!r}", path
            )
        missing = [f.name for f in fields(cls) if f.name not in values and f.name not in _OPTIONAL_FIELDS]
        if missing:
            raise ShardFormatError(f"shard metadata lacks {', '.join(missing)}", path)
        info = cls(**{f.name: values[f.name] for f in fields(cls) if f.name in values})
        problems = info.problems()
        if problems:
            raise ShardFormatError(f"bad shard metadata: {'; '.join(problems)}", path)
        return info

    def problems(self) -> list[str]:
        """What is wrong with the metadata on its own (empty list: nothing)."""
        out = []
        if self.format not in FORMATS:
            out.append(f"format must be one of {', '.join(FORMATS)}, found {self.format!r}")
        if not isinstance(self.calibration, dict) or any(k not in self.calibration for k in CALIBRATION_KEYS):
            out.append(f"calibration must be a dict with keys {', '.join(CALIBRATION_KEYS)}")
        if not isinstance(self.config, dict):
            out.append(f"config must be a dict, found {type(self.config).__name__}")
        if not _is_int(self.records) or self.records < 1:
            out.append(f"records must be a positive integer, found {self.records!r}")
        if self.start_pose is not None and not _is_matrix4(self.start_pose):
            out.append(f"start_pose must be None or a 4x4 nested list of numbers, found {self.start_pose!r}")
        if self.start_pose_source is not None and (
            self.start_pose_source not in START_POSE_SOURCES or self.start_pose is None
        ):
            sources = " or ".join(START_POSE_SOURCES)
            out.append(
                f"start_pose_source must be None or, with a start_pose, {sources}; found {self.start_pose_source!r}"
            )
        try:
            self.to_json()
        except (ValueError, RecursionError) as exc:
            out.append(str(exc))
        return out


def shard_problems(records: Sequence[PairLabel], info: ShardInfo, fmt: str) -> list[str]:
    """Everything that keeps these records and this info from forming one shard (empty list: fine)."""
    if not records:
        return ["a shard needs at least one record"]
    out = info.problems() + [f"record {i}: {p}" for i, r in enumerate(records) for p in record_problems(r)]
    if out:
        return out
    first, last = records[0], records[-1]
    expected = {
        "schema_version": SCHEMA_VERSION,
        "format": fmt,
        "records": len(records),
        "first": first.index_cur,
        "last": last.index_cur,
    }
    out += [
        f"info.{k} is {getattr(info, k)!r}, the records give {v!r}"
        for k, v in expected.items()
        if getattr(info, k) != v
    ]
    for i, r in enumerate(records):
        if (r.dataset, r.sequence) != (info.dataset, info.sequence):
            out.append(f"record {i} is from {r.dataset}/{r.sequence}, the shard is {info.dataset}/{info.sequence}")
        if r.size != first.size:
            out.append(f"record {i} is {r.size[0]}x{r.size[1]}, record 0 is {first.size[0]}x{first.size[1]}")
        prev = records[i - 1] if i else None
        if prev is not None and (r.index_prev, r.t_prev_ns) != (prev.index_cur, prev.t_cur_ns):
            out.append(
                f"record {i} starts at frame {r.index_prev} ({r.t_prev_ns} ns), record {i - 1} ends at "
                f"frame {prev.index_cur} ({prev.t_cur_ns} ns): a shard is one contiguous range"
            )
    train = info.calibration.get("training_size")
    if not isinstance(train, (list, tuple)) or list(train) != list(first.size):
        out.append(f"calibration training_size is {train}, the flow is {first.size[0]}x{first.size[1]}")
    return out


def record_problems(r: PairLabel) -> list[str]:
    """Shape, dtype and consistency problems of one record (empty list: fine)."""
    out = []
    for name in ("dataset", "sequence"):
        if not isinstance(getattr(r, name), str) or not getattr(r, name):
            out.append(f"{name} must be a non-empty string")
    for name in ("index_prev", "index_cur", "t_prev_ns", "t_cur_ns", "inliers"):
        if not _is_int(getattr(r, name)) or getattr(r, name) < 0:
            out.append(f"{name} must be a non-negative integer, found {getattr(r, name)!r}")
    if not out and not (r.index_prev < r.index_cur and r.t_prev_ns <= r.t_cur_ns):
        out.append(f"pair ({r.index_prev} @ {r.t_prev_ns} ns, {r.index_cur} @ {r.t_cur_ns} ns) goes back in time")
    for name in ("fitness", "inlier_rmse"):
        if not isinstance(getattr(r, name), Real):
            out.append(f"{name} must be a number, found {getattr(r, name)!r}")
    if not _is_bool(r.valid_pair):
        out.append(f"valid_pair must be a bool, found {r.valid_pair!r}")
    elif bool(r.valid_pair) != (r.reject_reason is None) or not isinstance(r.reject_reason, (str, type(None))):
        out.append(f"valid_pair {r.valid_pair} needs reject_reason {'None' if r.valid_pair else 'a string'}")
    out += _array_problem("T_prev_cur", r.T_prev_cur, (4, 4), "f")
    out += _array_problem("se3", r.se3, (6,), "f")
    out += _image_problems(r)
    out += _imu_problems(r)
    for name in ("T_cam_imu", "gt_T_prev_cur"):
        if getattr(r, name) is not None:
            out += _array_problem(name, getattr(r, name), (4, 4), "f")
    return out


def _image_problems(r: PairLabel) -> list[str]:
    out = _array_problem("flow", r.flow, (None, None, 2), "f", np.float16)
    if out:
        return out
    h, w = r.flow.shape[:2]
    out += _array_problem("valid", r.valid, (h, w), "b")
    out += _array_problem("dynamic", r.dynamic, (h, w), "b")
    for name in ("image_prev", "image_cur"):
        image = getattr(r, name)
        shape = (h, w) if isinstance(image, np.ndarray) and image.ndim == 2 else (h, w, 3)
        out += _array_problem(name, image, shape, "u", np.uint8)
    if not out and r.image_prev.shape != r.image_cur.shape:
        out.append(f"image_prev is {r.image_prev.shape}, image_cur is {r.image_cur.shape}")
    return out


def _imu_problems(r: PairLabel) -> list[str]:
    given = [getattr(r, name) is not None for name in IMU_FIELDS]
    if not any(given):
        return []
    if not all(given):
        return [f"{', '.join(IMU_FIELDS)} must all be None or all be given"]
    out = _array_problem("imu_t_ns", r.imu_t_ns, (None,), "iu")
    if out:
        return out
    n = len(r.imu_t_ns)
    out += _array_problem("imu_gyro", r.imu_gyro, (n, 3), "f")
    out += _array_problem("imu_accel", r.imu_accel, (n, 3), "f")
    if not _is_bool(r.imu_valid):
        out.append(f"imu_valid must be a bool, found {r.imu_valid!r}")
    if n > 1 and np.any(np.diff(r.imu_t_ns) < 0):
        out.append("imu_t_ns must be non-decreasing")
    return out


def _array_problem(name: str, value, shape: tuple, kinds: str, dtype=None) -> list[str]:
    """[] when value is an ndarray of this shape (None: any length) and dtype kind, else one problem."""
    want = "x".join("N" if s is None else str(s) for s in shape)
    kind = np.dtype(dtype).name if dtype is not None else {"f": "float", "b": "bool", "iu": "integer"}[kinds]
    if not isinstance(value, np.ndarray):
        return [f"{name} must be a ({want}) {kind} array, found {type(value).__name__}"]
    ok_shape = value.ndim == len(shape) and all(s is None or s == v for s, v in zip(shape, value.shape, strict=True))
    ok_dtype = value.dtype == dtype if dtype is not None else value.dtype.kind in kinds
    if ok_shape and ok_dtype:
        return []
    return [f"{name} must be a ({want}) {kind} array, found {value.shape} {value.dtype}"]


_TEXT_FIELDS = ("code_version", "dataset", "sequence", "format", "start_pose_source")
_INT_FIELDS = ("schema_version", "first", "last", "records")
_JSON_FIELDS = ("config", "calibration", "start_pose")
_OPTIONAL_FIELDS = ("start_pose", "start_pose_source")


def _parse_int(name: str, text: str, path: Path) -> int:
    try:
        return int(text)
    except ValueError:
        raise ShardFormatError(f"shard metadata {name} must be a decimal integer, found {text!r}", path) from None


def _dumps(value) -> str:
    try:
        return json.dumps(value, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"shard info is not JSON-serialisable: {exc}") from exc


def _is_matrix4(value) -> bool:
    rows = value if isinstance(value, (list, tuple)) else []
    return len(rows) == 4 and all(
        isinstance(row, (list, tuple)) and len(row) == 4 and all(_is_number(x) for x in row) for row in rows
    )


def _is_number(value) -> bool:
    return isinstance(value, Real) and not _is_bool(value)


def _is_int(value) -> bool:
    return isinstance(value, Integral) and not _is_bool(value)


def _is_bool(value) -> bool:
    return isinstance(value, (bool, np.bool_))
