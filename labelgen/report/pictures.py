"""The picture of one labelled pair (``labelgen inspect --png``): the image, the depth recomputed from the
dataset, the flow and the masks, each panel with its key."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from labelgen.errors import LabelgenError
from labelgen.shards import flow_to_rgb
from labelgen.shards.preview import flow_key

VALID_COLOUR, DYNAMIC_COLOUR = (0, 200, 0), (230, 0, 0)  # mask overlays, RGB


def _overlay(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    rgb[mask] = (0.5 * rgb[mask] + 0.5 * np.array(colour)).astype(np.uint8)
    return rgb


def pair_picture(record, depth: np.ndarray | None) -> np.ndarray:
    """:func:`pair_figure` as one (h, w, 3) uint8 RGB picture."""
    import matplotlib.pyplot as plt

    fig = pair_figure(record, depth)
    fig.canvas.draw()
    picture = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return picture


def pair_figure(record, depth: np.ndarray | None):
    """The matplotlib figure of a pair, each panel titled and followed by its key:

    previous image | depth of the previous frame with a colour bar in metres (or a note when the dataset
    cannot be opened) / flow in the Middlebury colours with the colour-wheel key and its largest
    magnitude | the valid (green) and dynamic (red) masks on the image with their legend.
    depth: (H, W) m at any resolution (resized here), non-finite or <= 0 where unknown.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = record.valid.shape
    fig = plt.figure(figsize=(2 * w / 100 * 1.25, 2 * h / 100 + 1.3), dpi=100, layout="constrained")
    grid = fig.add_gridspec(2, 4, width_ratios=[1, 0.16, 1, 0.34])
    axes = [[fig.add_subplot(grid[row, col]) for col in range(4)] for row in range(2)]
    for ax in (a for row in axes for a in row):
        ax.set_axis_off()
    (image_ax, _, depth_ax, bar_ax), (flow_ax, key_ax, mask_ax, legend_ax) = axes
    image_ax.imshow(record.image_prev, cmap="gray", vmin=0, vmax=255)
    image_ax.set_title(f"previous image (frame {record.index_prev})", fontsize=9)
    _depth_panel(fig, depth_ax, bar_ax, depth, record)
    _flow_panel(flow_ax, key_ax, record)
    _mask_panel(mask_ax, legend_ax, record)
    verdict = "valid" if record.valid_pair else f"REJECTED: {record.reject_reason}"
    fig.suptitle(f"{record.dataset} {record.sequence}, pair {record.index_prev} -> {record.index_cur}: {verdict}")
    return fig


def _depth_panel(fig, ax, bar_ax, depth: np.ndarray | None, record) -> None:
    import matplotlib

    h, w = record.valid.shape
    if depth is None:
        ax.imshow(np.zeros((h, w)), cmap="gray", vmin=0, vmax=1)
        ax.text(0.5, 0.5, "depth: dataset not available", color="white", ha="center", va="center",
                transform=ax.transAxes)  # fmt: skip
        ax.set_title("depth (recomputed from the dataset)", fontsize=9)
        return
    d = cv2.resize(
        np.nan_to_num(depth, nan=0.0, posinf=0.0).astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST
    )
    known = d > 0
    far = float(np.percentile(d[known], 95)) if known.any() else 1.0
    cmap = matplotlib.colormaps["turbo_r"].with_extremes(bad="black")
    image = ax.imshow(np.ma.masked_where(~known, d), cmap=cmap, vmin=0.0, vmax=max(far, 1e-3))
    ax.set_title(f"depth of frame {record.index_prev} (black: unknown)", fontsize=9)
    cax = bar_ax.inset_axes([0.0, 0.0, 0.16, 1.0])
    fig.colorbar(image, cax=cax, extend="max").set_label("depth (m)", fontsize=8)
    cax.tick_params(labelsize=7)


def _flow_panel(ax, key_ax, record) -> None:
    flow = record.flow.astype(np.float32)
    ok = record.valid & np.isfinite(flow).all(axis=-1)
    largest = float(np.linalg.norm(flow[ok], axis=-1).max()) if ok.any() else 0.0
    ax.imshow(flow_to_rgb(flow, record.valid))
    ax.set_title(f"flow {record.index_prev} -> {record.index_cur} (black: no label)", fontsize=9)
    key, inside = flow_key()
    key_ax.imshow(np.dstack([key, np.where(inside, 255, 0).astype(np.uint8)]))
    key_ax.set_title("direction\n(u right, v down)", fontsize=7)
    rim = f"rim = largest |flow|\n{largest:.1f} px" if largest > 0 else "no valid flow"
    key_ax.text(0.5, -0.08, rim, ha="center", va="top", fontsize=8, transform=key_ax.transAxes)


def _mask_panel(ax, legend_ax, record) -> None:
    from matplotlib.patches import Patch

    ax.imshow(_overlay(_overlay(record.image_prev, record.valid, VALID_COLOUR), record.dynamic, DYNAMIC_COLOUR))
    ax.set_title("masks", fontsize=9)
    handles = [
        Patch(color=np.array(VALID_COLOUR) / 255, label=f"valid flow\n{100 * record.valid.mean():.1f} %"),
        Patch(color=np.array(DYNAMIC_COLOUR) / 255, label=f"dynamic\n{100 * record.dynamic.mean():.1f} %"),
    ]
    legend_ax.legend(handles=handles, loc="center left", fontsize=8, frameon=False)


def recompute_depth(folder: Path, record) -> np.ndarray | None:
    """Depth of the pair's previous frame, recomputed from the dataset named in the folder's config.json.

    Shards do not store depth; None (with the reason logged) when the dataset cannot be opened.
    """
    config = Path(folder) / "config.json"
    if not config.is_file():
        return None
    saved = json.loads(config.read_text())
    from labelgen.config import RunConfig
    from labelgen.core.configtree import build
    from labelgen.pipeline import frame_geometry
    from labelgen.readers import open_sequence

    options = {k: (None if v == "None" else Path(v)) for k, v in saved.get("reader_options", {}).items()}
    try:
        cfg = build(RunConfig, saved["config"])
        key = saved.get("sequence_keys", {}).get(record.sequence, record.sequence)
        reader = open_sequence(saved["dataset"], saved["root"], key, **options, colour=cfg.colour)
        return frame_geometry(reader[record.index_prev], cfg.labels).depth
    except LabelgenError as exc:
        logging.getLogger(__name__).warning("depth panel left empty: %s", exc)
        return None
