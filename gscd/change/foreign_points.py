"""Template clouds without the points another view shows as a different object.

A move-out mask can merge two changed objects that stand close in one view (swap seed 3: two
cans side by side in view 0), while another view sees them apart, as two masks. Association
gives the merged mask to one object's template, whose cloud then holds part of the other
object; `segment3d` prompts the segmenter with that cloud's box, and the object's 3D mask spans
both. Here each member cloud loses the points that another member's view sees (they are in
front there, not hidden) inside one of that view's *other* move-out masks and outside the
template's own mask: that view tells those points apart as something else. Points no other
view shows, or shows inside no mask at all (a mask that caught one face of a box), stay.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from gscd.change.voxels import pixel_index


def foreign_points(points: np.ndarray, own_mask: np.ndarray, other_masks: np.ndarray, depth: np.ndarray,
                   K: np.ndarray, w2c: np.ndarray, depth_tolerance: float) -> np.ndarray:
    """(N,) bool: the points this view sees inside one of ``other_masks`` and outside ``own_mask``.

    Args:
        points: (N, 3) world points.
        own_mask: (H, W) bool, the template's mask in this view.
        other_masks: (L, H, W) bool, the view's other move-out masks (L may be 0).
        depth: (H, W) rendered z-depth of the pre-change model, NaN or inf where unknown.
        K: (3, 3). w2c: (4, 4).
        depth_tolerance: a point is seen when its z-depth is within this fraction of the
            rendered depth of its pixel (farther: hidden behind what the view shows there).
    """
    points = np.asarray(points, np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    other_masks = np.asarray(other_masks, bool)
    H, W = np.shape(own_mask)
    assert other_masks.ndim == 3 and other_masks.shape[1:] == (H, W), (other_masks.shape, (H, W))
    assert np.shape(depth) == (H, W), (np.shape(depth), (H, W))
    out = np.zeros(len(points), bool)
    if not len(other_masks) or not len(points):
        return out
    rows, cols, ok = pixel_index(points, K, w2c, W, H)
    r, c = rows[ok], cols[ok]
    z = points[ok] @ w2c[2, :3] + w2c[2, 3]
    d = np.asarray(depth, np.float64)[r, c]
    with np.errstate(invalid="ignore"):
        seen = np.isfinite(d) & (np.abs(z - d) <= depth_tolerance * d)
    out[np.flatnonzero(ok)] = seen & other_masks.any(0)[r, c] & ~np.asarray(own_mask, bool)[r, c]
    return out


def drop_foreign_points(template, observations: Sequence[Sequence], depths: Sequence[np.ndarray],
                        depth_tolerance: float, min_keep: float = 0.2):
    """``template`` (gscd.change.associate.Template) with each member cloud cut by `foreign_points`
    in the template's other views.

    Args:
        observations: per detection view, every move-out observation of that view (all
            templates'), each with ``mask``, ``K``, ``w2c``.
        depths: per detection view, the (H, W) rendered depth its clouds came from.
        min_keep: a member keeps its whole cloud when less than this fraction would stay
            (the other view's masks are then more likely wrong than the member).
    Returns:
        (the new Template, points dropped in all).
    """
    if len(template.views) < 2:
        return template, 0
    # Per member b: the union of its view's other masks, once (every other member tests against it).
    other_union = {}
    for b in template.observations:
        others = [o.mask for o in observations[b.view] if o is not b and o.mask is not None]
        if others:
            other_union[id(b)] = np.logical_or.reduce(np.asarray(others, bool))[None]
    members, dropped = [], 0
    for a in template.observations:
        cloud = a.cloud
        if cloud is None or not len(cloud):
            members.append(a)
            continue
        drop = np.zeros(len(cloud), bool)
        for b in template.observations:
            if b.view == a.view or id(b) not in other_union:
                continue
            drop |= foreign_points(cloud, b.mask, other_union[id(b)], depths[b.view], b.K, b.w2c, depth_tolerance)
        if drop.any() and (~drop).mean() >= min_keep:
            members.append(replace(a, cloud=cloud[~drop]))
            dropped += int(drop.sum())
        else:
            members.append(a)
    return replace(template, observations=members), dropped
