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


def beside_the_base(points: np.ndarray, up: np.ndarray, height_frac: float = 0.15, cell_frac: float = 0.05,
                    min_count: int = 3, max_frac: float = 0.5, min_widening: float = 0.1) -> np.ndarray:
    """(M,) bool: the points of an object's (M, 3) cloud that lie on its support beside it.

    A move-out mask can merge a flat pattern printed on the support next to the object (a
    segmenter returns "object and the decal at its foot" as one confident whole), and its depth
    points then join the object's template: they widen the template's box, the pre-view box
    prompts merge the pattern again, and the 3D mask holds it. Such points lie at the cloud's base
    height and under none of the object: a point is flagged when it lies within ``height_frac``
    of the cloud's height above its base (1st and 99th percentiles along ``up``), and in a plan
    cell (side ``cell_frac`` of that height) whose 8-neighbourhood holds fewer than ``min_count``
    points above that band. A box's or can's own foot lies under its walls and stays. When more
    than ``max_frac`` of the cloud would go, nothing is flagged: that cloud is mostly support.
    Nothing is flagged either when the flagged points widen the cloud's plan extent (along the
    plan axes of `gscd.change.footprint.plan_basis`) by under ``min_widening`` of it: the points
    matter only through the box they span, and a template's box prompts grow by 5 % anyway.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    u = np.asarray(up, np.float64)
    assert u.shape == (3,) and np.linalg.norm(u) > 0, u
    assert height_frac > 0 and cell_frac > 0 and min_count >= 1, (height_frac, cell_frac, min_count)
    out = np.zeros(len(P), bool)
    if len(P) < 20:
        return out
    from scipy.ndimage import binary_dilation

    from gscd.change.footprint import plan_basis

    h = P @ (u / np.linalg.norm(u))
    base, top = np.percentile(h, [1, 99])
    if not top > base:
        return out
    low = h < base + height_frac * (top - base)
    q = P @ plan_basis(u).T
    ij = np.floor((q - q.min(0)) / (cell_frac * (top - base))).astype(np.int64)
    counts = np.zeros(ij.max(0) + 1, np.int64)
    np.add.at(counts, tuple(ij[~low].T), 1)
    covered = binary_dilation(counts >= min_count, structure=np.ones((3, 3), bool))
    out = low & ~covered[tuple(ij.T)]
    if not out.any() or out.sum() > max_frac * len(P):
        return np.zeros(len(P), bool)
    kept = q[~out]
    widening = ((q.max(0) - kept.max(0)) + (kept.min(0) - q.min(0))) / np.maximum(q.max(0) - q.min(0), 1e-12)
    return out if widening.max() >= min_widening else np.zeros(len(P), bool)
