"""Rigid poses: interpolation of a camera trajectory."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def interpolate_poses(t_src: np.ndarray, T_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-to-world poses at times ``t`` (M,) from a trajectory ``t_src`` (N,), ``T_src`` (N, 4, 4).

    Positions are interpolated linearly, rotations by slerp; times are seconds, ``t`` must lie
    within ``[t_src[0], t_src[-1]]`` (clip it first). Returns (M, 4, 4).
    """
    slerp = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = slerp(t).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(t, t_src, T_src[:, k, 3])
    return out
