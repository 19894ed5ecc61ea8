"""Pose fusion: an error-state EKF over position, velocity, orientation and IMU biases.

State (world frame: local ENU metres, z up; body = the depth camera's axes, in which
``imu.csv`` is given): nominal p (3), v (3), R_world_from_body, b_a (3) m/s², b_g (3) rad/s;
error state δx (16) = [δp, δv, δθ (body frame), δb_a, δb_g, δs] with s the tracking camera's
velocity scale error (odometry scale drifts by a fraction of a percent) (Solà, "Quaternion kinematics for
the error-state Kalman filter", 2017). Prediction integrates the IMU (specific force and body
rate at ~200 Hz). Corrections: tracking-camera velocity (world frame), tracking-camera
orientation (through the IMU-to-tracking rotation from :mod:`.calibrate`), GNSS position.

Sensor files (CSV with a header; times in seconds on one clock):
``imu.csv`` t, ax, ay, az (m/s², specific force), gx, gy, gz (rad/s) — depth-camera axes;
``gnss.csv`` t, x, y, z (local ENU metres); ``tracking.csv`` t, x, y, z, qx, qy, qz, qw
(tracking body pose in its odometry frame, assumed gravity-aligned and yaw-aligned with the
world at the start), vx, vy, vz (m/s, odometry frame), ax, ay, az (m/s², tracking IMU axes).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sitelens.errors import InputError
from sitelens.io.depth import read_csv_table
from sitelens.volume.calibrate import calibrate_imus
from sitelens.geo.poses import check_gap_frames
from sitelens.volume.scan import MAX_POSE_GAP_S, Scan, frames_in_pose_gaps

logger = logging.getLogger(__name__)

GRAVITY = np.array([0.0, 0.0, -9.81])
IMU_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
GNSS_COLUMNS = ("t", "x", "y", "z")
TRACKING_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "ax", "ay", "az")


@dataclass(frozen=True)
class EkfConfig:
    """Noise densities and measurement sigmas (SI units)."""

    acc_noise: float = 0.05       # m/s²/√Hz-ish per sample
    gyro_noise: float = 0.003     # rad/s
    acc_bias_walk: float = 1e-3   # m/s²/√s
    gyro_bias_walk: float = 1e-4  # rad/s/√s
    gnss_sigma_m: float = 1.5
    vel_sigma_m_s: float = 0.05
    att_sigma_deg: float = 0.5
    p0_sigma_m: float = 0.5
    vel_scale_sigma: float = 0.02  # prior on the tracking velocity scale error
    vel_scale_walk: float = 1e-4    # its random walk, 1/√s
    imu_decimate: int = 1         # >1: predict with block-averaged samples (faster, less accurate)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) → (3, 3)."""
    th = float(np.sqrt(w @ w))
    K = _skew(w)
    if th < 1e-8:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1 - np.cos(th)) / (th * th)) * (K @ K)


def _log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → rotation vector (3,) (angles below π)."""
    c = np.clip((R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-8:
        return v / 2
    return v * (th / (2 * np.sin(th)))


def decimate_imu(imu: np.ndarray, factor: int) -> np.ndarray:
    """Average (N, 7) IMU samples in blocks of ``factor`` (the last partial block dropped)."""
    if factor <= 1:
        return imu
    m = len(imu) // factor * factor
    return imu[:m].reshape(-1, factor, imu.shape[1]).mean(1)


@dataclass(frozen=True)
class EkfTrack:
    """Filtered states at the IMU times: t (N,), p (N, 3), v (N, 3), R (N, 3, 3) world_from_body,
    b_a, b_g (N, 3), and the 1σ position uncertainty (N, 3)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    b_a: np.ndarray
    b_g: np.ndarray
    sigma_p: np.ndarray
    vel_scale: np.ndarray | None = None

    def world_from_body(self, t: np.ndarray) -> np.ndarray:
        """(M, 4, 4) poses at times ``t`` (clipped to the track), lerp + slerp."""
        t = np.clip(t, self.t[0], self.t[-1])
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = Slerp(self.t, Rotation.from_matrix(self.R))(t).as_matrix()
        for k in range(3):
            T[:, k, 3] = np.interp(t, self.t, self.p[:, k])
        return T


def run_ekf(imu: np.ndarray, gnss: np.ndarray | None, vel: np.ndarray | None, att: np.ndarray | None,
            p0: np.ndarray, v0: np.ndarray, R0: np.ndarray, cfg: EkfConfig = EkfConfig(),
            smooth: bool = True) -> EkfTrack:
    """Filter (and, with ``smooth``, a Rauch–Tung–Striebel backward pass over the error state,
    so that a scan recorded offline gets poses without the filter's GNSS jitter).

    ``imu`` (N, 7) [t, f(3), ω(3)]; ``gnss`` (G, 4) [t, p]; ``vel`` (V, 4) [t, v_world];
    ``att`` (A,) pairs (t, R_world_from_body (3, 3)) or None."""
    n = len(imu)
    if n < 2:
        raise InputError("EKF: need at least 2 IMU samples")
    p, v, R = p0.astype(float).copy(), v0.astype(float).copy(), R0.copy()
    ba, bg = np.zeros(3), np.zeros(3)
    P = np.diag([cfg.p0_sigma_m ** 2] * 3 + [0.2 ** 2] * 3 + [np.radians(2) ** 2] * 3 + [0.1 ** 2] * 3 + [0.01 ** 2] * 3
                + [cfg.vel_scale_sigma ** 2])
    sc = 0.0
    I15 = np.eye(16)
    events = []
    for src, arr in (("gnss", gnss), ("vel", vel)):
        if arr is not None:
            events += [(float(r[0]), src, i) for i, r in enumerate(arr)]
    if att is not None:
        events += [(float(t), "att", i) for i, (t, _) in enumerate(att)]
    events.sort()
    ei = 0
    out_p, out_v, out_R = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3, 3))
    out_ba, out_bg, out_s = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    Rg = np.eye(3) * cfg.gnss_sigma_m ** 2
    Rv = np.eye(3) * cfg.vel_sigma_m_s ** 2
    Ra = np.eye(3) * np.radians(cfg.att_sigma_deg) ** 2

    def update(H: np.ndarray, r: np.ndarray, Rm: np.ndarray) -> None:
        nonlocal p, v, R, ba, bg, P, sc
        S = H @ P @ H.T + Rm
        K = np.linalg.solve(S, H @ P).T
        dx = K @ r
        p = p + dx[0:3]
        v = v + dx[3:6]
        R = R @ _exp(dx[6:9])
        ba = ba + dx[9:12]
        bg = bg + dx[12:15]
        sc = sc + dx[15]
        IKH = I15 - K @ H
        P = IKH @ P @ IKH.T + K @ Rm @ K.T

    Hp = np.zeros((3, 16)); Hp[:, 0:3] = np.eye(3)
    Ht = np.zeros((3, 16)); Ht[:, 6:9] = np.eye(3)
    Pf = np.zeros((n, 16, 16)) if smooth else None
    Fs = np.zeros((n, 16, 16)) if smooth else None
    Pp = np.zeros((n, 16, 16)) if smooth else None
    out_sc = np.zeros(n)
    pred = [None] * n if smooth else None  # nominal state predicted to k (before k's updates)
    for k in range(n):
        t = imu[k, 0]
        if smooth:
            pred[k] = (p.copy(), v.copy(), R.copy(), ba.copy(), bg.copy(), sc)
            Pp[k] = P
        # corrections up to this time
        while ei < len(events) and events[ei][0] <= t:
            _, src, i = events[ei]
            ei += 1
            if src == "gnss":
                update(Hp, gnss[i, 1:4] - p, Rg)
            elif src == "vel":
                Hv = np.zeros((3, 16))
                Hv[:, 3:6] = np.eye(3) * (1 + sc)
                Hv[:, 15] = v
                update(Hv, vel[i, 1:4] - (1 + sc) * v, Rv)
            else:
                update(Ht, _log(R.T @ att[i][1]), Ra)
        out_p[k], out_v[k], out_R[k], out_ba[k], out_bg[k], out_sc[k] = p, v, R, ba, bg, sc
        out_s[k] = np.sqrt(np.diag(P)[0:3])
        if smooth:
            Pf[k] = P
        if k + 1 == n:
            break
        dt = imu[k + 1, 0] - t
        f = imu[k, 1:4] - ba
        w = imu[k, 4:7] - bg
        a_w = R @ f + GRAVITY
        p = p + v * dt + 0.5 * a_w * dt * dt
        v = v + a_w * dt
        dR = _exp(w * dt)
        R = R @ dR
        F = I15.copy()
        F[0:3, 3:6] = np.eye(3) * dt
        F[3:6, 6:9] = -R @ _skew(f) * dt
        F[3:6, 9:12] = -R * dt
        F[6:9, 6:9] = dR.T
        F[6:9, 12:15] = -np.eye(3) * dt
        Q = np.zeros(16)
        Q[3:6] = (cfg.acc_noise * dt) ** 2
        Q[6:9] = (cfg.gyro_noise * dt) ** 2
        Q[9:12] = cfg.acc_bias_walk ** 2 * dt
        Q[12:15] = cfg.gyro_bias_walk ** 2 * dt
        Q[15] = cfg.vel_scale_walk ** 2 * dt
        P = F @ P @ F.T + np.diag(Q)
        if smooth:
            Fs[k] = F
    if smooth:
        for k in range(n - 2, -1, -1):
            pp, pv, pR, pba, pbg, psc = pred[k + 1]
            d = np.concatenate([out_p[k + 1] - pp, out_v[k + 1] - pv,
                                _log(pR.T @ out_R[k + 1]),
                                out_ba[k + 1] - pba, out_bg[k + 1] - pbg, [out_sc[k + 1] - psc]])
            C = np.linalg.solve(Pp[k + 1].T, Fs[k] @ Pf[k].T).T  # Pf Fᵀ Pp⁻¹
            dx = C @ d
            out_p[k] += dx[0:3]
            out_v[k] += dx[3:6]
            out_R[k] = out_R[k] @ _exp(dx[6:9])
            out_ba[k] += dx[9:12]
            out_bg[k] += dx[12:15]
            out_sc[k] += dx[15]
    return EkfTrack(imu[:, 0].copy(), out_p, out_v, out_R, out_ba, out_bg, out_s, out_sc)


def fuse_scan(scan: Scan, cfg: EkfConfig = EkfConfig(), max_gap_s: float = MAX_POSE_GAP_S) -> tuple[Scan, dict]:
    """The scan placed by :func:`fuse_scan_poses`, less its depth frames that fall in a gap of
    ``tracking.csv`` longer than ``max_gap_s`` seconds (or, tracking that comes regularly, 3 of its
    intervals: see :func:`sitelens.volume.scan.pose_gap_limit_s`) over which the tracked pose
    moved (more than 5 cm or 2°: :func:`sitelens.geo.poses.frames_in_pose_gaps`): across such a
    gap the EKF has no tracking velocity or attitude, only the IMU and, where ``gnss.csv`` is
    there, GNSS fixes at their rate (each good to ``gnss_sigma_m``, 1.5 m): metres of error over
    seconds either way, drift without GNSS and its noise with it. One warning gives how many frames and the gaps; InputError naming
    ``tracking.csv`` when no frame is left. ``info['frames_in_tracking_gaps']`` counts them."""
    for name in ("imu.csv", "tracking.csv"):      # as fuse_scan_poses says it
        if not (scan.root / name).exists():
            raise InputError(f"{scan.root / name}: --fuse needs the raw sensors imu.csv and tracking.csv "
                             "(gnss.csv optional)")
    tfile = scan.root / "tracking.csv"
    trk = read_csv_table(tfile, TRACKING_COLUMNS)
    trk = trk[np.argsort(trk[:, 0], kind="stable")]
    T_trk = np.tile(np.eye(4), (len(trk), 1, 1))          # the tracked poses, to tell a still camera by
    T_trk[:, :3, 3] = trk[:, 1:4]
    q = trk[:, 4:8]
    qn = np.linalg.norm(q, axis=1)
    if len(trk) and np.all(qn > 0):
        T_trk[:, :3, :3] = Rotation.from_quat(q / qn[:, None]).as_matrix()
    gap, spans, limit = frames_in_pose_gaps(trk[:, 0], scan.timestamps, max_gap_s, T_trk)
    check_gap_frames(tfile, "the tracking data", gap, spans, limit, logger)
    if gap.any():
        scan = scan.subset(~gap)
    poses, info = fuse_scan_poses(scan, cfg)
    info["frames_in_tracking_gaps"] = int(gap.sum())
    return scan.with_poses(poses), info


def fuse_scan_poses(scan: Scan, cfg: EkfConfig = EkfConfig()) -> tuple[np.ndarray, dict]:
    """Camera-to-world poses (N, 4, 4) at the scan's frame times from imu/gnss/tracking CSVs:
    calibrate the tracking IMU against the depth camera's IMU (Kabsch), then run the EKF. Frames in
    gaps of the tracking data are placed too (bridged by the IMU): :func:`fuse_scan` leaves them out."""
    root = scan.root
    for name in ("imu.csv", "tracking.csv"):
        if not (root / name).exists():
            raise InputError(f"{root / name}: --fuse needs the raw sensors imu.csv and tracking.csv (gnss.csv optional)")
    imu = read_csv_table(root / "imu.csv", IMU_COLUMNS)
    trk = read_csv_table(root / "tracking.csv", TRACKING_COLUMNS)
    gnss = read_csv_table(root / "gnss.csv", GNSS_COLUMNS) if (root / "gnss.csv").exists() else None
    if scan.timestamps[0] < imu[0, 0] - 0.05 or scan.timestamps[-1] > imu[-1, 0] + 0.05:
        raise InputError(f"{root / 'imu.csv'}: IMU data ({imu[0, 0]:.2f}–{imu[-1, 0]:.2f} s) does not cover the "
                         f"depth frames ({scan.timestamps[0]:.2f}–{scan.timestamps[-1]:.2f} s)")
    # as imu.csv: a tracking camera that stopped early would leave the rest of the flight to the IMU alone
    tol = max(0.05, float(np.median(np.diff(trk[:, 0])))) if len(trk) > 1 else 0.05
    if scan.timestamps[0] < trk[0, 0] - tol or scan.timestamps[-1] > trk[-1, 0] + tol:
        raise InputError(f"{root / 'tracking.csv'}: tracking data ({trk[0, 0]:.2f}–{trk[-1, 0]:.2f} s) does not "
                         f"cover the depth frames ({scan.timestamps[0]:.2f}–{scan.timestamps[-1]:.2f} s)")
    qn = np.linalg.norm(trk[:, 4:8], axis=1)
    if np.any(np.abs(qn - 1) > 1e-2):  # as poses.txt is checked (sitelens.io.depth.read_tum_poses)
        i = int(np.argmax(np.abs(qn - 1)))
        raise InputError(f"{root / 'tracking.csv'}: row {i + 2} quaternion qx, qy, qz, qw is not unit length "
                         f"(|q| = {qn[i]:.4f})")
    calib = calibrate_imus(trk[:, 0], trk[:, 11:14], imu[:, 0], imu[:, 1:4],  # R_cam_from_trk
                           names=(str(root / "tracking.csv"), str(root / "imu.csv")))
    R_cam_from_trk = calib.R_b_from_a
    q = trk[:, 4:8] / qn[:, None]
    R_w_trk = Rotation.from_quat(q).as_matrix()
    R_w_cam = R_w_trk @ R_cam_from_trk.T
    att = [(trk[i, 0], R_w_cam[i]) for i in range(len(trk))]
    vel = trk[:, [0, 8, 9, 10]]
    i0 = int(np.searchsorted(trk[:, 0], imu[0, 0]))
    i0 = min(i0, len(trk) - 1)
    track = run_ekf(decimate_imu(imu, cfg.imu_decimate), gnss, vel, att, trk[i0, 1:4], trk[i0, 8:11],
                    R_w_cam[i0], cfg)
    poses = track.world_from_body(scan.timestamps)
    info = {"imu_samples": int(len(imu)), "tracking_samples": int(len(trk)),
            "gnss_fixes": int(len(gnss)) if gnss is not None else 0,
            "calibration_rms_m_s2": round(calib.rms_m_s2, 4),
            "calibration_condition": round(calib.condition, 4),
            "calibration_about_gravity_sigma_deg": round(calib.about_gravity_sigma_deg, 3),
            "R_cam_from_trk": np.round(R_cam_from_trk, 6).tolist(),
            "position_sigma_m": round(float(np.median(track.sigma_p)), 4),
            "gyro_bias_rad_s": np.round(track.b_g[-1], 5).tolist(),
            "acc_bias_m_s2": np.round(track.b_a[-1], 4).tolist(),
            "tracking_velocity_scale_error": round(float(np.median(track.vel_scale)), 5)}
    return poses, info
