"""3D segmentation of an inserted object from its post-change move-in masks (method step 7).

An inserted object has no pre-change views: its grid is voted over the detection views' move-in
masks (the authors sample points in the scene box and keep those inside every mask), then cut
where the pre-change surface is in front, carved where stereo sees through it
(`gscd.change.stereo`), eroded, kept to its largest piece (where views abstain on hidden
nodes, the piece with the most nodes no view hides; with ``inserted_keep_under``, what the
erosion cut off under it too), cut to the footprint of its visible
surface (`gscd.change.footprint`), and dropped when its silhouettes do not cover its masks.
Parameters are `gscd.change.segment3d.Segment3DParams`'s ``inserted_*`` and ``stereo_*``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gscd.cameras import camera_center
from gscd.change.segment3d import Segment3DParams, Segment3DResult, _nondegenerate
from gscd.change.voxels import (VoxelGrid, behind_surface, expand_box, mask_votes, occluded_mask_votes, pixel_index,
                                vote_grid)


def segment_inserted(
    masks: Sequence[np.ndarray],
    Ks: np.ndarray,
    w2cs: np.ndarray,
    scene_min: np.ndarray,
    scene_max: np.ndarray,
    params: Segment3DParams = Segment3DParams(),
    depths: Sequence[np.ndarray] | None = None,
    images: Sequence[np.ndarray] | None = None,
    up: np.ndarray | None = None,
) -> Segment3DResult:
    """3D segmentation of an inserted object from its post-change move-in masks (world frame).

    1. Sample ``inserted_samples`` points (along mask rays or uniformly in the scene box, see
       ``params.inserted_sampling``); keep those seen by at least
       ``inserted_min_views`` views and inside the mask in >= ``inserted_vote`` of them (with
       ``depths`` and ``inserted_max_hidden``, a view where the point is hidden behind the
       pre-change surface outside its mask does not vote).
    2. Keep the kept points within the ``inserted_percentile`` of distance to their median (drops
       stray carvings far from the object).
    3. Vote a grid over their box grown ``bbox_expand`` as for moved objects.

    Args:
        masks: V (H_v, W_v) bool move-in masks of this object. Ks: (V, 3, 3). w2cs: (V, 4, 4).
        scene_min, scene_max: (3,) the region the object can be in (e.g. the SfM points' box).
        depths: optional V (H_v, W_v) z-depth at the same views of what was there before and
            still is (the pre-change model rendered without the moved and removed objects);
            with ``params.inserted_depth_margin`` points behind that surface are dropped (steps 1, 3).
        images: optional V (H_v, W_v, 3) uint8 captures of the same views; with
            ``params.inserted_stereo_margin`` the grid's nodes that a view sees through (stereo
            depth of its mask pixels, `gscd.change.stereo`) are carved (step 4).
        up: optional (3,) support-surface normal; with ``params.inserted_footprint_margin`` the
            grid is cut to the prism over its visible surface's plan (`footprint_cut`), and with
            ``params.stereo_slanted_planes`` the stereo also sweeps planes level with it and
            upright (`gscd.change.stereo.slanted_families`).
    4. Carve (optionally, in this order) the nodes behind the surface of ``depths``, those a
       capture sees through, erode, keep the largest piece (and the nodes under it that the
       erosion cut off, `pieces_under`), and cut to the footprint; a grid
       whose silhouettes do not cover its masks is dropped.
    """
    V = len(masks)
    if V == 0:
        return Segment3DResult(None, np.zeros(0, np.int64), [], None, "no move-in masks")
    lo, hi = np.asarray(scene_min, np.float64), np.asarray(scene_max, np.float64)
    if not np.all(hi > lo):
        raise ValueError(f"segment_inserted: scene box max {hi} must exceed min {lo}")
    masks = [np.asarray(m, bool) for m in masks]
    rng = np.random.default_rng(params.seed)
    if params.inserted_sampling == "rays":
        pts = mask_ray_samples(masks, Ks, w2cs, lo, hi, params.inserted_samples, rng)
    elif params.inserted_sampling == "uniform":
        pts = lo + rng.random((params.inserted_samples, 3)) * (hi - lo)
    else:
        raise ValueError(f"inserted_sampling: expected 'rays' or 'uniform', got {params.inserted_sampling!r}")
    need = max(1, min(params.inserted_min_views, V))
    carve = depths is not None and params.inserted_depth_margin is not None
    if carve and len(depths) != V:
        raise ValueError(f"segment_inserted: {len(depths)} depth maps for {V} masks")
    occluded = carve and params.inserted_max_hidden is not None
    if occluded:
        seen, inside, hidden, vetoed = occluded_mask_votes(pts, masks, depths, Ks, w2cs, params.inserted_depth_margin)
        framed = seen + hidden
        sel = ((framed >= need) & (seen >= min(2, need)) & (inside >= params.inserted_vote * seen - 1e-9)
               & (hidden <= params.inserted_max_hidden * framed + 1e-9) & ~vetoed)
    else:
        seen, inside = mask_votes(pts, masks, Ks, w2cs)
        sel = (seen >= need) & (inside >= params.inserted_vote * seen - 1e-9)
        if carve:
            sel[sel] = ~behind_surface(pts[sel], depths, Ks, w2cs, params.inserted_depth_margin)
    if sel.sum() < 4:
        return Segment3DResult(None, np.arange(V), masks, None, f"only {int(sel.sum())} sampled points agree with the move-in masks")
    p = pts[sel]
    d = np.linalg.norm(p - np.median(p, 0), axis=1)
    p = p[d <= np.percentile(d, params.inserted_percentile)]
    blo, bhi = _nondegenerate(*expand_box(p.min(0), p.max(0), params.bbox_expand))
    min_views = max(params.min_views, need)
    dil = params.dilation if params.inserted_dilation is None else params.inserted_dilation
    if occluded:
        grid = vote_grid(blo, bhi, params.resolution, masks, Ks, w2cs, params.vote_threshold, min_views, dil,
                         depths=depths, hidden_margin=params.inserted_depth_margin,
                         max_hidden=params.inserted_max_hidden, min_seen=min(2, need))
    else:
        grid = vote_grid(blo, bhi, params.resolution, masks, Ks, w2cs, params.vote_threshold, min_views, dil)
    unhidden = None  # with views abstaining: (X, Y, Z) bool, nodes no view hides
    stereo_depths = None  # the stereo carving's depth maps, for the footprint prior
    if carve:
        occ = grid.occupancy.reshape(-1).copy()
        nodes = grid.node_points().reshape(-1, 3)
        if occluded:
            _, _, hidden, vetoed = occluded_mask_votes(nodes[occ], masks, depths, Ks, w2cs, params.inserted_depth_margin)
            unhidden = np.zeros(occ.shape, bool)
            unhidden[np.flatnonzero(occ)] = hidden == 0
            unhidden = unhidden.reshape(grid.resolution)
            occ[occ] = ~vetoed
        else:
            occ[occ] = ~behind_surface(nodes[occ], depths, Ks, w2cs, params.inserted_depth_margin)
        grid = VoxelGrid(occ.reshape(grid.resolution), grid.bbox_min, grid.bbox_max)
    if params.inserted_stereo_margin is not None and images is not None:
        if len(images) != V:
            raise ValueError(f"segment_inserted: {len(images)} images for {V} masks")
        decide = params.stereo_surface_max_seen_through is not None and depths is not None
        # Swept on back to the surface that was there before (for the decision only): a grid the
        # views see that surface through almost everywhere is not an object (its masks are on it).
        carved, seen, stereo_depths = _carve(grid, images, masks, Ks, w2cs, params.inserted_stereo_margin,
                                             params.stereo(), depths if decide else None, up)
        if decide and seen > params.stereo_surface_max_seen_through:
            return Segment3DResult(None, np.arange(V), masks, None,
                                   f"the views see the surface that was there before through {seen:.2f} of its grid")
        grid = carved
    uneroded = grid.occupancy
    if params.inserted_erosion > 0:
        from scipy.ndimage import binary_erosion

        grid = VoxelGrid(binary_erosion(grid.occupancy, iterations=params.inserted_erosion), grid.bbox_min, grid.bbox_max)
    if params.inserted_largest_component and grid.occupancy.any():
        # Where views abstain on hidden nodes, a piece only hidden views allow can outgrow the
        # part every view sees (erosion may cut the two apart): count the nodes no view hides.
        weight = None if unhidden is None else unhidden & grid.occupancy
        keep = largest_component(grid.occupancy, weight)
        if params.inserted_keep_under and up is not None:
            keep |= pieces_under(grid, keep, uneroded, up)
        grid = VoxelGrid(keep, grid.bbox_min, grid.bbox_max)
    if params.inserted_footprint_margin is not None and up is not None and grid.occupancy.any():
        from gscd.change.footprint import max_elevation_deg

        centre = np.median(grid.occupied_points(), 0)
        if max_elevation_deg(centre, w2cs, up) >= params.inserted_footprint_min_elevation:
            grid = footprint_cut(grid, Ks, w2cs, masks, up, stereo_depths, params)
    if params.inserted_min_coverage is not None or params.inserted_median_coverage is not None:
        cover = mask_coverage(grid, masks, Ks, w2cs)  # V >= 1 here
        best, median = float(cover.max()), float(np.median(cover))
        if params.inserted_min_coverage is not None and best < params.inserted_min_coverage:
            return Segment3DResult(None, np.arange(V), masks, None,
                                   f"its masks are not of one object: the grid's silhouette covers at most {best:.2f} of one")
        if params.inserted_median_coverage is not None and median < params.inserted_median_coverage:
            return Segment3DResult(None, np.arange(V), masks, None,
                                   f"its masks are not of one object: the grid's silhouette covers "
                                   f"{', '.join(f'{c:.2f}' for c in cover)} of them (median {median:.2f})")
    return Segment3DResult(grid, np.arange(V), masks, None)


def footprint_cut(grid: VoxelGrid, Ks: np.ndarray, w2cs: np.ndarray, masks: Sequence[np.ndarray], up: np.ndarray,
                  stereo_depths: Sequence[np.ndarray] | None, params: Segment3DParams) -> VoxelGrid:
    """The grid cut to its footprint (`gscd.change.footprint.cut_to_footprint` with the
    ``inserted_footprint_*`` params; views as `segment_inserted`, ``stereo_depths`` V (H, W)
    z-depth maps with NaN where unknown, or None). With ``inserted_footprint_per_node`` the
    stereo-confirmed visible nodes bound it; when that cut leaves the grid's silhouette covering
    less than ``1 - inserted_footprint_max_uncover`` of what it covered of some view's mask, the
    view rule (``inserted_footprint_min_confirmed``) cuts instead: the prior may only take what
    the silhouettes do not need, and a few confirmed nodes in one corner of the object would
    uncover masks the object fills."""
    from gscd.change.footprint import cut_to_footprint

    def cut(per_node: bool) -> VoxelGrid:
        return cut_to_footprint(grid, Ks, w2cs, masks, up, params.inserted_footprint_margin,
                                params.inserted_footprint_erode_px, stereo_depths, params.inserted_stereo_margin or 0.0,
                                params.inserted_footprint_min_confirmed, params.inserted_footprint_cross_angle,
                                params.inserted_footprint_min_neighbours, per_node,
                                params.inserted_footprint_top_layers)[0]

    per_node = params.inserted_footprint_per_node and stereo_depths is not None
    out = cut(per_node)
    if per_node and params.inserted_footprint_max_uncover is not None:
        before, after = mask_coverage(grid, masks, Ks, w2cs), mask_coverage(out, masks, Ks, w2cs)
        if np.any(after < (1.0 - params.inserted_footprint_max_uncover) * before):
            return cut(False)
    if per_node and params.inserted_footprint_restore > 0:
        out = restore_uncovered(grid, out, masks, Ks, w2cs, params.inserted_footprint_restore)
    return out


def restore_uncovered(before: VoxelGrid, after: VoxelGrid, masks: Sequence[np.ndarray], Ks: np.ndarray,
                      w2cs: np.ndarray, max_layers: int = 3) -> VoxelGrid:
    """``after`` (a cut of ``before``, same lattice) grown back, a node layer at a time (at most
    ``max_layers``), where the cut uncovered mask pixels: per view, the pixels of its (H, W)
    mask that ``before``'s nodes reach and the current grid's no longer do (nodes projected to
    their pixels, closed by a 3 x 3 square); a cut node next to the current grid (26-neighbours)
    that projects into such a pixel in some view comes back. Why: the hull's wedge projects
    inside the object's own silhouette in every view (which is why no mask cuts it), so cutting
    it uncovers nothing, while a cut into the object's side uncovers its outline; layer by layer,
    the side comes back without the wedge along the same rays."""
    import cv2
    from scipy.ndimage import binary_dilation

    assert before.occupancy.shape == after.occupancy.shape
    kernel = np.ones((3, 3), np.uint8)

    def reach(points, K, w2c, H, W):
        rows, cols, ok = pixel_index(points, K, w2c, W, H)
        img = np.zeros((H, W), np.uint8)
        img[rows[ok], cols[ok]] = 1
        return cv2.morphologyEx(img, cv2.MORPH_CLOSE, kernel) > 0

    views = [(np.asarray(m, bool), K, w2c) for m, K, w2c in zip(masks, Ks, w2cs)]
    all_pts = before.occupied_points()
    full = [m & reach(all_pts, K, w2c, *m.shape) for m, K, w2c in views]
    occ = after.occupancy.copy()
    for _ in range(max_layers):
        ring = before.occupancy & ~occ & binary_dilation(occ, np.ones((3, 3, 3), bool))
        if not ring.any():
            break
        idx = np.argwhere(ring)
        pts = before.bbox_min + idx * before.spacing
        current = VoxelGrid(occ, after.bbox_min, after.bbox_max).occupied_points()
        back = np.zeros(len(idx), bool)
        for (m, K, w2c), f in zip(views, full):
            uncovered = f & ~reach(current, K, w2c, *m.shape)
            if uncovered.any():
                rows, cols, ok = pixel_index(pts, K, w2c, m.shape[1], m.shape[0])
                back[ok] |= uncovered[rows[ok], cols[ok]]
        if not back.any():
            break
        occ[tuple(idx[back].T)] = True
    return VoxelGrid(occ, after.bbox_min, after.bbox_max)


def largest_component(occupancy: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) bool -> the same with only its largest 26-connected component; with ``weight``
    (X, Y, Z) >= 0, the component of the largest weight sum (ties: the larger one)."""
    from scipy.ndimage import label

    lab, n = label(occupancy, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return occupancy.copy()
    sizes = np.bincount(lab.ravel())[1:]
    if weight is None:
        return lab == (1 + int(np.argmax(sizes)))
    assert weight.shape == occupancy.shape, (weight.shape, occupancy.shape)
    sums = np.bincount(lab.ravel(), weights=np.asarray(weight, np.float64).ravel(), minlength=n + 1)[1:]
    return lab == (1 + int(np.lexsort((sizes, sums))[-1]))


def pieces_under(grid: VoxelGrid, main: np.ndarray, joined: np.ndarray, up: np.ndarray,
                 min_share: float = 0.1) -> np.ndarray:
    """(X, Y, Z) bool: the nodes of ``grid`` outside ``main`` (X, Y, Z) bool that lie under it, in
    the 26-connected pieces of ``grid`` that have at least ``min_share`` x ``main``'s node count
    there and lie in a 26-connected piece of ``joined`` (X, Y, Z) bool (the grid before it was
    eroded) that ``main`` is in. Under: in plan along ``up`` (3,) within the convex hull of
    ``main``'s nodes grown by a node spacing, and below ``main``'s highest node. Why the share:
    an object cut in two leaves two large pieces; the erosion's leftover fringe bits are small.
    Empty when ``main`` spans no plan area."""
    from scipy.ndimage import label
    from scipy.spatial import ConvexHull, QhullError

    from gscd.change.footprint import plan_basis

    occ = grid.occupancy
    assert main.shape == joined.shape == occ.shape, (main.shape, joined.shape, occ.shape)
    out = np.zeros(occ.shape, bool)
    if not main.any():
        return out
    jl, _ = label(joined | occ, structure=np.ones((3, 3, 3), bool))
    near = occ & ~main & np.isin(jl, np.unique(jl[main]))
    if not near.any():
        return out
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    B = plan_basis(u)
    pts_main = grid.bbox_min + np.argwhere(main) * grid.spacing
    try:
        hull = ConvexHull(pts_main @ B.T)
    except QhullError:  # the kept piece lies on a line in plan
        return out
    idx = np.argwhere(near)
    pts = grid.bbox_min + idx * grid.spacing
    under = (((pts @ B.T) @ hull.equations[:, :2].T + hull.equations[:, 2] <= float(grid.spacing.max())).all(1)
             & (pts @ u <= float((pts_main @ u).max())))
    lab, n = label(near, structure=np.ones((3, 3, 3), bool))
    pl = lab[tuple(idx.T)]
    big = np.bincount(pl[under], minlength=n + 1) >= min_share * main.sum()
    under &= big[pl]
    out[tuple(idx[under].T)] = True
    return out


def mask_coverage(grid: VoxelGrid, masks: Sequence[np.ndarray], Ks: np.ndarray, w2cs: np.ndarray,
                  max_points: int = 4000) -> np.ndarray:
    """(V,) fraction of each (H_v, W_v) bool mask's pixels that the grid's silhouette covers
    (its surface nodes projected, each a square that closes the gaps between them; as
    `gscd.change.pairing.silhouette`). 0 for an empty grid or mask."""
    from gscd.change.pairing import footprint_radius, silhouette, surface_points

    pts, n_surface = surface_points(grid.occupancy, grid.bbox_min, grid.spacing, max_points)
    out = np.zeros(len(masks))
    for v, m in enumerate(masks):
        m = np.asarray(m, bool)
        if len(pts) == 0 or not m.any():
            continue
        r = footprint_radius(pts, float(grid.spacing.max()), Ks[v], w2cs[v], len(pts), n_surface)
        sil = silhouette(pts, Ks[v], w2cs[v], m.shape[0], m.shape[1], r)
        out[v] = (sil & m).sum() / m.sum()
    return out


def carve_seen_through(grid: VoxelGrid, images: Sequence[np.ndarray], masks: Sequence[np.ndarray], Ks: np.ndarray,
                       w2cs: np.ndarray, rel_margin: float, stereo) -> VoxelGrid:
    """The grid without the occupied nodes some view sees through: per view, the stereo depth of
    its mask pixels against the other views (searched over the occupied nodes' depth range),
    and a node in front of it by more than ``rel_margin`` of that depth is empty space."""
    return carve_seen_through_both(grid, images, masks, Ks, w2cs, rel_margin, stereo, None)[0]


def carve_seen_through_both(grid: VoxelGrid, images: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                            Ks: np.ndarray, w2cs: np.ndarray, rel_margin: float, stereo,
                            surface: Sequence[np.ndarray] | None) -> tuple[VoxelGrid, float]:
    """(`carve_seen_through`'s grid, the fraction of its occupied nodes seen through when the
    sweep goes on back to ``surface``, V (H, W) z-depth of what was there before; 0.0 without
    it), from one sweep per view (`gscd.change.stereo.hull_depth_maps_both`)."""
    return _carve(grid, images, masks, Ks, w2cs, rel_margin, stereo, surface)[:2]


def _carve(grid, images, masks, Ks, w2cs, rel_margin, stereo, surface, up=None):
    """`carve_seen_through_both` and the V (H, W) depth maps it carved with (None for an empty grid)."""
    from gscd.change.stereo import hull_depth_maps_both, in_front_of_depth

    occ = grid.occupancy.reshape(-1).copy()
    if not occ.any():
        return grid, 0.0, None
    nodes = grid.node_points().reshape(-1, 3)[occ]
    to_surface, hull_only = hull_depth_maps_both(nodes, images, masks, Ks, w2cs, stereo, surface, grid, up)
    seen = float(in_front_of_depth(nodes, to_surface, Ks, w2cs, rel_margin).mean()) if surface is not None else 0.0
    occ[occ] = ~in_front_of_depth(nodes, hull_only, Ks, w2cs, rel_margin)
    return VoxelGrid(occ.reshape(grid.resolution), grid.bbox_min, grid.bbox_max), seen, hull_only


def mask_ray_samples(masks: Sequence[np.ndarray], Ks: np.ndarray, w2cs: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     n: int, rng: np.random.Generator) -> np.ndarray:
    """About ``n`` (M, 3) points on the rays of random mask pixels (random sub-pixel position),
    uniform in depth over each ray's segment inside the box [lo, hi]; split evenly over the views.

    Args: masks V (H, W) bool; Ks (V, 3, 3); w2cs (V, 4, 4) (`gscd.cameras` conventions).
    """
    out = []
    per_view = max(1, n // max(len(masks), 1))
    for m, K, w2c in zip(masks, Ks, w2cs):
        rows, cols = np.nonzero(m)
        if not len(rows):
            continue
        k = rng.integers(0, len(rows), per_view)
        uv1 = np.stack([cols[k] + rng.random(per_view), rows[k] + rng.random(per_view), np.ones(per_view)], 1)
        d = np.linalg.solve(K, uv1.T).T @ w2c[:3, :3]  # world directions (R^T d_cam), unnormalised
        o = camera_center(w2c)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - o) / d, (hi - o) / d
        near = np.nanmax(np.minimum(t0, t1), 1).clip(min=0)
        far = np.nanmin(np.maximum(t0, t1), 1)
        ok = far > near
        s = near[ok] + rng.random(int(ok.sum())) * (far[ok] - near[ok])
        out.append(o + d[ok] * s[:, None])
    return np.concatenate(out) if out else np.zeros((0, 3))
