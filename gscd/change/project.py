"""Occlusion-aware projection of 3D object masks into an evaluation view (paper IV.H, method step 10).

1. Initial mask: the object's occupied voxel nodes (moved by its pose change dT for the move-in
   mask) are projected into the view, each covering the pixel footprint of one voxel.
2. Occlusion check: the caller renders a z-depth map at the view (pre-change model for move-out,
   the moved model for move-in); each initial-mask pixel is back-projected through its depth and
   kept only when that 3D point lies inside the object's slightly dilated 3D mask (for move-in,
   after mapping it back by dT^-1 into the frame the grid was built in). A pixel whose visible
   surface is another object in front fails the check and is dropped.
3. (Addition, ``add_covered``) pixels next to the checked mask that the object's own Gaussians
   cover, by their rendered weight, are added back: at the outline the expected depth blends the
   object and what lies behind it, lands outside the grid, and step 2 drops the object's own
   outline pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.ndimage import binary_closing, binary_dilation, binary_fill_holes

from gscd.cameras import check_rigid, invert_rigid
from gscd.change.voxels import VoxelGrid, pixel_index


@dataclass
class ProjectParams:
    check_dilation: int = 1
    """Extra 26-neighbourhood dilation passes of the 3D mask used by the occlusion check (the
    authors' ``mask3d_dilate_uniform``): rendered depth lies on the surface, at or just outside
    the object's outermost voxel nodes."""
    occlusion_check: bool = True
    """Apply the depth check; False returns the initial (voxel-projection) masks."""
    fill_holes: bool = True
    """Fill the holes of each object's final mask: a hole enclosed by an object's own kept pixels
    is where the rendered depth of its surface strayed from the carved grid, not an occluder
    (an occluder in front of an object reaches the mask's outline unless it is smaller than
    the object and wholly inside its silhouette)."""
    footprint_scale: float = 1.0
    """Each projected node covers a square of this many projected voxel spacings (>= 1 closes the
    gaps between neighbouring nodes)."""
    footprint_closed: bool = False
    """Close the gaps between node pixels and grow the outline by half a footprint rounded,
    instead of growing every node pixel by half a footprint rounded up (`initial_mask`; the
    project stage turns it on)."""


@dataclass
class ProjectedMasks:
    """Masks of K objects at one view (H, W)."""

    mask: np.ndarray
    """(H, W) bool union over the objects."""
    per_object: np.ndarray
    """(K, H, W) bool final mask of each object."""
    initial: np.ndarray
    """(K, H, W) bool masks before the occlusion check."""


def initial_mask(grid: VoxelGrid, dT: np.ndarray | None, K: np.ndarray, w2c: np.ndarray, W: int, H: int,
                 footprint_scale: float = 1.0, closed: bool = False) -> np.ndarray:
    """Project the occupied nodes (moved by dT when given) into a W x H view -> (H, W) bool.

    Each node's pixel grows to the node's footprint (``footprint_scale`` spacings, ``px`` pixels
    at the nodes' median depth): by ``ceil((px - 1) / 2)`` pixels, or with ``closed`` the gaps
    between node pixels are closed by that radius and the outline grows by
    ``round((px - 1) / 2)`` only. Why closed: the growth jumps from none to a pixel all round as
    ``px`` passes 1 (a node 1.03 px across paints 3 x 3 pixels), while nodes under 2 px apart
    leave gaps of at most a pixel, which the closing fills. Its outline lies on the outer nodes'
    pixels: a grid whose outer nodes sit inside the object's surface (an eroded one) comes out
    smaller than the object."""
    pts = grid.occupied_points()
    out = np.zeros((H, W), bool)
    if len(pts) == 0:
        return out
    if dT is not None:
        dT = check_rigid(dT, "pose change dT")
        pts = pts @ dT[:3, :3].T + dT[:3, 3]
    rows, cols, ok = pixel_index(pts, K, w2c, W, H)
    if not ok.any():
        return out
    out[rows[ok], cols[ok]] = True
    # A voxel spans `spacing` in 3D: at depth z that is f * spacing / z pixels. Grow each node's
    # pixel to that footprint so neighbouring nodes leave no holes (the depth check trims the rest).
    z = (pts[ok] @ w2c[2, :3] + w2c[2, 3])
    px = footprint_scale * max(K[0, 0], K[1, 1]) * grid.spacing.max() / np.median(z)
    r = int(np.ceil((px - 1.0) / 2))
    if r > 0 and closed:
        square = np.ones((2 * r + 1, 2 * r + 1), bool)
        out = binary_closing(np.pad(out, r), structure=square)[r:-r, r:-r]  # padded: no loss at the border
        grow = int(np.floor((px - 1.0) / 2 + 0.5))
        if grow > 0:
            out = binary_dilation(out, structure=np.ones((2 * grow + 1, 2 * grow + 1), bool))
    elif r > 0:
        out = binary_dilation(out, structure=np.ones((2 * r + 1, 2 * r + 1), bool))
    return out


def depth_check(grid: VoxelGrid, dT: np.ndarray | None, candidate: np.ndarray, depth: np.ndarray,
                K: np.ndarray, w2c: np.ndarray, check_dilation: int = 1) -> np.ndarray:
    """Keep the candidate pixels whose back-projected depth lies inside the (dilated) 3D mask.

    Args:
        candidate: (H, W) bool pixels to test. depth: (H, W) float z-depth rendered at the view.
        dT: the object's pose change when testing the move-in (moved) mask, else None.
    Returns:
        (H, W) bool.
    """
    assert candidate.shape == depth.shape and candidate.dtype == bool, (candidate.shape, depth.shape)
    rows, cols = np.nonzero(candidate)
    out = np.zeros_like(candidate)
    if len(rows) == 0:
        return out
    z = depth[rows, cols].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    # Back-project only the candidate pixels (gscd.cameras.backproject_depth does whole maps).
    u, v = cols + 0.5, rows + 0.5
    Xc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    c2w = invert_rigid(np.asarray(w2c, np.float64))
    Xw = Xc @ c2w[:3, :3].T + c2w[:3, 3]
    if dT is not None:
        inv = invert_rigid(check_rigid(dT, "pose change dT"))
        Xw = Xw @ inv[:3, :3].T + inv[:3, 3]
    g = grid.dilated(check_dilation) if check_dilation > 0 else grid
    inside = np.zeros(len(rows), bool)
    inside[valid] = g.query(Xw[valid])
    out[rows[inside], cols[inside]] = True
    return out


def add_covered(mask: np.ndarray, weight: np.ndarray, threshold: float = 0.5, reach_px: int = 2) -> np.ndarray:
    """``mask`` plus the pixels within ``reach_px`` of it whose ``weight`` exceeds ``threshold``.

    Args:
        mask: (H, W) bool, the checked mask of one view.
        weight: (H, W) float, the rendered weight sum_i(alpha_i T_i) of the objects' own Gaussians
            in the model the mask was checked against (so an occluder in front lowers it).
    Returns:
        (H, W) bool. Why the reach: the Gaussians inside a 3D mask include a few floaters and
        fringe Gaussians of neighbours; far from the checked mask their weight is not the object.
    """
    assert mask.shape == weight.shape and mask.dtype == bool, (mask.shape, weight.shape, mask.dtype)
    assert threshold > 0 and reach_px >= 0, (threshold, reach_px)
    if not mask.any():
        return mask.copy()
    near = binary_dilation(mask, structure=np.ones((3, 3), bool), iterations=reach_px) if reach_px else mask
    return mask | (near & (weight > threshold))


def project_masks(
    grids: Sequence[VoxelGrid],
    dTs: Sequence[np.ndarray | None],
    K: np.ndarray,
    w2c: np.ndarray,
    width: int,
    height: int,
    depth: np.ndarray | None,
    params: ProjectParams = ProjectParams(),
) -> ProjectedMasks:
    """Occlusion-aware masks of K objects at one view.

    Args:
        grids: K voxel grids in the frame they were built in (pre-change for moved/removed).
        dTs: K pose changes applied to the grids (None: the mask at the old location, i.e. the
            move-out mask, or an inserted object whose grid is already in the post frame).
        K: (3, 3), w2c: (4, 4) the evaluation camera. width, height: image size.
        depth: (H, W) z-depth rendered at the view with the model matching ``dTs`` (pre-change
            model for move-out, moved model for move-in); may be None only when
            ``params.occlusion_check`` is False.
    """
    if len(grids) != len(dTs):
        raise ValueError(f"project_masks: {len(grids)} grids but {len(dTs)} pose changes")
    H, W = int(height), int(width)
    if params.occlusion_check:
        if depth is None or np.shape(depth) != (H, W):
            raise ValueError(f"project_masks: depth must be a ({H}, {W}) map, got {None if depth is None else np.shape(depth)}")
    init = np.zeros((len(grids), H, W), bool)
    final = np.zeros_like(init)
    for k, (g, dT) in enumerate(zip(grids, dTs)):
        init[k] = initial_mask(g, dT, K, w2c, W, H, params.footprint_scale, params.footprint_closed)
        final[k] = depth_check(g, dT, init[k], np.asarray(depth), K, w2c, params.check_dilation) if params.occlusion_check else init[k]
        if params.fill_holes and final[k].any():
            final[k] = binary_fill_holes(final[k])
    return ProjectedMasks(final.any(0) if len(grids) else np.zeros((H, W), bool), final, init)
