"""npz shards: the same records as the MCAP format, as stacked arrays in one zip, no pickles.

R records of one size (h, w); arrays, by name:

- ``info``: 0-d str, the ShardInfo as one JSON object.
- ``index_prev, index_cur, t_prev_ns, t_cur_ns, inliers`` (R,) int64; ``fitness,
  inlier_rmse`` (R,) float64; ``valid_pair`` (R,) bool; ``T_prev_cur`` (R, 4, 4);
  ``se3`` (R, 6); ``reject_reason`` (R,) str with ``reject_reason_present`` (R,) bool.
- ``flow`` (R, h, w, 2) float16; ``valid, dynamic`` (R, h, w) bool.
- ``image_bytes`` uint8, the encoded images prev_0, cur_0, prev_1, ... back to back;
  ``image_offsets`` (2R + 1,) int64 into it; ``image_codec`` 0-d str; ``image_channels`` (R,).
- ``imu_present, imu_valid`` (R,) bool; ``imu_offsets`` (R + 1,) int64 into the
  concatenated ``imu_t_ns`` (M,) int64, ``imu_gyro, imu_accel`` (M, 3) float64.
- ``T_cam_imu, gt_T_prev_cur`` (R, 4, 4), zeros where the ``*_present`` (R,) bool flag is False.

dataset and sequence of every record are the shard's (ShardInfo). Entries carry a
fixed zip date, so equal input gives equal bytes.
"""

from __future__ import annotations

import io
import tokenize
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import IO

import numpy as np

from labelgen.errors import ShardFormatError
from labelgen.shards import codec
from labelgen.shards.record import PairLabel, ShardInfo

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_SCALARS = {"index_prev": np.int64, "index_cur": np.int64, "t_prev_ns": np.int64, "t_cur_ns": np.int64,
            "inliers": np.int64, "fitness": np.float64, "inlier_rmse": np.float64, "valid_pair": bool}  # fmt: skip
_STACKED = {"T_prev_cur": np.float64, "se3": np.float64, "flow": np.float16, "valid": bool, "dynamic": bool}
_OPTIONAL_MATRICES = ("T_cam_imu", "gt_T_prev_cur")
# What numpy, zipfile and zlib raise on a corrupt file (a garbled .npy header fails in tokenize or eval).
# RuntimeError (NotImplementedError among them): zipfile's answer to an entry flagged encrypted or using
# a feature it lacks.
_ERRORS = (OSError, ValueError, EOFError, KeyError, SyntaxError, tokenize.TokenError, zipfile.BadZipFile, zlib.error,
           RuntimeError)  # fmt: skip
_PER_RECORD = (*_SCALARS, *_STACKED, "reject_reason", "reject_reason_present", "image_channels", "imu_present",
               "imu_valid", *_OPTIONAL_MATRICES, *(f"{n}_present" for n in _OPTIONAL_MATRICES))  # fmt: skip
_POOLED = ("image_bytes", "image_offsets", "image_codec", "imu_offsets", "imu_t_ns", "imu_gyro", "imu_accel")


def write(stream: IO[bytes], records: Sequence[PairLabel], info: ShardInfo, image_codec: str) -> None:
    """Write checked records as one npz to an open binary stream (not closed here)."""
    arrays = {"info": np.array(info.to_json())}
    arrays |= {k: np.array([getattr(r, k) for r in records], dtype=t) for k, t in _SCALARS.items()}
    arrays |= {k: np.stack([getattr(r, k) for r in records]).astype(t) for k, t in _STACKED.items()}
    arrays["reject_reason"] = np.array([r.reject_reason or "" for r in records], dtype=str)
    arrays["reject_reason_present"] = np.array([r.reject_reason is not None for r in records])
    arrays |= _images(records, image_codec) | _imu(records)
    for name in _OPTIONAL_MATRICES:
        present = [getattr(r, name) is not None for r in records]
        arrays[f"{name}_present"] = np.array(present)
        arrays[name] = np.stack(
            [getattr(r, name) if p else np.zeros((4, 4)) for r, p in zip(records, present, strict=True)]
        )
    _write_entries(stream, {f"{name}.npy": _npy(array) for name, array in arrays.items()})


def restart(source: IO[bytes], stream: IO[bytes], start_pose: list, start_pose_source: str) -> list[np.ndarray]:
    """Write the npz shard read from source again with another start_pose in its info; every other
    array is copied as it is, so the bytes are those :func:`write` gives the shard's records with it.
    Returns the records' T_prev_cur."""
    try:
        with zipfile.ZipFile(source) as zf:
            entries = {e.filename: zf.read(e) for e in zf.infolist()}
        text = str(np.lib.format.read_array(io.BytesIO(entries["info.npy"]), allow_pickle=False))
        steps = np.lib.format.read_array(io.BytesIO(entries["T_prev_cur.npy"]), allow_pickle=False)
    except _ERRORS as exc:
        raise ValueError(f"cannot read the shard to restart it ({type(exc).__name__}: {exc})") from exc
    info = ShardInfo.from_json(text, Path(getattr(source, "name", "<shard bytes>")))
    info = replace(info, start_pose=start_pose, start_pose_source=start_pose_source)
    if info.problems():
        raise ValueError(f"cannot restart the shard: {'; '.join(info.problems())}")
    _write_entries(stream, entries | {"info.npy": _npy(np.array(info.to_json()))})
    return list(steps.astype(np.float64))


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _write_entries(stream: IO[bytes], entries: dict[str, bytes]) -> None:
    """The zip of name -> bytes, in order, with fixed dates and modes."""
    with zipfile.ZipFile(stream, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            entry = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            entry.compress_type, entry.external_attr = zipfile.ZIP_DEFLATED, 0o644 << 16
            zf.writestr(entry, data)


def _images(records: Sequence[PairLabel], image_codec: str) -> dict[str, np.ndarray]:
    encoded = [codec.encode_image(image, image_codec) for r in records for image in (r.image_prev, r.image_cur)]
    offsets = np.cumsum([0] + [len(e) for e in encoded], dtype=np.int64)
    return {
        "image_bytes": np.frombuffer(b"".join(encoded), dtype=np.uint8),
        "image_offsets": offsets,
        "image_codec": np.array(image_codec),
        "image_channels": np.array([1 if r.image_cur.ndim == 2 else 3 for r in records], dtype=np.int64),
    }


def _imu(records: Sequence[PairLabel]) -> dict[str, np.ndarray]:
    with_imu = [r for r in records if r.has_imu]
    counts = [len(r.imu_t_ns) if r.has_imu else 0 for r in records]
    return {
        "imu_present": np.array([r.has_imu for r in records]),
        "imu_valid": np.array([bool(r.imu_valid) for r in records]),
        "imu_offsets": np.cumsum([0] + counts, dtype=np.int64),
        "imu_t_ns": np.concatenate([np.zeros(0, np.int64)] + [r.imu_t_ns for r in with_imu]).astype(np.int64),
        "imu_gyro": np.concatenate([np.zeros((0, 3))] + [r.imu_gyro for r in with_imu]).astype(np.float64),
        "imu_accel": np.concatenate([np.zeros((0, 3))] + [r.imu_accel for r in with_imu]).astype(np.float64),
    }


def read_info(path: Path) -> ShardInfo:
    with _load(path) as z:
        return _info(z, path)


def iter_records(path: Path) -> Iterator[PairLabel]:
    """Load the shard (all arrays at once: npz has no streaming) and yield its records in order."""
    with _load(path) as z:
        info = _info(z, path)
        a = {name: _array(z, name, path) for name in (*_PER_RECORD, *_POOLED)}
    n = info.records
    expected = {name: n for name in _PER_RECORD} | {"image_offsets": 2 * n + 1, "imu_offsets": n + 1}
    for name, length in expected.items():
        found = a[name].shape[0] if a[name].ndim else "a scalar"
        if found != length:
            raise ShardFormatError(f"metadata promises {n} records: {name} needs length {length}, has {found}", path)
    for i in range(n):
        try:
            yield _record(a, i, info)
        except (ValueError, IndexError) as exc:
            raise ShardFormatError(f"record {i}: {exc}", path) from exc


def _record(a: dict[str, np.ndarray], i: int, info: ShardInfo) -> PairLabel:
    h, w = a["flow"].shape[1:3]
    shape = (h, w) if a["image_channels"][i] == 1 else (h, w, 3)
    lo, hi = a["imu_offsets"][i : i + 2]
    imu = bool(a["imu_present"][i])
    optional = {name: a[name][i].copy() if a[f"{name}_present"][i] else None for name in _OPTIONAL_MATRICES}
    return PairLabel(
        dataset=info.dataset,
        sequence=info.sequence,
        **{k: a[k][i].item() for k in _SCALARS},
        **{k: a[k][i].copy() for k in _STACKED},
        reject_reason=str(a["reject_reason"][i]) if a["reject_reason_present"][i] else None,
        image_prev=_image(a, 2 * i, shape),
        image_cur=_image(a, 2 * i + 1, shape),
        imu_t_ns=a["imu_t_ns"][lo:hi].copy() if imu else None,
        imu_gyro=a["imu_gyro"][lo:hi].copy() if imu else None,
        imu_accel=a["imu_accel"][lo:hi].copy() if imu else None,
        imu_valid=bool(a["imu_valid"][i]) if imu else None,
        **optional,
    )


def _image(a: dict[str, np.ndarray], k: int, shape: tuple[int, ...]) -> np.ndarray:
    lo, hi = a["image_offsets"][k : k + 2]
    return codec.decode_image(a["image_bytes"][lo:hi].tobytes(), shape, str(a["image_codec"]))


def _load(path: Path):
    if not path.is_file():
        raise ShardFormatError("shard file is missing", path)
    try:
        return np.load(path, allow_pickle=False)
    except _ERRORS as exc:
        raise ShardFormatError(f"truncated or corrupt npz ({type(exc).__name__}: {exc})", path) from exc


def _info(z, path: Path) -> ShardInfo:
    raw = _array(z, "info", path)
    if raw.shape != () or raw.dtype.kind != "U":
        raise ShardFormatError(f"info must be a 0-d string array, found {raw.shape} {raw.dtype}", path)
    return ShardInfo.from_json(str(raw), path)


def _array(z, name: str, path: Path) -> np.ndarray:
    if name not in z.files:
        raise ShardFormatError(f"npz shard lacks the array {name!r}", path)
    try:
        return z[name]
    except _ERRORS as exc:
        raise ShardFormatError(f"array {name!r} is corrupt ({type(exc).__name__}: {exc})", path) from exc


def integrity_problems(path: Path) -> list[str]:
    """Read every zip entry to its end, which checks its CRC-32."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except _ERRORS as exc:
        return [f"{path}: truncated or corrupt npz ({type(exc).__name__}: {exc})"]
    return [] if bad is None else [f"{path}: CRC mismatch in npz entry {bad}"]
