"""Property-based fuzzing of the parsers a user's files reach, with Hypothesis.

Each test writes a small valid dataset (KITTI odometry with raw IMU, EuRoC, a .mat IMU, MCAP and npz
shards with their manifest, a training config), puts a random or mutated version of one of its files in
place and opens it as the programs do. The property: a valid result (checked where it is cheap), or the
project's one-line error (labelgen.errors.LabelgenError, trainer.errors.TrainerError), never another
exception and never a hang (HANG_S seconds an example, by SIGALRM). Seeds are the valid files written
here, the repository's schema-1 shards and, with DEEPVIO_REALDATA set, real files read from there.

Profiles (HYPOTHESIS_PROFILE): ``fast`` (the default, a few examples a parser, the suite's), ``long``
(``make fuzz``: 100000 examples a parser, or ``FUZZ_EXAMPLES``).
"""

from __future__ import annotations

import atexit
import calendar
import contextlib
import json
import math
import os
import shutil
import signal
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from helpers import write_stamps
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labelgen.core import se3
from labelgen.errors import LabelgenError
from labelgen.readers.euroc import EurocReader
from labelgen.readers.kitti import KittiReader
from labelgen.readers.kitti_mat import VsvioImu
from labelgen.shards import SCHEMA_VERSION, PairLabel, ShardInfo, find_shards, iter_records, read_info, verify_shard
from labelgen.shards.api import manifest_problems, write_shard
from labelgen.shards.manifest import MANIFEST, file_digest, read_manifest
from trainer.config import load_train_config
from trainer.data import check_supervision
from trainer.errors import TrainerError

_CHECKS = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
settings.register_profile(
    "fast", max_examples=40, deadline=None, database=None, derandomize=True, suppress_health_check=_CHECKS
)
LONG_EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "100000"))  # a shorter long run: FUZZ_EXAMPLES=5000
settings.register_profile("long", max_examples=LONG_EXAMPLES, deadline=None, suppress_health_check=_CHECKS)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))

HANG_S = 20.0  # wall-clock seconds one example may take (the parsers need milliseconds)
PROJECT_ERRORS = (LabelgenError, TrainerError)
REPO = Path(__file__).resolve().parents[1]


class Hang(BaseException):
    """An example ran past HANG_S (a BaseException: no parser's `except Exception` swallows it)."""


@contextlib.contextmanager
def time_limit(seconds: float = HANG_S):
    def alarm(signum, frame):
        raise Hang(f"no result after {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def outcome(run):
    """run()'s result, or the project's error it raised (checked to be one line); anything else fails."""
    with time_limit():
        try:
            return run()
        except PROJECT_ERRORS as exc:
            assert "\n" not in str(exc).strip(), repr(exc)
            return exc


# --- inputs ---------------------------------------------------------------------------------------

# tokens a user's file (or a broken disk) may hold where a number, a key or a separator belongs
TOKENS = [
    b"nan", b"NaN", b"-nan", b"inf", b"-inf", b"Infinity", b"1e309", b"-1e309", b"1e-320", b"-0", b"0", b"-1", b"1",
    b"2", b"99999999999999999999999", b"9223372036854775808", b"-9223372036854775809", b"0x1f", b"1_000", b"1,5",
    b"", b" ", b"\n", b"\r\n", b"\t", b":", b",", b";", b"#", b"%", b"\x00", b"\xff\xfe", "\u0661\u0662".encode(),
    "\u00e9".encode(), b"e", b".", b"-", b"+", b"[", b"]", b"{", b"}", b"'", b'"', b"&a", b"*a", b"!!binary",
    b"!!python/object/apply:os.system", b"null", b"true", b"[]", b"{}", b"1e5", b"12:30:00", b"2011-09-26",
    b"2011-02-30 00:00:00.0", b"9999-12-31 23:59:59.999999999", b"[1, 2]", b"- a", b"? x",
]  # fmt: skip
_SPLIT = b" \t\n,:;[]{}"


def _tokens(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each run of bytes between separators."""
    spans, start = [], None
    for i, b in enumerate(data + b" "):
        if b in _SPLIT:
            if start is not None:
                spans.append((start, i))
                start = None
        elif start is None:
            start = i
    return spans


def mutate(data: bytes, ops: list[tuple]) -> bytes:
    """data with each operation applied in turn; positions wrap around the current length."""
    for op, a, b in ops:
        n = len(data)
        if op == "token":
            spans = _tokens(data)
            if spans:
                lo, hi = spans[a % len(spans)]
                data = data[:lo] + TOKENS[b % len(TOKENS)] + data[hi:]
        elif op == "flip" and n:
            data = data[: a % n] + bytes([data[a % n] ^ (1 << (b % 8))]) + data[a % n + 1 :]
        elif op == "byte" and n:
            data = data[: a % n] + bytes([b % 256]) + data[a % n + 1 :]
        elif op == "insert":
            data = data[: a % (n + 1)] + TOKENS[b % len(TOKENS)] + data[a % (n + 1) :]
        elif op == "delete" and n:
            data = data[: a % n] + data[a % n + 1 + b % 64 :]
        elif op == "truncate":
            data = data[: a % (n + 1)]
        elif op in ("line_dup", "line_del", "line_swap"):
            lines = data.split(b"\n")
            i, j = a % len(lines), b % len(lines)
            if op == "line_dup":
                lines.insert(i, lines[i])
            elif op == "line_del":
                del lines[i]
            else:
                lines[i], lines[j] = lines[j], lines[i]
            data = b"\n".join(lines)
    return data


OPS = st.tuples(
    st.sampled_from(["token", "token", "token", "flip", "byte", "insert", "delete", "truncate", "line_dup",
                     "line_del", "line_swap"]),
    st.integers(0, 2**24),
    st.integers(0, 2**16),
)  # fmt: skip


def inputs(seeds: list[bytes]) -> st.SearchStrategy[bytes]:
    """A seed mutated by a few operations (mostly), or random bytes, or random text."""
    mutated = st.builds(mutate, st.sampled_from(seeds), st.lists(OPS, min_size=1, max_size=6))
    return st.one_of(
        mutated,
        mutated,
        mutated,
        st.binary(max_size=300),
        st.text(max_size=300).map(lambda s: s.encode("utf-8", "surrogatepass")),
        st.sampled_from(seeds),
    )


@contextlib.contextmanager
def replaced(path: Path, data: bytes):
    """path holds data for the block, then its valid bytes again."""
    original = path.read_bytes()
    path.write_bytes(data)
    try:
        yield path
    finally:
        path.write_bytes(original)


def realdata_files(*relative: str) -> list[bytes]:
    """The bytes of these files under DEEPVIO_REALDATA (none without it)."""
    root = os.environ.get("DEEPVIO_REALDATA")
    if not root:
        return []
    return [(Path(root) / r).read_bytes() for r in relative if (Path(root) / r).is_file()]


def head(data: list[bytes], lines: int) -> list[bytes]:
    return [b"\n".join(d.splitlines()[:lines]) + b"\n" for d in data]


_TMP = Path(tempfile.mkdtemp(prefix="deepvio-fuzz-"))
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


# --- KITTI odometry and raw -----------------------------------------------------------------------

N, W, H = 3, 24, 16
CALIB = (
    "P0: 700 0 12 0 0 700 8 0 0 0 1 0\nP1: 700 0 12 -378 0 700 8 0 0 0 1 0\n"
    "P2: 700 0 12 45 0 700 8 -0.1 0 0 1 0.003\nP3: 700 0 12 -337 0 700 8 2.3 0 0 1 0.005\n"
    "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"
)
TIMES = "0.000000e+00\n1.036000e-01\n2.073000e-01\n"
DATE, DRIVE = "2000_01_01", "2000_01_01_drive_0001"
BASE_NS = calendar.timegm((2000, 1, 1, 0, 0, 0)) * 10**9
SYNC_NS = BASE_NS + 1_000_000_123 + np.arange(N) * 100_000_000
OXTS_NS = BASE_NS + 950_000_000 + np.arange(31) * 10_000_000


def _numbers(a) -> str:
    return " ".join(f"{v:.17g}" for v in np.ravel(a))


def _poses() -> str:
    rng = np.random.default_rng(3)
    return "".join(_numbers(se3.exp(rng.normal(size=6) * 0.2)[:3]) + "\n" for _ in range(N))


def write_kitti(root: Path) -> None:
    """A 3-frame odometry sequence 00 of 24x16 grey pairs, poses, and a raw drive mapped to it."""
    folder = root / "odom" / "sequences" / "00"
    for k in (0, 1):
        (folder / f"image_{k}").mkdir(parents=True)
        for i in range(N):
            cv2.imwrite(str(folder / f"image_{k}" / f"{i:06d}.png"), np.full((H, W), 40 * k + i, np.uint8))
    (folder / "calib.txt").write_text(CALIB)
    (folder / "times.txt").write_text(TIMES)
    (root / "odom" / "poses").mkdir()
    (root / "odom" / "poses" / "00.txt").write_text(_poses())
    raw = root / "raw"
    date = raw / DATE
    date.mkdir(parents=True)
    (raw / "odometry_mapping.txt").write_text(f"00 {DRIVE} 0 2\n")
    (date / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 01-Jan-2000 00:00:00\nR: {_numbers(np.eye(3))}\nT: -0.8 0.3 -0.8\n"
    )
    (date / "calib_velo_to_cam.txt").write_text("R: 0 -1 0 0 0 -1 1 0 0\nT: 0.0 -0.08 -0.27\n")
    P0 = "700 0 600 0 0 700 180 0 0 0 1 0"
    (date / "calib_cam_to_cam.txt").write_text(f"calib_time: x\nR_rect_00: {_numbers(np.eye(3))}\nP_rect_00: {P0}\n")
    write_stamps(date / f"{DRIVE}_sync" / "image_02" / "timestamps.txt", SYNC_NS)
    oxts = date / f"{DRIVE}_extract" / "oxts"
    write_stamps(oxts / "timestamps.txt", OXTS_NS)
    (oxts / "data").mkdir()
    for k in range(len(OXTS_NS)):
        fields = np.zeros(30)
        fields[11:14] = 0.5 + 0.01 * k, 0.2, 9.81
        fields[17:20] = 0.01, -0.02, 0.003 * k
        (oxts / "data" / f"{k:010d}.txt").write_text(_numbers(fields) + "\n")


KITTI = _TMP / "kitti"
write_kitti(KITTI)
SEQ = KITTI / "odom" / "sequences" / "00"
RAW_DATE = KITTI / "raw" / DATE
OXTS = RAW_DATE / f"{DRIVE}_extract" / "oxts"


def open_kitti(raw: bool) -> KittiReader:
    """The sequence as labelgen kitti opens it, every frame read; its values checked."""
    reader = KittiReader(KITTI / "odom", "00", raw_root=KITTI / "raw" if raw else None)
    t = reader.times_ns
    assert t.dtype == np.int64 and len(t) == len(reader) and np.all(np.diff(t) > 0), t
    assert np.isfinite(reader.K).all() and reader.K[0, 0] > 0 and reader.K[1, 1] > 0, reader.K
    assert 0 < reader.baseline < 10
    for i in range(len(reader)):
        frame = reader[i]
        if frame.T_world_cam is not None:
            assert np.isfinite(frame.T_world_cam).all()
        if frame.imu is not None:
            assert np.isfinite(frame.imu.gyro).all() and np.isfinite(frame.imu.accel).all()
            assert np.all(np.diff(frame.imu.t_ns) >= 0)
    return reader


REAL_ODOM = "kitti-odom-00-excerpt"
_REAL_CALIBS = realdata_files(*(f"kitti-odom-{s}-excerpt/sequences/{s}/calib.txt" for s in ("00", "01", "06")))
KITTI_TARGETS = {
    "calib.txt": (SEQ / "calib.txt", [CALIB.encode(), *_REAL_CALIBS]),
    "times.txt": (SEQ / "times.txt", [TIMES.encode(), *head(realdata_files(f"{REAL_ODOM}/sequences/00/times.txt"), N)]),
    "poses": (
        KITTI / "odom" / "poses" / "00.txt",
        [_poses().encode(), *head(realdata_files(f"{REAL_ODOM}/poses/00.txt"), N)],
    ),
}
_RAW, _SYNC = "kitti-raw-2011_09_26/2011_09_26", "kitti-raw-2011_09_26/2011_09_26/2011_09_26_drive_0001_sync"
RAW_TARGETS = {
    "oxts record": (OXTS / "data" / "0000000010.txt", realdata_files(f"{_SYNC}/oxts/data/0000000000.txt")),
    "oxts timestamps": (OXTS / "timestamps.txt", []),
    "sync timestamps": (
        RAW_DATE / f"{DRIVE}_sync" / "image_02" / "timestamps.txt",
        head(realdata_files(f"{_SYNC}/image_02/timestamps.txt"), N),
    ),
    **{name: (RAW_DATE / f"{name}.txt", realdata_files(f"{_RAW}/{name}.txt"))
       for name in ("calib_imu_to_velo", "calib_velo_to_cam", "calib_cam_to_cam")},
    "odometry_mapping": (KITTI / "raw" / "odometry_mapping.txt", []),
}  # fmt: skip


@pytest.mark.parametrize("target", sorted(KITTI_TARGETS))
def test_kitti_odometry_files(target):
    path, seeds = KITTI_TARGETS[target]

    @given(inputs(seeds))
    def check(data):
        with replaced(path, data):
            outcome(lambda: open_kitti(raw=False))

    check()


@pytest.mark.parametrize("target", sorted(RAW_TARGETS))
def test_kitti_raw_oxts_timestamps_and_calibration(target):
    path, seeds = RAW_TARGETS[target]

    @given(inputs([path.read_bytes(), *seeds]))
    def check(data):
        with replaced(path, data):
            outcome(lambda: open_kitti(raw=True))

    check()


# --- EuRoC ----------------------------------------------------------------------------------------


def _sensor_yaml(kind: str, T_BS: np.ndarray, extra: str) -> str:
    rows = ", ".join(f"{v:.12g}" for v in T_BS.ravel())
    return f"%YAML:1.0\nsensor_type: {kind}\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{rows}]\n{extra}"


CAMERA = (
    "rate_hz: 20\nresolution: [24, 16]\ncamera_model: pinhole\nintrinsics: [14.6, 14.5, 11.7, 7.9]\n"
    "distortion_model: radial-tangential\ndistortion_coefficients: [-0.28, 0.07, 0.0002, 1.8e-05]\n"
)
EUROC_T0 = 1403715274312143104


def write_euroc(mav0: Path) -> None:
    """3 frames of 24x16 at 20 Hz, 200 Hz IMU, ASL ground truth."""
    right = np.eye(4)
    right[0, 3] = 0.11
    for cam, T in (("cam0", np.eye(4)), ("cam1", right)):
        (mav0 / cam / "data").mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(_sensor_yaml("camera", T, CAMERA))
        lines = ["#timestamp [ns],filename"]
        for i in range(N):
            t = EUROC_T0 + i * 50_000_000
            cv2.imwrite(str(mav0 / cam / "data" / f"{t}.png"), np.full((H, W), 60 + i, np.uint8))
            lines.append(f"{t},{t}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
    (mav0 / "imu0").mkdir()
    (mav0 / "imu0" / "sensor.yaml").write_text(_sensor_yaml("imu", np.eye(4), "rate_hz: 200\n"))
    t_imu = EUROC_T0 - 10_000_000 + np.arange(25) * 5_000_000
    rows = [f"{t},{0.001 * k},0.017,0.077,9.08,0.13,-3.69" for k, t in enumerate(t_imu)]
    (mav0 / "imu0" / "data.csv").write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + "\n".join(rows) + "\n")
    gt = mav0 / "state_groundtruth_estimate0"
    gt.mkdir()
    rows = [f"{t},{0.01 * k},0.0,1.0,1.0,0.0,0.0,0.0,0,0,0,0,0,0,0,0,0" for k, t in enumerate(t_imu[::4])]
    (gt / "data.csv").write_text(
        "#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v,v,v,bw,bw,bw,ba,ba,ba\n" + "\n".join(rows) + "\n"
    )


EUROC = _TMP / "euroc"
write_euroc(EUROC / "mav0")
_REAL_EUROC = "euroc-V1_01-micro/mav0"
EUROC_TARGETS = {
    name: (EUROC / "mav0" / name, seeds)
    for name, seeds in {
        "cam0/sensor.yaml": realdata_files(f"{_REAL_EUROC}/cam0/sensor.yaml"),
        "cam1/sensor.yaml": realdata_files(f"{_REAL_EUROC}/cam1/sensor.yaml"),
        "imu0/sensor.yaml": realdata_files(f"{_REAL_EUROC}/imu0/sensor.yaml"),
        "cam0/data.csv": head(realdata_files(f"{_REAL_EUROC}/cam0/data.csv"), N + 1),
        "imu0/data.csv": head(realdata_files(f"{_REAL_EUROC}/imu0/data.csv"), 25),
        "state_groundtruth_estimate0/data.csv": [],
    }.items()
}


def open_euroc() -> EurocReader:
    reader = EurocReader(EUROC, ".")
    assert np.all(np.diff(reader.times_ns) > 0) and np.isfinite(reader.K).all() and reader.baseline > 0
    for i in range(len(reader)):
        frame = reader[i]
        if frame.imu is not None:
            assert np.isfinite(frame.imu.gyro).all() and np.isfinite(frame.imu.accel).all()
        if frame.T_world_cam is not None:
            assert np.isfinite(frame.T_world_cam).all()
    return reader


@pytest.mark.parametrize("target", sorted(EUROC_TARGETS))
def test_euroc_csv_and_sensor_yaml(target):
    path, seeds = EUROC_TARGETS[target]

    @given(inputs([path.read_bytes(), *seeds]))
    def check(data):
        with replaced(path, data):
            outcome(open_euroc)

    check()


# --- the .mat IMU ---------------------------------------------------------------------------------

MAT = _TMP / "imu" / "00.mat"
MAT.parent.mkdir()
scipy.io.savemat(MAT, {"imu_data_interp": np.random.default_rng(0).normal(size=(10 * (N - 1) + 1, 6))})
MAT_FRAMES = np.arange(N, dtype=np.int64) * 103_600_000


def _mat_seeds() -> list[tuple[bytes, np.ndarray]]:
    """(bytes, frame times) of the .mat written here and of the real ones (frames from their rows)."""
    out = [(MAT.read_bytes(), MAT_FRAMES)]
    root = os.environ.get("DEEPVIO_REALDATA")
    for path in sorted((Path(root) / "kitti-odom-imu-100hz-vsvio").glob("*.mat")) if root else []:
        rows = scipy.io.loadmat(path)["imu_data_interp"].shape[0]
        out.append((path.read_bytes(), np.arange((rows - 1) // 10 + 1, dtype=np.int64) * 103_600_000))
        break  # one real file: each is about a megabyte
    return out


MAT_SEEDS = _mat_seeds()


@given(st.integers(0, len(MAT_SEEDS) - 1), st.lists(OPS, max_size=6), st.booleans())
def test_mat_imu(seed, ops, random_bytes):
    data, frames = MAT_SEEDS[seed]
    data = mutate(data, ops) if not random_bytes else mutate(data[:128], ops)
    with replaced(MAT, data):
        imu = outcome(lambda: VsvioImu(MAT, frames))
    if not isinstance(imu, Exception):
        assert np.isfinite(imu.gyro).all() and np.isfinite(imu.accel).all() and np.all(np.diff(imu.t_ns) > 0)


# --- shards and the manifest ----------------------------------------------------------------------


def _records() -> list[PairLabel]:
    rng = np.random.default_rng(1)
    out = []
    for k in (1, 2):
        T = se3.exp(rng.normal(size=6) * 0.1)
        out.append(
            PairLabel(
                dataset="kitti", sequence="00", index_prev=k - 1, index_cur=k, t_prev_ns=(k - 1) * 10**8,
                t_cur_ns=k * 10**8, T_prev_cur=T, se3=se3.log(T), valid_pair=k == 1,
                reject_reason=None if k == 1 else "too few inliers", fitness=0.8, inlier_rmse=0.05, inliers=900,
                flow=rng.normal(size=(4, 6, 2)).astype(np.float16), valid=rng.random((4, 6)) > 0.3,
                dynamic=np.zeros((4, 6), bool), image_prev=rng.integers(0, 256, (4, 6), np.uint8),
                image_cur=rng.integers(0, 256, (4, 6), np.uint8),
                imu_t_ns=np.linspace((k - 1) * 1e8, k * 1e8, 3).astype(np.int64), imu_gyro=rng.normal(size=(3, 3)),
                imu_accel=rng.normal(size=(3, 3)), imu_valid=True,
                T_cam_imu=np.eye(4), gt_T_prev_cur=T,
            )
        )  # fmt: skip
    return out


def _info(fmt: str) -> ShardInfo:
    return ShardInfo(
        schema_version=SCHEMA_VERSION, code_version="0.1.0", config={"shard_size": 2}, dataset="kitti",
        calibration={"K": [[5.0, 0, 3], [0, 5, 2], [0, 0, 1]], "baseline": 0.54, "source_size": [24, 16],
                     "training_size": [6, 4]},
        sequence="00", first=1, last=2, records=2, format=fmt, start_pose=np.eye(4).tolist(),
        start_pose_source="labels",
    )  # fmt: skip


SHARDS = _TMP / "labels"
SHARDS.mkdir()
for _fmt in ("mcap", "npz"):
    write_shard(SHARDS / f"00_000001-000002.{_fmt}", _records(), _info(_fmt), fmt=_fmt)
SHARD_SEEDS = {
    fmt: [
        (SHARDS / f"00_000001-000002.{fmt}").read_bytes(),
        (REPO / "tests/labelgen/shards/data" / f"schema1_shard.{fmt}").read_bytes(),
    ]
    for fmt in ("mcap", "npz")
}


def read_shard(path: Path) -> list[PairLabel]:
    """What labelgen inspect / verify and the trainer do with a shard: its info, its records, verify."""
    problems = verify_shard(path)
    assert all(isinstance(p, str) and "\n" not in p for p in problems), problems
    info = read_info(path)
    records = list(iter_records(path))
    assert len(records) == info.records
    return records


@pytest.mark.parametrize("fmt", ["mcap", "npz"])
def test_shard_decoder(fmt):
    path = _TMP / f"fuzzed.{fmt}"

    @given(st.sampled_from(SHARD_SEEDS[fmt]), st.lists(OPS, min_size=1, max_size=6))
    def check(seed, ops):
        path.write_bytes(mutate(seed, [("flip" if op == "token" else op, a, b) for op, a, b in ops]))
        outcome(lambda: read_shard(path))

    check()


def _manifest() -> dict:
    shards = {}
    for p in sorted(SHARDS.glob("*.*")):
        stats = {"pairs": 2, "rejected": {"too few inliers": 1}, "coverage_sum": 0.7, "se3": [[0.0] * 6],
                 "fitness_sum": 1.6}  # fmt: skip
        shards[p.name] = {"config_hash": "ab12", "code_version": "0.1.0", "records": 2, "sequence": "00",
                          "bytes": p.stat().st_size, "sha256": file_digest(p), "first": 1, "last": 2,
                          "stats": stats}  # fmt: skip
    return {"shards": shards}


MANIFEST_SEED = json.dumps(_manifest(), indent=1, sort_keys=True).encode()
(SHARDS / MANIFEST).write_bytes(MANIFEST_SEED)
_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)
_entry_keys = st.sampled_from(["bytes", "sha256", "records", "stats", "config_hash", "first", "sequence"])
_stats_keys = st.sampled_from(["pairs", "rejected", "coverage_sum", "se3", "fitness_sum"])


def _changed_manifest(data) -> bytes:
    """The valid manifest with one entry's field (or one of its stats) set to random JSON."""
    manifest = _manifest()
    entry = manifest["shards"][data.draw(st.sampled_from(sorted(manifest["shards"])))]
    if data.draw(st.booleans()):
        entry[data.draw(_entry_keys)] = data.draw(_json)
    else:
        entry["stats"][data.draw(_stats_keys)] = data.draw(_json)
    return json.dumps(manifest).encode()


def use_labels() -> None:
    """What labelgen verify and trainer train do with a label folder's manifest."""
    manifest = read_manifest(SHARDS)
    shards = find_shards([SHARDS])
    for path in shards:
        problems = manifest_problems(path, None if manifest is None else manifest["shards"].get(path.name))
        assert all(isinstance(p, str) for p in problems)
    check_supervision(shards)


@given(st.data())
def test_manifest(data):
    text = _changed_manifest(data) if data.draw(st.booleans()) else data.draw(inputs([MANIFEST_SEED]))
    with replaced(SHARDS / MANIFEST, text):
        outcome(use_labels)


# --- the trainer's config -------------------------------------------------------------------------


def _toml(data: dict, prefix: str = "") -> str:
    """A flat-enough dict as TOML text (tables for the nested dicts)."""
    top = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    tables = [f"\n[{prefix}{k}]\n" + _toml(v, f"{prefix}{k}.") for k, v in data.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n" + "".join(tables)


_SHIPPED = sorted((REPO / "trainer" / "configs").glob("*.yaml"))
import yaml  # noqa: E402 (with the other config seeds)

YAML_SEEDS = [p.read_bytes() for p in _SHIPPED]
TOML_SEEDS = [_toml(yaml.safe_load(p.read_text())).encode() for p in _SHIPPED]


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
def test_trainer_config(suffix):
    path = _TMP / f"config{suffix}"
    seeds = YAML_SEEDS if suffix == ".yaml" else TOML_SEEDS

    @given(inputs(seeds))
    def check(data):
        path.write_bytes(data)
        cfg = outcome(lambda: load_train_config(path))
        if not isinstance(cfg, Exception):
            assert not cfg.problems()
            assert all(math.isfinite(v) for v in (cfg.lr, cfg.lr_min, cfg.weight_decay, cfg.grad_clip))

    check()


@given(st.dictionaries(st.sampled_from(["lr", "steps", "model", "data", "loss", "labels", "preset", "threads",
                                        "weight_decay", "batch_size", "device", "x"]), _json, max_size=4))  # fmt: skip
def test_trainer_config_values(values):
    path = _TMP / "values.yaml"
    path.write_text(yaml.safe_dump(values))
    outcome(lambda: load_train_config(path))


def test_the_manifest_check_knows_every_stats_field():
    from dataclasses import fields

    from labelgen.run.records import ShardStats
    from labelgen.shards.manifest import STATS_FIELDS

    assert set(STATS_FIELDS) == {f.name for f in fields(ShardStats)}
