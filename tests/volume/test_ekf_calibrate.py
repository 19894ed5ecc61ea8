"""Pose fusion: the Kabsch IMU cross-calibration and the EKF on a synthetic trajectory."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitelens.errors import InputError
from sitelens.volume.calibrate import calibrate_imus, kabsch_rotation, rotation_angle_deg
from sitelens.volume.ekf import fuse_scan_poses
from sitelens.volume.pipeline import measure_scan
from sitelens.volume.scan import open_scan


def test_kabsch_recovers_a_known_rotation_exactly():
    rng = np.random.default_rng(0)
    R = Rotation.from_euler("xyz", [20, -130, 75], degrees=True).as_matrix()
    a = rng.normal(size=(50, 3))
    assert np.allclose(kabsch_rotation(a, a @ R.T), R, atol=1e-12)
    # a mirrored target still gives a proper rotation
    Rk = kabsch_rotation(a, a * [1, 1, -1])
    assert np.linalg.det(Rk) == pytest.approx(1.0)
    with pytest.raises(InputError):
        kabsch_rotation(a, a[:, :2])


def test_imu_cross_calibration_from_acceleration_sequences():
    rng = np.random.default_rng(1)
    R_b_from_a = Rotation.from_euler("zyx", [93, 178, -4], degrees=True).as_matrix()
    t = np.arange(0, 30, 1 / 200)
    # a body tilting and accelerating: gravity sweeps a cone, plus manoeuvres
    tilt = Rotation.from_rotvec(np.column_stack([0.2 * np.sin(0.7 * t), 0.15 * np.sin(0.45 * t + 1), 0.3 * np.sin(0.2 * t)]))
    acc_world = np.column_stack([1.5 * np.sin(0.9 * t), 1.0 * np.cos(0.6 * t), 0.3 * np.sin(1.3 * t)]) + [0, 0, 9.81]
    acc_a = tilt.inv().apply(acc_world) + rng.normal(0, 0.05, (len(t), 3))
    tb = np.arange(0.003, 30, 1 / 62.5)  # another rate and phase
    acc_b = np.column_stack([np.interp(tb, t, (tilt.inv().apply(acc_world) @ R_b_from_a.T)[:, i]) for i in range(3)])
    acc_b += rng.normal(0, 0.05, acc_b.shape)
    cal = calibrate_imus(t, acc_a, tb, acc_b)
    assert rotation_angle_deg(cal.R_b_from_a.T @ R_b_from_a) < 0.3
    assert cal.rms_m_s2 < 0.1 and cal.samples > 5000


@pytest.mark.parametrize("motion_m_s2, refused", [(0.0, True), (0.5, False)])
def test_a_recording_held_still_cannot_calibrate_the_turn_about_gravity(motion_m_s2, refused):
    """Gravity alone fixes the two tilts, not the turn about it: a still recording was calibrated
    146° off with a condition (0.57) and residual (0.03 m/s²) that looked healthy, and the fused
    poses used it; now refused naming the files, while a moving one gives its σ."""
    rng = np.random.default_rng(0)
    R_true = Rotation.from_euler("zyx", [70, 10, -5], degrees=True).as_matrix()
    t = np.arange(0, 20, 1 / 200)
    acc = [0, 0, 9.81] + motion_m_s2 * np.column_stack([np.sin(1.3 * t), np.sin(0.7 * t + 1), 0.3 * np.sin(2.1 * t)])
    a = acc + rng.normal(0, 0.05, (len(t), 3))
    b = acc @ R_true.T + rng.normal(0, 0.05, (len(t), 3))
    if refused:
        with pytest.raises(InputError, match=r"IMU calibration of tracking.csv against imu.csv: the accelerations "
                                             r"barely vary across gravity .* known only to ±\d+°"):
            calibrate_imus(t, a, t, b, names=("tracking.csv", "imu.csv"))
    else:
        cal = calibrate_imus(t, a, t, b)
        assert rotation_angle_deg(cal.R_b_from_a.T @ R_true) < 3 * cal.about_gravity_sigma_deg < 1.0


def test_calibration_refuses_disjoint_sequences():
    t = np.linspace(0, 1, 100)
    with pytest.raises(InputError, match="overlap"):
        calibrate_imus(t, np.ones((100, 3)), t + 5, np.ones((100, 3)))


def test_ekf_poses_against_truth(small_scan):
    scan_dir, truth = small_scan
    scan = open_scan(scan_dir)
    T_true = scan.world_from_cam
    poses, info = fuse_scan_poses(scan)
    R_cam_from_trk = np.array(truth["R_cam_from_trk"])
    assert rotation_angle_deg(np.array(info["R_cam_from_trk"]).T @ R_cam_from_trk) < 0.5
    err = np.linalg.norm(poses[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert err.max() < 0.6  # absolute: GNSS (1.5 m noise) and a 1 %-drifting tracker
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0) - np.diff(T_true[:, :3, 3], axis=0), axis=1)
    assert step.mean() < 0.03  # frame to frame: what the map needs
    ang = [rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(poses, T_true)]
    assert max(ang) < 0.6
    assert info["gnss_fixes"] > 50


def test_fuse_end_to_end(small_scan):
    scan_dir, truth = small_scan
    r = measure_scan(scan_dir, grid_m=0.10, fuse=True)
    assert len(r.objects) == len(truth["piles"])
    for p in truth["piles"]:
        o = min(r.objects, key=lambda o: math.dist(o.centroid_m[:2], p["center_m"]))
        assert math.dist(o.centroid_m[:2], p["center_m"]) < 0.8  # the map may be offset by the GNSS error
        assert abs(o.volume_m3 - p["volume_m3"]) / p["volume_m3"] < 0.12, p["kind"]
    assert r.extra["poses"] == "fused (EKF)" and "ekf_s" in r.seconds


def test_fuse_without_raw_sensors(small_scan, tmp_path):
    import shutil

    dst = tmp_path / "scan"
    shutil.copytree(small_scan[0], dst)
    (dst / "imu.csv").unlink()
    with pytest.raises(InputError, match="imu.csv"):
        measure_scan(dst, fuse=True)
