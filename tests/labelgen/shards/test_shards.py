"""Shards: round trips through both formats, determinism, corruption, atomic writes, previews."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from labelgen.core import se3
from labelgen.core.geometry import chain
from labelgen.errors import ShardFormatError
from labelgen.shards import (
    SCHEMA_VERSION,
    PairLabel,
    ShardInfo,
    codec,
    encode_shard,
    flow_to_rgb,
    iter_records,
    mcap_format,
    pre_encode,
    proto,
    read_info,
    record,
    restart_shard,
    verify_shard,
    write_shard,
)

H, W = 24, 40
FORMATS = ("mcap", "npz")


def make_label(rng, k: int, colour: bool = True, imu: bool = True, gt: bool = True, reason: str | None = None):
    """Pair (k-1, k) with random contents; invalid flow pixels are NaN to check bit-exact float16."""
    T = se3.exp(rng.normal(size=6) * 0.1)
    valid = rng.random((H, W)) > 0.3
    flow = (rng.normal(size=(H, W, 2)) * 5).astype(np.float16)
    flow[~valid] = np.nan
    shape = (H, W, 3) if colour else (H, W)
    n = 11
    return PairLabel(
        dataset="kitti",
        sequence="05",
        index_prev=k - 1,
        index_cur=k,
        t_prev_ns=(k - 1) * 100_000_000,
        t_cur_ns=k * 100_000_000,
        T_prev_cur=T,
        se3=se3.log(T),
        valid_pair=reason is None,
        reject_reason=reason,
        fitness=float(rng.random()),
        inlier_rmse=float(rng.random()) * 0.1,
        inliers=int(rng.integers(0, 10_000)),
        flow=flow,
        valid=valid,
        dynamic=rng.random((H, W)) > 0.9,
        image_prev=rng.integers(0, 256, shape, dtype=np.uint8),
        image_cur=rng.integers(0, 256, shape, dtype=np.uint8),
        imu_t_ns=np.linspace((k - 1) * 1e8, k * 1e8, n).astype(np.int64) if imu else None,
        imu_gyro=rng.normal(size=(n, 3)).astype(np.float32) if imu else None,  # float32 in, float64 out
        imu_accel=rng.normal(size=(n, 3)) if imu else None,
        imu_valid=(k % 2 == 1) if imu else None,
        T_cam_imu=se3.exp(rng.normal(size=6)) if imu else None,
        gt_T_prev_cur=se3.exp(rng.normal(size=6) * 0.1) if gt else None,
    )


def make_records(colour: bool = True, seed: int = 0) -> list[PairLabel]:
    rng = np.random.default_rng(seed)
    return [
        make_label(rng, 11, colour),
        make_label(rng, 12, colour, imu=False, gt=False),
        make_label(rng, 13, colour, reason="too few inliers 12 < 500"),
    ]


def make_info(records: list[PairLabel], fmt: str) -> ShardInfo:
    return ShardInfo(
        schema_version=SCHEMA_VERSION,
        code_version="0.1.0",
        config={"labels": {"band": [1.0, 30.0], "backend": "gicp"}, "shard_size": 3},
        calibration={
            "K": [[360.0, 0, 320], [0, 360, 96], [0, 0, 1]],
            "baseline": 0.54,
            "source_size": [1241, 376],
            "training_size": [W, H],
        },  # fmt: skip
        dataset="kitti",
        sequence="05",
        first=records[0].index_cur,
        last=records[-1].index_cur,
        records=len(records),
        format=fmt,
    )


def write(tmp_path: Path, fmt: str, records=None, name: str = "shard", **kwargs) -> Path:
    records = make_records() if records is None else records
    path = tmp_path / f"{name}.{fmt}"
    write_shard(path, records, make_info(records, fmt), fmt=fmt, **kwargs)
    return path


def assert_same_label(a: PairLabel, b: PairLabel, exact_images: bool = True) -> None:
    for field in dataclasses.fields(PairLabel):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.shape == y.shape, field.name
            if x.dtype == np.float16:
                assert y.dtype == np.float16 and np.array_equal(x.view(np.uint16), y.view(np.uint16)), field.name
            elif field.name.startswith("image") and not exact_images:
                assert y.dtype == np.uint8 and np.abs(x.astype(int) - y).mean() < 2, field.name
            else:
                assert np.array_equal(x, y), field.name
        else:
            assert x == y and type(x) is type(y), field.name


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("colour", [True, False])
@pytest.mark.parametrize("image_codec", ["png", "raw"])
def test_round_trip_gives_equal_fields(tmp_path, fmt, colour, image_codec):
    records = make_records(colour)
    path = write(tmp_path, fmt, records, image_codec=image_codec)
    back = list(iter_records(path))
    assert len(back) == len(records)
    for a, b in zip(records, back, strict=True):
        assert_same_label(a, b)
    assert back[1].imu_t_ns is None and back[1].gt_T_prev_cur is None and back[1].T_cam_imu is None
    assert back[2].valid_pair is False and back[2].reject_reason == "too few inliers 12 < 500"
    assert back[0].imu_gyro.dtype == np.float64 and back[0].T_prev_cur.dtype == np.float64
    assert read_info(path) == make_info(records, fmt)
    assert verify_shard(path, expected_records=3) == []


def smooth_image(k: int) -> np.ndarray:
    """(H, W, 3) uint8 with a different ramp per channel, so a swapped channel order shows."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([x * 255 // W, y * 255 // H, np.full_like(x, 40 + k)], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("fmt", FORMATS)
def test_jpeg_images_are_close_and_everything_else_exact(tmp_path, fmt):
    records = [dataclasses.replace(r, image_prev=smooth_image(k), image_cur=smooth_image(k + 1))
               for k, r in enumerate(make_records())]  # fmt: skip
    path = write(tmp_path, fmt, records, image_codec="jpeg")
    for a, b in zip(records, iter_records(path), strict=True):
        assert_same_label(a, b, exact_images=False)


@pytest.mark.parametrize("fmt", FORMATS)
def test_equal_input_gives_identical_bytes(tmp_path, fmt):
    a = write(tmp_path, fmt, name="a").read_bytes()
    b = write(tmp_path, fmt, make_records(), name="b").read_bytes()
    assert a == b
    assert a != write(tmp_path, fmt, make_records(seed=1), name="c").read_bytes()


@pytest.mark.parametrize("fmt", FORMATS)
def test_encoded_shard_is_the_written_file_and_checked_alike(tmp_path, fmt):
    """A worker encodes, the run's driver writes the bytes: the same file as write_shard's."""
    records = make_records()
    assert encode_shard(records, make_info(records, fmt), fmt=fmt) == write(tmp_path, fmt, records).read_bytes()
    with pytest.raises(ValueError, match="info.records is 2"):
        encode_shard(records, dataclasses.replace(make_info(records, fmt), records=2), fmt=fmt)


@pytest.mark.parametrize("codec", ["raw", "png"])
def test_chunks_compressed_in_pieces_give_the_same_shard(codec):
    """Workers compress their pieces' chunks; the driver places them, as they are, into the bytes of
    encoding the shard whole. A piece must open a chunk of its shard."""
    records = make_records()
    info = make_info(records, "mcap")
    parts = pre_encode(records[:2], info, "mcap", codec, 11) + pre_encode(records[2:], info, "mcap", codec, 11)
    whole = encode_shard(records, info, "mcap", codec)
    assert encode_shard(records, info, "mcap", codec, parts) == whole
    assert len(parts) == 2 and all(chunk.record in whole for chunk in parts)
    assert encode_shard(records, info, "mcap", codec, parts[::-1]) != whole  # the chunks are what is written
    with pytest.raises(ValueError, match="its pair 1 opens none"):
        pre_encode(records[1:], info, "mcap", codec, 11)
    assert pre_encode(records, make_info(records, "npz"), "npz", codec, 11) is None


def test_mcap_shard_reads_in_time_order_with_every_topic_and_an_indexed_summary(tmp_path):
    """Chunks of CHUNK_PAIRS pairs and one chunk of the trails and /tf after them: a reader of the index (as
    Foxglove) gets every topic of a pair together in log-time order, and the summary counts them all."""
    records = make_records()
    path = write(tmp_path, "mcap", records)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        found = [(channel.topic, message.log_time) for _, channel, message in reader.iter_messages()]
    topics = ["/labels", "/camera/image", "/camera/flow_preview", "/camera/calibration", "/tf"]
    trails = ["/trajectory/labels", "/trajectory/gt"]  # one message each, at the first pair's time
    assert sorted(found, key=lambda x: x[1]) == found and len(found) == 5 * len(records) + 2
    assert {t for t, time in found if time == records[1].t_cur_ns} == set(topics)
    assert {t for t, time in found if time == records[0].t_cur_ns} == set(topics + trails)
    stats = summary.statistics
    assert (
        stats.message_count == 17
        and stats.chunk_count == 3
        and stats.channel_message_counts == {**{i: 3 for i in range(1, 6)}, 6: 1, 7: 1}
    )
    offsets = [sorted(c.message_index_offsets) for c in summary.chunk_indexes]
    assert offsets == [[1, 2, 3, 4], [1, 2, 3, 4], [5, 6, 7]]
    assert [c.topic for c in summary.channels.values()] == topics + trails and len(summary.schemas) == 5
    assert verify_shard(path, expected_records=3) == []


@pytest.mark.parametrize("keep", [0.999, 0.5, 0.02])
def test_truncated_mcap_raises_and_is_reported(tmp_path, keep):
    data = write(tmp_path, "mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ShardFormatError, match="cut.mcap"):
        list(iter_records(cut))
    problems = verify_shard(cut)
    assert problems and all("cut.mcap" in p for p in problems)


def test_flipped_byte_inside_a_chunk_is_a_crc_problem(tmp_path):
    path = write(tmp_path, "mcap")
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x01
    path.write_bytes(bytes(data))
    problems = verify_shard(path)
    assert any("CRC mismatch" in p for p in problems), problems
    with pytest.raises(ShardFormatError, match="shard.mcap: truncated or corrupt MCAP"):
        list(iter_records(path))


def test_corrupt_npz_raises_and_is_reported(tmp_path):
    path = write(tmp_path, "npz")
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardFormatError, match="cut.npz"):
        list(iter_records(cut))
    with zipfile.ZipFile(path) as z:  # flip a byte inside the compressed flow, not in a header field
        entry = z.getinfo("flow.npy")
        inside = entry.header_offset + 30 + len(entry.filename) + len(entry.extra) + entry.compress_size // 2
    flipped = bytearray(data)
    flipped[inside] ^= 0x01
    path.write_bytes(bytes(flipped))
    assert any("CRC" in p for p in verify_shard(path))


def test_an_npz_entry_flagged_encrypted_is_a_corrupt_shard(tmp_path):
    """Found by the long fuzz profile: zipfile raises RuntimeError (password required) for it."""
    path = write(tmp_path, "npz")
    data = bytearray(path.read_bytes())
    central = data.index(b"PK\x01\x02")  # the first central directory entry; its flag bits at offset 8
    data[central + 8] |= 0x01
    locked = tmp_path / "locked.npz"
    locked.write_bytes(bytes(data))
    with pytest.raises(ShardFormatError, match="locked.npz"):
        list(iter_records(locked))


@pytest.mark.parametrize("fmt", FORMATS)
def test_other_schema_version_is_refused(tmp_path, fmt, monkeypatch):
    records = make_records()
    monkeypatch.setattr(record, "SCHEMA_VERSION", 3)
    path = tmp_path / f"future.{fmt}"
    write_shard(path, records, dataclasses.replace(make_info(records, fmt), schema_version=3), fmt=fmt)
    monkeypatch.undo()
    for read in (read_info, lambda p: list(iter_records(p))):
        with pytest.raises(ShardFormatError, match="expected shard schema version 1 or 2, found 3"):
            read(path)
    assert any("schema version" in p for p in verify_shard(path))


@pytest.mark.parametrize("fmt", FORMATS)
def test_missing_file_raises_naming_it(tmp_path, fmt):
    path = tmp_path / f"nowhere.{fmt}"
    for read in (read_info, iter_records):
        with pytest.raises(ShardFormatError, match=f"nowhere.{fmt}: shard file is missing"):
            read(path)
    assert verify_shard(path) == [f"{path}: shard file is missing"]


def test_mcap_record_without_a_field_raises(tmp_path, monkeypatch):
    encode = proto.encode

    def without_flow(r, image_codec):
        m = proto.PairLabelMessage.FromString(encode(r, image_codec))
        m.ClearField("flow")
        return m.SerializeToString()

    monkeypatch.setattr(proto, "encode", without_flow)
    path = write(tmp_path, "mcap")
    monkeypatch.undo()
    with pytest.raises(ShardFormatError, match="record 0: deepvio.PairLabel lacks flow"):
        list(iter_records(path))


def test_npz_without_an_array_raises(tmp_path):
    path = write(tmp_path, "npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "dynamic"}
    stripped = tmp_path / "stripped.npz"
    np.savez(stripped, **arrays)
    with pytest.raises(ShardFormatError, match="lacks the array 'dynamic'"):
        list(iter_records(stripped))


def test_importing_and_reading_pulls_in_neither_open3d_nor_torch(tmp_path):
    path = write(tmp_path, "mcap")
    code = (
        "import sys; from pathlib import Path; import labelgen.shards as s\n"
        f"assert len(list(s.iter_records(Path({str(path)!r})))) == 3\n"
        "heavy = [m for m in ('open3d', 'torch') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("fmt", FORMATS)
def test_bad_record_raises_before_touching_an_existing_shard(tmp_path, fmt):
    path = write(tmp_path, fmt)
    good = path.read_bytes()
    records = make_records(seed=3)
    records[2] = dataclasses.replace(records[2], flow=records[2].flow[..., :1])
    with pytest.raises(ValueError, match=r"record 2: flow must be a \(NxNx2\) float16 array"):
        write_shard(path, records, make_info(records, fmt), fmt=fmt)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@pytest.mark.parametrize("fmt", FORMATS)
def test_failure_midway_removes_the_temporary_file(tmp_path, fmt, monkeypatch):
    path = write(tmp_path, fmt)
    good = path.read_bytes()
    calls, encode_image = [], codec.encode_image

    def failing_encode(image, image_codec):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("disk on fire")
        return encode_image(image, image_codec)

    monkeypatch.setattr(codec, "encode_image", failing_encode)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_shard(path, make_records(seed=4), make_info(make_records(seed=4), fmt), fmt=fmt)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda rs, i: (rs, dataclasses.replace(i, records=2)), "info.records is 2"),
        (lambda rs, i: (rs, dataclasses.replace(i, format="npz")), "info.format is 'npz'"),
        (lambda rs, i: ([rs[0], rs[2]], dataclasses.replace(i, records=2)), "one contiguous range"),
        (lambda rs, i: ([dataclasses.replace(rs[0], flow=rs[0].flow.astype(np.float32))], i), "float16"),
        (lambda rs, i: ([dataclasses.replace(rs[0], valid_pair=False)], i), "needs reject_reason a string"),
        (lambda rs, i: ([dataclasses.replace(rs[1], imu_valid=True)], i), "must all be None or all be given"),
        (lambda rs, i: (rs, dataclasses.replace(i, calibration={"K": []})), "calibration must be a dict"),
        (lambda rs, i: (rs, dataclasses.replace(i, config={"x": object()})), "not JSON-serialisable"),
        (lambda rs, i: (rs, dataclasses.replace(i, start_pose=[[1, 0, 0]])), "start_pose must be None or a 4x4"),
    ],
)
def test_inconsistent_input_is_refused(tmp_path, change, message):
    records, info = change(make_records(), make_info(make_records(), "mcap"))
    with pytest.raises(ValueError, match=message):
        write_shard(tmp_path / "x.mcap", records, info)
    assert not list(tmp_path.iterdir())


def test_suffix_must_match_format(tmp_path):
    records = make_records()
    with pytest.raises(ValueError, match=r"must be named \*.npz"):
        write_shard(tmp_path / "x.mcap", records, make_info(records, "npz"), fmt="npz")


def test_verify_reports_a_count_other_than_expected(tmp_path):
    path = write(tmp_path, "mcap")
    assert verify_shard(path, expected_records=3) == []
    assert verify_shard(path, expected_records=4) == [f"{path}: expected 4 records, the shard has 3"]


def decoded_topics(path: Path) -> dict[str, list]:
    """topic -> [(schema, message, decoded)], decoded by mcap-protobuf-support from the file's own schemas."""
    topics: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append((schema, message, decoded))
    return topics


def descriptor(message_class) -> descriptor_pb2.DescriptorProto:
    out = descriptor_pb2.DescriptorProto()
    message_class.DESCRIPTOR.CopyToProto(out)
    return out


def test_mcap_topics_open_with_the_schemas_in_the_file(tmp_path):
    """What Foxglove sees: every channel decodes with the official decoder, the Foxglove ones into the
    official foxglove-schemas-protobuf messages; images, flow preview and calibration agree."""
    records = make_records()
    path = write(tmp_path, "mcap", records, image_codec="png")
    topics = decoded_topics(path)
    official = {"/camera/image": RawImage, "/camera/flow_preview": RawImage, "/camera/calibration": CameraCalibration,
                "/tf": FrameTransforms, "/trajectory/labels": PosesInFrame, "/trajectory/gt": PosesInFrame}  # fmt: skip
    assert sorted(topics) == sorted([*official, "/labels"])
    for topic, messages in topics.items():
        times = [r.t_cur_ns for r in records][: 1 if topic.startswith("/trajectory/") else None]
        assert [m.log_time for _, m, _ in messages] == times, topic
        for schema, message, decoded in messages:
            kind = official.get(topic)
            if kind is not None:  # the embedded schema is the official one, and so is what it decodes
                assert schema.name == kind.DESCRIPTOR.full_name and descriptor(type(decoded)) == descriptor(kind)
                again = kind.FromString(message.data).SerializeToString(deterministic=True)
                assert decoded.SerializeToString(deterministic=True) == again, topic
    labels = topics["/labels"][0][2]
    assert [d.index_cur for _, _, d in topics["/labels"]] == [11, 12, 13]
    png_bgr = cv2.imdecode(np.frombuffer(labels.image_cur, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(png_bgr[..., ::-1], records[0].image_cur)  # a standard RGB PNG
    image = topics["/camera/image"][0][2]
    assert (image.encoding, image.width, image.height, image.step) == ("rgb8", W, H, 3 * W)
    assert image.frame_id == "camera_optical"
    assert np.frombuffer(image.data, np.uint8).reshape(H, W, 3).tolist() == records[0].image_cur.tolist()
    preview = topics["/camera/flow_preview"][2][2]
    expected = flow_to_rgb(records[2].flow, records[2].valid)
    assert np.array_equal(np.frombuffer(preview.data, np.uint8).reshape(H, W, 3), expected)
    calibration = topics["/camera/calibration"][1][2]
    K = np.array(make_info(records, "mcap").calibration["K"])
    assert (calibration.frame_id, calibration.width, calibration.height) == ("camera_optical", W, H)
    assert np.array_equal(np.reshape(calibration.K, (3, 3)), K) and list(calibration.D) == [0.0] * 5
    assert np.array_equal(np.reshape(calibration.P, (3, 4)), np.hstack([K, np.zeros((3, 1))]))
    assert np.array_equal(np.reshape(calibration.R, (3, 3)), np.eye(3))


def tf_poses(decoded) -> dict[str, tuple[str, np.ndarray]]:
    """child frame -> (parent frame, (4, 4) pose) of one foxglove.FrameTransforms message."""
    out = {}
    for t in decoded.transforms:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]).as_matrix()
        T[:3, 3] = t.translation.x, t.translation.y, t.translation.z
        out[t.child_frame_id] = (t.parent_frame_id, T)
    return out


def test_transforms_hang_the_optical_camera_below_a_z_up_world(tmp_path):
    """A camera 5 m along its optical axis from frame 0, moving 1 m per pair forward: in world it is on the
    x axis at height 0, and camera_optical's z (the viewing direction) is world x."""
    forward = np.eye(4)
    forward[2, 3] = 1.0
    records = [dataclasses.replace(r, T_prev_cur=forward, se3=se3.log(forward), gt_T_prev_cur=forward)
               for r in make_records()]  # fmt: skip
    start = np.eye(4)
    start[2, 3] = 5.0
    path = tmp_path / "shard.mcap"
    write_shard(path, records, dataclasses.replace(make_info(records, "mcap"), start_pose=start.tolist()))
    for k, (_, _, decoded) in enumerate(decoded_topics(path)["/tf"]):
        poses = tf_poses(decoded)
        assert sorted(poses) == ["camera", "camera_gt", "camera_optical"]
        assert poses["camera"][0] == poses["camera_gt"][0] == "world" and poses["camera_optical"][0] == "camera"
        for frame in ("camera", "camera_gt"):
            assert np.allclose(poses[frame][1][:3, 3], [6 + k, 0, 0]) and np.allclose(
                poses[frame][1][:3, :3], np.eye(3)
            )
        optical = poses["camera_optical"][1][:3, :3]
        assert np.allclose(optical @ [0, 0, 1], [1, 0, 0]) and np.allclose(optical @ [0, 1, 0], [0, 0, -1])


def trail_poses(decoded) -> np.ndarray:
    """(N, 4, 4) poses of one foxglove.PosesInFrame message."""
    out = np.tile(np.eye(4), (len(decoded.poses), 1, 1))
    for T, p in zip(out, decoded.poses, strict=True):
        T[:3, :3] = Rotation.from_quat([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]).as_matrix()
        T[:3, 3] = p.position.x, p.position.y, p.position.z
    return out


def test_trails_are_the_chained_labels_and_ground_truth_in_world(tmp_path):
    """/trajectory/labels and /trajectory/gt decode with the official PosesInFrame schema into the start pose
    and the chained label (ground-truth) poses in the z-up world, the poses /tf gives camera (camera_gt);
    the ground-truth trail ends where the ground truth does."""
    records = make_records()
    start = se3.exp(np.array([0.1, -0.2, 0.05, 1.0, 2.0, 3.0]))
    path = tmp_path / "shard.mcap"
    write_shard(path, records, dataclasses.replace(make_info(records, "mcap"), start_pose=start.tolist()))
    topics = decoded_topics(path)
    (schema, _, labels), (_, _, truth) = topics["/trajectory/labels"][0], topics["/trajectory/gt"][0]
    assert schema.name == "foxglove.PosesInFrame" and descriptor(type(labels)) == descriptor(PosesInFrame)
    assert labels.frame_id == truth.frame_id == "world"
    B = mcap_format.BODY_T_OPTICAL
    expected = chain(np.stack([r.T_prev_cur for r in records]), first=start)  # optical axes, start included
    np.testing.assert_allclose(trail_poses(labels), B @ expected @ B.T, atol=1e-12)
    world = mcap_format.world_poses(records, start.tolist(), ground_truth=False)
    np.testing.assert_allclose(trail_poses(labels)[1:], world, atol=1e-12)
    tf = [tf_poses(d) for _, _, d in topics["/tf"]]
    np.testing.assert_allclose(trail_poses(labels)[1:], [t["camera"][1] for t in tf], atol=1e-12)
    assert records[1].gt_T_prev_cur is None  # the ground truth stops after the first pair
    np.testing.assert_allclose(trail_poses(truth), B @ np.stack([start, start @ records[0].gt_T_prev_cur]) @ B.T)
    no_truth = [dataclasses.replace(r, gt_T_prev_cur=None) for r in records]
    write_shard(path, no_truth, make_info(no_truth, "mcap"))
    assert "/trajectory/gt" not in decoded_topics(path)
    np.testing.assert_allclose(trail_poses(decoded_topics(path)["/trajectory/labels"][0][2])[0], np.eye(4))


def test_shards_of_one_sequence_share_the_world_frame(tmp_path):
    """Cut into two shards, the second starting at the ground-truth pose of its first frame, the sequence
    gives the same camera_gt poses as one shard: the world frame does not restart."""
    records = [dataclasses.replace(r, gt_T_prev_cur=se3.exp(np.full(6, 0.1 * k))) for k, r in enumerate(make_records())]
    whole = tmp_path / "whole.mcap"
    write_shard(whole, records, make_info(records, "mcap"))
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_shard(first, records[:1], make_info(records[:1], "mcap"))
    start = records[0].gt_T_prev_cur.tolist()
    write_shard(second, records[1:], dataclasses.replace(make_info(records[1:], "mcap"), start_pose=start))
    assert read_info(second).start_pose == start
    expected = [tf_poses(d)["camera_gt"][1] for _, _, d in decoded_topics(whole)["/tf"]]
    cut = [tf_poses(d)["camera_gt"][1] for path in (first, second) for _, _, d in decoded_topics(path)["/tf"]]
    assert np.allclose(cut, expected, atol=1e-12)
    B = mcap_format.BODY_T_OPTICAL  # the label chain, too, starts at start_pose, not at the origin
    label = tf_poses(decoded_topics(second)["/tf"][0][2])["camera"][1]
    assert np.allclose(label, B @ records[0].gt_T_prev_cur @ records[1].T_prev_cur @ B.T, atol=1e-12)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("image_codec", ["raw", "jpeg"])
def test_restart_gives_the_bytes_of_writing_with_that_start_pose(tmp_path, fmt, image_codec):
    """A shard written from the origin and restarted with a start pose is byte for byte the shard written
    with it: the labels, images (JPEG too: copied, not coded again) and previews are kept, the metadata and
    /tf follow the new start, and the records' T_prev_cur come back for the next shard's start."""
    records = make_records()
    start = se3.exp(np.arange(6) * 0.1).tolist()
    origin = write(tmp_path, fmt, records, name="origin", image_codec=image_codec)
    direct = tmp_path / f"direct.{fmt}"
    info = dataclasses.replace(make_info(records, fmt), start_pose=start, start_pose_source="labels")
    write_shard(direct, records, info, fmt=fmt, image_codec=image_codec)
    for source in (origin, origin.read_bytes()):
        restarted, steps = restart_shard(source, fmt, start, "labels")
        assert restarted == direct.read_bytes()
        assert all(np.array_equal(T, r.T_prev_cur) for T, r in zip(steps, records, strict=True))
    assert read_info(direct).start_pose == start and read_info(direct).start_pose_source == "labels"
    with pytest.raises(ValueError, match="start_pose must be None or a 4x4"):
        restart_shard(origin, fmt, [[1, 0, 0]], "labels")
    with pytest.raises(ValueError, match="cannot read the shard to restart it"):
        restart_shard(origin.read_bytes()[:200], fmt, start, "labels")


def test_chained_poses_carry_the_world_frame_from_shard_to_shard():
    """The last pose of a shard's chain, the next shard's start, gives that shard the poses one shard would."""
    steps = [se3.exp(np.full(6, 0.05 * k)) for k in range(1, 7)]
    whole = mcap_format.chained_poses(None, steps)
    first = mcap_format.chained_poses(None, steps[:4])
    rest = mcap_format.chained_poses(first[-1].tolist(), steps[4:])
    assert all(np.array_equal(a, b) for a, b in zip(first + rest, whole, strict=True))


def test_start_pose_source_is_checked_and_left_out_without_a_start_pose(tmp_path):
    records = make_records()
    info = make_info(records, "mcap")
    assert "start_pose_source" not in info.to_strings()
    assert any("start_pose_source" in p for p in dataclasses.replace(info, start_pose_source="labels").problems())
    bad = dataclasses.replace(info, start_pose=np.eye(4).tolist(), start_pose_source="guess")
    assert any("start_pose_source must be None or" in p for p in bad.problems())
    path = tmp_path / "shard.mcap"
    write_shard(path, records, dataclasses.replace(info, start_pose=np.eye(4).tolist(), start_pose_source="labels"))
    with open(path, "rb") as f:
        (metadata,) = [m.metadata for m in make_reader(f).iter_metadata()]
    assert metadata["start_pose_source"] == "labels" and read_info(path).start_pose_source == "labels"


def test_mcap_metadata_values_are_plain_strings_naming_the_schema(tmp_path):
    path = write(tmp_path, "mcap")
    with open(path, "rb") as f:
        (metadata,) = [m.metadata for m in make_reader(f).iter_metadata()]
    assert metadata["dataset"] == "kitti" and metadata["sequence"] == "05" and metadata["format"] == "mcap"
    assert (
        metadata["schema_version"] == str(SCHEMA_VERSION) and metadata["first"] == "11" and metadata["records"] == "3"
    )
    assert metadata["labels_message"] == "deepvio.PairLabel"
    assert metadata["labels_proto"] == "labelgen/shards/pair_label.proto"
    assert json.loads(metadata["calibration"])["baseline"] == 0.54 and "start_pose" not in metadata


def test_malformed_metadata_value_names_the_field_and_the_file(tmp_path, monkeypatch):
    to_strings = ShardInfo.to_strings
    monkeypatch.setattr(ShardInfo, "to_strings", lambda self: to_strings(self) | {"first": "eleven"})
    path = write(tmp_path, "mcap")
    monkeypatch.undo()
    with pytest.raises(
        ShardFormatError, match="shard.mcap: shard metadata first must be a decimal integer, found 'eleven'"
    ):
        read_info(path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_shards_written_with_schema_1_still_read(fmt):
    """tests/labelgen/shards/data/schema1_shard.*: make_records() and make_info() written by the schema-1 writer
    (JSON-quoted MCAP metadata, no start_pose)."""
    path = Path(__file__).parent / "data" / f"schema1_shard.{fmt}"
    info = read_info(path)
    assert info == dataclasses.replace(make_info(make_records(), fmt), schema_version=1)
    for a, b in zip(make_records(), iter_records(path), strict=True):
        assert_same_label(a, b)
    assert verify_shard(path, expected_records=3) == []


def proto_fields(text: str) -> list[tuple[str, str, str, str, int]]:
    """(message, label, type, name, number) of every field of a .proto text, comments left out."""
    text = re.sub(r"//[^\n]*", "", text)
    out = []
    for message, body in re.findall(r"message\s+(\w+)\s*\{([^}]*)\}", text):
        for label, kind, name, number in re.findall(r"(optional|repeated)\s+(\w+)\s+(\w+)\s*=\s*(\d+)", body):
            out.append((message, label, kind, name, int(number)))
    return out


def test_shipped_proto_text_is_the_embedded_schema():
    """labelgen/shards/pair_label.proto declares exactly the fields of the descriptor the shards embed,
    and its comments give the byte layouts."""
    names = {v: k[len("TYPE_") :].lower() for k, v in descriptor_pb2.FieldDescriptorProto.Type.items()}
    embedded = []
    for message in proto.FILE.message_type:
        for f in message.field:
            kind = f.type_name.split(".")[-1] if f.type == f.TYPE_MESSAGE else names[f.type]
            label = "repeated" if f.label == f.LABEL_REPEATED else "optional"
            embedded.append((message.name, label, kind, f.name, f.number))
    text = proto.proto_text()
    assert proto_fields(text) == embedded
    assert "package deepvio;" in text and 'syntax = "proto2";' in text
    for layout in ("little-endian", "float16", "(height, width, 2)", "most", "significant bit first", "row-major",
                   "[omega_x, omega_y, omega_z, rho_x, rho_y, rho_z]", "rad", "metres"):  # fmt: skip
        assert layout in text, layout


def test_raw_image_shards_read_without_opencv(tmp_path):
    path = write(tmp_path, "mcap", image_codec="raw")
    code = (
        "import sys; sys.modules['cv2'] = None  # import cv2 now raises ImportError\n"
        "from pathlib import Path; import labelgen.shards as s\n"
        f"assert len(list(s.iter_records(Path({str(path)!r})))) == 3\n"
        f"assert s.verify_shard(Path({str(path)!r})) == []\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_flow_to_rgb_follows_the_middlebury_wheel():
    directions = np.array([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1], [0.5, 0], [2, 0]], np.float32)
    rgb = flow_to_rgb(directions.reshape(1, -1, 2), max_flow=1.0)[0].astype(int)
    white, right, down, left, up, half_right, beyond = rgb
    assert white.tolist() == [255, 255, 255]
    assert right[0] == 255 and right[1] < 30 and right[2] < 50  # +x red
    assert down[0] == 255 and down[1] > 200 and down[2] < 30  # +y (down) yellow
    assert left[2] == 255 and left[0] < 30 and left[1] > 150  # -x cyan-blue
    assert up[2] == 255 and up[1] < 30 and 50 < up[0] < 130  # -y blue-violet
    assert half_right[0] == 255 and 100 < half_right[1] < 160  # half the magnitude: paler red
    assert beyond.tolist() == [191, 0, 0]  # past max_flow: darkened


def test_flow_to_rgb_blacks_out_invalid_pixels_and_normalises_by_the_largest_flow():
    flow = np.array([[[4, 0], [2, 0], [np.nan, 0], [100, 0]]], np.float32)
    rgb = flow_to_rgb(flow, valid=np.array([[True, True, True, False]]))
    assert rgb[0, 0].tolist() == [255, 0, 0]  # the largest valid flow is fully saturated
    assert rgb[0, 2].tolist() == [0, 0, 0] and rgb[0, 3].tolist() == [0, 0, 0]
    assert flow_to_rgb(np.zeros((2, 3, 2), np.float16)).tolist() == np.full((2, 3, 3), 255).tolist()


def _float16_edges() -> np.ndarray:
    """float32 values where a conversion to float16 can go wrong: every float16 value, the midpoints
    between neighbours (ties: round to even), one float32 step either side of them, the subnormals and
    the overflow threshold (65520 rounds to inf, just below it to 65504), signed zeros and infinities."""
    finite = np.arange(0x7C00, dtype=np.uint16).view(np.float16).astype(np.float32)  # 0 .. 65504
    upper = np.append(finite[1:], np.float32(65536.0))  # float16's next value (65536: where inf begins)
    mid = ((finite.astype(np.float64) + upper) / 2).astype(np.float32)  # exact in float32
    near = [mid, np.nextafter(mid, np.float32(0)), np.nextafter(mid, np.float32(np.inf)), finite]
    special = np.array([0.0, np.inf, 65519.996, 65520.0, 1e-8, 3e-8, 1e30], np.float32)
    values = np.concatenate([*near, special])
    return np.concatenate([values, -values])


def test_to_float16_gives_numpys_float16_to_the_bit_through_opencv(monkeypatch):
    values = _float16_edges()
    calls = []
    multiply = cv2.multiply
    monkeypatch.setattr(cv2, "multiply", lambda *a, **k: calls.append(1) or multiply(*a, **k))
    for x in (values[: len(values) // 2 * 2].reshape(-1, 2), values[: len(values) // 4 * 4].reshape(-1, 2, 2)):
        got = codec.to_float16(x)
        assert got.dtype == np.float16 and got.shape == x.shape
        with np.errstate(over="ignore"):
            assert got.view(np.uint16).tolist() == x.astype(np.float16).view(np.uint16).tolist()
    assert len(calls) == 2  # both went through OpenCV
    with_nan = values[:64].reshape(8, 8).copy()
    with_nan[3, 3] = np.float32(np.nan)  # NaN, a float64 array and a strided one: numpy's own conversion
    for x in (with_nan, values[:64].reshape(8, 8).astype(np.float64), values[:128].reshape(8, 16)[:, ::2]):
        assert codec.to_float16(x).view(np.uint16).tolist() == x.astype(np.float16).view(np.uint16).tolist()
    assert len(calls) == 2


def test_flow_to_rgb_of_float16_flow_is_that_of_the_same_flow_in_float32():
    rng = np.random.default_rng(4)
    flow = (rng.normal(size=(30, 50, 2)) * 20).astype(np.float16)
    flow[0, :5] = [[np.nan, 1], [np.inf, 0], [-0.0, -0.0], [-0.0, 1e-7], [6e-8, -6e-8]]
    valid = rng.random((30, 50)) > 0.2
    for args in ((flow,), (flow, valid), (flow[:, ::2], valid[:, ::2])):
        assert flow_to_rgb(*args).tolist() == flow_to_rgb(args[0].astype(np.float32), *args[1:]).tolist()
