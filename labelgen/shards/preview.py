"""Human-viewable renderings of labels: the Middlebury flow colour wheel and its key."""

from __future__ import annotations

import numpy as np

from labelgen.shards.codec import float16_to_float32

# Middlebury colour wheel (Baker et al., "A Database and Evaluation Methodology
# for Optical Flow", IJCV 2011): segment length, channel held at 255, channel
# ramped, ramp rising; red -> yellow -> green -> cyan -> blue -> magenta -> red.
_SEGMENTS = ((15, 0, 1, True), (6, 1, 0, False), (4, 1, 2, True), (11, 2, 1, False), (13, 2, 0, True), (6, 0, 2, False))


def colour_wheel() -> np.ndarray:
    """(55, 3) float64 RGB in [0, 255], hue by hue around the wheel."""
    rows = []
    for n, full, ramp_channel, rising in _SEGMENTS:
        seg = np.zeros((n, 3))
        ramp = np.floor(255 * np.arange(n) / n)
        seg[:, full] = 255
        seg[:, ramp_channel] = ramp if rising else 255 - ramp
        rows.append(seg)
    return np.concatenate(rows)


_WHEEL = colour_wheel()
_WHEEL_CLOSED = np.ascontiguousarray(np.concatenate([_WHEEL, _WHEEL[:1]]).T, np.float32)  # (3, 56): entry 55 is entry 0


def flow_to_rgb(flow: np.ndarray, valid: np.ndarray | None = None, max_flow: float | None = None) -> np.ndarray:
    """Colour-code optical flow the Middlebury way: hue is direction, saturation is magnitude.

    flow: (h, w, 2) px (u right, v down), any float dtype; valid: (h, w) bool
    or None (all finite pixels). max_flow: the magnitude drawn fully
    saturated (px); None takes the largest valid magnitude. Zero flow is
    white, +u red, +v yellow-orange, -u cyan-blue, -v violet; magnitudes above
    max_flow are darkened; invalid or non-finite pixels are black.
    Returns (h, w, 3) uint8 RGB.
    """
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (h, w, 2), found {flow.shape}")
    if max_flow is not None and not max_flow > 0:
        raise ValueError(f"max_flow must be positive, found {max_flow}")
    import cv2  # here: reading shards needs no OpenCV (a trainer machine may have none)

    if flow.dtype == np.float16:  # a shard's flow
        flow = float16_to_float32(flow)
    u, v = flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32)  # float32: a preview
    ok = np.isfinite(u) & np.isfinite(v)
    if valid is not None:
        ok &= valid

    # only the pixels drawn (the others stay black); OpenCV's angle, good to about 0.3 deg, instead of
    # numpy's arctan2: 2.9 against 4.6 ms a 640x192 preview, a colour channel 1 of 255 off on 0.2 % of pixels
    rad, angle = (x.ravel() for x in cv2.cartToPolar(u[ok], v[ok]))  # angle in [0, 2 pi) from +u towards +v
    scale = float(max_flow) if max_flow is not None else max(float(rad.max(initial=0.0)), 1e-9)
    rad /= np.float32(scale)
    n = len(_WHEEL)
    fk = angle * np.float32((n - 1) / (2 * np.pi))  # in [0, n - 1]: +u (angle 0) is the wheel's red
    k0 = np.clip(np.floor(fk).astype(np.intp), 0, n - 1)
    k1 = k0 + 1  # on the closed wheel: (k0 + 1) % n costs more than the colour
    f = fk - k0.astype(np.float32)
    g = 1 - f
    inside = rad <= 1
    out = np.zeros((*ok.shape, 3), np.uint8)
    for c in range(3):  # channel by channel: an (n, 3) float array costs more than the arithmetic
        wheel = _WHEEL_CLOSED[c]
        col = (g * wheel[k0] + f * wheel[k1]) * np.float32(1 / 255)  # in [0, 1]
        col = np.where(inside, 1 - rad * (1 - col), col * np.float32(0.75))
        out[..., c][ok] = np.clip(np.floor(np.float32(255) * col), 0, 255)  # float32 rounding can dip below 0
    return out


def flow_key(size: int = 65) -> tuple[np.ndarray, np.ndarray]:
    """The key of :func:`flow_to_rgb`: a (size, size, 3) uint8 RGB disc, each pixel coloured as the flow
    from the centre to it with the rim at max_flow (u right, v down as in an image), and the (size, size)
    bool mask of the disc."""
    radius = (size - 1) / 2
    v, u = np.mgrid[0:size, 0:size] - radius  # [size x size] each, px from the centre
    inside = np.hypot(u, v) <= radius
    rgb = flow_to_rgb(np.stack([u, v], axis=-1), inside, max_flow=radius)
    return rgb, inside
