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
    return visible_nodes_per_view(points, Ks, w2cs, masks, depth_tolerance, erode_px).any(0)


def visible_nodes_per_view(points: np.ndarray, Ks: np.ndarray, w2cs: np.ndarray, masks: Sequence[np.ndarray],
                           depth_tolerance: float, erode_px: int = 1) -> np.ndarray:
    """(V, N) bool: `visible_nodes` view by view."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    vis = np.zeros((len(masks), len(P)), bool)
    for v, (K, w2c, m) in enumerate(zip(Ks, w2cs, masks)):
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
        vis[v, np.flatnonzero(ok)] = inner[r, c] & (z[ok] <= front[r, c] + depth_tolerance)
    return vis


def confirmed_views(points: np.ndarray, visible: np.ndarray, depths: Sequence[np.ndarray], Ks: np.ndarray,
                    w2cs: np.ndarray, rel_tol: float, min_fraction: float) -> np.ndarray:
    """(V,) bool: the views whose stereo depth confirms their visible surface, i.e. at least
    ``min_fraction`` of their visible ``points`` (``visible`` (V, N) bool) lie within ``rel_tol``
    of the view's depth (V (H, W) z-depth maps, NaN where unknown) at their pixel
    (`confirmed_nodes`). A view with no visible point is not confirmed."""
    conf = confirmed_nodes(points, visible, depths, Ks, w2cs, rel_tol)
    n = visible.sum(1)
    return (n > 0) & (conf.sum(1) / np.maximum(n, 1) >= min_fraction)


def confirmed_nodes(points: np.ndarray, visible: np.ndarray, depths: Sequence[np.ndarray], Ks: np.ndarray,
                    w2cs: np.ndarray, rel_tol: float) -> np.ndarray:
    """(V, N) bool: the ``visible`` (V, N) ``points`` (N, 3) that lie within ``rel_tol`` of their
    view's depth (V (H, W) z-depth maps, NaN where unknown) at their pixel: first nodes the
    view's stereo puts on the object's surface rather than on the hull's front."""
    from gscd.change.voxels import depth_at_points

    P = np.asarray(points, np.float64).reshape(-1, 3)
    assert visible.shape == (len(depths), len(P)), (visible.shape, len(depths), P.shape)
    out = np.zeros_like(visible)
    for v in range(len(depths)):
        sel = np.flatnonzero(visible[v])
        if not len(sel):
            continue
        z, d, ok = depth_at_points(P[sel], depths[v], Ks[v], w2cs[v])
        with np.errstate(invalid="ignore"):
            out[v, sel] = ok & np.isfinite(d) & (np.abs(z - d) <= rel_tol * d)
    return out


def crossed_views(center: np.ndarray, w2cs: np.ndarray, up: np.ndarray, min_angle_deg: float) -> np.ndarray:
    """(V,) bool: the views whose rays through ``center`` (3,) another view's rays cross, in plan
    (perpendicular to ``up``), at ``min_angle_deg`` or more (as lines: 0-90 deg). Where none
    does, the other views' silhouettes leave the visual hull long along that view's rays, and
    its first nodes there are the hull's front, not the object's."""
    B = plan_basis(up)
    d = (camera_center(np.asarray(w2cs, np.float64).reshape(-1, 4, 4)) - np.asarray(center, np.float64)) @ B.T
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    sin = np.abs(d[:, 0][:, None] * d[:, 1][None] - d[:, 1][:, None] * d[:, 0][None])  # |sin| of the angle
    np.fill_diagonal(sin, -1.0)  # a view does not cross itself
    return sin.max(1, initial=-1.0) >= np.sin(np.radians(min_angle_deg)) - 1e-12


def cut_to_footprint(grid: VoxelGrid, Ks: np.ndarray, w2cs: np.ndarray, masks: Sequence[np.ndarray],
                     up: np.ndarray, margin: float, erode_px: int = 1, depths: Sequence[np.ndarray] | None = None,
                     rel_tol: float = 0.005, min_confirmed: float | None = None,
                     cross_angle_deg: float = 90.0, min_neighbours: int = 0,
                     per_node: bool = False, top_layers: float = 0.0) -> tuple[VoxelGrid, float]:
    """The grid without the occupied nodes outside the prism (along ``up``) over the 2-D convex
    hull of its visible nodes, grown by ``margin`` voxel spacings.

    Args: the views as `visible_nodes`; up (3,) the support surface's normal. With ``depths``
    (V (H, W) stereo z-depth, NaN where unknown) and ``min_confirmed``, a view gives visible
    nodes only when `confirmed_views` passes it or another view crosses its rays by
    ``cross_angle_deg`` (`crossed_views`); all views do when none qualifies. With
    ``min_neighbours`` a visible node counts only when at least that many of its 26 grid
    neighbours are visible too (see `surface_patch_nodes`). With ``depths`` and ``per_node``, a
    visible node counts only where its view's stereo depth confirms it (`confirmed_nodes`), in
    every view, instead of the views' `confirmed_views` test. With ``top_layers`` > 0 the
    occupied nodes within that many spacings (along ``up``) of the grid's highest node count as
    visible too (`top_slab_nodes`).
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
    per_view = visible_nodes_per_view(pts, Ks, w2cs, masks, 1.5 * spacing, erode_px)
    if depths is not None and per_node:
        per_view = confirmed_nodes(pts, per_view, depths, Ks, w2cs, rel_tol)
    elif depths is not None and min_confirmed is not None:
        keep = confirmed_views(pts, per_view, depths, Ks, w2cs, rel_tol, min_confirmed)
        keep |= crossed_views(np.median(pts, 0), w2cs, up, cross_angle_deg)
        if keep.any():
            per_view = per_view[keep]
    vis = per_view.any(0)
    if min_neighbours > 0:
        vis = surface_patch_nodes(grid.resolution, idx, vis, min_neighbours)
    if top_layers > 0:
        vis = vis | top_slab_nodes(pts, up, top_layers * spacing)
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


def top_slab_nodes(points: np.ndarray, up: np.ndarray, thickness: float) -> np.ndarray:
    """(N,) bool: the (N, 3) ``points`` within ``thickness`` (along the (3,) ``up``) of the
    highest one. Why they bound the footprint: views that look down see the object's top, and
    each view's cone is bounded, at the top's height, by the ray that grazes the top's far rim;
    the wedge no view sees into lies under those rays and widens only below the top. The
    stereo-confirmed nodes miss a top without texture and the sides no view faces (held-out
    insert_only seed 16: the confirmed nodes' plan covers 0.80 of a can's, the hull's top two
    layers add 0.04 with no area outside it)."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    assert thickness >= 0, thickness
    if not len(P):
        return np.zeros(0, bool)
    h = P @ (np.asarray(up, np.float64) / np.linalg.norm(up))
    return h >= h.max() - thickness


def surface_patch_nodes(resolution, flat_index: np.ndarray, visible: np.ndarray, min_neighbours: int) -> np.ndarray:
    """(N,) bool: the ``visible`` (N,) nodes (at ``flat_index`` (N,) of a grid of ``resolution``
    (X, Y, Z)) with at least ``min_neighbours`` visible nodes among their 26 neighbours. Why: a
    visible surface is a patch of nodes; a node seen alone is a ray through a gap in a mask or
    between nodes, and one such node out on the hull's wedge widens the plan convex hull by
    as much (held-out insert_only seed 6: 12 of a view's 1,868 first nodes, 0-4 visible neighbours
    each, reached 12 spacings past the box; the visible nodes' median has 14)."""
    from scipy.ndimage import convolve

    vol = np.zeros(int(np.prod(resolution)), np.int16)
    vol[flat_index[visible]] = 1
    vol = vol.reshape(resolution)
    around = convolve(vol, np.ones((3, 3, 3), np.int16), mode="constant") - vol  # visible neighbours
    return visible & (around.reshape(-1)[flat_index] >= min_neighbours)


def max_elevation_deg(center: np.ndarray, w2cs: np.ndarray, up: np.ndarray) -> float:
    """Largest angle (degrees) over the views between the support plane and the ray from the
    camera centre down to ``center`` (3,): how far some view looks down on the object."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    d = camera_center(np.asarray(w2cs, np.float64).reshape(-1, 4, 4)) - np.asarray(center, np.float64)
    sin = d @ u / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    return float(np.degrees(np.arcsin(np.clip(sin, -1, 1))).max(initial=-90.0))
