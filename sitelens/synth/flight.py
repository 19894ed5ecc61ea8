"""The drone's flight in front of the synthetic facade, its attitude and its telemetry.

Frames: the facade frame F (see :mod:`sitelens.synth.facade_geometry`) for the path, local
ENU metres (origin = drawing origin) for the truth, WGS84 for the telemetry. Attitude follows
the DJI gimbal convention of docs/SCENE_FORMAT.md: yaw = compass heading of the optical axis
(degrees clockwise from north), pitch = elevation (negative looking down), roll about the
optical axis (positive clockwise seen from behind).
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
from scipy.interpolate import CubicSpline

from sitelens.synth.render import Pose

# (time fraction, camera (x, y, z) in F, looked-at drawing point (x, y)); the flight visits each
# marker cluster at 3.5–5 m, views the facade up to ±40° out of plane, low (ground) and high (sky);
# from t ≈ 0.4–0.5 and t ≥ 0.7 it sees no marker.
WAYPOINTS = (
    (0.00, (-6.5, 2.6, 12.5), (4.0, 2.2)),
    (0.10, (1.8, 2.5, 6.0), (4.1, 2.3)),
    (0.17, (4.2, 2.25, 3.6), (4.15, 2.2)),
    (0.26, (7.5, 4.6, 7.0), (9.5, 5.5)),
    (0.35, (11.7, 9.3, 4.2), (12.0, 9.3)),
    (0.45, (14.5, 12.0, 8.0), (16.5, 14.8)),
    (0.55, (20.2, 9.4, 4.6), (20.0, 9.3)),
    (0.65, (27.0, 7.0, 9.0), (19.5, 7.0)),
    (0.76, (20.0, 2.0, 11.0), (15.0, 0.3)),
    (0.88, (14.0, 2.2, 7.5), (16.0, 1.5)),
    (1.00, (8.0, 5.8, 5.0), (8.0, 5.8)),
)


def R_world_from_cam(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """(3, 3) camera (OpenCV axes) → ENU for a DJI-convention attitude."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    z = np.array([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)])
    x0 = np.array([np.cos(y), -np.sin(y), 0.0])
    y0 = np.cross(z, x0)
    x = np.cos(r) * x0 + np.sin(r) * y0
    yy = -np.sin(r) * x0 + np.cos(r) * y0
    return np.column_stack([x, yy, z])


def attitude_from_R(R_world_from_cam_: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`R_world_from_cam`: (yaw ∈ [0, 360), pitch, roll) in degrees."""
    x, z = R_world_from_cam_[:, 0], R_world_from_cam_[:, 2]
    pitch = np.degrees(np.arcsin(np.clip(z[2], -1, 1)))
    yaw = np.degrees(np.arctan2(z[0], z[1])) % 360.0
    yr = np.radians(yaw)
    x0 = np.array([np.cos(yr), -np.sin(yr), 0.0])
    y0 = np.cross(z, x0)
    roll = np.degrees(np.arctan2(x @ y0, x @ x0))
    return float(yaw), float(pitch), float(roll)


def look_at(C: np.ndarray, target: np.ndarray, roll_deg: float, R_world_from_F: np.ndarray) -> np.ndarray:
    """R_cam_from_F of a camera at ``C`` (F) looking at ``target`` (F) with the given roll."""
    d = R_world_from_F @ (target - C)
    d /= np.linalg.norm(d)
    yaw = np.degrees(np.arctan2(d[0], d[1]))
    pitch = np.degrees(np.arcsin(d[2]))
    R_wc = R_world_from_cam(yaw, pitch, roll_deg)
    return R_wc.T @ R_world_from_F


@dataclass(frozen=True)
class FlightPath:
    """A smooth path: camera centre and looked-at point as cubic splines of time (seconds)."""

    duration_s: float
    center: CubicSpline      # t -> (3,) F
    target: CubicSpline      # t -> (3,) F
    roll: CubicSpline        # t -> degrees
    R_world_from_F: np.ndarray

    def pose(self, t: float) -> Pose:
        C = np.asarray(self.center(t), float)
        R = look_at(C, np.asarray(self.target(t), float), float(self.roll(t)), self.R_world_from_F)
        return Pose(R_cam_from_F=R, C_F=C)

    def speed(self, t: float) -> float:
        return float(np.linalg.norm(self.center(t, 1)))


def make_path(rng: np.random.Generator, duration_s: float, R_world_from_F: np.ndarray) -> FlightPath:
    """The waypoint path with a seed-dependent jitter (±0.3 m, targets ±0.3 m) and a gentle wobble."""
    s = np.array([w[0] for w in WAYPOINTS]) * duration_s
    C = np.array([w[1] for w in WAYPOINTS], float)
    T = np.array([(w[2][0], w[2][1], 0.0) for w in WAYPOINTS], float)
    C += rng.uniform(-0.3, 0.3, C.shape) * np.array([1.0, 1.0, 0.5])
    T[:, :2] += rng.uniform(-0.3, 0.3, (len(T), 2))
    # wobble: a few slow sinusoids, as a hovering drone drifts
    tt = np.linspace(0.0, duration_s, 4 * len(s) + 1)
    Cs = CubicSpline(s, C, bc_type="natural")(tt)
    Ts = CubicSpline(s, T, bc_type="natural")(tt)
    for k in range(3):
        f = rng.uniform(0.05, 0.2)
        ph = rng.uniform(0, 2 * np.pi, 3)
        Cs += 0.08 * np.sin(2 * np.pi * f * tt[:, None] + ph)
    roll = rng.uniform(-2.0, 2.0, len(tt))
    roll = np.convolve(roll, np.ones(5) / 5, mode="same")
    return FlightPath(duration_s=duration_s, center=CubicSpline(tt, Cs, bc_type="natural"),
                      target=CubicSpline(tt, Ts, bc_type="natural"),
                      roll=CubicSpline(tt, roll, bc_type="natural"), R_world_from_F=R_world_from_F)


# ---------------------------------------------------------------------------------------------
# Earth coordinates: thin wrappers over sitelens.geo.earth
# ---------------------------------------------------------------------------------------------
def enu_to_geodetic(enu: np.ndarray, lat0: float, lon0: float, alt0: float) -> np.ndarray:
    """ENU metres (N, 3) around (lat0, lon0, alt0 ellipsoidal) → (N, 3) lat°, lon°, alt m (WGS84)."""
    from sitelens.geo.earth import EnuFrame

    lat, lon, alt = EnuFrame(lat0, lon0, alt0).to_geodetic(np.asarray(enu, float).reshape(-1, 3))
    return np.column_stack([lat, lon, alt])


def geodetic_to_enu(lla: np.ndarray, lat0: float, lon0: float, alt0: float) -> np.ndarray:
    """Inverse of :func:`enu_to_geodetic`: (N, 3) lat°, lon°, alt → ENU metres (N, 3)."""
    from sitelens.geo.earth import EnuFrame

    lla = np.asarray(lla, float).reshape(-1, 3)
    return EnuFrame(lat0, lon0, alt0).to_enu(lla[:, 0], lla[:, 1], lla[:, 2])


# ---------------------------------------------------------------------------------------------
# Telemetry errors and files
# ---------------------------------------------------------------------------------------------
def gauss_markov(rng: np.random.Generator, t: np.ndarray, tau_s: float, dims: int) -> np.ndarray:
    """A unit-variance first-order Gauss–Markov process sampled at times ``t`` (N,) → (N, dims)."""
    out = np.empty((len(t), dims))
    out[0] = rng.normal(0, 1, dims)
    for k in range(1, len(t)):
        phi = np.exp(-(t[k] - t[k - 1]) / tau_s)
        out[k] = phi * out[k - 1] + np.sqrt(1 - phi * phi) * rng.normal(0, 1, dims)
    return out


@dataclass(frozen=True)
class TelemetryErrors:
    """Errors added to the true telemetry: ENU metres (N, 3) and gimbal degrees (N, 3)."""

    enu_m: np.ndarray
    attitude_deg: np.ndarray
    horizontal_rms_m: float
    vertical_rms_m: float


def telemetry_errors(rng: np.random.Generator, t: np.ndarray, *, horizontal_rms_m: float = 1.5,
                     vertical_rms_m: float | None = None, tau_s: float = 20.0,
                     attitude_sigma_deg: float = 1.0) -> TelemetryErrors:
    """GPS error as a Gauss–Markov process (τ = ``tau_s``) scaled so that this flight's own
    horizontal RMS is exactly ``horizontal_rms_m`` and its vertical RMS ``vertical_rms_m``
    (drawn in 0.2–0.5 m when None); gimbal angles get a faster GM error of σ ≈ 1°."""
    if vertical_rms_m is None:
        vertical_rms_m = float(rng.uniform(0.2, 0.5))
    g = gauss_markov(rng, t, tau_s, 3)
    h = g[:, :2]
    g[:, :2] = h * horizontal_rms_m / np.sqrt(np.mean(np.sum(h * h, axis=1)))
    g[:, 2] = g[:, 2] * vertical_rms_m / np.sqrt(np.mean(g[:, 2] ** 2))
    att = gauss_markov(rng, t, 3.0, 3) * attitude_sigma_deg
    return TelemetryErrors(enu_m=g, attitude_deg=att, horizontal_rms_m=horizontal_rms_m, vertical_rms_m=vertical_rms_m)


@dataclass(frozen=True)
class TelemetryRow:
    frame: int
    t_s: float
    lat: float
    lon: float
    abs_alt_m: float
    rel_alt_m: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    iso: int
    shutter_s: float
    ev: float


START_TIME = datetime(2026, 6, 12, 10, 15, 3, 120000)


def _srt_time(t: float) -> str:
    ms = int(round(t * 1000))
    h, ms = divmod(ms, 3600_000)
    m, ms = divmod(ms, 60_000)
    s, ms = divmod(ms, 1000)
    return f"{h:02d}:{m:02d}:{s:02d},{ms:03d}"


def format_srt(rows: list[TelemetryRow], fps: float) -> str:
    """DJI Mavic 3 style SRT, one subtitle per frame, with the gimbal block of newer firmware."""
    out = io.StringIO()
    dt = 1.0 / fps
    for i, r in enumerate(rows):
        stamp = (START_TIME + timedelta(seconds=r.t_s)).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
        yaw = (r.yaw_deg + 180.0) % 360.0 - 180.0        # DJI writes gimbal yaw in (-180, 180]
        out.write(f"{i + 1}\n{_srt_time(r.t_s)} --> {_srt_time(r.t_s + dt)}\n")
        out.write(f'<font size="28">FrameCnt: {r.frame + 1}, DiffTime: {int(round(dt * 1000))}ms\n{stamp}\n')
        out.write(f"[iso: {r.iso}] [shutter: 1/{1.0 / r.shutter_s:.1f}] [fnum: 2.8] [ev: {r.ev:g}] [ct: 5300] "
                  f"[color_md : default] [focal_len: 24.00] [latitude: {r.lat:.6f}] [longitude: {r.lon:.6f}] "
                  f"[rel_alt: {r.rel_alt_m:.3f} abs_alt: {r.abs_alt_m:.3f}] "
                  f"[gb_yaw: {yaw:.1f} gb_pitch: {r.pitch_deg:.1f} gb_roll: {r.roll_deg:.1f}] </font>\n\n")
    return out.getvalue()


CSV_COLUMNS = ("frame", "t_s", "lat", "lon", "abs_alt_m", "rel_alt_m", "gimbal_yaw_deg", "gimbal_pitch_deg", "gimbal_roll_deg")


def format_csv(rows: list[TelemetryRow]) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([r.frame, f"{r.t_s:.4f}", f"{r.lat:.8f}", f"{r.lon:.8f}", f"{r.abs_alt_m:.3f}", f"{r.rel_alt_m:.3f}",
                    f"{r.yaw_deg % 360.0:.2f}", f"{r.pitch_deg:.2f}", f"{r.roll_deg:.2f}"])
    return out.getvalue()
