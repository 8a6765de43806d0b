"""Does a removed object's old place still show it? (an addition; the 3DGS-CD paper has no such step)

An object is reported removed when its template matches nothing in the post-change captures.
That also happens to an object still in place that something new now covers in the views where
change detection saw it (held-out mix seed 8: a flat disk under an inserted box; its move-out
masks changed because the box is on them). What tells the two apart is the rest of its old
place: where a removed object was visible the captures show what was behind it, so nearly
every pixel changed (98-100 % in every detection view of six scenes' removed objects), while an
object still there shows itself unchanged wherever nothing covers it (the disk: 79-99 % changed
in the views where the box covers most of it, 2 % of the 48 px one view sees beside the box;
86 % pooled).

Pipeline per detection view: the object's voxel grid is projected with the occlusion check of
`gscd.change.project` against the pre-change model's depth (its visible surface, what an
unchanged object in front hides left out); the capture, warped onto the render by change
detection's homography and exposure-matched to it, is compared with the render after the same
blur; the pixels that differ by at least a threshold are the changed ones.

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4, pixel centres at +0.5).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from gscd.change.change_mask import blur, match_exposure, warp_to_render
from gscd.change.project import ProjectParams, project_masks
from gscd.change.prompts import changed_pixels
from gscd.change.voxels import VoxelGrid

class OldPlace(NamedTuple):
    """One object's old place at one view: pixels of its visible surface, and how many changed."""

    visible: int
    changed: int


def changed_map(render: np.ndarray, capture: np.ndarray, homography: np.ndarray, min_change: float,
                blur_frac: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """(changed, valid), (H, W) bool each: pixels where the capture, warped onto the render,
    differs from it, and the pixels the warped capture covers (changed is False outside them).

    Args:
        render, capture: uint8 (H, W, 3) pre-change render and post-change capture of one view.
        homography: (3, 3) capture -> render pixels, +0.5 convention (`change2d.stats`' per view).
        min_change: mean absolute RGB difference (0-255) of the blurred images that counts.
    The capture's exposure is matched to the render first, so that a photo under other light
    does not read as changed everywhere.
    """
    assert render.shape == capture.shape and render.ndim == 3, (render.shape, capture.shape)
    assert np.shape(homography) == (3, 3), np.shape(homography)
    warped, valid = warp_to_render(capture, homography)
    render_b, warped_b = blur(render, blur_frac), blur(warped, blur_frac)
    warped_b = match_exposure(warped_b, render_b, valid)
    return changed_pixels(render_b, warped_b, valid, min_change), valid


class ViewMaps(NamedTuple):
    """What `old_place` compares at V views: (H, W) bool changed and valid maps (`changed_map`)
    and (H, W) float32 depth maps of the renders, one of each per view."""

    changed: list
    valid: list
    depths: list


def view_maps(renders, captures, depths, homographies, min_change: float) -> ViewMaps:
    """`ViewMaps` of V views from their uint8 (H, W, 3) renders and captures, (H, W) render
    depths and (3, 3) capture -> render homographies (`changed_map`).
    Raises ValueError naming the view whose images do not match."""
    if not len(renders) == len(captures) == len(depths) == len(homographies):
        raise ValueError(f"{len(renders)} renders, {len(captures)} captures, {len(depths)} depth maps and "
                         f"{len(homographies)} homographies: expected one of each per view")
    out = ViewMaps([], [], [])
    for v in range(len(renders)):
        rgb, cap, d = np.asarray(renders[v]), np.asarray(captures[v]), np.asarray(depths[v], np.float32)
        if rgb.shape != cap.shape or rgb.ndim != 3 or d.shape != rgb.shape[:2]:
            raise ValueError(f"view {v}: render {rgb.shape}, capture {cap.shape} and depth {d.shape} do not match")
        c, ok = changed_map(rgb, cap, np.asarray(homographies[v], np.float64), min_change)
        out.changed.append(c), out.valid.append(ok), out.depths.append(d)
    return out


def old_place(grid: VoxelGrid, Ks: np.ndarray, w2cs: np.ndarray, maps: ViewMaps) -> list[OldPlace]:
    """Per view, the object's visible old place and how much of it changed.

    Args:
        grid: the object's voxel grid (pre-change frame). Ks: (V, 3, 3); w2cs: (V, 4, 4).
        maps: the views' `ViewMaps` (depths: the pre-change model, with the object, rendered
            there); a visible pixel outside ``maps.valid`` is not counted.
    """
    assert len(Ks) == len(w2cs) == len(maps.depths) == len(maps.changed), (len(Ks), len(w2cs), len(maps.depths))
    out = []
    for v in range(len(Ks)):
        H, W = np.shape(maps.depths[v])
        seen = project_masks([grid], [None], Ks[v], w2cs[v], W, H, maps.depths[v], ProjectParams()).mask
        seen &= maps.valid[v]
        out.append(OldPlace(int(seen.sum()), int((seen & maps.changed[v]).sum())))
    return out


def still_there(places: Sequence[OldPlace], min_changed: float, min_pixels: int) -> bool:
    """True when, pooled over the views, less than ``min_changed`` of the visible old place
    changed; with fewer than ``min_pixels`` visible pixels there is no evidence (False)."""
    assert 0 < min_changed <= 1 and min_pixels >= 1, (min_changed, min_pixels)
    visible = sum(p.visible for p in places)
    if visible < min_pixels:
        return False
    return sum(p.changed for p in places) < min_changed * visible
