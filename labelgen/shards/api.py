"""Write, read and verify shards of either format; the format follows from the file suffix."""

from __future__ import annotations

import io
import logging
import os
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import IO

import numpy as np

from labelgen.errors import ShardFormatError, ShardNotFoundError
from labelgen.shards import mcap_format, npz_format
from labelgen.shards.manifest import MANIFEST, config_digest, file_digest, read_manifest
from labelgen.shards.mcap_format import chained_poses
from labelgen.shards.record import IMAGE_CODECS, PairLabel, ShardInfo, record_problems, shard_problems

log = logging.getLogger(__name__)
FORMATS: dict[str, ModuleType] = {"mcap": mcap_format, "npz": npz_format}
SUFFIXES = tuple(f".{name}" for name in FORMATS)
# pairs per MCAP chunk, counted from a shard's first pair: a piece of a shard that starts on one can
# encode its own chunks (pre_encode)
CHUNK_PAIRS = mcap_format.CHUNK_PAIRS


def shard_files(path: Path) -> list[Path]:
    """The shard itself, or the shard files (.mcap, .npz) of a folder sorted by name; none is opened."""
    path = Path(path)
    return [path] if path.is_file() else sorted(p for p in path.iterdir() if p.suffix in SUFFIXES)


def listed_shards(folder: Path) -> list[Path]:
    """The shard files of a label folder that its manifest lists (all of them without a manifest).

    A shard the manifest does not list (written by a run interrupted before listing it, or copied in) is
    left out with a warning naming it.
    """
    manifest = read_manifest(folder)
    shards = shard_files(folder)
    if manifest is None:
        return shards
    unlisted = [p.name for p in shards if p.name not in manifest["shards"]]
    if unlisted:
        log.warning(
            "%s: ignoring %d shard(s) not listed in %s: %s", folder, len(unlisted), MANIFEST, ", ".join(unlisted)
        )
    return [p for p in shards if p.name in manifest["shards"]]


def find_shards(paths: Sequence[str | Path], sequences: Sequence[str] | None = None) -> list[Path]:
    """Shard files from files and label folders, in (dataset, sequence, first pair) order.

    sequences: keep only these sequence names (None: all). Raises ShardNotFoundError naming the path when
    a path is missing, a folder has no shards or a requested sequence has none.
    """
    found: list[Path] = []
    for path in map(Path, paths):
        if not path.is_file() and not path.is_dir():
            raise ShardNotFoundError("no such label folder or shard", path)
        shards = shard_files(path) if path.is_file() else listed_shards(path)
        if not shards:
            raise ShardNotFoundError("no label shards (.mcap or .npz) in this folder; run labelgen first", path)
        found += shards
    infos = {p: read_info(p) for p in found}
    if sequences is not None:
        missing = sorted(set(sequences) - {i.sequence for i in infos.values()})
        if missing:
            have = sorted({i.sequence for i in infos.values()})
            raise ShardNotFoundError(
                f"no shards for sequence(s) {', '.join(missing)} in {', '.join(map(str, paths))}; have {have}"
            )
        found = [p for p in found if infos[p].sequence in sequences]
    return sorted(found, key=lambda p: (infos[p].dataset, infos[p].sequence, infos[p].first))


def write_shard(
    path: Path, records: Sequence[PairLabel], info: ShardInfo, fmt: str = "mcap", image_codec: str = "raw"
) -> None:
    """Write one shard atomically: checked records -> ``<path>.<pid>.tmp`` -> fsync -> rename onto path.

    path must end in ``.<fmt>``. info must describe the records (count, first
    and last index_cur, dataset, sequence, format). Invalid input raises
    ValueError before any file is touched; a failure while writing (a full
    disk, say) removes the temporary file, leaves an existing shard at path as
    it was and raises the OSError.
    """
    path = Path(path)
    module = _writer(records, info, fmt, image_codec, path.suffix, str(path))
    write_atomically(path, lambda f: module.write(f, records, info, image_codec))


def encode_shard(
    records: Sequence[PairLabel],
    info: ShardInfo,
    fmt: str = "mcap",
    image_codec: str = "raw",
    chunks: Sequence | None = None,
) -> bytes:
    """The bytes of the shard write_shard would write, for a process that leaves the writing to another
    (a labelling worker hands them to the run's driver). Invalid input raises ValueError as there.
    chunks: pre_encode's output for these records, piece by piece in pair order (MCAP only; None:
    encoded here); the bytes are the same either way."""
    module = _writer(records, info, fmt, image_codec, f".{fmt}", f"{info.sequence} {info.first}-{info.last}")
    stream = io.BytesIO()
    if chunks is not None and fmt == "mcap":
        mcap_format.write(stream, records, info, image_codec, chunks)
    else:
        module.write(stream, records, info, image_codec)
    return stream.getvalue()


def pre_encode(
    records: Sequence[PairLabel], info: ShardInfo, fmt: str, image_codec: str, shard_first: int
) -> list | None:
    """What a worker can encode of a piece of a shard before the shard is put together: with MCAP the
    records' compressed chunks (mcap_format.encode_chunks; the piece must start on a chunk of the shard,
    whose first pair is shard_first), which encode_shard only places; None for npz, which has nothing to
    gain (its arrays are stacked over the whole shard)."""
    if fmt != "mcap":
        return None
    return mcap_format.encode_chunks(records, info, image_codec, shard_first)


def restart_shard(shard: bytes | Path, fmt: str, start_pose: list, start_pose_source: str) -> tuple[bytes, list]:
    """The bytes of a shard (its bytes, or its file) with another start_pose (ShardInfo), and its records'
    T_prev_cur: records, images and previews are copied, not encoded again; only what the start pose
    decides (metadata, MCAP /tf and trails) is new. ValueError saying what is wrong when the shard cannot be
    read or the pose is malformed."""
    module = _module(fmt, f".{fmt}")
    stream = io.BytesIO()
    with open(shard, "rb") if isinstance(shard, Path) else io.BytesIO(shard) as source:
        steps = module.restart(source, stream, start_pose, start_pose_source)
    return stream.getvalue(), steps


def label_steps(path: Path) -> list:
    """T_prev_cur (4, 4) of every record of the shard at path, in order."""
    return [r.T_prev_cur for r in iter_records(path)]


def end_pose(start_pose: list, steps: Sequence[np.ndarray]) -> list:
    """The pose (4x4 nested list, optical axes) of the frame after the last of steps (T_prev_cur (4, 4),
    at least one), chained from start_pose as the shard's /tf chains it: the start_pose of the shard
    that follows, so that a sequence cut into shards lies in one world frame."""
    return chained_poses(start_pose, steps)[-1].tolist()


def manifest_problems(path: Path, entry: dict | None) -> list[str]:
    """The shard file at path against its manifest entry (None: not listed): listed, present, of the
    listed size and, where the entry has one, of the listed sha256 (empty list: it matches)."""
    if entry is None:
        return [f"{path}: not listed in {MANIFEST} (unfinished or foreign); the trainer ignores it"]
    if not path.is_file():
        return [f"{path}: shard file is missing"]
    if path.stat().st_size != entry.get("bytes"):
        return [f"{path}: {path.stat().st_size} bytes, {MANIFEST} lists {entry.get('bytes')}"]
    if "sha256" in entry and file_digest(path) != entry["sha256"]:
        return [f"{path}: content differs from {MANIFEST} (sha256 mismatch): changed after it was written"]
    return []


# What a shard is made with: the traits all shards of one label folder share (one labelling config),
# and those that every shard trained together must share (batches stack their images, flow and IMU).
FOLDER_TRAITS = ("size", "schema", "config")
TRAINING_TRAITS = ("size", "colour", "imu")


def check_consistent(shards: Sequence[Path]) -> None:
    """ShardFormatError naming the first shard (in the order given) that does not go with the others:
    in its folder, another training size, schema version or config hash than most of the folder's
    shards; across folders, another training size, image colour or IMU samples per pair. Reads each
    shard's metadata (read_info), before any record: a mixed set fails before training starts."""
    problems = consistency_problems(shards)
    for shard in map(Path, shards):
        if shard in problems:
            raise ShardFormatError(problems[shard], shard)


def consistency_problems(shards: Sequence[Path]) -> dict[Path, str]:
    """The shards that do not go with the others (check_consistent), each with its problem in words: what
    it is and what the others are."""
    traits = {Path(p): _traits(read_info(p)) for p in shards}
    problems: dict[Path, str] = {}
    folders: dict[Path, list[Path]] = {}
    for shard in traits:
        folders.setdefault(shard.parent, []).append(shard)
    for folder, members in folders.items():
        advice = "a folder holds the shards of one labelling config: remove it, or label into a new folder"
        problems |= _odd_ones(members, traits, FOLDER_TRAITS, f"of {folder}", advice)
    advice = "shards trained together need one training size, image colour and IMU sample count"
    rest = [p for p in traits if p not in problems]
    problems |= _odd_ones(rest, traits, TRAINING_TRAITS, "of the label folders given", advice)
    return problems


def _traits(info: ShardInfo) -> dict[str, str]:
    """The shard's FOLDER_TRAITS and TRAINING_TRAITS in words."""
    size = info.calibration.get("training_size") if isinstance(info.calibration, dict) else None
    config = info.config if isinstance(info.config, dict) else {}
    return {
        "size": "x".join(map(str, size)) if isinstance(size, list) else f"size {size}",
        "schema": f"schema {info.schema_version}",
        "config": f"config {config_digest(config)}",
        "colour": "colour" if config.get("colour") else "grey",
        "imu": f"{config.get('imu_samples', '?')} IMU samples a pair",
    }


def _odd_ones(
    shards: list[Path], traits: dict[Path, dict[str, str]], keys: tuple[str, ...], where: str, advice: str
) -> dict[Path, str]:
    """The shards whose traits under keys differ from those of most shards (the first such on a tie)."""
    kinds = Counter(tuple(traits[p][k] for k in keys) for p in shards)
    if len(kinds) < 2:
        return {}
    usual, count = kinds.most_common(1)[0]
    example = next(p for p in shards if tuple(traits[p][k] for k in keys) == usual)
    out = {}
    for shard in shards:
        own = tuple(traits[shard][k] for k in keys)
        if own != usual:
            differ = [i for i in range(len(keys)) if own[i] != usual[i]]
            out[shard] = (
                f"{', '.join(own[i] for i in differ)}, but {count} other shard(s) {where} have "
                f"{', '.join(usual[i] for i in differ)} (as {example.name}); {advice}"
            )
    return out


def _writer(records: Sequence[PairLabel], info: ShardInfo, fmt: str, image_codec: str, suffix: str, name: str):
    """The format module that writes these records; ValueError naming the shard when they do not fit info."""
    module = _module(fmt, suffix)
    _check(records, info, fmt, image_codec, name)
    return module


def _check(records: Sequence[PairLabel], info: ShardInfo, fmt: str, image_codec: str, name: str) -> None:
    """ValueError naming the shard when the records do not form one with info in this format."""
    if image_codec not in IMAGE_CODECS:
        raise ValueError(f"image_codec must be one of {', '.join(IMAGE_CODECS)}, found {image_codec!r}")
    problems = shard_problems(records, info, fmt)
    if problems:
        more = f"; and {len(problems) - 5} more" if len(problems) > 5 else ""
        raise ValueError(f"cannot write shard {name}: {'; '.join(problems[:5])}{more}")


def write_atomically(path: Path, write: Callable[[IO], object], binary: bool = True, tmp: Path | None = None) -> None:
    """write(f) into ``tmp`` (default ``<path>.<pid>.tmp``), fsync, rename onto path, fsync the folder.

    Any failure (a full disk, say) removes the temporary file, leaves path as it was and raises. The
    default temporary name is one per process, so two writers of the same path never share it; a
    writer that is alone (a training run's checkpoint) may give a fixed one that its next write replaces.
    """
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp") if tmp is None else tmp
    try:
        with open(tmp, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def read_info(path: Path) -> ShardInfo:
    """The shard's metadata; ShardFormatError when missing, corrupt or of another schema version."""
    path = Path(path)
    info = _module_of(path).read_info(path)
    if info.format != _format_of(path):
        raise ShardFormatError(f"file suffix says {_format_of(path)}, metadata says {info.format}", path)
    return info


def iter_records(path: Path) -> Iterator[PairLabel]:
    """The shard's records in order. MCAP streams chunk by chunk; npz loads the file at once.

    Raises ShardFormatError (naming the file) for a missing, truncated or
    corrupt file, another schema version, a missing field or a malformed record.
    """
    path = Path(path)
    info = read_info(path)  # fail now, not at the first next(), on a missing or foreign file
    return _checked(path, info, _module_of(path).iter_records(path))


def _checked(path: Path, info: ShardInfo, records: Iterator[PairLabel]) -> Iterator[PairLabel]:
    for i, r in enumerate(records):
        problems = record_problems(r)
        if (r.dataset, r.sequence) != (info.dataset, info.sequence):
            problems.append(f"is from {r.dataset}/{r.sequence}, the shard is {info.dataset}/{info.sequence}")
        if problems:
            raise ShardFormatError(f"record {i}: {'; '.join(problems)}", path)
        yield r


def verify_shard(path: Path, expected_records: int | None = None) -> list[str]:
    """Problems found reading the whole shard (empty list: fine).

    Checks every CRC (MCAP data section, chunks and summary; npz zip
    entries), the schema version, that every record decodes and is well
    formed, and the record count against the metadata and expected_records.
    """
    path = Path(path)
    if not path.is_file():
        return [f"{path}: shard file is missing"]
    try:
        module = _module_of(path)
    except ShardFormatError as exc:
        return [str(exc)]
    problems = module.integrity_problems(path)
    try:
        info = read_info(path)
        for _ in iter_records(path):
            pass
    except ShardFormatError as exc:
        return problems + [str(exc)]
    if expected_records is not None and info.records != expected_records:
        problems.append(f"{path}: expected {expected_records} records, the shard has {info.records}")
    return problems


def _format_of(path: Path) -> str:
    fmt = path.suffix.lstrip(".")
    if fmt not in FORMATS:
        raise ShardFormatError(f"unknown shard suffix {path.suffix!r}; expected one of .{', .'.join(FORMATS)}", path)
    return fmt


def _module_of(path: Path) -> ModuleType:
    return FORMATS[_format_of(path)]


def _module(fmt: str, suffix: str) -> ModuleType:
    if fmt not in FORMATS:
        raise ValueError(f"shard format must be one of {', '.join(FORMATS)}, found {fmt!r}")
    if suffix != f".{fmt}":
        raise ValueError(f"a {fmt} shard must be named *.{fmt}, found suffix {suffix!r}")
    return FORMATS[fmt]


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (POSIX; folders cannot be opened on Windows)."""
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
