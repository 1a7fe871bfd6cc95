"""Registration stage: backends recover a known motion, guesses, PnP, the image normals, the quality gate on
registered clouds, config errors."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, make_T, rotation_angle_deg, transform_points
from labelgen.errors import ConfigError
from labelgen.readers.base import ImuSamples
from labelgen.stages import guess as guess_module
from labelgen.stages.gate import Verdict, quality_gate
from labelgen.stages.guess import (
    GUESSES,
    TRACK_LEVELS,
    TRACK_WINDOW,
    Guess,
    PnpInputs,
    PnpSolution,
    detect_corners,
    gyro_rotation,
    initial_guess,
    make_guess,
    pnp_guess,
    pnp_solve,
    track_features,
)
from labelgen.stages.normals import grid_normals, smallest_eigenvectors, window_normals
from labelgen.stages.registration import REGISTRATION, prepare_cloud, register
from labelgen.stages.registration_config import BACKENDS, RegistrationConfig, normal_neighbours, normals_source

# 1 m forward and 2 deg yaw (about the camera's y axis, which points down).
T_TRUE = make_T(Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), [0.05, 0.0, 1.0])
# A guess off by 10 cm and 0.5 deg, about what constant velocity gives.
T_GUESS = T_TRUE @ make_T(Rotation.from_rotvec(np.radians([0.2, 0.4, 0.2])).as_matrix(), [0.06, -0.04, 0.07])
# Coarse to fine: these clean clouds allow wide stages that noisy stereo clouds would not.
COARSE = RegistrationConfig(
    max_correspondence_distance=(0.5, 0.2, 0.1), kernel_scale=(0.2, 0.05, 0.02), max_iterations=40, max_points=20000
)


def _box(rng: np.random.Generator, lo, hi, n: int) -> np.ndarray:
    """n points on the surface of the axis-aligned box [lo, hi] (camera frame: x right, y down, z forward)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    p = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def street_canyon(rng: np.random.Generator, n: int = 30000) -> np.ndarray:
    """(n, 3) points of a street in the first camera's frame: road, facades with setbacks, cars, poles."""
    road = np.column_stack([rng.uniform(-6, 6, n // 4), np.full(n // 4, 1.65), rng.uniform(2, 30, n // 4)])
    boxes = [
        ((-9, -6, 2), (-8, 1.65, 12)),  # left facade, then a setback
        ((-11, -6, 12), (-10, 1.65, 30)),
        ((8, -8, 2), (9, 1.65, 18)),  # right facade with a step
        ((7, -8, 18), (8, 1.65, 30)),
        ((-5, 0.2, 8), (-3.2, 1.65, 12.5)),  # parked cars
        ((3.5, 0.2, 14), (5.3, 1.65, 18.5)),
        ((2, -3, 6), (2.2, 1.65, 6.2)),  # poles
        ((-2.5, -3, 20), (-2.3, 1.65, 20.2)),
    ]
    parts = [road] + [_box(rng, lo, hi, (3 * n // 4) // len(boxes)) for lo, hi in boxes]
    return np.concatenate(parts)


def cloud_pair(seed: int = 0, noise: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Two independent samplings of the street: prev in camera t-1, cur in camera t = T_TRUE, with noise (m)."""
    rng = np.random.default_rng(seed)
    prev, cur_world = street_canyon(rng), street_canyon(rng)
    prev, cur_world = prev + rng.normal(0, noise, prev.shape), cur_world + rng.normal(0, noise, cur_world.shape)
    return prev, transform_points(inv_T(T_TRUE), cur_world)


def pose_error(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of inv(T_ref) @ T."""
    E = inv_T(T_ref) @ T
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3])


def test_the_config_names_the_backends_that_exist():
    assert tuple(REGISTRATION) == BACKENDS


@pytest.mark.parametrize("backend", sorted(REGISTRATION))
def test_backend_recovers_known_motion(backend):
    prev, cur = cloud_pair()
    result = register(prev, cur, T_GUESS, replace(COARSE, backend=backend))
    dt, dr = pose_error(result.T_prev_cur, T_TRUE)
    assert dt < 0.02 and dr < 0.1, f"{backend}: {dt * 100:.2f} cm, {dr:.3f} deg"
    assert result.backend == backend and result.seconds > 0
    assert result.fitness > 0.4 and result.inliers > 1000 and result.inlier_rmse < 0.02
    assert quality_gate(result, COARSE, previous_T=T_TRUE, gyro_T=T_TRUE[:3, :3]).valid


def test_default_config_does_not_drift_from_the_truth_on_noisy_clouds():
    # With 3 cm noise an unweighted ICP walks off by ~4 mm / 0.03 deg; the tight Tukey kernel stays.
    prev, cur = cloud_pair(seed=1, noise=0.03)
    dt, dr = pose_error(register(prev, cur, T_TRUE, RegistrationConfig()).T_prev_cur, T_TRUE)
    assert dt < 0.002 and dr < 0.02, f"{dt * 100:.2f} cm, {dr:.3f} deg"


def test_gate_flags_random_clouds():
    rng = np.random.default_rng(2)
    prev, cur = rng.uniform(-10, 10, (20000, 3)), rng.uniform(-10, 10, (20000, 3))
    cfg = RegistrationConfig()
    verdict = quality_gate(register(prev, cur, np.eye(4), cfg), cfg)
    assert not verdict.valid and "low fitness" in verdict.reason and "low-fitness" in verdict.code


def test_gate_flags_jump_and_gyro_disagreement():
    prev, cur = cloud_pair()
    result = register(prev, cur, T_GUESS, COARSE)
    previous = make_T(np.eye(3), [0.0, 0.0, 2.8])  # the previous pair moved 2.8 m
    verdict = quality_gate(result, COARSE, previous_T=previous)
    assert not verdict.valid and verdict.reason.startswith("jump vs previous motion 1.8") and verdict.code == "jump"
    gyro = Rotation.from_euler("y", 6.0, degrees=True).as_matrix()
    verdict = quality_gate(result, COARSE, previous_T=T_TRUE, gyro_T=gyro)
    assert verdict == Verdict(False, "rotation disagrees with gyro by 4.0 deg", "gyro")


def test_gate_rmse_passes_a_right_pose_beside_a_mover_and_fails_a_wrong_one():
    # A truck of a third of the points moves 15 cm along z between the frames: its faces across z lie
    # off the static planes, so the RMS over every inlier is the truck's; the best-fitting half is the
    # static scene's 2 cm noise. A pose 8 cm off along every axis fails either way.
    rng = np.random.default_rng(0)

    def scene(truck_z: float) -> np.ndarray:
        truck = _box(rng, (-1.5, -2.0, 9.0), (1.5, 1.65, 17.0), 16000) + [0.0, 0.0, truck_z]
        points = np.concatenate([street_canyon(rng), truck])
        return points + rng.normal(0, 0.02, points.shape)

    prev, cur = scene(0.0), transform_points(inv_T(T_TRUE), scene(0.15))
    cfg = RegistrationConfig()
    right = register(prev, cur, T_TRUE, cfg, refine=False)
    every = register(prev, cur, T_TRUE, replace(cfg, rmse_share=1.0), refine=False)
    assert right.inlier_rmse < 0.02 and every.inlier_rmse > 3 * right.inlier_rmse
    assert quality_gate(right, cfg) == Verdict(True, None, None)
    wrong = register(prev, cur, T_TRUE @ make_T(np.eye(3), [0.08, 0.08, 0.08]), cfg, refine=False)
    verdict = quality_gate(wrong, cfg)
    assert not verdict.valid and verdict.reason.startswith("rmse 0.0") and verdict.reason.endswith("> 0.035 m")


def test_too_few_points_skip_icp_and_fail_the_gate():
    cfg = RegistrationConfig()
    result = register(np.zeros((3, 3)), np.ones((3, 3)), T_GUESS, cfg)
    assert np.array_equal(result.T_prev_cur, T_GUESS) and result.inliers == 0
    verdict = quality_gate(result, cfg)
    assert not verdict.valid and "too few inliers" in verdict.reason and verdict.code.startswith("few-inliers")


def constant_rate_imu(omega_imu: np.ndarray, seconds: float = 0.1, rate_hz: int = 100) -> ImuSamples:
    n = int(round(seconds * rate_hz)) + 1
    t_ns = np.round(np.linspace(0, seconds, n) * 1e9).astype(np.int64)
    return ImuSamples(t_ns, np.tile(omega_imu, (n, 1)), np.tile([0.0, 0.0, 9.81], (n, 1)))


# A KITTI-like mounting: camera z = IMU x, camera x = -IMU y, camera y = -IMU z.
T_CAM_IMU = make_T(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), [0.3, 0.7, -1.1])


def test_gyro_guess_from_constant_rate():
    omega = np.radians([3.0, -5.0, 20.0])  # rad/s in the IMU frame
    previous = make_T(np.eye(3), [0.1, 0.0, 0.9])
    T = initial_guess("gyro", previous, constant_rate_imu(omega), T_CAM_IMU)
    expected = Rotation.from_rotvec(T_CAM_IMU[:3, :3] @ omega * 0.1).as_matrix()
    assert rotation_angle_deg(expected.T @ T[:3, :3]) < 1e-6
    assert np.allclose(T[:3, 3], previous[:3, 3])  # translation from constant velocity
    # Yaw left about IMU z is a turn about the camera's -y axis.
    assert np.allclose(Rotation.from_matrix(T[:3, :3]).as_rotvec(), np.radians([0.5, -2.0, 0.3]), atol=1e-9)


def test_gyro_guess_falls_back_to_constant_velocity():
    previous = make_T(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), [0.0, 0.0, 1.0])
    gap = replace(constant_rate_imu(np.ones(3)), valid=False, reason="IMU gap of 50.0 ms")
    assert gyro_rotation(gap, T_CAM_IMU) is None and gyro_rotation(None, T_CAM_IMU) is None
    assert np.array_equal(initial_guess("gyro", previous, gap, T_CAM_IMU), previous)
    assert np.array_equal(initial_guess("constant-velocity", None), np.eye(4))
    assert np.array_equal(initial_guess("identity", previous), np.eye(4))


K_PLANE = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
T_PLANE = make_T(Rotation.from_euler("xyz", [0.3, 1.5, -0.2], degrees=True).as_matrix(), [0.15, -0.05, 0.4])


def textured_plane_pair(depth: float = 5.0, T: np.ndarray = T_PLANE) -> tuple[np.ndarray, np.ndarray]:
    """Images of a fronto-parallel textured plane at depth (m) from the first camera and from T."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    prev = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    T_cur_prev = inv_T(T)
    n = np.array([[0.0, 0.0, 1.0]])  # plane n^T x = depth in the first camera
    H = K_PLANE @ (T_cur_prev[:3, :3] + T_cur_prev[:3, 3:] @ n / depth) @ np.linalg.inv(K_PLANE)
    cur = cv2.warpPerspective(prev, H, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return prev, cur


def test_pnp_guess_recovers_motion_from_a_textured_plane():
    prev, cur = textured_plane_pair()
    T = pnp_guess(prev, cur, np.full(prev.shape, 5.0), K_PLANE)
    assert T is not None
    dt, dr = pose_error(T, T_PLANE)
    assert dt < 0.01 and dr < 0.1, f"{dt * 100:.2f} cm, {dr:.3f} deg"


def test_tracks_keep_what_both_full_lucas_kanade_passes_keep():
    """The backward pass runs only on the forward successes inside the image: the kept tracks are
    those of a backward pass over every corner (Lucas-Kanade tracks each point on its own), in the order
    of the corners given (OpenCV gets them in image-row order)."""
    prev, cur = textured_plane_pair(T=make_T(np.eye(3), [0.3, 0.0, 0.1]))  # corners leave the image
    cur[200:260, 300:380] = 0  # and some cannot be tracked
    corners = detect_corners(prev)
    lk = {"winSize": (TRACK_WINDOW, TRACK_WINDOW), "maxLevel": TRACK_LEVELS}
    start = corners.reshape(-1, 1, 2)
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(prev, cur, start, None, **lk)
    backward, ok_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, forward, None, **lk)
    inside = (forward[:, 0] >= 0).all(axis=1) & (forward[:, 0, 0] <= 639) & (forward[:, 0, 1] <= 479)
    keep = (ok_f[:, 0] == 1) & (ok_b[:, 0] == 1) & inside
    keep &= np.linalg.norm(backward[:, 0] - start[:, 0], axis=1) < 0.5
    uv_prev, uv_cur = track_features(prev, cur, corners=corners)
    assert 100 < keep.sum() < (ok_f[:, 0] == 1).sum() < len(corners)
    assert np.array_equal(uv_prev, start[keep, 0].astype(np.float64))
    assert np.array_equal(uv_cur, forward[keep, 0].astype(np.float64))


def test_lucas_kanade_gives_what_the_plain_opencv_call_gives_where_windows_leave_the_image():
    """Tracking in row order with OPTFLOW_LK_GET_MIN_EIGENVALS (no error pass) returns the plain call's
    positions and status to the bit, also for the tracks that only the error pass fails (their window
    ends wholly outside the image), which the flag by itself would keep. The image moves sideways by
    26-60 px, so the corners at one edge leave it; points outside the first image are given too."""
    prev, _ = textured_plane_pair()
    rng = np.random.default_rng(5)
    outside = rng.uniform([-40.0, -40.0], [680.0, 520.0], (400, 1, 2)).astype(np.float32)
    points = np.concatenate([detect_corners(prev).reshape(-1, 1, 2), outside])
    lk = {"winSize": (TRACK_WINDOW, TRACK_WINDOW), "maxLevel": TRACK_LEVELS}
    only_the_error_pass_fails = 0
    for shift in (26, 28, 30, 32, 40, 60):
        left, right = np.zeros_like(prev), np.zeros_like(prev)
        left[:, :-shift], right[:, shift:] = prev[:, shift:], prev[:, :-shift]
        for cur in (left, right):
            plain, ok, _ = cv2.calcOpticalFlowPyrLK(prev, cur, points, None, **lk)
            flag = cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
            _, ok_flag, _ = cv2.calcOpticalFlowPyrLK(prev, cur, points, None, flags=flag, **lk)
            moved, status = guess_module._lucas_kanade(prev, cur, points, lk)
            assert np.array_equal(moved, plain) and np.array_equal(status, ok), f"{shift} px"
            assert 100 < ok.sum() < len(points)
            only_the_error_pass_fails += int(((ok_flag == 1) & (ok == 0)).sum())
    assert only_the_error_pass_fails > 0  # the case the status test in numpy is there for


def test_pnp_tracks_only_corners_with_depth_and_solves_as_from_every_corner(monkeypatch):
    """Corners without depth are not tracked (PnP could not use them): the solution is the one from
    tracking every corner, bit for bit, and the tracker sees only corners with depth."""
    prev, cur = textured_plane_pair()
    depth = np.full(prev.shape, 5.0)
    depth[:, :320] = np.inf  # no stereo depth on the left half
    depth[300:, 320:] = 0.0
    corners = detect_corners(prev)
    reference = guess_module._solve_pnp(*track_features(prev, cur, corners=corners), depth, K_PLANE, 30, 30.0)
    tracked = []

    def counting(grey_prev, grey_cur, max_features=0, corners=None):
        tracked.append(corners)
        return track_features(grey_prev, grey_cur, corners=corners)

    monkeypatch.setattr(guess_module, "track_features", counting)
    solution = pnp_solve(PnpInputs(prev, cur, depth, K_PLANE))
    assert reference is not None and solution is not None
    assert np.array_equal(solution.T, reference.T) and solution.inliers == reference.inliers
    (given,) = tracked
    cols, rows = np.round(given).astype(int).T
    assert len(given) < len(corners) / 2 and np.isfinite(depth[rows, cols]).all() and (depth[rows, cols] > 0).all()


def test_pnp_guess_without_texture_or_depth_falls_back():
    prev, cur = textured_plane_pair()
    blank = np.full(prev.shape, 128, np.uint8)
    assert pnp_guess(blank, blank, np.full(prev.shape, 5.0), K_PLANE) is None
    assert pnp_guess(prev, cur, np.full(prev.shape, np.inf), K_PLANE) is None
    previous = make_T(np.eye(3), [0.0, 0.0, 0.8])
    imu = constant_rate_imu(np.radians([0.0, 0.0, 10.0]))
    T = initial_guess("pnp", previous, imu, T_CAM_IMU, PnpInputs(blank, blank, np.full(prev.shape, 5.0), K_PLANE))
    assert np.array_equal(T, initial_guess("gyro", previous, imu, T_CAM_IMU))


def test_guided_second_pass_tracks_what_the_first_loses_at_speed():
    # 1.2 m towards a plane 5 m away: the image grows by a third and its rim moves 80 px, beyond the
    # tracker's window and pyramid; tracking again through the first solution's warp recovers it.
    T = make_T(Rotation.from_euler("xyz", [0.3, 1.5, -0.2], degrees=True).as_matrix(), [0.1, -0.05, 1.2])
    prev, cur = textured_plane_pair(T=T)
    depth = np.full(prev.shape, 5.0)
    single = pnp_solve(PnpInputs(prev, cur, depth, K_PLANE, guided_below=0))
    guided = pnp_solve(PnpInputs(prev, cur, depth, K_PLANE, guided_below=100_000))
    assert single is not None and guided is not None
    assert guided.inliers > 2 * single.inliers, (single.inliers, guided.inliers)
    dt, dr = pose_error(guided.T, T)
    assert dt < 0.002 and dr < 0.02, f"{dt * 100:.2f} cm, {dr:.3f} deg"
    assert guided.near_inliers == guided.inliers  # every point is at 5 m, inside the default 30 m


def test_near_inliers_count_only_points_inside_the_near_depth():
    prev, cur = textured_plane_pair()
    solution = pnp_solve(PnpInputs(prev, cur, np.full(prev.shape, 5.0), K_PLANE, near_depth=4.0))
    assert solution is not None and solution.inliers > 100 and solution.near_inliers == 0


def test_gate_flags_a_scale_that_rests_on_far_points():
    rng = np.random.default_rng(0)
    prev = street_canyon(rng)
    cur = transform_points(inv_T(T_TRUE), prev)
    result = register(prev, cur, T_TRUE, COARSE)
    cfg = replace(COARSE, guess="pnp", min_scale_inliers=30)
    assert quality_gate(result, cfg, guess=Guess(T_TRUE, PnpSolution(T_TRUE, 300, 30))).valid
    verdict = quality_gate(result, cfg, guess=Guess(T_TRUE, PnpSolution(T_TRUE, 300, 12)))
    reason = "scale rests on far points: 12 of 300 PnP inliers inside the depth band < 30"
    assert verdict == Verdict(False, reason, "far-scale")
    verdict = quality_gate(result, cfg, guess=Guess(T_TRUE))
    assert not verdict.valid and verdict.reason.startswith("no PnP solution") and verdict.code == "no-pnp"
    # other strategies have no PnP solution to check
    assert quality_gate(result, replace(cfg, guess="gyro"), guess=Guess(T_TRUE)).valid


def test_make_guess_carries_the_pnp_solution_and_falls_back_without_one():
    prev, cur = textured_plane_pair()
    depth = np.full(prev.shape, 5.0)
    guess = make_guess("pnp", None, None, None, PnpInputs(prev, cur, depth, K_PLANE))
    assert guess.pnp is not None and np.array_equal(guess.T, guess.pnp.T)
    blank = np.full(prev.shape, 128, np.uint8)
    fallback = make_guess("pnp", None, None, None, PnpInputs(blank, blank, depth, K_PLANE))
    assert fallback.pnp is None and np.array_equal(fallback.T, np.eye(4))


def test_normals_take_30_neighbours_only_where_icp_runs_on_every_pair():
    assert normal_neighbours(RegistrationConfig()) == 15  # ICP only as PnP's fallback: the normals score the gate
    assert normal_neighbours(RegistrationConfig(icp="always")) == 30
    assert normal_neighbours(RegistrationConfig(guess="gyro")) == 30  # no PnP: ICP on every pair
    assert normal_neighbours(RegistrationConfig(icp="always", normal_neighbours=12)) == 12
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-5, 5, (2000, 2)), 10 + 0.01 * rng.standard_normal(2000)])
    for cfg in (RegistrationConfig(), RegistrationConfig(icp="always")):
        cloud = prepare_cloud(points, cfg)
        assert np.abs(np.asarray(cloud.normals)[:, 2]).min() > 0.99  # a plane's normals either way


def test_closed_form_smallest_eigenvectors_agree_with_eigh():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(500, 3, 3))
    C = np.concatenate([A @ A.transpose(0, 2, 1), [np.diag([1.0, 2.0, 3.0]), np.diag([4.0, 4.0, 1e-9])]])
    C[-3] = np.diag([2.0, 1.0, 1.0]) * 1e-4 + 0.5 * np.outer([1, 2, 2], [1, 2, 2])  # two equal eigenvalues
    normals = smallest_eigenvectors(*(C[:, i, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))))
    expected = np.linalg.eigh(C)[1][:, :, 0]
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    cosine = np.abs(np.einsum("ij,ij->i", normals, expected))
    assert cosine[:-3].min() > 1 - 1e-9 and cosine[-2:].min() > 1 - 1e-9
    # where the two smallest eigenvalues are equal, any unit vector of their plane is right
    assert abs(normals[-3] @ [1, 2, 2]) < 1e-6
    degenerate = smallest_eigenvectors(*(np.zeros(2) if k else np.array([0.0, np.nan]) for k in range(6)))
    assert degenerate.tolist() == [[0.0, 0.0, 1.0]] * 2


def test_window_normals_fit_the_plane_of_a_depth_image_and_need_three_points():
    h, w = 40, 60
    v, u = np.mgrid[0:h, 0:w].astype(float)
    normal = np.array([0.0, -0.6, -0.8])  # a floor tilted towards the camera: n . X = -4
    rays = np.stack([(u - 30) / 50, (v - 20) / 50, np.ones_like(u)], axis=-1)
    points = rays * (-4.0 / (rays @ normal))[..., None] + np.random.default_rng(0).normal(0, 1e-4, (h, w, 3))
    valid = np.ones((h, w), bool)
    valid[:, 30:] = False  # the right half is not in the band: its points take no part
    points[:, 30:] = 100.0
    valid[0:3, 0:3] = False
    valid[0, 0] = valid[1, 1] = True  # two valid points around pixel (0, 0) within radius 1
    rows, cols = np.array([20, 5, 39, 0]), np.array([10, 29, 0, 0])
    normals = window_normals(points, valid, rows, cols, radius=2)
    assert np.abs(normals[:3] @ normal).min() > 0.999
    assert window_normals(points, valid, rows, cols, radius=1)[3].tolist() == [0.0, 0.0, 1.0]
    nan = points.copy()
    nan[15:25, 5:15] = np.nan  # no depth there: skipped like points outside the band
    assert abs(window_normals(nan, valid, np.array([20]), np.array([16]), radius=2)[0] @ normal) > 0.999


def test_grid_normals_sit_on_the_clouds_points_and_open3d_makes_them_otherwise():
    h, w, stride = 60, 80, 2
    v, u = np.mgrid[0:h, 0:w].astype(float)
    wall = np.array([0.6, 0.0, -0.8])  # a wall turning away to the right: wall . X = -4
    rays = np.stack([(u - 40) / 50, (v - 30) / 50, np.ones_like(u)], axis=-1)
    image = rays * (-4.0 / (rays @ wall))[..., None]
    grid, valid = image[::stride, ::stride], np.ones((h // stride, w // stride), bool)
    pixels = np.flatnonzero(np.ones((h, w), bool))[::7]
    cfg = RegistrationConfig(max_points=10**6)
    normals = grid_normals(grid, valid, pixels, w, stride, cfg)
    assert normals.shape == (len(pixels), 3) and np.abs(normals @ wall).min() > 0.999
    for other in (replace(cfg, normals="open3d"), replace(cfg, sampling="voxel"), replace(cfg, icp="always")):
        assert grid_normals(grid, valid, pixels, w, stride, other) is None
    points = image.reshape(-1, 3)[pixels]
    points[3] = np.nan  # dropped by the cloud: the normals must stay with their points
    marked = np.tile([0.0, 0.0, 1.0], (len(pixels), 1))
    marked[5] = [1.0, 0.0, 0.0]  # kept: the finite points are 0, 1, 2, 4, 5, ..., every second of them kept
    cloud = prepare_cloud(points, replace(cfg, max_points=len(pixels) // 2), normals=marked)
    kept = np.asarray(cloud.points)
    assert np.array_equal(kept, points[np.isfinite(points[:, 0])][::2])
    at = np.flatnonzero((kept == points[5]).all(axis=1))
    assert len(at) == 1 and np.asarray(cloud.normals)[at[0]].tolist() == [1.0, 0.0, 0.0]
    assert np.asarray(cloud.normals)[:, 2].sum() == len(kept) - 1


def test_image_normals_only_where_icp_is_the_fallback_and_icp_itself_gets_open3d_normals():
    assert normals_source(RegistrationConfig()) == "image"
    assert (
        normals_source(RegistrationConfig(icp="always")) == normals_source(RegistrationConfig(guess="gyro")) == "open3d"
    )
    assert normals_source(RegistrationConfig(icp="always", normals="image")) == "image"
    assert normals_source(RegistrationConfig(normals="image", sampling="voxel")) == "open3d"
    prev, cur = cloud_pair()
    cfg = COARSE  # ICP only as PnP's fallback: the clouds' own normals are the image's
    wrong = np.tile([1.0, 0.0, 0.0], (len(prev), 1))  # stand-ins for normals from an image: ICP must not see them
    with_image = [prepare_cloud(p, cfg, normals=np.tile([1.0, 0.0, 0.0], (len(p), 1))) for p in (prev, cur)]
    plain = [prepare_cloud(p, cfg) for p in (prev, cur)]
    assert np.array_equal(np.asarray(with_image[0].normals)[:3], wrong[:3])
    for backend in ("o3d-gicp", "o3d-point-to-plane"):  # open3d's threads sum in any order: the last bits vary
        b = replace(cfg, backend=backend)
        T, T_plain = (register(*clouds, T_GUESS, b).T_prev_cur for clouds in (with_image, plain))
        assert np.allclose(T, T_plain, rtol=0, atol=1e-9) and pose_error(T, T_TRUE)[0] < 0.02
    assert np.array_equal(np.asarray(with_image[0].normals)[:3], wrong[:3])  # the frame's cloud is left as it was


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"normals": "pca"}, "unknown registration.normals 'pca'; expected one of: image, open3d"),
        ({"normal_window": 0}, "normal_window must be positive"),
        ({"min_scale_inliers": -1}, "min_scale_inliers"),
        ({"guided_below": -1}, "guided_below"),
        ({"backend": "icp"}, "o3d-point-to-plane, o3d-gicp, kiss-icp"),
        ({"guess": "oracle"}, ", ".join(GUESSES)),
        ({"kernel": "cauchy"}, "tukey, huber, none"),
        ({"max_correspondence_distance": (1.0, 0.2), "kernel_scale": (0.1,)}, "same number"),
        ({"max_points": 0}, "max_points"),
        ({"min_fitness": 1.5}, "min_fitness"),
        ({"normal_neighbours": 0}, "normal_neighbours must be positive or None, found 0"),
        ({"rmse_share": 0.0}, r"rmse_share must be in \(0, 1\]"),
        ({"rmse_share": 1.5}, "rmse_share"),
    ],
)
def test_bad_config_raises(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        RegistrationConfig(**kwargs)


def test_unknown_strategy_raises():
    with pytest.raises(ConfigError, match="identity, constant-velocity, gyro, pnp"):
        initial_guess("magic")


def test_second_pass_is_skipped_when_the_first_has_near_inliers_enough():
    prev, cur = textured_plane_pair()  # 0.4 m: the first pass keeps several hundred near inliers
    depth = np.full(prev.shape, 5.0)
    default = pnp_solve(PnpInputs(prev, cur, depth, K_PLANE))
    single = pnp_solve(PnpInputs(prev, cur, depth, K_PLANE, guided_below=0))
    assert default is not None and default.near_inliers >= 100
    assert np.array_equal(default.T, single.T)
