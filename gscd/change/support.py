"""The support surface objects are moved on: the world's up direction from the cameras and the
normal of the dominant plane near it (pair turns objects about it, segment3d's footprint prior
and refine's turn scan use it too).

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4).
"""

from __future__ import annotations

import numpy as np


def up_axis(w2c: np.ndarray) -> np.ndarray:
    """(C, 4, 4) world-to-camera -> (3,) unit world "up": the mean of the cameras' -y axes."""
    w2c = np.asarray(w2c, np.float64).reshape(-1, 4, 4)
    up = -w2c[:, 1, :3].sum(0)  # row 1 of R is the camera y axis in world coordinates
    n = np.linalg.norm(up)
    if n < 1e-9:
        raise ValueError("up_axis: the cameras' up directions cancel out")
    return up / n



def support_normal(points: np.ndarray, up_hint: np.ndarray, max_angle_deg: float = 30.0, iterations: int = 500,
                   rel_tolerance: float = 0.01, seed: int = 0) -> np.ndarray:
    """(3,) unit normal of the dominant plane of (N, 3) scene points among planes within
    ``max_angle_deg`` of ``up_hint``, oriented along it: the surface objects are moved on.
    RANSAC on 3-point samples; inlier distance ``rel_tolerance`` times the points' spread.
    Falls back to ``up_hint`` (normalised) when fewer than 3 points or no plane qualifies."""
    hint = np.asarray(up_hint, np.float64) / np.linalg.norm(up_hint)
    X = np.asarray(points, np.float64).reshape(-1, 3)
    if len(X) < 3:
        return hint
    tol = rel_tolerance * float(np.linalg.norm(X.std(0)))
    cos_max = np.cos(np.radians(max_angle_deg))
    rng = np.random.default_rng(seed)
    best_n, best_count = None, 0
    for _ in range(iterations):
        s = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if n @ hint < 0:
            n = -n
        if n @ hint < cos_max:
            continue
        count = int((np.abs((X - s[0]) @ n) < tol).sum())
        if count > best_count:
            best_n, best_count = n, count
    return hint if best_n is None else best_n
