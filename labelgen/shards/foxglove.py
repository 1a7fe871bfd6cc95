"""The Foxglove messages of an MCAP shard (labelgen.shards.mcap_format): images, calibration, the /tf
tree and the trajectory trails, each built from numpy arrays and a time in ns."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

WORLD_FRAME, CAMERA_FRAME, OPTICAL_FRAME, GT_FRAME = "world", "camera", "camera_optical", "camera_gt"
# T_body_optical: optical axes (x right, y down, z forward) -> body axes (x forward, y left, z up)
BODY_T_OPTICAL = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=int(t_ns) // 1_000_000_000, nanos=int(t_ns) % 1_000_000_000)


def raw_image_message(image: np.ndarray, t_ns: int) -> bytes:
    """(h, w) -> mono8, (h, w, 3) -> rgb8 foxglove.RawImage bytes."""
    h, w = image.shape[:2]
    channels = 1 if image.ndim == 2 else 3
    msg = RawImage(
        timestamp=stamp(t_ns),
        frame_id=OPTICAL_FRAME,
        width=w,
        height=h,
        encoding="mono8" if channels == 1 else "rgb8",
        step=w * channels,
        data=np.ascontiguousarray(image).tobytes(),
    )
    return msg.SerializeToString(deterministic=True)


def calibration_message(calibration: dict, t_ns: int) -> bytes:
    """foxglove.CameraCalibration of the rectified left camera at the training resolution."""
    K = np.asarray(calibration["K"], dtype=np.float64)
    w, h = calibration["training_size"]
    msg = CameraCalibration(
        timestamp=stamp(t_ns),
        frame_id=OPTICAL_FRAME,
        width=int(w),
        height=int(h),
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
    )
    return msg.SerializeToString(deterministic=True)


def quaternions(poses: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
    """(x, y, z, w) of each pose's rotation (None stays None), in one scipy call: 0.5 ms for 120 poses
    where one call per pose took 17, and bit for bit the same quaternions."""
    from scipy.spatial.transform import Rotation

    known = [k for k, T in enumerate(poses) if T is not None]
    out: list[np.ndarray | None] = [None] * len(poses)
    if known:
        quaternions = Rotation.from_matrix(np.stack([poses[k][:3, :3] for k in known])).as_quat()
        for k, q in zip(known, quaternions, strict=True):
            out[k] = q
    return out


@functools.cache
def optical_quaternion() -> np.ndarray:
    """(x, y, z, w) of BODY_T_OPTICAL's rotation."""
    return quaternions([BODY_T_OPTICAL])[0]


def trail_message(t_ns: int, poses: Sequence[np.ndarray | None], quaternions: Sequence[np.ndarray | None]) -> bytes:
    """foxglove.PosesInFrame at t_ns in world: the (4, 4) poses up to the first None, with their rotations'
    (x, y, z, w) quaternions (:func:`_quaternions`)."""
    msg = PosesInFrame(timestamp=stamp(t_ns), frame_id=WORLD_FRAME)
    for pose, quaternion in zip(poses, quaternions, strict=True):
        if pose is None:
            break
        added = msg.poses.add()
        added.position.x, added.position.y, added.position.z = (float(x) for x in pose[:3, 3])
        x, y, z, w = quaternion
        added.orientation.x, added.orientation.y, added.orientation.z = float(x), float(y), float(z)
        added.orientation.w = float(w)
    return msg.SerializeToString(deterministic=True)


def transforms_message(
    t_ns: int, T: np.ndarray, T_gt: np.ndarray | None, q: np.ndarray, q_gt: np.ndarray | None
) -> bytes:
    """The /tf message at t_ns: world -> camera T, camera -> camera_optical, world -> camera_gt T_gt (left
    out when None); q, q_gt: the (x, y, z, w) of T's and T_gt's rotations (:func:`_quaternions`)."""
    msg = FrameTransforms()
    links = (
        (WORLD_FRAME, CAMERA_FRAME, T, q),
        (CAMERA_FRAME, OPTICAL_FRAME, BODY_T_OPTICAL, optical_quaternion()),
        (WORLD_FRAME, GT_FRAME, T_gt, q_gt),
    )
    for parent, child, pose, quaternion in links:
        if pose is None:
            continue
        tf = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
        tf.timestamp.CopyFrom(stamp(t_ns))
        tf.translation.x, tf.translation.y, tf.translation.z = (float(x) for x in pose[:3, 3])
        x, y, z, w = quaternion
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = float(x), float(y), float(z), float(w)
    return msg.SerializeToString(deterministic=True)
