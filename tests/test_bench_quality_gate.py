"""bench/quality_gate.py: the wrong poses it judges are off by what it says, and the former gate is the old one."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from labelgen.core.geometry import inv_T, make_T, rotation_angle_deg
from labelgen.stages.registration_config import RegistrationConfig

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "quality_gate.py"
spec = importlib.util.spec_from_file_location("quality_gate", SCRIPT)
quality_gate = importlib.util.module_from_spec(spec)
spec.loader.exec_module(quality_gate)


def test_wrong_poses_are_off_by_their_share_of_the_step_or_their_turn():
    T = make_T(Rotation.from_euler("y", 3.0, degrees=True).as_matrix(), [0.1, 0.0, 1.2])
    for step in (np.linalg.norm(T[:3, 3]), 0.02):  # a step under 5 cm is moved by shares of 5 cm
        T[:3, 3] *= step / np.linalg.norm(T[:3, 3])
        poses = quality_gate.wrong_poses(T, np.random.default_rng(0))
        assert len(poses) == len(quality_gate.POSES) - 1
        moved = [np.linalg.norm(P[:3, 3] - T[:3, 3]) for P in poses[:3]]
        expected = [share * max(step, quality_gate.MIN_STEP_M) for share in quality_gate.STEP_ERRORS]
        assert np.allclose(moved, expected)
        for P in poses[:3]:
            assert np.allclose(P[:3, :3], T[:3, :3])
        turns = [rotation_angle_deg((P @ inv_T(T))[:3, :3]) for P in poses[3:]]
        assert np.allclose(turns, quality_gate.TURNS_DEG)
        for P in poses[3:]:
            assert np.allclose(P[:3, 3], T[:3, 3])


def test_former_gate_is_the_rms_of_every_inlier_at_8_cm_and_fitness_0_3():
    former = quality_gate.former_gate(RegistrationConfig())
    assert (former.rmse_share, former.max_inlier_rmse, former.min_fitness) == (1.0, 0.08, 0.3)
