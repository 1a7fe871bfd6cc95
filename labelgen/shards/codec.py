"""Byte encodings shared by both shard formats: images, flow and masks.

Decoders raise ValueError with what was expected and found; the format
modules add the file and record and raise ShardFormatError. OpenCV is
imported only for PNG and JPEG images and the float16 conversions of writing
and previews: raw-image shards read without it.
"""

from __future__ import annotations

import numpy as np

JPEG_QUALITY = 95
PNG_COMPRESSION = 3  # OpenCV's default; fixed here so the bytes do not depend on it
FLOW_DTYPE = np.dtype("<f2")  # float16, little-endian


def encode_image(image: np.ndarray, codec: str) -> bytes:
    """(h, w) grey or (h, w, 3) RGB uint8 -> raw row-major bytes (lossless, fastest to read; the
    MCAP chunk / npz compression then applies), PNG (lossless) or JPEG (quality 95) bytes."""
    if codec == "raw":
        return np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    import cv2

    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if codec == "png":
        ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    elif codec == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    else:
        raise ValueError(f"image codec must be 'raw', 'png' or 'jpeg', found {codec!r}")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {codec}")
    return data.tobytes()


def decode_image(data: bytes, shape: tuple[int, ...], codec: str = "png") -> np.ndarray:
    """Encoded bytes -> uint8 image of the expected shape ((h, w) grey or (h, w, 3) RGB)."""
    if codec == "raw":
        if len(data) != int(np.prod(shape)):
            raise ValueError(f"expected {int(np.prod(shape))} bytes of a raw {tuple(shape)} image, found {len(data)}")
        return np.frombuffer(data, np.uint8).reshape(shape).copy()
    import cv2

    flags = cv2.IMREAD_GRAYSCALE if len(shape) == 2 else cv2.IMREAD_COLOR
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if image is None:
        raise ValueError(f"cannot decode the {len(data)}-byte image (corrupt or empty)")
    if image.shape != tuple(shape) or image.dtype != np.uint8:
        raise ValueError(f"expected a {tuple(shape)} uint8 image, decoded {image.shape} {image.dtype}")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_float16(x: np.ndarray) -> np.ndarray:
    """x as float16, to the bit what ``x.astype(np.float16)`` gives (round to nearest even, inf beyond
    65504). A C-contiguous float32 (h, w) or (h, w, c) array without NaN is converted by OpenCV, which
    uses the CPU's F16C instructions where numpy converts in software (0.05 against 0.5 ms a 640x192 flow;
    the same result for every float32 but NaN, checked over all 2^32 of them); anything else by numpy
    (OpenCV makes every NaN its own quiet NaN)."""
    x = np.asarray(x)
    if x.dtype != np.float32 or x.ndim not in (2, 3) or x.size == 0 or not x.flags.c_contiguous or np.isnan(x).any():
        return x.astype(np.float16)
    return _opencv_cast(x, "CV_16F")


def float16_to_float32(x: np.ndarray) -> np.ndarray:
    """A float16 (h, w) or (h, w, c) array x in float32, by OpenCV (F16C, a tenth of numpy's time): the
    values of ``x.astype(np.float32)``, NaN staying NaN (OpenCV quiets it: its bits may differ)."""
    x = np.asarray(x)
    if x.dtype != np.float16 or x.ndim not in (2, 3) or x.size == 0:
        return x.astype(np.float32)
    return _opencv_cast(np.ascontiguousarray(x), "CV_32F")


def _opencv_cast(x: np.ndarray, depth: str) -> np.ndarray:
    """C-contiguous x (h, w[, c]) converted to OpenCV's depth (a cv2 constant's name) by multiplying by 1."""
    import cv2

    # as one channel: OpenCV 4 reads the number as the scalar (1, 0, 0, 0), which scales the first channel only
    return cv2.multiply(x.reshape(x.shape[0], -1), 1.0, dtype=getattr(cv2, depth)).reshape(x.shape)


def flow_to_bytes(flow: np.ndarray) -> bytes:
    """(h, w, 2) float16 -> little-endian float16 bytes, row-major, (u, v) interleaved."""
    return np.ascontiguousarray(flow, dtype=FLOW_DTYPE).tobytes()


def flow_from_bytes(data: bytes, height: int, width: int) -> np.ndarray:
    """Inverse of :func:`flow_to_bytes`: (h, w, 2) float16, bit-exact."""
    expected = height * width * 2 * FLOW_DTYPE.itemsize
    if len(data) != expected:
        raise ValueError(f"flow of {width}x{height} needs {expected} bytes, found {len(data)}")
    return np.frombuffer(data, FLOW_DTYPE).reshape(height, width, 2).astype(np.float16)


def mask_to_bytes(mask: np.ndarray) -> bytes:
    """(h, w) bool -> np.packbits bytes (row-major, most significant bit first)."""
    return np.packbits(mask.ravel()).tobytes()


def mask_from_bytes(data: bytes, height: int, width: int) -> np.ndarray:
    """Inverse of :func:`mask_to_bytes`: (h, w) bool."""
    expected = (height * width + 7) // 8
    if len(data) != expected:
        raise ValueError(f"a {width}x{height} mask needs {expected} packed bytes, found {len(data)}")
    bits = np.unpackbits(np.frombuffer(data, np.uint8), count=height * width)
    return bits.astype(bool).reshape(height, width)
