"""Group move-in masks across views by 3D consistency (not in the paper; see docs/change-detection.md).

The authors group move-in masks by embedding similarity alone. On scenes whose objects look
alike that mixes objects across views, and every later step (classification, the inserted
hull, pairing) then works on a group that is two objects. Here the masks' viewing cones are
intersected instead:

1. Points are sampled along the rays of each mask's pixels, in front of the pre-change surface
   the pixel shows (a new object hides that surface, so it lies before it).
2. A point is *consistent* when it is seen (in the image, not behind the pre-change surface) by
   at least two detection views, falls inside some move-in mask in at least two of them, and in
   at least ``min_hit_fraction`` of the views that see it.
3. Each consistent point has a *signature*: per view, the mask it falls in (or unseen / no
   mask). One object's hull fills one signature; where the cones of different objects cross
   (a phantom), the signature mixes their masks and misses a mask in some view that sees it.
4. Signatures become groups greedily: those that hit masks in more views first; among equals
   those that hit a mask in every view that sees them, then the rest, each by point count; one
   is kept only when it brings a mask no kept
   group has (a phantom's masks all belong to the objects it is made of). A mask spanning
   two objects is in both their signatures, so it joins both groups. Masks in no kept
   signature are left to the caller.
5. A mask that two kept groups share stays only in the groups whose points are the nearest on
   at least ``min_visible_share`` of the pixels they reach in it: an object hidden behind
   another in a view falls inside the other's mask there without being seen in it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage

from gscd.cameras import camera_center
from gscd.change.voxels import pixel_index


@dataclass
class GroupingParams:
    """Parameters of the 3D-consistency grouping of move-in masks."""

    step_px: float = 2.0
    """Sample spacing along the rays, in pixel footprints at the masks' median pre-change
    depth (sets the scale without a scene unit)."""
    max_rays: int = 600
    """Mask pixels (strided) whose rays are sampled, per mask."""
    near_fraction: float = 0.05
    """Rays start at this fraction of the pixel's pre-change depth."""
    depth_tolerance: float = 0.03
    """A point is behind the pre-change surface (unseen) beyond (1 + this) x its depth."""
    mask_dilate_px: int = 2
    """Masks are grown by this many pixels for the hit test (mask edges and pose error)."""
    min_hit_fraction: float = 0.75
    """Fraction of the views seeing a point whose masks it must fall in."""
    min_signature_fraction: float = 0.05
    """Signatures with fewer points than this fraction of the largest one are ignored."""
    min_visible_share: float = 0.3
    """A mask two groups share stays in a group only if that group's points are the nearest
    ones on at least this share of the mask pixels they reach (else the group is only hidden
    behind the other object there)."""


UNSEEN, MISSED = -1, -2
"""Signature entries besides a mask index: outside the image or behind the pre-change surface;
seen but in no move-in mask."""


@dataclass
class ViewData:
    """One detection view: move-in masks (K, H, W) bool, pre-change depth (H, W) (inf where the
    render is empty), intrinsics (3, 3) and world-to-camera (4, 4)."""

    masks: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    w2c: np.ndarray


def _ray_points(mask: np.ndarray, view: ViewData, step: float, p: GroupingParams) -> np.ndarray:
    """(N, 3) points every ``step`` (z-depth units) along the rays of strided mask pixels, from
    near_fraction x depth to just past the pre-change depth (rays over an empty render skipped)."""
    rows, cols = np.nonzero(mask)
    keep = np.isfinite(view.depth[rows, cols])
    rows, cols = rows[keep], cols[keep]
    if not len(rows):
        return np.zeros((0, 3))
    s = max(1, int(np.ceil(len(rows) / p.max_rays)))
    rows, cols = rows[::s], cols[::s]
    d = view.depth[rows, cols]
    uv1 = np.stack([cols + 0.5, rows + 0.5, np.ones(len(rows))], 1)
    dirs = np.linalg.solve(view.K, uv1.T).T @ view.w2c[:3, :3]  # world directions with unit z-depth
    t_min, t_max = p.near_fraction * d, (1.0 + p.depth_tolerance) * d
    n = np.floor((t_max - t_min) / step).astype(int) + 1
    ray = np.repeat(np.arange(len(d)), n)
    k = np.arange(len(ray)) - np.repeat(np.cumsum(n) - n, n)
    return camera_center(view.w2c) + dirs[ray] * (t_min[ray] + step * k)[:, None]


def _project(points: np.ndarray, view: ViewData):
    """(M, 3) world points -> flat pixel index (M,), in-image flag (M,), z-depth (M,) in the view."""
    H, W = view.depth.shape
    rows, cols, ok = pixel_index(points, view.K, view.w2c, W, H)
    return rows * W + cols, ok, points @ view.w2c[2, :3] + view.w2c[2, 3]


def signatures(points: np.ndarray, views: Sequence[ViewData], grown: Sequence[np.ndarray], tol: float) -> np.ndarray:
    """(M, V) int: per point and view the index of the (grown) move-in mask it falls in, UNSEEN
    (outside the image, behind the camera or behind the pre-change surface) or MISSED."""
    out = np.full((len(points), len(views)), UNSEEN, np.int64)
    for v, (view, masks) in enumerate(zip(views, grown)):
        pix, ok, z = _project(points, view)
        seen = ok & (z <= (1.0 + tol) * view.depth.ravel()[pix])
        out[seen, v] = MISSED
        for j in range(len(masks) - 1, -1, -1):  # the first mask wins where grown masks overlap
            out[seen & masks[j].ravel()[pix], v] = j
    return out


def consistent_points(views: Sequence[ViewData], params: GroupingParams) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) consistent points of all move-in masks and their (N, V) signatures."""
    depths = [v.depth[m] for v in views for m in v.masks]
    depths = np.concatenate(depths) if depths else np.zeros(0)
    depths = depths[np.isfinite(depths)]
    V = len(views)
    if not len(depths):
        return np.zeros((0, 3)), np.zeros((0, V), np.int64)
    f = float(np.median([v.K[0, 0] for v in views]))
    step = params.step_px * float(np.median(depths)) / f
    kernel = np.ones((2 * params.mask_dilate_px + 1,) * 2, bool)
    grown = [np.stack([ndimage.binary_dilation(m, kernel) for m in v.masks]) if len(v.masks) else v.masks
             for v in views]
    pts, sigs = [], []
    for view in views:
        for m in view.masks:
            p = _ray_points(m, view, step, params)
            if not len(p):
                continue
            s = signatures(p, views, grown, params.depth_tolerance)
            n_seen, n_hit = (s != UNSEEN).sum(1), (s >= 0).sum(1)
            ok = (n_seen >= 2) & (n_hit >= 2) & (n_hit >= params.min_hit_fraction * n_seen)
            pts.append(p[ok])
            sigs.append(s[ok])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, V), np.int64)
    return np.concatenate(pts), np.concatenate(sigs)


def group_signatures(sigs: np.ndarray, min_fraction: float):
    """(N, V) signatures of consistent points -> groups (lists of (view, mask index)) in the
    order kept, and the kept signatures (V,) each.

    Signatures that hit masks in more views come first (two cones always cross somewhere; a
    third view's mask rarely passes through the same crossing), and among equals those with no
    MISSED view, then by point count (largest first); a signature is kept when it holds a mask
    no kept group holds yet.
    """
    if not len(sigs):
        return [], []
    uniq, counts = np.unique(sigs, axis=0, return_counts=True)
    keep = counts >= min_fraction * counts.max()
    uniq, counts = uniq[keep], counts[keep]
    missed = (uniq == MISSED).any(1)
    n_hit = (uniq >= 0).sum(1)
    order = np.lexsort((-counts, missed, -n_hit))
    groups, kept, taken = [], [], set()
    for i in order:
        members = [(v, int(j)) for v, j in enumerate(uniq[i]) if j >= 0]
        if any(m not in taken for m in members):
            groups.append(members)
            kept.append(uniq[i])
            taken.update(members)
    return groups, kept


def _visible_shares(points: np.ndarray, sigs: np.ndarray, kept: list[np.ndarray], views: Sequence[ViewData]):
    """Per kept signature and view: the share of the mask pixels its points reach on which they
    are the nearest points of any kept signature (z-buffer over the groups' points)."""
    owner = np.full(len(points), -1)
    for g, sig in enumerate(kept):
        owner[(sigs == sig).all(1)] = g
    pts, owner = points[owner >= 0], owner[owner >= 0]
    share = np.ones((len(kept), len(views)))
    for v, view in enumerate(views):
        pix, ok, z = _project(pts, view)
        pix, z, own = pix[ok], z[ok], owner[ok]
        order = np.lexsort((z, pix))
        first = np.unique(pix[order], return_index=True)[1]
        winner = np.full(view.depth.size, -1)
        winner[pix[order][first]] = own[order][first]
        for g in range(len(kept)):
            reached = np.unique(pix[own == g])
            if len(reached):
                share[g, v] = float((winner[reached] == g).mean())
    return share


def group_move_in(views: Sequence[ViewData], params: GroupingParams) -> list[list[tuple[int, int]]]:
    """Move-in masks of all views -> groups, each a list of (view, mask index), one per object.

    views: per detection view its `ViewData`. A mask may be in two groups (it spans two objects)
    or in none (no consistent points: e.g. the object is seen by one view only).
    """
    for v in views:
        assert v.masks.ndim == 3 and v.masks.shape[1:] == v.depth.shape, (v.masks.shape, v.depth.shape)
    points, sigs = consistent_points(views, params)
    groups, kept = group_signatures(sigs, params.min_signature_fraction)
    counts: dict[tuple[int, int], int] = {}
    for members in groups:
        for m in members:
            counts[m] = counts.get(m, 0) + 1
    if any(c > 1 for c in counts.values()):
        share = _visible_shares(points, sigs, kept, views)
        groups = [[(v, j) for v, j in members if counts[(v, j)] == 1 or share[g, v] >= params.min_visible_share]
                  for g, members in enumerate(groups)]
    return [g for g in groups if g]
