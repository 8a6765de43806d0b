"""Footprint prior for an inserted object's visual hull: cut it to the prism over what the views see.

An inserted object has no pre-change views, so its grid is the intersection of the viewing cones
of a few post-change masks, carved where stereo sees through it. Every view looks at the object
from roughly one side, and the cones leave a wedge behind it that no view sees into: the hull's
"shadow" along the rays, which hugs the support surface and projects beside the object in new
views (held-out insert_only seed 5: a thin box's hull reached 43 mm behind its 28 mm half-depth,
precision 0.70). No image of the detection views can cut it.

The prior: seen from above, an object standing on the support surface does not reach beyond
the region its visible surface covers. The visible surface is the first occupied node along each
ray through the inside of a view's mask (views that look down see the top, so its plan covers
the object's depth); the grid keeps only the nodes whose projection along the support normal
falls inside the 2-D convex hull of the visible nodes' projections (plus a margin). Rays near
the outline of the mask and the grid's silhouette are not used: a mask a pixel wider than the
object puts rays past its sides, and their first node lies in the wedge.

Conventions as `gscd.cameras`: K maps camera coordinates to pixel coordinates where pixel
(row, col) covers [col, col + 1) x [row, row + 1); w2c (4, 4) world -> camera (OpenCV axes).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.ndimage import binary_erosion

from gscd.cameras import camera_center
from gscd.change.voxels import VoxelGrid, pixel_index


def plan_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane perpendicular to the (3,) ``up`` direction."""
    u = np.asarray(up, np.float64)
    assert u.shape == (3,) and np.linalg.norm(u) > 0, u
    u = u / np.linalg.norm(u)
    a = np.eye(3)[int(np.argmin(np.abs(u)))]  # the axis least parallel to up
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1)])


def visible_nodes(points: np.ndarray, Ks: np.ndarray, w2cs: np.ndarray, masks: Sequence[np.ndarray],
                  depth_tolerance: float, erode_px: int = 1) -> np.ndarray:
    """Which of the (N, 3) world points some view sees first along a ray through its mask.

    Args:
        points: (N, 3) occupied node positions. Ks: (V, 3, 3). w2cs: (V, 4, 4). masks: V (H, W)
            bool, the object's mask in each view (a point hidden behind another object projects
            outside it).
        depth_tolerance: a point counts as first when its z-depth is within this of the nearest
            point in its pixel (about one voxel spacing: a surface is one or two nodes thick).
        erode_px: pixels ignored next to the outline of the mask and of the points' silhouette
            (rays there pass the object's sides).
    Returns:
        (N,) bool.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    vis = np.zeros(len(P), bool)
    for K, w2c, m in zip(Ks, w2cs, masks):
        m = np.asarray(m, bool)
        H, W = m.shape
        rows, cols, ok = pixel_index(P, K, w2c, W, H)
        if not ok.any():
            continue
        z = P @ w2c[2, :3] + w2c[2, 3]
        front = np.full((H, W), np.inf)
        np.minimum.at(front, (rows[ok], cols[ok]), z[ok])
        inner = np.isfinite(front) & m
        if erode_px > 0:
            inner = binary_erosion(inner, np.ones((3, 3), bool), iterations=erode_px)
        r, c = rows[ok], cols[ok]
        vis[np.flatnonzero(ok)] |= inner[r, c] & (z[ok] <= front[r, c] + depth_tolerance)
    return vis


def cut_to_footprint(grid: VoxelGrid, Ks: np.ndarray, w2cs: np.ndarray, masks: Sequence[np.ndarray],
                     up: np.ndarray, margin: float, erode_px: int = 1) -> tuple[VoxelGrid, float]:
    """The grid without the occupied nodes outside the prism (along ``up``) over the 2-D convex
    hull of its visible nodes, grown by ``margin`` voxel spacings.

    Args: the views as `visible_nodes`; up (3,) the support surface's normal.
    Returns: (grid, fraction of the occupied nodes kept). The grid is returned unchanged when
    fewer than three visible nodes span a plan area (nothing to bound it by).
    """
    from scipy.spatial import ConvexHull, QhullError

    assert margin >= 0 and erode_px >= 0, (margin, erode_px)
    occ = grid.occupancy.reshape(-1).copy()
    idx = np.flatnonzero(occ)
    if len(idx) == 0:
        return grid, 1.0
    spacing = float(grid.spacing.max())
    pts = grid.node_points().reshape(-1, 3)[idx]
    vis = visible_nodes(pts, Ks, w2cs, masks, 1.5 * spacing, erode_px)
    q = pts @ plan_basis(up).T
    if vis.sum() < 3:
        return grid, 1.0
    try:
        hull = ConvexHull(q[vis])
    except QhullError:  # the visible nodes lie on a line in plan
        return grid, 1.0
    # hull.equations rows (a, b, c): a x + b y + c <= 0 inside, (a, b) unit outward normals.
    inside = (q @ hull.equations[:, :2].T + hull.equations[:, 2] <= margin * spacing).all(1)
    occ[idx[~inside]] = False
    return VoxelGrid(occ.reshape(grid.resolution), grid.bbox_min, grid.bbox_max), float(inside.mean())


def max_elevation_deg(center: np.ndarray, w2cs: np.ndarray, up: np.ndarray) -> float:
    """Largest angle (degrees) over the views between the support plane and the ray from the
    camera centre down to ``center`` (3,): how far some view looks down on the object."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    d = camera_center(np.asarray(w2cs, np.float64).reshape(-1, 4, 4)) - np.asarray(center, np.float64)
    sin = d @ u / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    return float(np.degrees(np.arcsin(np.clip(sin, -1, 1))).max(initial=-90.0))
