"""Plane-sweep stereo inside a mask, and free-space carving of a visual hull with its depth.

An inserted object's grid is the intersection of its move-in masks' viewing cones (a visual
hull), which is larger than the object wherever no view's silhouette cuts it: four views from
one side of a table leave wedges along the object's edges that project a few pixels past it in
new views. The captures themselves say more than the silhouettes: the object is textured, so
each view's pixels inside the mask have a depth that the other views confirm photometrically
(normalised cross-correlation of small windows, as multi-view stereo). A hull node that lies in
front of the surface a view sees there, along that view's ray, is empty space (the view sees
past it) and is carved.

Conventions as `gscd.cameras`: K maps camera coordinates to pixel coordinates where pixel
(row, col) covers [col, col + 1) x [row, row + 1); w2c (4, 4) world -> camera (OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from gscd.change.voxels import depth_at_points


@dataclass
class StereoParams:
    planes: int = 64
    """Depth hypotheses per reference view, uniform in inverse depth over the hull's depth range."""
    window: int = 7
    """Side (pixels, odd) of the square window whose colours are correlated."""
    min_ncc: float = 0.8
    """A pixel's depth counts only when the mean correlation of its best sources reaches this.
    Demo, inserted box, two nearer views (``top_k`` 1): 0.6 put 66-84 % of its depths within 5 mm
    of the true surface, 0.8 81-90 % (with 54-64 % as many depths)."""
    top_k: int = 1
    """Correlations of the best ``top_k`` source views are averaged per depth (a source where the
    point is hidden or off-image does not veto it). On the demo's inserted box 2 left 28 % as many
    depths as 1 at ``min_ncc`` 0.6, under 4 % at 0.8: two of the three other views rarely both see
    a point well."""
    min_std: float = 4.0
    """A window whose reference colours vary less than this (0-255, per-channel standard
    deviation, mean over channels) has no texture to match and gets no depth."""
    median: int = 5
    """Side of the median filter applied to the depth map inside the mask (drops single-pixel
    mismatches); 1 = none."""
    consistency: float | None = None
    """(`hull_depth_maps`) keep a pixel's depth only when another view's depth map agrees with
    it: its point, projected into that view, lands on a depth within this fraction of its own
    z-depth there (geometric consistency, as multi-view stereo fusion). None = no check. 0.01
    dropped the few wrong depths that carve tunnels into an object (mix seed 3: 16 pixels of 4
    views) but also good ones: F1 0.000-0.003 lower on 6 of 16 scenes, none higher."""
    front_range: float | None = None
    """(`hull_depth_maps`) also sweep depths in front of the hull's range, down to ``1 -
    front_range`` times its near end, with ``front_planes`` more planes. Why: a move-in mask
    that merges two changed objects, one in front of the other, puts the front one's pixels in
    the stereo of the one behind; with the sweep kept to the hull's depths their best match is a
    wrong depth behind the true surface, and the nodes in front of it (the hidden part of the
    object behind) were carved. None = the hull's range only."""
    front_planes: int = 64
    """Planes of the front sweep (uniform in inverse depth)."""
    back_planes: int = 32
    """(`hull_depth_maps_both` with ``surface``) planes from the hull's far end back to the surface that
    was there before."""
    hull_margin: int | None = None
    """(`hull_depth_maps_both` given the hull grid) a plane of the hull's range counts for a pixel
    only where the pixel's point on it lies inside the hull grown by this many nodes
    (26-neighbourhood): the object's surface lies inside its visual hull, while the planes span
    the hull's whole depth range in the view; the growth allows for masks a pixel tighter than
    the object. Needed by ``slanted_planes`` (an oblique plane crosses the whole range across
    the crop). Alone it changed little: on held-out insert_only seed 9 most wrong depths came
    from the front sweep (20-60 % in front of the surface, outside the hull's range), and the
    carving kept 95,884 of the box's 106,479 nodes against 92,432 without it. None = every plane
    counts everywhere (the front and back planes, outside the hull's range, always do)."""
    slanted_planes: int = 0
    """(`hull_depth_maps_both` given the support's ``up``) planes per slanted family swept after
    the fronto-parallel ones, each counted only inside the grown hull (``hull_margin``, 2 when
    None): horizontal planes (an object's top) and vertical planes facing the view and turned
    45 deg either way (its sides). Why: the views stand 45-90 deg apart, and a window on a face
    seen that obliquely warps into a shape no fronto-parallel plane reproduces; on held-out
    insert_only seed 9 the best correlation at the true depth had a median of 0.41-0.63 per
    view and 4-24 % of the mask pixels reached ``min_ncc``. 0 = fronto-parallel planes only."""
    fill: int = 3
    """Mask pixels left without a depth take that of the nearest pixel with one when it is at most
    this many pixels away (0 = no fill). Why: a window on the outline straddles the object and
    what is behind it and correlates at no single depth, so the outline's pixels, whose rays
    pass the hull's wedges, would get none. Measured with 0 / 3 / 5: demo 0.956 / 0.956 / 0.956,
    swap seed 4 0.768 / 0.859 / 0.860, mix seed 1 0.972 / 0.974 / 0.974, insert_only seed 1
    0.930 / 0.935 / 0.931."""


def _cv_K(K: np.ndarray) -> np.ndarray:
    # OpenCV's warps put pixel centres at integer coordinates; gscd's K puts them at +0.5.
    Kc = np.array(K, np.float64)
    Kc[0, 2] -= 0.5
    Kc[1, 2] -= 0.5
    return Kc


def plane_homography(K_ref: np.ndarray, w2c_ref: np.ndarray, K_src: np.ndarray, w2c_src: np.ndarray,
                     depth: float, normal: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) map from reference pixels (OpenCV centres) to source pixels for the plane
    ``normal`` . X = ``depth`` in reference camera coordinates (default normal (0, 0, 1): the
    fronto-parallel plane z_ref = ``depth``)."""
    rel = w2c_src @ np.linalg.inv(w2c_ref)  # reference camera -> source camera
    R, t = rel[:3, :3], rel[:3, 3:]
    n = np.array([[0.0, 0.0, 1.0]]) if normal is None else np.asarray(normal, np.float64).reshape(1, 3)
    return _cv_K(K_src) @ (R + t @ n / depth) @ np.linalg.inv(_cv_K(K_ref))


def _box(x: np.ndarray, w: int) -> np.ndarray:
    import cv2

    return cv2.boxFilter(x, -1, (w, w), normalize=True, borderType=cv2.BORDER_REFLECT)


def plane_sweep_depth(ref: np.ndarray, K_ref: np.ndarray, w2c_ref: np.ndarray, sources: Sequence[np.ndarray],
                      K_src: np.ndarray, w2c_src: np.ndarray, mask: np.ndarray, depth_range: tuple[float, float],
                      params: StereoParams = StereoParams(),
                      back_to: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the reference view's mask pixels by plane sweep and windowed colour NCC.

    Args:
        ref: (H, W, 3) uint8 reference image. K_ref (3, 3), w2c_ref (4, 4).
        sources: S (H_s, W_s, 3) uint8 images; K_src (S, 3, 3); w2c_src (S, 4, 4).
        mask: (H, W) bool pixels to estimate. depth_range: (near, far) z-depths, near > 0.
        back_to: optional z-depth beyond ``far``: ``params.back_planes`` more planes reach it.
    Returns:
        depth (H, W) float64 z-depth, NaN where no reliable depth (outside the mask, no texture,
        best correlation below ``min_ncc``); score (H, W) float64 best mean correlation (NaN
        outside the mask).
    """
    return _plane_sweep(ref, K_ref, w2c_ref, sources, K_src, w2c_src, mask, depth_range, params, back_to)[0]


def _plane_sweep(ref, K_ref, w2c_ref, sources, K_src, w2c_src, mask, depth_range, params, back_to, in_hull=None,
                 slanted=()):
    """`plane_sweep_depth`'s (depth, score), and the same over the planes before the ``back_to``
    ones (the result without them; None when no back planes were swept): one sweep gives both.
    With ``in_hull`` ((M, 3) world points -> (M,) bool), a plane of the hull's range (not a front
    or a back one) counts for a mask pixel only where the pixel's point on it is inside.
    ``slanted``: (normal (3,) in reference camera coordinates, offsets (P,)) plane families
    ``normal . X = offset`` swept after the fronto-parallel hull planes; such a plane counts for
    a pixel only where its depth there lies in ``depth_range`` (and inside, with ``in_hull``)."""
    import cv2

    ref = np.asarray(ref)
    assert ref.ndim == 3 and ref.shape[2] == 3, ref.shape
    mask = np.asarray(mask, bool)
    H, W = mask.shape
    assert ref.shape[:2] == (H, W), (ref.shape, mask.shape)
    S = len(sources)
    assert np.shape(K_src) == (S, 3, 3) and np.shape(w2c_src) == (S, 4, 4), (S, np.shape(K_src), np.shape(w2c_src))
    near, far = float(depth_range[0]), float(depth_range[1])
    if not 0 < near < far:
        raise ValueError(f"plane_sweep_depth: depth_range {depth_range} must satisfy 0 < near < far")
    if params.window < 3 or params.window % 2 == 0:
        raise ValueError(f"stereo window: {params.window}; expected an odd size >= 3")
    if params.front_range is not None and not 0 < params.front_range < 1:
        raise ValueError(f"stereo front_range: {params.front_range}; expected in (0, 1) or None")
    if S == 0 or not mask.any():
        return (np.full((H, W), np.nan), np.full((H, W), np.nan)), None
    w, k = params.window, max(1, min(params.top_k, S))
    # Work on the mask's box grown by the window: the windows of its pixels lie inside it, so
    # the figures are those of the whole image at a tenth of the cost.
    rows, cols = np.nonzero(mask)
    m = w // 2 + 1
    r0, r1 = max(rows.min() - m, 0), min(rows.max() + m + 1, H)
    c0, c1 = max(cols.min() - m, 0), min(cols.max() + m + 1, W)
    shift = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
    size = (int(c1 - c0), int(r1 - r0))
    a = ref[r0:r1, c0:c1].astype(np.float32)
    ma = _box(a, w)
    va = np.maximum(_box(a * a, w) - ma * ma, 0.0)
    textured = np.sqrt(va).mean(2) >= params.min_std
    srcs = [np.asarray(img).astype(np.float32) for img in sources]
    ones = [np.ones(img.shape[:2], np.float32) for img in sources]
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    fronto = np.array([0.0, 0.0, 1.0])
    # Planes as (normal, offset, restricted): inverse-depth steps for the fronto-parallel ones
    # (equal steps in pixels of disparity rather than in metres).
    inv = np.linspace(1.0 / near, 1.0 / far, max(2, params.planes))
    planes = []
    if params.front_range is not None and params.front_planes > 0:
        front = np.linspace(1.0 / (near * (1.0 - params.front_range)), 1.0 / near, params.front_planes + 1)[:-1]
        planes += [(fronto, 1.0 / q, False) for q in front]
    planes += [(fronto, 1.0 / q, in_hull is not None) for q in inv]
    planes += [(np.asarray(n, np.float64), float(d), True) for n, ds in slanted for d in ds]
    n_hull = len(planes)
    if back_to is not None and back_to > far and params.back_planes > 0:
        planes += [(fronto, 1.0 / q, False) for q in np.linspace(1.0 / far, 1.0 / back_to, params.back_planes + 1)[1:]]
    best = np.full(a.shape[:2], -np.inf, np.float32)
    best_d = np.full(a.shape[:2], np.nan)
    hull_only = None
    crop = mask[r0:r1, c0:c1]
    # The crop's mask pixels' rays at camera depth 1 (pixel centres at +0.5, as gscd.cameras).
    pr, pc = np.nonzero(crop)
    rays = np.stack([pc + c0 + 0.5, pr + r0 + 0.5, np.ones(len(pr))], 1) @ np.linalg.inv(np.asarray(K_ref, np.float64)).T
    c2w = np.linalg.inv(np.asarray(w2c_ref, np.float64))
    for i, (n, d, restricted) in enumerate(planes):
        if i == n_hull:  # the back planes start: keep the result without them
            hull_only = (best.copy(), best_d.copy())
        if n is fronto:
            z_pix = np.full(len(pr), d)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                z_pix = d / (rays @ n)
        ok = np.isfinite(z_pix) & (z_pix > 0)
        if n is not fronto:
            ok &= (z_pix >= near) & (z_pix <= far)
        if restricted and in_hull is not None and ok.any():
            ok[ok] = in_hull((rays[ok] * z_pix[ok, None]) @ c2w[:3, :3].T + c2w[:3, 3])
        if not ok.any():
            continue
        nccs = np.full((S,) + a.shape[:2], -1.0, np.float32)
        for s in range(S):
            Hm = plane_homography(K_ref, w2c_ref, K_src[s], w2c_src[s], d, None if n is fronto else n) @ shift
            b = cv2.warpPerspective(srcs[s], Hm, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            inside = cv2.warpPerspective(ones[s], Hm, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mb = _box(b, w)
            vb = np.maximum(_box(b * b, w) - mb * mb, 0.0)
            cov = _box(a * b, w) - ma * mb
            ncc = (cov / np.sqrt(va * vb + 1e-3)).mean(2)
            # The whole window must lie in the source image.
            ncc[_box(inside, w) < 0.999] = -1.0
            nccs[s] = ncc
        agg = (-np.sort(-nccs, 0)[:k].mean(0) if S > 1 else nccs[0])[pr, pc]
        better = ok & (agg > best[pr, pc])
        best[pr[better], pc[better]] = agg[better]
        best_d[pr[better], pc[better]] = z_pix[better]

    def finish(best, best_d):
        depth, score = np.full((H, W), np.nan), np.full((H, W), np.nan)
        ok = crop & textured & (best >= params.min_ncc)
        depth[r0:r1, c0:c1][ok] = best_d[ok]
        score[r0:r1, c0:c1][crop] = best[crop]
        ok = np.isfinite(depth)
        if params.median > 1 and ok.any():
            depth = _masked_median(depth, params.median)
        if params.fill > 0 and ok.any():
            depth = _fill_nearest(depth, mask, params.fill)
        return depth, score

    return finish(best, best_d), None if hull_only is None else finish(*hull_only)


def _fill_nearest(depth: np.ndarray, mask: np.ndarray, reach: float) -> np.ndarray:
    """``depth`` with the mask pixels that have none set to the nearest finite one within ``reach`` px."""
    from scipy.ndimage import distance_transform_edt

    has = np.isfinite(depth)
    dist, (r, c) = distance_transform_edt(~has, return_indices=True)
    take = mask & ~has & (dist <= reach)
    out = depth.copy()
    out[take] = depth[r[take], c[take]]
    return out


def _masked_median(depth: np.ndarray, size: int) -> np.ndarray:
    """Median of the finite depths in each pixel's ``size`` window, at pixels that have a depth."""
    from numpy.lib.stride_tricks import sliding_window_view

    r = size // 2
    pad = np.pad(depth, r, constant_values=np.nan)
    win = sliding_window_view(pad, (size, size)).reshape(*depth.shape, -1)
    out = np.full_like(depth, np.nan)
    has = np.isfinite(depth)
    out[has] = np.nanmedian(win[has], axis=1)
    return out


def in_front_of_depth(points: np.ndarray, depths: Sequence[np.ndarray], Ks: np.ndarray, w2cs: np.ndarray,
                      rel_margin: float) -> np.ndarray:
    """(M,) bool: the point is seen through in some view, i.e. it projects to a pixel with a
    depth and its own z-depth is below ``(1 - rel_margin) * depth`` there.

    Args: points (M, 3) world; depths V (H_v, W_v) z-depth maps with NaN where unknown;
    Ks (V, 3, 3); w2cs (V, 4, 4).
    """
    points = np.asarray(points, np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    V = len(depths)
    assert np.shape(Ks) == (V, 3, 3) and np.shape(w2cs) == (V, 4, 4), (V, np.shape(Ks), np.shape(w2cs))
    out = np.zeros(len(points), bool)
    for v in range(V):
        z, d, ok = depth_at_points(points, depths[v], Ks[v], w2cs[v])
        with np.errstate(invalid="ignore"):
            out |= ok & np.isfinite(d) & (z < (1.0 - rel_margin) * d)
    return out


def hull_depth_maps(nodes: np.ndarray, images: Sequence[np.ndarray], masks: Sequence[np.ndarray], Ks: np.ndarray,
                    w2cs: np.ndarray, params: StereoParams = StereoParams()) -> list[np.ndarray]:
    """Per view, the plane-sweep depth of its mask pixels against the other views, searched over
    the z-depth range of the hull ``nodes`` (M, 3) in that view (grown 10 %; in front of it too
    with ``params.front_range``).

    Args: images V (H_v, W_v, 3) uint8; masks V (H_v, W_v) bool; Ks (V, 3, 3); w2cs (V, 4, 4).
    Returns V (H_v, W_v) depth maps, NaN where unknown.
    """
    return hull_depth_maps_both(nodes, images, masks, Ks, w2cs, params)[0]


def hull_depth_maps_both(nodes: np.ndarray, images: Sequence[np.ndarray], masks: Sequence[np.ndarray], Ks: np.ndarray,
                         w2cs: np.ndarray, params: StereoParams = StereoParams(),
                         surface: Sequence[np.ndarray] | None = None,
                         hull=None, up: np.ndarray | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(the depth maps searched on back to ``surface``, `hull_depth_maps`) from one sweep per
    view. With ``surface`` (V (H, W) z-depth of what was there before) the sweep goes on past
    the hull to that surface's depth in the mask (95th percentile, grown 5 %;
    ``params.back_planes`` planes): what a view sees in its mask is the new object or, where the
    mask is wrong, that surface. The second maps are those of the planes before the back ones;
    without ``surface`` both are `hull_depth_maps`. With ``hull`` (the `gscd.change.voxels.VoxelGrid`
    whose occupied nodes are ``nodes``) and ``params.hull_margin``, the hull's planes count only
    inside the grown hull (`StereoParams.hull_margin`); with ``hull``, ``up`` (3,) (the support
    surface's normal, world) and ``params.slanted_planes``, slanted planes are swept too
    (`slanted_families`)."""
    V = len(images)
    in_hull = None
    slant = hull is not None and up is not None and params.slanted_planes > 0
    if hull is not None and (params.hull_margin is not None or slant):
        in_hull = hull.dilated(2 if params.hull_margin is None else params.hull_margin).contains_nodes
    assert len(masks) == V and np.shape(Ks) == (V, 3, 3) and np.shape(w2cs) == (V, 4, 4)
    out, hull_only = [], []
    for r in range(V):
        z = nodes @ w2cs[r][2, :3] + w2cs[r][2, 3]
        z = z[z > 1e-6]
        H, W = np.shape(masks[r])
        if len(z) == 0 or V < 2:
            out.append(np.full((H, W), np.nan))
            hull_only.append(out[-1])
            continue
        span = z.max() - z.min()
        rng = (max(z.min() - 0.1 * span, 1e-3), z.max() + 0.1 * span + 1e-6)
        src = [s for s in range(V) if s != r]
        back = None
        if surface is not None:
            sd = np.asarray(surface[r], np.float64)[np.asarray(masks[r], bool)]
            sd = sd[np.isfinite(sd) & (sd > 0)]
            back = 1.05 * float(np.percentile(sd, 95)) if len(sd) else None
        fam = slanted_families(nodes, w2cs[r], up, params.slanted_planes) if slant else ()
        full, before_back = _plane_sweep(images[r], Ks[r], w2cs[r], [images[s] for s in src], Ks[src], w2cs[src],
                                         masks[r], rng, replace(params, fill=0), back, in_hull, fam)
        out.append(full[0])
        hull_only.append(full[0] if before_back is None else before_back[0])
    fused = _fused(out, masks, Ks, w2cs, params)
    return fused, fused if surface is None else _fused(hull_only, masks, Ks, w2cs, params)


def slanted_families(nodes: np.ndarray, w2c: np.ndarray, up: np.ndarray, planes: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Slanted plane families for a view: [(normal (3,) in camera coordinates, offsets (planes,))]
    for the horizontal planes (normal ``up``, world (3,)) and the vertical planes whose normal
    points from the ``nodes`` (M, 3) towards the camera in plan, and 45 deg either way. Offsets
    (``normal . X = offset``) span the nodes' range grown 10 %. None of them when the view looks
    along ``up`` (no horizontal direction to face)."""
    R, t = np.asarray(w2c, np.float64)[:3, :3], np.asarray(w2c, np.float64)[:3, 3]
    X = np.asarray(nodes, np.float64) @ R.T + t
    u = R @ (np.asarray(up, np.float64) / np.linalg.norm(up))
    toward = -np.median(X, 0)
    h = toward - (toward @ u) * u
    if np.linalg.norm(h) < 1e-9 * max(np.linalg.norm(toward), 1e-12):
        return []
    h /= np.linalg.norm(h)
    side = np.cross(u, h)
    normals = [u] + [np.cos(a) * h + np.sin(a) * side for a in np.radians([0.0, 45.0, -45.0])]
    out = []
    for n in normals:
        o = X @ n
        span = o.max() - o.min()
        out.append((n, np.linspace(o.min() - 0.1 * span, o.max() + 0.1 * span, max(2, planes))))
    return out


def _fused(out, masks, Ks, w2cs, params: StereoParams) -> list[np.ndarray]:
    if params.consistency is not None:
        out = consistent_depths(out, Ks, w2cs, params.consistency)
    if params.fill > 0:
        out = [_fill_nearest(d, np.asarray(m, bool), params.fill) if np.isfinite(d).any() else d
               for d, m in zip(out, masks)]
    return out


def consistent_depths(depths: Sequence[np.ndarray], Ks: np.ndarray, w2cs: np.ndarray, rel_tol: float) -> list[np.ndarray]:
    """The depth maps with each pixel's depth kept only where some other view's map agrees: the
    pixel's 3D point projects into that view onto a finite depth within ``rel_tol`` of the
    point's z-depth there. Args: depths V (H_v, W_v) with NaN where unknown; Ks (V, 3, 3);
    w2cs (V, 4, 4)."""
    from gscd.cameras import backproject_depth

    V = len(depths)
    out = []
    for r in range(V):
        d = np.asarray(depths[r], np.float64)
        has = np.isfinite(d)
        keep = np.zeros_like(has)
        if has.any():
            X = backproject_depth(np.where(has, d, 1.0), Ks[r], w2cs[r])[has]
            agree = np.zeros(len(X), bool)
            for s in range(V):
                if s == r:
                    continue
                z, ds, ok = depth_at_points(X, depths[s], Ks[s], w2cs[s])
                with np.errstate(invalid="ignore"):
                    agree |= ok & (np.abs(ds - z) <= rel_tol * z)
            keep[has] = agree
        out.append(np.where(keep, d, np.nan))
    return out
