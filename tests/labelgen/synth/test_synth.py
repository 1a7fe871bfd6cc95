"""Exactness of the synthetic world: flow, disparity and IMU against the written ground truth."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from labelgen.core.geometry import inv_T, rotation_angle_deg
from labelgen.core.imu import integrate
from labelgen.errors import ConfigError
from labelgen.readers import open_sequence
from labelgen.synth.config import SynthConfig
from labelgen.synth.frame import FrameRenderer
from labelgen.synth.sequence import render_once, render_sequence

# KITTI field of view at a quarter of the resolution keeps the tests fast.
SMALL_KITTI = dict(
    frames=4, width=310, height=94, fx=179.714, fy=179.714, cx=151.8, cy=46.3, moving=3, imu_noise=False, seed=7
)
SMALL_EUROC = dict(
    frames=4, width=188, height=120, fx=108.8, fy=108.8, cx=91.9, cy=63.1, moving=2, imu_noise=False, seed=5
)


def at_size(small: dict, width: int, height: int) -> dict:
    """small at width x height, the preset's intrinsics scaled to that size (SynthConfig.preset)."""
    return {**{k: v for k, v in small.items() if k not in ("fx", "fy", "cx", "cy")}, "width": width, "height": height}


@pytest.fixture(scope="module")
def kitti_seq(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    render_sequence(SynthConfig.preset("kitti", **SMALL_KITTI), root / "k")
    return root


@pytest.fixture(scope="module")
def euroc_seq(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    render_sequence(SynthConfig.preset("euroc", **SMALL_EUROC), root / "e")
    return root


def ego_flow(depth: np.ndarray, K: np.ndarray, T_next_cur: np.ndarray) -> np.ndarray:
    """Flow of every pixel if the scene were static: back-project, move, project (H, W, 2)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    X = np.where(np.isfinite(depth)[..., None], depth[..., None].astype(np.float64), 1.0) * rays
    Y = X @ T_next_cur[:3, :3].T + T_next_cur[:3, 3]
    uv = (Y @ K.T)[..., :2] / Y[..., 2:3]
    return uv - np.stack([u, v], -1)


def static_flow_error(reader, k: int) -> tuple[float, int, float]:
    """Max |written flow - ego flow| over static pixels, their count, and the max on dynamic pixels."""
    truth = reader.truth(k)
    T_next_cur = inv_T(reader[k + 1].T_world_cam) @ reader[k].T_world_cam
    expected = ego_flow(truth.depth, reader.K, T_next_cur)
    static = np.isfinite(truth.depth) & ~truth.dynamic
    err = np.linalg.norm(truth.flow - expected, axis=-1)
    dyn = err[truth.dynamic & np.isfinite(truth.depth)]
    return float(err[static].max()), int(static.sum()), float(dyn.max()) if dyn.size else 0.0


def test_static_flow_is_projection_of_depth_moved_by_gt_pose(kitti_seq):
    reader = open_sequence("synthetic", kitti_seq, "k")
    worst, dynamic_max = 0.0, 0.0
    for k in range(len(reader) - 1):
        err, n, dyn = static_flow_error(reader, k)
        assert n > 0.5 * reader.truth(k).depth.size
        worst, dynamic_max = max(worst, err), max(dynamic_max, dyn)
    assert worst < 0.01
    # moving cars really move: their true flow departs from the ego-motion flow
    assert dynamic_max > 1.0


def test_euroc_layout_flow_through_rectification_and_interpolated_gt(euroc_seq):
    reader = open_sequence("synthetic", euroc_seq, "e")
    assert reader.baseline == pytest.approx(0.110, abs=1e-6)
    assert np.allclose(reader.K, SynthConfig.preset("euroc", **SMALL_EUROC).K, atol=1e-4)
    # the 200 Hz body ground truth is interpolated at frame times; measured error ~2e-4 px
    worst = max(static_flow_error(reader, k)[0] for k in range(len(reader) - 1))
    assert worst < 0.01


def test_disparity_is_f_b_over_depth(kitti_seq):
    reader = open_sequence("synthetic", kitti_seq, "k")
    truth = reader.truth(1)
    finite = np.isfinite(truth.depth)
    f_b = reader.K[0, 0] * reader.baseline
    assert np.allclose(truth.disparity[finite], f_b / truth.depth[finite].astype(np.float64), rtol=1e-6)
    assert np.all(truth.disparity[~finite] == 0)
    assert (~finite).any(), "the sky should be visible"


def _integration_errors(reader) -> tuple[float, float]:
    """Worst rotation (deg) and position (m) error integrating each frame interval's IMU."""
    state = reader.imu_state()
    T_gt_world = reader.T_gt_world
    worst_r, worst_t = 0.0, 0.0
    for k in range(1, len(reader)):
        prev, cur = reader[k - 1], reader[k]
        T0 = inv_T(T_gt_world) @ prev.T_world_cam @ reader.T_cam_imu
        T1 = inv_T(T_gt_world) @ cur.T_world_cam @ reader.T_cam_imu
        v0 = np.array([np.interp(prev.t_ns, state[:, 0], state[:, 8 + i]) for i in range(3)])
        imu = cur.imu
        assert imu is not None and imu.valid
        assert imu.t_ns[0] == prev.t_ns and imu.t_ns[-1] == cur.t_ns
        R, _, p = integrate(imu.t_ns / 1e9, imu.gyro, imu.accel, T0[:3, :3], v0, T0[:3, 3])
        worst_r = max(worst_r, rotation_angle_deg(R.T @ T1[:3, :3]))
        worst_t = max(worst_t, float(np.linalg.norm(p - T1[:3, 3])))
    return worst_r, worst_t


def test_noise_free_imu_integrates_to_gt_relative_pose_kitti(kitti_seq):
    reader = open_sequence("synthetic", kitti_seq, "k")
    assert reader.T_cam_imu is not None and not np.allclose(reader.T_cam_imu, np.eye(4), atol=0.05)
    rot, trans = _integration_errors(reader)
    assert rot < 0.01 and trans < 1e-3


def test_noise_free_imu_integrates_to_gt_relative_pose_euroc(euroc_seq):
    rot, trans = _integration_errors(open_sequence("synthetic", euroc_seq, "e"))
    assert rot < 0.01 and trans < 1e-3


def test_imu_noise_and_bias_are_written_and_nonzero(tmp_path):
    cfg = SynthConfig.preset("kitti", **{**at_size(SMALL_KITTI, 64, 32), "imu_noise": True, "frames": 2})
    render_sequence(cfg, tmp_path / "n")
    reader = open_sequence("synthetic", tmp_path, "n")
    state = reader.imu_state()
    assert np.allclose(state[0, 11:14], [0.002, -0.001, 0.0015], atol=1e-3)
    assert np.ptp(state[:, 14]) > 0  # accelerometer bias random walk moves
    assert reader[1].imu is not None and reader[1].imu.valid


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != "meta.json":
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_output_is_deterministic_for_a_seed(tmp_path):
    cfg = SynthConfig.preset("kitti", **{**SMALL_KITTI, "frames": 2, "imu_noise": True})
    render_sequence(cfg, tmp_path / "a")
    render_sequence(cfg, tmp_path / "b", workers=2)
    render_sequence(SynthConfig.preset("kitti", **{**SMALL_KITTI, "frames": 2, "seed": 8}), tmp_path / "c")
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_render_once_renders_a_config_once_and_another_again(tmp_path):
    tiny = {**at_size(SMALL_KITTI, 64, 32), "frames": 2}
    cfg, other = SynthConfig.preset("kitti", **tiny), SynthConfig.preset("kitti", **{**tiny, "seed": 8})
    said = []
    assert render_once(cfg, tmp_path / "s", say=said.append)
    assert said == ["rendering s: 2 frames (kitti) ..."] and (tmp_path / "s" / "meta.json").is_file()
    assert not render_once(cfg, tmp_path / "s", say=said.append) and len(said) == 1
    assert render_once(other, tmp_path / "s", say=said.append) and len(said) == 2


@pytest.mark.parametrize("layout", ["kitti", "kitti-raw", "euroc"])
def test_a_shorter_rendering_over_a_longer_one_leaves_nothing_of_it(tmp_path, layout):
    small = SMALL_EUROC if layout == "euroc" else SMALL_KITTI
    tiny = at_size(small, 64, 40)
    render_sequence(SynthConfig.preset(layout, **{**tiny, "frames": 4}), tmp_path / "s")
    render_sequence(SynthConfig.preset(layout, **{**tiny, "frames": 2, "seed": 8}), tmp_path / "s")
    assert len(list((tmp_path / "s" / "truth").glob("*.npz"))) == 2
    assert len(list((tmp_path / "s").rglob("*.png"))) == 2 * 2  # two frames, left and right
    assert len(open_sequence("synthetic", tmp_path, "s")) == 2


def test_rendering_into_a_folder_of_other_files_is_refused_and_keeps_them(tmp_path):
    tiny = {**at_size(SMALL_KITTI, 64, 32), "frames": 2}
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"notes\.txt, which no rendering writes"):
        render_sequence(SynthConfig.preset("kitti", **tiny), tmp_path / "s")
    assert (tmp_path / "s" / "notes.txt").read_text() == "mine"


def test_follows_a_real_kitti_trajectory(realdata, tmp_path):
    poses_file = realdata / "kitti-odom-eval" / "poses" / "05.txt"
    cfg = SynthConfig.preset("kitti", **{**at_size(SMALL_KITTI, 64, 32), "frames": 5, "trajectory": str(poses_file)})
    render_sequence(cfg, tmp_path / "f")
    reader = open_sequence("synthetic", tmp_path, "f")
    kitti = np.loadtxt(poses_file, max_rows=20).reshape(-1, 3, 4)
    kitti = np.concatenate([kitti, np.tile([[[0, 0, 0, 1.0]]], (len(kitti), 1, 1))], axis=1)
    first = 5  # frame 0 is at 0.5 s on the 10 Hz pose grid
    for k in range(1, 5):
        ours = inv_T(reader[k - 1].T_world_cam) @ reader[k].T_world_cam
        theirs = inv_T(kitti[first + k - 1]) @ kitti[first + k]
        assert np.allclose(ours, theirs, atol=1e-6)


@pytest.fixture(scope="module")
def highway_seq(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    render_sequence(SynthConfig.preset("kitti", **{**SMALL_KITTI, "scene": "highway"}), root / "h")
    return root


def test_highway_scene_is_open_road_at_speed_with_exact_flow(highway_seq):
    reader = open_sequence("synthetic", highway_seq, "h")
    meta = reader.meta
    assert meta["config"]["scene"] == "highway" and meta["config"]["speed"] == 25.0
    kinds = set(meta["objects"].values())
    assert {"rail", "rail_post", "barrier", "tree", "car_moving"} <= kinds and "facade" not in kinds
    assert 2.0 < meta["mean_speed_m_per_frame"] < 3.0  # 25 m/s at 10 Hz, +-20 % speed changes
    worst = max(static_flow_error(reader, k)[0] for k in range(len(reader) - 1))
    assert worst < 0.01
    truth = reader.truth(0)
    near = np.isfinite(truth.depth) & (truth.depth < 30.0)
    assert near.mean() < 0.5  # few near features: road, rails; most of the view is far or sky


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"scene": "desert"}, "unknown scene 'desert'; expected one of: street, highway")],
)
def test_bad_scene_is_named(overrides, message):
    with pytest.raises(ConfigError, match=message):
        SynthConfig.preset("kitti", **overrides).validate()


def test_euroc_layout_has_no_highway():
    with pytest.raises(ConfigError, match="euroc layout renders a room"):
        SynthConfig.preset("euroc", scene="highway").validate()


def test_aperiodic_materials_do_not_repeat_at_their_tile():
    # A single tileable layer repeats every tile; at highway speeds (2-3 m per frame) that fooled the tracker.
    from labelgen.synth.render import _MAT, Renderer
    from labelgen.synth.scene import MATERIAL_IDS, MeshBuilder, Scene, box

    b = MeshBuilder()
    b.add(*box((1.0, 1.0, 1.0), np.eye(4)), "asphalt", 1)
    renderer = Renderer(Scene(b.arrays(), (), {1: "road"}), SynthConfig().K, (64, 32), seed=0)
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(0, 50, 200), rng.uniform(-5, 5, 200), np.zeros(200)])
    n = np.tile([0.0, 0.0, 1.0], (200, 1))
    z = np.full(200, 3.0)
    for name, repeats in (("asphalt", True), ("open_asphalt", False)):
        props = _MAT[np.full(200, MATERIAL_IDS[name])]
        tile = props[0, 4]
        a = renderer._texture(p, n, z, props)
        shifted = renderer._texture(p + [tile, 0.0, 0.0], n, z, props)
        assert np.allclose(a, shifted, atol=1e-4) == repeats, name


def test_hard_movers_are_added_only_when_asked_and_the_truck_fills_a_quarter():
    small = dict(frames=3, width=310, height=94, fx=179.7, fy=179.7, cx=151.8, cy=46.3, moving=2, seed=1)
    default = FrameRenderer.from_config(SynthConfig.preset("kitti", **small))
    hard = FrameRenderer.from_config(SynthConfig.preset("kitti", movers="hard", **small))
    kinds = hard.renderer.scene.kinds
    assert len(hard.renderer.scene.movers) == len(default.renderer.scene.movers) + 3
    assert {"truck_moving", "car_crossing"} <= set(
        kinds.values()
    ) and "truck_moving" not in default.renderer.scene.kinds.values()
    frame = hard.render(0)
    truck = [k for k, v in kinds.items() if v == "truck_moving"]
    assert np.isin(frame.object_id, truck).mean() > 0.25  # a quarter of the image (31 % at 1226x370)
