"""The ``deepvio.PairLabel`` protobuf message of the MCAP ``/labels`` topic, built without protoc.

proto2 syntax, so every scalar has explicit presence (``HasField``); an
absent ``reject_reason`` is None, an absent ``imu`` message means no IMU,
and an empty ``T_cam_imu`` / ``gt_T_prev_cur`` means None. Matrices are
row-major repeated doubles; flow is little-endian float16 bytes (h, w, 2);
masks are np.packbits bytes; images are raw, PNG or JPEG bytes (``image_codec``),
``image_channels`` 1 (grey) or 3 (RGB). Field numbers follow the order of
_PAIR_FIELDS and _IMU_FIELDS (1, 2, ...): append new fields, never reorder.

``pair_label.proto`` beside this module is the same schema as .proto text,
with every byte layout in its comments (:func:`proto_text`); a test keeps the
two equal.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from labelgen.shards import codec
from labelgen.shards.record import PairLabel

PACKAGE = "deepvio"
MESSAGE_NAME = f"{PACKAGE}.PairLabel"
PROTO_FILE = "pair_label.proto"  # beside this module, shipped as package data
PROTO_RESOURCE = f"labelgen/shards/{PROTO_FILE}"  # how the shard metadata names it

_F = descriptor_pb2.FieldDescriptorProto
_IMU_FIELDS = (("t_ns", _F.TYPE_INT64, True), ("gyro", _F.TYPE_DOUBLE, True), ("accel", _F.TYPE_DOUBLE, True),
               ("valid", _F.TYPE_BOOL, False))  # fmt: skip
_PAIR_FIELDS = (
    ("dataset", _F.TYPE_STRING, False),
    ("sequence", _F.TYPE_STRING, False),
    ("index_prev", _F.TYPE_INT64, False),
    ("index_cur", _F.TYPE_INT64, False),
    ("t_prev_ns", _F.TYPE_INT64, False),
    ("t_cur_ns", _F.TYPE_INT64, False),
    ("T_prev_cur", _F.TYPE_DOUBLE, True),  # 16, row-major
    ("se3", _F.TYPE_DOUBLE, True),  # 6, [omega, rho]
    ("valid_pair", _F.TYPE_BOOL, False),
    ("reject_reason", _F.TYPE_STRING, False),
    ("fitness", _F.TYPE_DOUBLE, False),
    ("inlier_rmse", _F.TYPE_DOUBLE, False),
    ("inliers", _F.TYPE_INT64, False),
    ("height", _F.TYPE_UINT32, False),
    ("width", _F.TYPE_UINT32, False),
    ("flow", _F.TYPE_BYTES, False),  # float16 LE, (h, w, 2)
    ("valid", _F.TYPE_BYTES, False),  # packbits, (h, w)
    ("dynamic", _F.TYPE_BYTES, False),  # packbits, (h, w)
    ("image_codec", _F.TYPE_STRING, False),  # "raw" | "png" | "jpeg"
    ("image_channels", _F.TYPE_UINT32, False),  # 1 grey, 3 RGB
    ("image_prev", _F.TYPE_BYTES, False),
    ("image_cur", _F.TYPE_BYTES, False),
    ("imu", "Imu", False),
    ("T_cam_imu", _F.TYPE_DOUBLE, True),  # 16 or empty (None)
    ("gt_T_prev_cur", _F.TYPE_DOUBLE, True),  # 16 or empty (None)
)
_REQUIRED = tuple(n for n, _, rep in _PAIR_FIELDS if not rep and n not in ("reject_reason", "imu"))


def _message(file: descriptor_pb2.FileDescriptorProto, name: str, table) -> None:
    msg = file.message_type.add(name=name)
    for number, (field, kind, repeated) in enumerate(table, start=1):
        f = msg.field.add(name=field, number=number, label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
        if isinstance(kind, str):
            f.type, f.type_name = _F.TYPE_MESSAGE, f".{PACKAGE}.{kind}"
        else:
            f.type = kind
        if repeated:
            f.options.packed = True


def _file() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto(name="deepvio/pair_label.proto", package=PACKAGE, syntax="proto2")
    _message(file, "Imu", _IMU_FIELDS)
    _message(file, "PairLabel", _PAIR_FIELDS)
    return file


FILE = _file()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE)
PairLabelMessage = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(MESSAGE_NAME))


def schema_bytes() -> bytes:
    """The serialized FileDescriptorSet that MCAP stores as the /labels schema."""
    return descriptor_pb2.FileDescriptorSet(file=[FILE]).SerializeToString(deterministic=True)


def proto_text() -> str:
    """The schema as commented .proto text (``labelgen/shards/pair_label.proto``)."""
    return resources.files("labelgen.shards").joinpath(PROTO_FILE).read_text(encoding="utf-8")


def encode(r: PairLabel, image_codec: str) -> bytes:
    """A checked record -> serialized ``deepvio.PairLabel`` (deterministic bytes)."""
    w, h = r.size
    m = PairLabelMessage(
        dataset=r.dataset,
        sequence=r.sequence,
        index_prev=int(r.index_prev),
        index_cur=int(r.index_cur),
        t_prev_ns=int(r.t_prev_ns),
        t_cur_ns=int(r.t_cur_ns),
        T_prev_cur=_doubles(r.T_prev_cur),
        se3=_doubles(r.se3),
        valid_pair=bool(r.valid_pair),
        fitness=float(r.fitness),
        inlier_rmse=float(r.inlier_rmse),
        inliers=int(r.inliers),
        height=h,
        width=w,
        flow=codec.flow_to_bytes(r.flow),
        valid=codec.mask_to_bytes(r.valid),
        dynamic=codec.mask_to_bytes(r.dynamic),
        image_codec=image_codec,
        image_channels=1 if r.image_cur.ndim == 2 else 3,
        image_prev=codec.encode_image(r.image_prev, image_codec),
        image_cur=codec.encode_image(r.image_cur, image_codec),
        T_cam_imu=_doubles(r.T_cam_imu),
        gt_T_prev_cur=_doubles(r.gt_T_prev_cur),
    )
    if r.reject_reason is not None:
        m.reject_reason = r.reject_reason
    if r.has_imu:
        m.imu.t_ns.extend(int(t) for t in r.imu_t_ns)
        m.imu.gyro.extend(_doubles(r.imu_gyro))
        m.imu.accel.extend(_doubles(r.imu_accel))
        m.imu.valid = bool(r.imu_valid)
    return m.SerializeToString(deterministic=True)


def decode(data: bytes) -> PairLabel:
    """Serialized ``deepvio.PairLabel`` -> record; ValueError says what is missing or malformed."""
    try:
        m = PairLabelMessage.FromString(data)
    except DecodeError as exc:
        raise ValueError(f"not a {MESSAGE_NAME} message: {exc}") from exc
    missing = [name for name in _REQUIRED if not m.HasField(name)]
    if missing:
        raise ValueError(f"{MESSAGE_NAME} lacks {', '.join(missing)}")
    h, w, channels = m.height, m.width, m.image_channels
    if channels not in (1, 3):
        raise ValueError(f"image_channels must be 1 or 3, found {channels}")
    shape = (h, w) if channels == 1 else (h, w, 3)
    imu = _imu(m.imu) if m.HasField("imu") else (None, None, None, None)
    return PairLabel(
        dataset=m.dataset,
        sequence=m.sequence,
        index_prev=m.index_prev,
        index_cur=m.index_cur,
        t_prev_ns=m.t_prev_ns,
        t_cur_ns=m.t_cur_ns,
        T_prev_cur=_matrix("T_prev_cur", m.T_prev_cur, (4, 4)),
        se3=_matrix("se3", m.se3, (6,)),
        valid_pair=m.valid_pair,
        reject_reason=m.reject_reason if m.HasField("reject_reason") else None,
        fitness=m.fitness,
        inlier_rmse=m.inlier_rmse,
        inliers=m.inliers,
        flow=codec.flow_from_bytes(m.flow, h, w),
        valid=codec.mask_from_bytes(m.valid, h, w),
        dynamic=codec.mask_from_bytes(m.dynamic, h, w),
        image_prev=codec.decode_image(m.image_prev, shape, m.image_codec),
        image_cur=codec.decode_image(m.image_cur, shape, m.image_codec),
        imu_t_ns=imu[0],
        imu_gyro=imu[1],
        imu_accel=imu[2],
        imu_valid=imu[3],
        T_cam_imu=_matrix("T_cam_imu", m.T_cam_imu, (4, 4)) if len(m.T_cam_imu) else None,
        gt_T_prev_cur=_matrix("gt_T_prev_cur", m.gt_T_prev_cur, (4, 4)) if len(m.gt_T_prev_cur) else None,
    )


def decode_poses(data: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """(T_prev_cur, gt_T_prev_cur or None) of a serialized ``deepvio.PairLabel``, the rest left undecoded."""
    try:
        m = PairLabelMessage.FromString(data)
    except DecodeError as exc:
        raise ValueError(f"not a {MESSAGE_NAME} message: {exc}") from exc
    gt = _matrix("gt_T_prev_cur", m.gt_T_prev_cur, (4, 4)) if len(m.gt_T_prev_cur) else None
    return _matrix("T_prev_cur", m.T_prev_cur, (4, 4)), gt


def _imu(m) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    if not m.HasField("valid"):
        raise ValueError(f"{MESSAGE_NAME}.imu lacks valid")
    t = np.array(m.t_ns, dtype=np.int64)
    n = len(t)
    return t, _matrix("imu.gyro", m.gyro, (n, 3)), _matrix("imu.accel", m.accel, (n, 3)), m.valid


def _doubles(a: np.ndarray | None) -> list[float]:
    return [] if a is None else np.asarray(a, dtype=np.float64).ravel().tolist()


def _matrix(name: str, values, shape: tuple[int, ...]) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{name} needs {int(np.prod(shape))} values, found {a.size}")
    return a.reshape(shape)
