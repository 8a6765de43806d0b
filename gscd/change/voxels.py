"""Binary voxel grids over an axis-aligned box: multi-view mask voting, dilation, trilinear query.

A grid of resolution (Nx, Ny, Nz) over the box [bbox_min, bbox_max] holds one sample per
lattice node: node (i, j, k) sits at ``bbox_min + (i, j, k) * (bbox_max - bbox_min) / (N - 1)``,
so the outermost nodes lie on the box faces (the authors' layout; it matches
``grid_sample(..., align_corners=True)``, which makes the trilinear query exact at the nodes).

Projection follows `gscd.cameras`: OpenCV axes, world-to-camera 4x4, pixel centres at +0.5;
the pixel holding continuous point (u, v) is ``(floor(v), floor(u))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import binary_dilation, generate_binary_structure


@dataclass
class VoxelGrid:
    """Occupancy grid of one object, in the world frame it was built in (pre-change for moved/removed)."""

    occupancy: np.ndarray
    """(Nx, Ny, Nz) bool: node occupied (inside the object)."""
    bbox_min: np.ndarray
    """(3,) float64 world coordinates of node (0, 0, 0)."""
    bbox_max: np.ndarray
    """(3,) float64 world coordinates of node (Nx-1, Ny-1, Nz-1)."""

    def __post_init__(self) -> None:
        self.occupancy = np.asarray(self.occupancy, dtype=bool)
        self.bbox_min = np.asarray(self.bbox_min, dtype=np.float64).reshape(3)
        self.bbox_max = np.asarray(self.bbox_max, dtype=np.float64).reshape(3)
        if self.occupancy.ndim != 3 or min(self.occupancy.shape) < 2:
            raise ValueError(f"VoxelGrid.occupancy: expected (Nx, Ny, Nz) with every N >= 2, got {self.occupancy.shape}")
        if not np.all(self.bbox_max > self.bbox_min):
            raise ValueError(f"VoxelGrid: bbox_max {self.bbox_max} must exceed bbox_min {self.bbox_min} on every axis")

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.occupancy.shape)

    @property
    def spacing(self) -> np.ndarray:
        """(3,) distance between neighbouring nodes along x, y, z."""
        return (self.bbox_max - self.bbox_min) / (np.asarray(self.resolution) - 1)

    def node_points(self) -> np.ndarray:
        """(Nx, Ny, Nz, 3) float64 world coordinates of every node."""
        return grid_nodes(self.bbox_min, self.bbox_max, self.resolution)

    def occupied_points(self) -> np.ndarray:
        """(M, 3) float64 world coordinates of the occupied nodes."""
        idx = np.argwhere(self.occupancy)
        return self.bbox_min + idx * self.spacing

    def dilated(self, iterations: int = 1) -> "VoxelGrid":
        """A copy dilated ``iterations`` times with the 26-neighbourhood."""
        return VoxelGrid(dilate(self.occupancy, iterations), self.bbox_min.copy(), self.bbox_max.copy())

    def contains_nodes(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) bool: the nearest node is occupied (False outside the box
        grown by half a spacing)."""
        ijk = np.rint((np.asarray(points, np.float64).reshape(-1, 3) - self.bbox_min) / self.spacing).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < np.asarray(self.resolution)), axis=1)
        out = np.zeros(len(ijk), bool)
        out[ok] = self.occupancy[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
        return out

    def query(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) bool: trilinear occupancy > 0.5 (False outside the box)."""
        return query_occupancy(self, points) > 0.5


def grid_nodes(bbox_min: np.ndarray, bbox_max: np.ndarray, resolution) -> np.ndarray:
    """(3,), (3,), int or (3,) -> (Nx, Ny, Nz, 3) float64 node coordinates (faces included)."""
    res = _resolution3(resolution)
    axes = [np.linspace(bbox_min[a], bbox_max[a], res[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def expand_box(bbox_min: np.ndarray, bbox_max: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale a box about its centre: each extent becomes ``factor`` times longer. (3,), (3,) -> (3,), (3,)."""
    if factor <= 0:
        raise ValueError(f"box expansion factor: expected > 0, got {factor}")
    lo, hi = np.asarray(bbox_min, np.float64), np.asarray(bbox_max, np.float64)
    c, half = (lo + hi) / 2, (hi - lo) / 2 * factor
    return c - half, c + half


def _resolution3(resolution) -> tuple[int, int, int]:
    res = np.broadcast_to(np.asarray(resolution, dtype=np.int64), (3,))
    if np.any(res < 2):
        raise ValueError(f"voxel resolution: expected >= 2 nodes per axis, got {res.tolist()}")
    return tuple(int(r) for r in res)


def dilate(occupancy: np.ndarray, iterations: int = 1) -> np.ndarray:
    """(Nx, Ny, Nz) bool -> same shape, dilated with the full 3x3x3 structuring element."""
    assert occupancy.ndim == 3
    if iterations < 0:
        raise ValueError(f"dilation iterations: expected >= 0, got {iterations}")
    if iterations == 0:
        return occupancy.astype(bool).copy()
    return binary_dilation(occupancy, structure=generate_binary_structure(3, 3), iterations=iterations)


def mask_votes(
    points: np.ndarray, masks, Ks: np.ndarray, w2cs: np.ndarray, chunk: int = 1 << 20
) -> tuple[np.ndarray, np.ndarray]:
    """Count, per point, the views that see it and the views whose mask holds it.

    Args:
        points: (M, 3) world points.
        masks: (V, H, W) bool array, or a sequence of V (H_v, W_v) bool masks (sizes may differ).
        Ks: (V, 3, 3) intrinsics (+0.5 convention). w2cs: (V, 4, 4) world-to-camera.
    Returns:
        seen (M,) int32: views where the point is in front of the camera and inside the image;
        inside (M,) int32: of those, views where the mask pixel is set.
    """
    points = np.asarray(points, dtype=np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    V = len(masks)
    Ks = np.asarray(Ks, np.float64)
    w2cs = np.asarray(w2cs, np.float64)
    assert Ks.shape == (V, 3, 3) and w2cs.shape == (V, 4, 4), (V, Ks.shape, w2cs.shape)
    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    for v in range(V):
        m = np.asarray(masks[v])
        assert m.ndim == 2 and m.dtype == bool, (v, m.shape, m.dtype)
        H, W = m.shape
        for s in range(0, len(points), chunk):
            rows, cols, ok = pixel_index(points[s : s + chunk], Ks[v], w2cs[v], W, H)
            seen[s : s + chunk] += ok
            inside[s : s + chunk] += ok & m[rows, cols]
    return seen, inside


def occluded_mask_votes(points: np.ndarray, masks, depths, Ks: np.ndarray, w2cs: np.ndarray,
                        rel_margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`mask_votes` where a view does not vote on a point it cannot see.

    In view v a point outside the mask that lies behind the surface of ``depths[v]`` by more
    than ``rel_margin`` of its depth is hidden (what stands there hides it, so the mask says
    nothing about it); a point inside the mask that lies behind that surface is vetoed (the
    pixel shows something in front of what was there; the point is behind even that).

    Args: points (M, 3); masks V (H_v, W_v) bool; depths V (H_v, W_v) z-depth (<= 0: unknown);
        Ks (V, 3, 3); w2cs (V, 4, 4).
    Returns: seen (M,) int32 views that see the point (in the image and not hidden), inside (M,)
        int32 of those whose mask holds it, hidden (M,) int32, vetoed (M,) bool.
    """
    P = np.asarray(points, np.float64)
    assert P.ndim == 2 and P.shape[1] == 3, P.shape
    V = len(masks)
    assert len(depths) == V and np.shape(Ks) == (V, 3, 3) and np.shape(w2cs) == (V, 4, 4), (V, len(depths))
    seen = np.zeros(len(P), np.int32)
    inside = np.zeros(len(P), np.int32)
    hidden = np.zeros(len(P), np.int32)
    vetoed = np.zeros(len(P), bool)
    for v in range(V):
        m = np.asarray(masks[v])
        d = np.asarray(depths[v], np.float64)
        assert m.dtype == bool and d.shape == m.shape, (v, m.dtype, d.shape, m.shape)
        rows, cols, ok = pixel_index(P, Ks[v], w2cs[v], m.shape[1], m.shape[0])
        z = P @ w2cs[v][2, :3] + w2cs[v][2, 3]
        dv = d[rows, cols]
        behind = ok & (dv > 0) & (z > (1.0 + rel_margin) * dv)
        in_mask = ok & m[rows, cols]
        vetoed |= behind & in_mask
        hid = behind & ~in_mask
        hidden += hid
        seen += ok & ~hid
        inside += in_mask
    return seen, inside, hidden, vetoed


def behind_surface(points: np.ndarray, depths, Ks: np.ndarray, w2cs: np.ndarray, rel_margin: float) -> np.ndarray:
    """(M,) bool: the point lies behind a known surface in some view.

    Args:
        points: (M, 3) world points. depths: V (H_v, W_v) z-depth maps (e.g. rendered from a
        model). Ks: (V, 3, 3). w2cs: (V, 4, 4). rel_margin: slack as a fraction of the map's depth.
    A point counts as behind in view v when it is in front of the camera, inside the image, and
    its z-depth exceeds ``(1 + rel_margin) * depth`` at its pixel.
    """
    points = np.asarray(points, dtype=np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    V = len(depths)
    assert np.shape(Ks) == (V, 3, 3) and np.shape(w2cs) == (V, 4, 4), (V, np.shape(Ks), np.shape(w2cs))
    out = np.zeros(len(points), bool)
    for v in range(V):
        z, d, ok = depth_at_points(points, depths[v], Ks[v], w2cs[v])
        out |= ok & (z > (1.0 + rel_margin) * d)
    return out


def depth_at_points(points: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray):
    """(M, 3) world points -> (z (M,) their z-depth in the view, d (M,) the map's depth at the
    pixel each lands in, ok (M,) bool: in front of the camera and inside the map)."""
    d = np.asarray(depth, np.float64)
    rows, cols, ok = pixel_index(points, K, w2c, d.shape[1], d.shape[0])
    return points @ w2c[2, :3] + w2c[2, 3], d[rows, cols], ok


def pixel_index(points: np.ndarray, K: np.ndarray, w2c: np.ndarray, W: int, H: int, near: float = 1e-6):
    """(M, 3) world points -> (row (M,), col (M,), ok (M,) bool) of the pixel each lands in.

    ``ok`` is False behind the camera (z <= near) or outside the W x H image; row/col are 0
    there so they can still index safely.
    """
    Xc = points @ w2c[:3, :3].T + w2c[:3, 3]
    return _camera_pixels(Xc, K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H, near)


def pixel_index_views(points: np.ndarray, Ks: np.ndarray, w2cs: np.ndarray, W: int, H: int, near: float = 1e-6):
    """`pixel_index` of (M, 3) world points in V views at once (Ks (V, 3, 3), w2cs (V, 4, 4)):
    (row (V, M), col (V, M), ok (V, M) bool), the same values view by view, in a few array
    operations instead of a dozen per view (the pose searches call this thousands of times)."""
    Ks, w2cs = np.asarray(Ks, np.float64), np.asarray(w2cs, np.float64)
    assert Ks.ndim == 3 and Ks.shape[1:] == (3, 3) and w2cs.shape == (len(Ks), 4, 4), (Ks.shape, w2cs.shape)
    Xc = np.matmul(points[None], w2cs[:, :3, :3].transpose(0, 2, 1)) + w2cs[:, None, :3, 3]
    col = lambda a: a[:, None]  # noqa: E731  (V,) -> (V, 1), against the (V, M) coordinates
    return _camera_pixels(Xc, col(Ks[:, 0, 0]), col(Ks[:, 1, 1]), col(Ks[:, 0, 2]), col(Ks[:, 1, 2]), W, H, near)


def _camera_pixels(Xc: np.ndarray, fx, fy, cx, cy, W: int, H: int, near: float):
    """(..., 3) camera-frame points -> (row, col, ok) of shape (...) (see `pixel_index`)."""
    z = Xc[..., 2]
    front = z > near
    zs = np.where(front, z, 1.0)
    u = fx * Xc[..., 0] / zs + cx
    v = fy * Xc[..., 1] / zs + cy
    ok = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    # Outside the image (NaN included: its comparisons are False) index pixel 0 instead; cheaper
    # than nan_to_num + clip, and the same pixels where ok.
    cols = np.where(ok, u, 0.0).astype(np.int64)
    rows = np.where(ok, v, 0.0).astype(np.int64)
    return rows, cols, ok


def vote_grid(
    bbox_min: np.ndarray,
    bbox_max: np.ndarray,
    resolution,
    masks: np.ndarray,
    Ks: np.ndarray,
    w2cs: np.ndarray,
    vote_threshold: float = 0.95,
    min_views: int = 1,
    dilation: int = 1,
    depths=None,
    hidden_margin: float = 0.02,
    max_hidden: float = 0.5,
    near=None,
    min_seen: int | None = None,
) -> VoxelGrid:
    """Multi-view mask fusion (paper eq. 6) on a grid over a box, then ``dilation`` passes.

    A node is occupied when at least ``min_views`` views see it and it lies inside the mask in
    at least ``vote_threshold`` of the views that see it.

    With ``depths`` (V z-depth maps of the scene at the views, each the size of its mask) a view
    does not vote on a node it cannot see: one outside its mask lying behind the surface at its
    pixel by more than ``hidden_margin`` x that depth (another object in front hides it, so the
    mask says nothing there). A node hidden so in more than ``max_hidden`` of the views it
    projects into is empty (what no view can see, e.g. the inside of the table under an object,
    is not kept on the word of the few views whose mask covers it). With ``near`` ((V,) depths of
    the object's nearest surface per view) only a surface nearer than that by ``hidden_margin``
    of it hides: a neighbour standing behind the object, or the table just in front of its foot,
    is not an occluder and its view still carves. With ``min_seen`` (and ``depths``) the
    ``min_views`` count includes the views where the node is hidden, and ``min_seen`` views must
    see it (a part of an object hidden in one view of a few is still held by the rest).

    Args:
        bbox_min, bbox_max: (3,) box corners. resolution: nodes per axis, int or (3,).
        masks: (V, H, W) bool or a list of V (H_v, W_v) bool. Ks: (V, 3, 3). w2cs: (V, 4, 4).
        depths: None, or (V, H, W) / a list of V (H_v, W_v) float z-depths (<= 0: unknown).
    """
    if not 0.0 < vote_threshold <= 1.0:
        raise ValueError(f"vote_threshold: expected in (0, 1], got {vote_threshold}")
    if len(masks) == 0:
        raise ValueError("vote_grid: no views to vote with (masks is empty)")
    res = _resolution3(resolution)
    nodes = grid_nodes(np.asarray(bbox_min, float), np.asarray(bbox_max, float), res).reshape(-1, 3)
    V = len(masks)
    Ks, w2cs = np.asarray(Ks, np.float64), np.asarray(w2cs, np.float64)
    assert Ks.shape == (V, 3, 3) and w2cs.shape == (V, 4, 4), (V, Ks.shape, w2cs.shape)
    if depths is not None and len(depths) != V:
        raise ValueError(f"vote_grid: {len(depths)} depth maps for {V} masks")
    if near is not None:
        near = np.asarray(near, np.float64).reshape(-1)
        if depths is None or len(near) != V:
            raise ValueError(f"vote_grid: near needs depths and one value per view ({V}), got {len(near)}")
    # A node that already failed more than (1 - threshold) V views can never pass
    # (inside >= threshold * seen needs fails <= (1 - threshold) * seen <= (1 - threshold) V):
    # stop projecting it. Most of the grown box empties after a few views (~5x faster).
    max_fail = (1.0 - vote_threshold) * V + 1e-9
    seen = np.zeros(len(nodes), np.int32)
    inside = np.zeros(len(nodes), np.int32)
    hidden = np.zeros(len(nodes), np.int32)
    active = np.arange(len(nodes))
    for v in range(V):
        m = np.asarray(masks[v])
        assert m.ndim == 2 and m.dtype == bool, (v, m.shape, m.dtype)
        rows, cols, ok = pixel_index(nodes[active], Ks[v], w2cs[v], m.shape[1], m.shape[0])
        in_mask = ok & m[rows, cols]
        if depths is not None:
            d = np.asarray(depths[v])
            assert d.shape == m.shape, (v, d.shape, m.shape)
            z = nodes[active] @ w2cs[v, 2, :3] + w2cs[v, 2, 3]
            dv = d[rows, cols]
            behind = ok & ~in_mask & (dv > 0) & (z > dv * (1.0 + hidden_margin))
            if near is not None:
                behind &= dv < near[v] * (1.0 - hidden_margin)
            hidden[active] += behind
            ok = ok & ~behind
        seen[active] += ok
        inside[active] += in_mask
        active = active[(seen[active] - inside[active]) <= max_fail]
        if len(active) == 0:
            break
    occ = np.zeros(len(nodes), bool)
    if min_seen is not None and depths is not None:
        enough = (seen[active] + hidden[active] >= max(min_views, 1)) & (seen[active] >= max(min_seen, 1))
    else:
        enough = seen[active] >= max(min_views, 1)
    occ[active] = enough & (inside[active] >= vote_threshold * seen[active] - 1e-9)
    if depths is not None:
        framed = seen[active] + hidden[active]
        occ[active] &= hidden[active] <= max_hidden * framed + 1e-9
    occ = dilate(occ.reshape(res), dilation)
    return VoxelGrid(occ, bbox_min, bbox_max)


def query_occupancy(grid: VoxelGrid, points: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N,) float32 trilinear occupancy in [0, 1]; 0 outside the box.

    Uses ``torch.nn.functional.grid_sample`` (align_corners=True: normalised -1/+1 are the
    first/last node). grid_sample's 5-D input is (N, C, D, H, W) indexed by (x->W, y->H, z->D),
    so the (Nx, Ny, Nz) grid is passed transposed to (Nz, Ny, Nx).
    """
    points = np.asarray(points, dtype=np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    out = np.zeros(len(points), np.float32)
    in_box = np.all((points >= grid.bbox_min) & (points <= grid.bbox_max), axis=1)
    if not in_box.any():
        return out
    normed = (points[in_box] - grid.bbox_min) / (grid.bbox_max - grid.bbox_min) * 2.0 - 1.0
    vol = torch.from_numpy(np.ascontiguousarray(grid.occupancy.transpose(2, 1, 0))).float()[None, None]
    g = torch.from_numpy(normed).float().view(1, 1, 1, -1, 3)
    with torch.no_grad():
        val = torch.nn.functional.grid_sample(vol, g, mode="bilinear", align_corners=True)
    out[in_box] = val.view(-1).numpy()
    return out
