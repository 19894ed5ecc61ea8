"""IMU-to-IMU extrinsic rotation from two acceleration sequences by SVD (Kabsch).

Two IMUs on one rigid body see the same specific force in their own axes:
``acc_b(t) = R_b_from_a · acc_a(t)`` (lever-arm terms ignored: the IMUs sit close together and
rotation rates are low). Stacking time-aligned samples, the rotation minimising
``Σ |acc_b − R acc_a|²`` is the Kabsch/Umeyama solution ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ``
from the SVD ``U S Vᵀ`` of ``Σ acc_a acc_bᵀ``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitelens.errors import InputError


@dataclass(frozen=True)
class ImuCalibration:
    """``R_b_from_a``: (3, 3); ``rms_m_s2``: residual RMS of the aligned accelerations;
    ``samples``: aligned samples used; ``condition``: second/first singular value ratio of the
    cross-covariance without gravity (near 0: the motion did not excite enough axes; noise alone
    also gives near 1, so it does not tell a still recording); ``about_gravity_sigma_deg``: the
    turn about gravity's uncertainty, from the motion across gravity against the fit's residual
    (``about_gravity_sigma_deg``, the function)."""

    R_b_from_a: np.ndarray
    rms_m_s2: float
    samples: int
    condition: float
    about_gravity_sigma_deg: float = 0.0


def kabsch_rotation(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The rotation R (3, 3) minimising Σ wᵢ |bᵢ − R aᵢ|² for (N, 3) vectors (no centring)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 2:
        raise InputError(f"Kabsch: need two (N, 3) arrays with N ≥ 2, got {a.shape} and {b.shape}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float)
    H = (a * w[:, None]).T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    k = np.ones(n) / n
    return np.column_stack([np.convolve(x[:, i], k, mode="same") for i in range(x.shape[1])])


#: aligned samples (after the smoothing's edges are dropped) below which no rotation is fitted
MIN_CALIBRATION_SAMPLES = 10
#: the most uncertain turn about gravity (degrees, 1σ) a calibration is used with
MAX_ABOUT_GRAVITY_SIGMA_DEG = 3.0


def about_gravity_sigma_deg(A: np.ndarray, rms: float, independent: float) -> tuple[float, float]:
    """(1σ uncertainty in degrees of the fitted rotation about gravity, the motion's acceleration
    across gravity in m/s² RMS) for (N, 3) accelerations A of IMU a: gravity (their mean) fixes
    the two tilts, only the acceleration across it the turn about it. A turn δ moves that part by
    δ·|h|, so against the residual ``rms`` (m/s²) over ``independent`` independent samples (the
    span over the smoothing length) δ is known to rms / (|h|_rms · √independent). A recording
    held still: |h| is smoothed noise, δ tens of degrees (146° off for a σ that looked fine)."""
    g = A.mean(0)
    g = g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
    c = A - A.mean(0)
    h = c - np.outer(c @ g, g)
    h_rms = float(np.sqrt(np.mean(np.sum(h ** 2, 1))))
    if h_rms <= 0:
        return 180.0, 0.0
    return min(180.0, math.degrees(rms / (h_rms * math.sqrt(max(1.0, independent))))), h_rms


def calibrate_imus(t_a: np.ndarray, acc_a: np.ndarray, t_b: np.ndarray, acc_b: np.ndarray,
                   smooth_s: float = 0.1, names: tuple[str, str] | None = None) -> ImuCalibration:
    """R_b_from_a from accelerations of IMU a (times (N,), (N, 3) m/s²) and IMU b (M,), (M, 3).

    Both are low-passed over ``smooth_s``, b is interpolated at a's times in the overlap, and
    the samples are weighted equally. The mean (gravity) is kept: it fixes two axes, the
    motion's accelerations fix the third. InputError when the overlap leaves fewer than
    ``MIN_CALIBRATION_SAMPLES`` aligned samples; ``names``: the files of a and b, for its message.
    """
    what = f"IMU calibration of {names[0]} against {names[1]}" if names else "IMU calibration"
    lo, hi = max(t_a[0], t_b[0]), min(t_a[-1], t_b[-1])
    m = (t_a >= lo) & (t_a <= hi)
    span = f"{lo:.2f}–{hi:.2f} s" if hi >= lo else "none"
    if m.sum() < MIN_CALIBRATION_SAMPLES:
        raise InputError(f"{what}: the sequences overlap in only {int(m.sum())} samples (overlap {span}); "
                         f"need at least {MIN_CALIBRATION_SAMPLES}")
    na = max(1, int(round(smooth_s / np.median(np.diff(t_a)))))
    nb = max(1, int(round(smooth_s / np.median(np.diff(t_b)))))
    A = _smooth(acc_a, na)[m]
    Bs = _smooth(acc_b, nb)
    B = np.column_stack([np.interp(t_a[m], t_b, Bs[:, i]) for i in range(3)])
    edge = max(na, nb)
    A, B = A[edge:-edge or None], B[edge:-edge or None]
    if len(A) < MIN_CALIBRATION_SAMPLES:  # the smoothing's edges ate a short overlap
        raise InputError(f"{what}: the sequences overlap in only {int(m.sum())} samples (overlap {span}), "
                         f"{len(A)} once the {smooth_s:g} s smoothing's edges are dropped; need at least "
                         f"{MIN_CALIBRATION_SAMPLES}")
    R = kabsch_rotation(A, B)
    rms = float(np.sqrt(np.mean(np.sum((B - A @ R.T) ** 2, 1))))
    s = np.linalg.svd((A - A.mean(0)).T @ (B - B.mean(0)), compute_uv=False)
    t_used = t_a[m][edge:-edge or None]
    sigma, h_rms = about_gravity_sigma_deg(A, rms, (t_used[-1] - t_used[0]) / max(smooth_s, 1e-9))
    if sigma > MAX_ABOUT_GRAVITY_SIGMA_DEG:
        raise InputError(f"{what}: the accelerations barely vary across gravity ({h_rms:.3f} m/s² RMS against a "
                         f"fit residual of {rms:.3f} m/s²), so the turn between the IMUs about gravity is known "
                         f"only to ±{sigma:.0f}° (at most ±{MAX_ABOUT_GRAVITY_SIGMA_DEG:g}° is used): a recording "
                         "held still cannot calibrate them; move the rig (tilt, swing) while recording")
    return ImuCalibration(R, rms, len(A), float(s[1] / s[0]) if s[0] > 0 else 0.0, sigma)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))
