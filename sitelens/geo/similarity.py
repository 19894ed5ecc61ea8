"""Least-squares similarity (Umeyama 1991) between point sets."""
from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True) -> np.ndarray:
    """Least-squares dst ≈ s R src + t for (N, d) arrays (s = 1 when not with_scale); returns the
    (d+1, d+1) homogeneous transform dst_from_src."""
    d = src.shape[1]
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[-1, -1] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 and with_scale else 1.0
    T = np.eye(d + 1)
    T[:d, :d] = s * R
    T[:d, d] = mu_d - s * R @ mu_s
    return T
