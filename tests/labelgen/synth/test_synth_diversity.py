"""What varies between synthetic sequences: IMU biases, speed profiles and ranges, camera-IMU extrinsics,
the camera at another size; and a rendering never clears a folder it did not make."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from labelgen.cli import main
from labelgen.core.geometry import inv_T, rotation_angle_deg
from labelgen.core.imu import integrate
from labelgen.errors import ConfigError
from labelgen.readers import open_sequence
from labelgen.synth import draws
from labelgen.synth import trajectory as traj_mod
from labelgen.synth.config import SynthConfig
from labelgen.synth.imu import ideal_imu
from labelgen.synth.layouts import rig_T_cam_imu
from labelgen.synth.sequence import already_rendered, clear_previous, render_sequence
from labelgen.synth.world import make_trajectory

# The presets' cameras scaled to 64 pixels wide (width/height without intrinsics scale them).
TINY = {"width": 64, "height": 32, "moving": 1, "seed": 7}
TINY_EUROC = {"width": 64, "height": 40, "moving": 1, "seed": 5}


def tiny(layout: str, **overrides) -> SynthConfig:
    return SynthConfig.preset(layout, **{**(TINY_EUROC if layout == "euroc" else TINY), **overrides})


def synth(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["synth", *args, "-j", "1"])
    return result.exit_code, result.output


def integration_errors(reader) -> tuple[float, float]:
    """Worst rotation (deg) and position (m) error integrating each frame interval's noise-free IMU from
    the true IMU state, with the reader's T_cam_imu."""
    state = reader.imu_state()
    worst_r, worst_t = 0.0, 0.0
    for k in range(1, len(reader)):
        prev, cur = reader[k - 1], reader[k]
        T0 = inv_T(reader.T_gt_world) @ prev.T_world_cam @ reader.T_cam_imu
        T1 = inv_T(reader.T_gt_world) @ cur.T_world_cam @ reader.T_cam_imu
        v0 = np.array([np.interp(prev.t_ns, state[:, 0], state[:, 8 + i]) for i in range(3)])
        R, _, p = integrate(cur.imu.t_ns / 1e9, cur.imu.gyro, cur.imu.accel, T0[:3, :3], v0, T0[:3, 3])
        worst_r = max(worst_r, rotation_angle_deg(R.T @ T1[:3, :3]))
        worst_t = max(worst_t, float(np.linalg.norm(p - T1[:3, 3])))
    return worst_r, worst_t


# --- IMU biases ----------------------------------------------------------------------------------


def test_the_default_biases_are_the_fixed_rig_and_a_random_draw_follows_the_seed():
    assert draws.imu_noise(SynthConfig()).gyro_bias0 == (0.002, -0.001, 0.0015)
    assert draws.imu_noise(SynthConfig()).accel_bias0 == (0.05, -0.03, 0.04)
    assert draws.imu_noise(SynthConfig(imu_noise=False)).gyro_bias0 == (0.0, 0.0, 0.0)
    drawn = [draws.imu_noise(SynthConfig(seed=s, gyro_bias_max=0.004, accel_bias_max=0.1)) for s in range(200)]
    gyro = np.array([n.gyro_bias0 for n in drawn])
    accel = np.array([n.accel_bias0 for n in drawn])
    assert np.linalg.norm(gyro, axis=1).max() <= 0.004 and np.linalg.norm(gyro, axis=1).max() > 0.0039
    assert np.linalg.norm(accel, axis=1).max() <= 0.1 and np.linalg.norm(accel, axis=1).min() < 0.01
    assert np.all(np.abs(gyro.mean(axis=0)) < 0.0006)  # no preferred direction
    again = draws.imu_noise(SynthConfig(seed=3, gyro_bias_max=0.004, accel_bias_max=0.1))
    assert again == drawn[3] and drawn[3] != drawn[4]
    # drawing the accelerometer's bias does not move the gyro's
    assert draws.imu_noise(SynthConfig(seed=3, gyro_bias_max=0.004)).gyro_bias0 == drawn[3].gyro_bias0


def test_a_perfect_imu_takes_no_bias():
    with pytest.raises(ConfigError, match=r"a perfect IMU \(--no-imu-noise\) has no bias"):
        SynthConfig(imu_noise=False, gyro_bias=(0.01, 0.0, 0.0)).validate()


@pytest.mark.parametrize("layout", ["kitti", "euroc"])
def test_given_biases_reach_meta_summary_truth_and_readings(tmp_path, layout):
    gyro, accel = (0.004, -0.003, 0.001), (-0.2, 0.1, 0.15)
    code, output = synth(
        "--out", str(tmp_path / "s"), "--layout", layout, "--frames", "6", "--width", "64", "--height", "40",
        "--gyro-bias=0.004,-0.003,0.001", "--accel-bias=-0.2,0.1,0.15", "--moving", "0", "--seed", "4",
    )  # fmt: skip
    assert code == 0, output
    assert "gyro (+0.00400, -0.00300, +0.00100) rad/s, accel (-0.20000, +0.10000, +0.15000) m/s^2" in output
    reader = open_sequence("synthetic", tmp_path, "s")
    assert reader.meta["gyro_bias0"] == list(gyro) and reader.meta["accel_bias0"] == list(accel)
    state = reader.imu_state()  # t_ns, p, q, v, gyro bias, accel bias
    assert np.allclose(state[0, 11:14], gyro, atol=2e-5) and np.allclose(state[0, 14:17], accel, atol=2e-3)
    # each written reading is the ideal one plus the written bias plus white noise: the truth's biases are
    # the ones the readings carry, sample by sample
    cfg = SynthConfig(**{**reader.meta["config"], "gyro_bias": gyro, "accel_bias": accel})
    traj = make_trajectory(cfg)
    t_ns = np.concatenate([f.imu.t_ns[1:-1] for f in (reader[k] for k in range(1, len(reader)))])
    gyro_read = np.concatenate([f.imu.gyro[1:-1] for f in (reader[k] for k in range(1, len(reader)))])
    accel_read = np.concatenate([f.imu.accel[1:-1] for f in (reader[k] for k in range(1, len(reader)))])
    rows = np.searchsorted(state[:, 0], t_ns)
    assert np.array_equal(state[rows, 0], t_ns)
    ideal_gyro, ideal_accel = ideal_imu(traj, reader.T_cam_imu, (t_ns - reader.meta["clock_ns"]) / 1e9)
    gyro_white = gyro_read - ideal_gyro - state[rows, 11:14]
    accel_white = accel_read - ideal_accel - state[rows, 14:17]
    rate = cfg.imu_rate_hz
    assert np.abs(gyro_white.mean(axis=0)).max() < 4 * 1.7e-4 * np.sqrt(rate / len(t_ns))
    assert np.std(gyro_white) == pytest.approx(1.6968e-4 * np.sqrt(rate), rel=0.2)
    assert np.std(accel_white) == pytest.approx(2.0e-3 * np.sqrt(rate), rel=0.2)
    if layout == "euroc":  # the ASL ground truth carries the same biases
        gt = np.loadtxt(tmp_path / "s" / "mav0" / "state_groundtruth_estimate0" / "data.csv", delimiter=",")
        assert np.allclose(gt[:, 11:17], state[:, 11:17], atol=1e-9)


def test_a_random_bias_is_drawn_per_seed_on_the_command_line(tmp_path):
    biases = []
    for seed in ("1", "1", "2"):
        out = tmp_path / f"s{len(biases)}"
        code, output = synth("--out", str(out), "--frames", "2", "--width", "64", "--height", "32",
                             "--gyro-bias", "random:0.004", "--accel-bias", "random:0.1", "--seed", seed)  # fmt: skip
        assert code == 0, output
        meta = json.loads((out / "meta.json").read_text())
        assert meta["config"]["gyro_bias_max"] == 0.004 and meta["config"]["accel_bias_max"] == 0.1
        biases.append((meta["gyro_bias0"], meta["accel_bias0"]))
        assert np.linalg.norm(meta["gyro_bias0"]) <= 0.004 and np.linalg.norm(meta["accel_bias0"]) <= 0.1
    assert biases[0] == biases[1] and biases[0] != biases[2]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--gyro-bias", "0.1,0.2"], "Invalid value for '--gyro-bias': expected 3 comma-separated numbers"),
        (["--accel-bias", "random:x"], "Invalid value for '--accel-bias': expected 1 comma-separated numbers"),
        (["--speed", "random:4"], "Invalid value for '--speed': expected random:LO-HI"),
        (["--speed", "random:9-4"], "speed range: expected LO-HI with 0 <= LO <= HI m/s, found 9-4"),
        (["--extrinsic-jitter", "2"], "Invalid value for '--extrinsic-jitter': expected 2 comma-separated numbers"),
        (["--speed-profile", "ramp", "--layout", "euroc"], "a speed profile needs the 'car' trajectory"),
        (["--gyro-bias", "random:0.01", "--no-imu-noise"], "a perfect IMU (--no-imu-noise) has no bias"),
    ],
)
def test_bad_variation_options_are_one_line(tmp_path, args, message):
    code, output = synth("--out", str(tmp_path / "s"), "--frames", "2", *args)
    assert code != 0 and message in output and "Traceback" not in output
    assert not (tmp_path / "s").exists()


# --- speed --------------------------------------------------------------------------------------


def _stops(speed: np.ndarray, dt: float) -> list[float]:
    """Lengths (s) of the runs where the speed is exactly 0."""
    runs, length = [], 0
    for still in speed == 0.0:
        if still:
            length += 1
        elif length:
            runs.append(length * dt)
            length = 0
    return runs + ([length * dt] if length else [])


def test_stop_and_go_stops_dead_several_times_and_peaks_at_the_speed():
    traj = traj_mod.car_profiled(120.0, 20.0, "stop-and-go", seed=3)
    t = np.arange(0.0, 120.0, 0.01)
    speed = np.linalg.norm(traj.velocity(t), axis=1)
    stops = _stops(speed, 0.01)
    assert len(stops) >= 3 and all(0.9 <= s <= 3.05 for s in stops[:-1])
    assert 0.7 * 20.0 < speed.max() <= 20.0 * 1.001
    still = speed == 0.0
    assert np.all(traj.acceleration(t)[still] == 0.0) and np.abs(traj.angular_rate(t)[still]).max() < 1e-9
    # C2: velocity and acceleration are the derivatives of position, and continuous
    h = 1e-4
    assert np.allclose((traj.position(t + h) - traj.position(t - h)) / (2 * h), traj.velocity(t), atol=1e-5)
    assert np.allclose((traj.velocity(t + h) - traj.velocity(t - h)) / (2 * h), traj.acceleration(t), atol=1e-4)
    assert np.abs(np.diff(traj.acceleration(t), axis=0)).max() < 0.05  # m/s^2 per 10 ms: no jump
    moving = ~still
    along = np.einsum("ij,ij->i", traj.acceleration(t)[moving], traj.velocity(t)[moving]) / speed[moving]
    assert np.abs(along).max() <= 4.5  # braking and pulling away; turns add the centripetal part


def test_varied_covers_the_range_of_speeds_with_stops_and_ends_moving():
    traj = traj_mod.car_profiled(90.0, 16.0, "varied", seed=5)
    t = np.arange(0.0, 90.0, 0.01)
    speed = np.linalg.norm(traj.velocity(t), axis=1)
    assert speed.max() <= 16.0 * 1.001 and speed[-1] > 0.0
    assert np.percentile(speed, 10) < 5.0 and np.percentile(speed, 90) > 11.0  # the range, not one level
    assert len(_stops(speed, 0.01)) >= 1
    filled = np.histogram(speed[speed > 0], bins=7, range=(0.0, 14.0))[0]
    assert (filled > 0).all()  # every 2 m/s band is driven
    assert np.abs(np.diff(traj.acceleration(t), axis=0)).max() < 0.15  # C2: no jump in acceleration


def test_ramp_starts_at_rest_and_speeds_up_to_the_speed():
    traj = traj_mod.car_profiled(30.0, 16.0, "ramp", seed=1)
    speed = np.linalg.norm(traj.velocity(np.arange(0.0, 32.0, 0.05)), axis=1)
    assert np.all(speed[:20] == 0.0) and np.all(np.diff(speed) >= -1e-9)
    assert speed[-1] == pytest.approx(16.0, rel=1e-3)  # the road is laid out at about 1 m per metre of s


def test_a_stop_and_go_rendering_stands_still_and_its_imu_integrates_to_the_poses(tmp_path):
    cfg = tiny("kitti", frames=40, speed=3.0, speed_profile="stop-and-go", imu_noise=False, seed=2)
    summary = render_sequence(cfg, tmp_path / "s")
    reader = open_sequence("synthetic", tmp_path, "s")
    steps = np.array(
        [np.linalg.norm((inv_T(reader[k - 1].T_world_cam) @ reader[k].T_world_cam)[:3, 3]) for k in range(1, 40)]
    )
    assert (steps < 1e-9).sum() >= 10, "a stop of at least a second"
    assert steps.max() > 0.2
    state = reader.imu_state()
    assert (np.linalg.norm(state[:, 8:11], axis=1) < 1e-9).sum() >= 100  # the IMU stands still too (100 Hz)
    assert summary["speed_m_s"]["min"] == 0.0 and 2.1 <= summary["speed_m_s"]["max"] <= 3.0
    assert summary["sky_pixel_fraction"] < 0.3  # the street goes on ahead of a car that stands
    rot, trans = integration_errors(reader)
    assert rot < 0.01 and trans < 1e-3


def test_a_speed_range_draws_one_speed_per_seed(tmp_path):
    speeds = [draws.speed(SynthConfig(seed=s, speed_range=(4.0, 16.0))) for s in range(100)]
    assert 4.0 <= min(speeds) < 5.0 and 15.0 < max(speeds) <= 16.0
    assert draws.speed(SynthConfig(seed=7, speed_range=(4.0, 16.0))) == speeds[7]
    code, output = synth("--out", str(tmp_path / "s"), "--frames", "4", "--width", "64", "--height", "32",
                         "--speed", "random:4-16", "--seed", "7", "--moving", "0")  # fmt: skip
    assert code == 0, output
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert meta["speed_m_s"]["drawn"] == speeds[7] and meta["config"]["speed_range"] == [4.0, 16.0]
    assert meta["mean_speed_m_per_frame"] == pytest.approx(speeds[7] / 10.0, rel=0.25)  # cruise: +-20 %
    assert f"cruise at {speeds[7]:.2f} m/s, drawn from 4-16" in output


# --- camera-IMU extrinsics ------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["kitti", "kitti-raw", "euroc"])
def test_extrinsic_jitter_reaches_every_layouts_calibration_and_the_imu(tmp_path, layout):
    cfg = tiny(layout, frames=4, imu_noise=False, extrinsic_jitter=(2.0, 0.05))
    render_sequence(cfg, tmp_path / "s")
    reader = open_sequence("synthetic", tmp_path, "s")
    rig = rig_T_cam_imu(layout)
    delta = inv_T(rig) @ reader.T_cam_imu
    assert 0.0 < rotation_angle_deg(delta[:3, :3]) <= 2.0 and 0.0 < np.linalg.norm(delta[:3, 3]) <= 0.05
    assert np.allclose(reader.T_cam_imu, draws.T_cam_imu(cfg), atol=1e-9)
    assert np.allclose(reader.meta["T_cam_imu"], reader.T_cam_imu, atol=1e-9)
    rot, trans = integration_errors(reader)
    # the raw drive's ground truth is its oxts interpolated at the image stamps: 1.3 mm with or without jitter
    assert rot < 0.01 and trans < (2e-3 if layout == "kitti-raw" else 1e-3)
    assert np.array_equal(draws.T_cam_imu(tiny(layout)), rig)  # no jitter: the layout's rig itself


def test_extrinsic_jitter_follows_the_seed():
    a, b = (draws.T_cam_imu(SynthConfig(seed=s, extrinsic_jitter=(2.0, 0.05))) for s in (1, 2))
    assert np.array_equal(a, draws.T_cam_imu(SynthConfig(seed=1, extrinsic_jitter=(2.0, 0.05))))
    assert not np.allclose(a, b)


# --- camera size ---------------------------------------------------------------------------------


def test_a_size_alone_scales_the_presets_intrinsics():
    cfg = SynthConfig.preset("kitti", width=320, height=128)
    assert cfg.fx == pytest.approx(718.856 * 320 / 1241) and cfg.fy == pytest.approx(718.856 * 128 / 376)
    assert cfg.cx == pytest.approx((607.1928 + 0.5) * 320 / 1241 - 0.5)
    assert cfg.cy == pytest.approx((185.2157 + 0.5) * 128 / 376 - 0.5)
    cfg.validate()
    explicit = dict(width=640, height=192, fx=370.0, fy=370.0, cx=320.0, cy=95.0)  # the Makefile's DEMO_CAMERA
    assert SynthConfig.preset("kitti", **explicit) == SynthConfig(**explicit)
    assert SynthConfig.preset("kitti") == SynthConfig()


def test_the_summary_prints_the_camera_and_a_principal_point_outside_is_refused(tmp_path):
    code, output = synth("--out", str(tmp_path / "s"), "--frames", "2", "--width", "320", "--height", "128")
    assert code == 0, output
    assert "camera             fx = 185.36, fy = 244.72, cx = 156.20, cy = 62.72 px" in output
    code, output = synth("--out", str(tmp_path / "t"), "--frames", "2", "--width", "320", "--height", "128",
                         "--fx", "185")  # fmt: skip
    assert code == 1
    assert output.strip() == (
        "error: the principal point (cx, cy) = (607.193, 185.216) lies outside the 320x128 image: give --cx/--cy "
        "inside it, or leave out --fx/--fy/--cx/--cy to scale the preset's with the size"
    )
    assert not (tmp_path / "t").exists()


# --- the output folder ---------------------------------------------------------------------------


def test_a_dataset_in_the_output_folder_is_refused_and_kept(tmp_path):
    kit = tmp_path / "kit"
    (kit / "sequences" / "05" / "image_0").mkdir(parents=True)
    (kit / "poses").mkdir()
    (kit / "sequences" / "05" / "image_0" / "000000.png").write_text("x")
    (kit / "poses" / "05.txt").write_text("x")
    code, output = synth("--out", str(kit), "--frames", "3")
    assert code == 1
    assert output.strip() == (
        f"error: {kit}: holds poses, sequences but no valid meta.json, so it is not an earlier rendering "
        "(a dataset?); nothing was removed: render into an empty or new folder"
    )
    assert (kit / "sequences" / "05" / "image_0" / "000000.png").read_text() == "x"
    assert (kit / "poses" / "05.txt").read_text() == "x"
    (kit / "meta.json").write_text("{not json")
    with pytest.raises(ConfigError, match="no valid meta.json"):
        clear_previous(kit)
    (kit / "mav0").mkdir()
    (kit / "meta.json").write_text(json.dumps({"layout": "kitti", "config": {}}))
    with pytest.raises(ConfigError, match=r"holds mav0, which a kitti rendering writes; nothing was removed"):
        clear_previous(kit)
    assert (kit / "poses" / "05.txt").is_file()


def test_an_unfinished_rendering_is_replaced(tmp_path):
    out = tmp_path / "s"
    (out / "truth").mkdir(parents=True)
    (out / "truth" / "000000.npz").write_text("half")
    (out / "rendering.unfinished").write_text("")
    render_sequence(tiny("kitti", frames=2), out)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "poses", "raw", "sequences", "truth"]
    assert len(open_sequence("synthetic", tmp_path, "s")) == 2


def test_a_rendering_made_before_the_variation_settings_still_counts_as_rendered(tmp_path):
    cfg = tiny("kitti", frames=2)
    render_sequence(cfg, tmp_path / "s")
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    for key in ("speed_profile", "speed_range", "gyro_bias", "gyro_bias_max", "accel_bias", "accel_bias_max"):
        del meta["config"][key]
    del meta["config"]["extrinsic_jitter"]
    (tmp_path / "s" / "meta.json").write_text(json.dumps(meta))
    assert already_rendered(tmp_path / "s", cfg)
    assert not already_rendered(tmp_path / "s", tiny("kitti", frames=2, gyro_bias_max=0.004))
