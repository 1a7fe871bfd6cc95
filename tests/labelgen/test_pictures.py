"""Pictures: the pair mosaic of `labelgen inspect --png` (panel titles, depth colour bar, flow key, mask
legend), the flow colour-wheel key, and the start marker of the label trajectory plot."""

from __future__ import annotations

import dataclasses

import matplotlib
import numpy as np
from figures import captured_figures

from labelgen.core import se3
from labelgen.report import pictures, trajectory
from labelgen.shards import PairLabel, flow_to_rgb
from labelgen.shards.preview import flow_key

matplotlib.use("Agg")
H, W = 48, 160


def pair(valid_pair: bool = True) -> PairLabel:
    """Flow (3, 4) px everywhere but one valid pixel of (6, 8) px (the largest valid magnitude: 10 px) and
    one pixel without a label of (100, 0) px."""
    rng = np.random.default_rng(0)
    flow = np.tile(np.array([3, 4], np.float16), (H, W, 1))
    flow[5, 100], flow[5, 7] = (6, 8), (100, 0)
    valid = np.ones((H, W), bool)
    valid[:, :40] = False  # a quarter without labels
    dynamic = np.zeros((H, W), bool)
    dynamic[:12, 80:] = True  # 12.5 %
    image = rng.integers(0, 256, (H, W), dtype=np.uint8)
    T = se3.exp(np.array([0, 0.01, 0, 0, 0, 1.0]))
    return PairLabel(
        dataset="synthetic", sequence="s", index_prev=4, index_cur=5, t_prev_ns=4, t_cur_ns=5, T_prev_cur=T,
        se3=se3.log(T), valid_pair=valid_pair, reject_reason=None if valid_pair else "fitness 0.1 < 0.3",
        fitness=0.9, inlier_rmse=0.01, inliers=1000, flow=flow, valid=valid, dynamic=dynamic, image_prev=image,
        image_cur=image, imu_t_ns=None, imu_gyro=None, imu_accel=None, imu_valid=None, T_cam_imu=None,
        gt_T_prev_cur=None,
    )  # fmt: skip


def texts(fig) -> list[str]:
    return [t.get_text() for t in fig.findobj(matplotlib.text.Text)]


def test_pair_figure_titles_every_panel_and_keys_depth_flow_and_masks():
    depth = np.linspace(2.0, 40.0, 2 * H * 2 * W).reshape(2 * H, 2 * W)  # another resolution: resized
    depth[0, 0] = np.nan
    fig = pictures.pair_figure(pair(), depth)
    titles = [ax.get_title() for ax in fig.axes]
    for title in ("previous image (frame 4)", "depth of frame 4 (black: unknown)", "masks"):
        assert title in titles, titles
    assert "flow 4 -> 5 (black: no label)" in titles
    assert fig.texts[0].get_text() == "synthetic s, pair 4 -> 5: valid"
    insets = [child for ax in fig.axes for child in ax.child_axes]
    bar = next(ax for ax in insets if ax.get_ylabel() == "depth (m)")  # the colour bar, in metres
    top = bar.get_ylim()[1]
    assert 36 < top < 40  # the 95th percentile of the depth: the rest is the 'extend' arrow
    all_text = texts(fig)
    assert "rim = largest |flow|\n10.0 px" in all_text
    legend = next(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == ["valid flow\n75.0 %", "dynamic\n12.5 %"]
    colours = [tuple(np.round(np.array(p.get_facecolor()[:3]) * 255)) for p in legend.get_patches()]
    assert colours == [pictures.VALID_COLOUR, pictures.DYNAMIC_COLOUR]


def test_pair_picture_without_depth_says_so_and_names_the_rejection():
    fig = pictures.pair_figure(pair(valid_pair=False), None)
    assert "depth: dataset not available" in texts(fig)
    assert fig.texts[0].get_text() == "synthetic s, pair 4 -> 5: REJECTED: fitness 0.1 < 0.3"
    picture = pictures.pair_picture(pair(), None)
    assert picture.dtype == np.uint8 and picture.ndim == 3 and picture.shape[2] == 3
    assert picture.shape[1] > 2 * W and picture.shape[0] > 2 * H


def test_flow_key_is_the_colour_wheel_of_the_flow_pictures():
    key, inside = flow_key(65)
    assert inside[32, 32] and not inside[0, 0] and inside[32, 64] and not inside[64, 64]
    assert key[32, 32].tolist() == [255, 255, 255]  # no motion: white
    rim = np.array([[[32, 0], [0, 32], [-32, 0], [0, -32]]], np.float32)  # right, down, left, up
    expected = flow_to_rgb(rim, max_flow=32.0)[0]
    assert np.array_equal(key[[32, 64, 32, 0], [64, 32, 0, 32]], expected)


def test_label_trajectory_plot_marks_the_start(tmp_path, monkeypatch):
    from labelgen.shards import SCHEMA_VERSION, ShardInfo, write_shard

    first = pair()
    second = dataclasses.replace(first, index_prev=5, index_cur=6, t_prev_ns=5, t_cur_ns=6)
    calibration = {"K": np.eye(3).tolist(), "baseline": 0.5, "source_size": [W, H], "training_size": [W, H]}
    info = ShardInfo(SCHEMA_VERSION, "0", {}, calibration, "synthetic", "s", 5, 6, 2, "mcap")
    write_shard(tmp_path / "s.mcap", [first, second], info)
    saved = captured_figures(monkeypatch)
    trajectory.plot_trajectory(tmp_path, None, tmp_path / "traj.png")
    (ax,) = saved[0].axes
    start = next(line for line in ax.get_lines() if line.get_label() == "start (frame 4)")
    assert (start.get_xdata()[0], start.get_ydata()[0]) == (0.0, 0.0)
    assert (tmp_path / "traj.png").stat().st_size > 1000
