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
    cross-covariance without gravity (near 0: the motion did not excite enough axes)."""

    R_b_from_a: np.ndarray
    rms_m_s2: float
    samples: int
    condition: float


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
    return ImuCalibration(R, rms, len(A), float(s[1] / s[0]) if s[0] > 0 else 0.0)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))
