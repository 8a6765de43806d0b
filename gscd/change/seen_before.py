"""Was a change mask's content there before? Tests against the pre-change captures themselves.

change2d compares each post-change capture with a render of the pre-change model. Where the
model renders poorly (a wall decal far from every training view, a floor patch it lacks) the two
differ though nothing changed, and the segmenter turns the difference into a mask. The photos
the model was trained on do not have that failure: a mask whose pixels, placed on the model's
surface (the rendered depth), look in the nearest pre-change captures as they look in the new
capture shows nothing new. And a mask whose surface no pre-change capture saw whole shows a
place the pre-change session never looked at, where no change can be told.

A true move-in mask shows a new object in the capture, while the pre-change captures show the
surface behind it; a true move-out mask shows the background in the capture, while the
pre-change captures show the object that stood there: both disagree with the old photos about as
much as with the render (ratio 0.84-1.12 over the 78 true masks of five scenes; 0.17 for a floor
stripe the model blurred).

With the pre-change model's depth at the pre-change views, a point counts as seen by a capture
only where nothing the model holds stands in front of it there: the nearest captures of a floor
patch may show the table that hides it, and a comparison with them compares with the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gscd.cameras import camera_center, project


@dataclass
class SeenBefore:
    """How a mask's content relates to the pre-change captures."""

    seen_fraction: float
    """Fraction of the mask's pixels whose surface point (at the rendered depth) falls inside,
    and in front of, at least one pre-change capture (and, given the pre-change depths, is not
    hidden there)."""
    agreement_ratio: float
    """Colour error of the capture against the nearest pre-change captures (median over them)
    divided by its error against the render, on the mask; NaN when no pre-change capture sees
    `min_view_fraction` of the mask."""
    views: list[int]
    """Indices (into the given pre-change cameras) of the captures compared."""


def _in_view(points: np.ndarray, K: np.ndarray, w2c: np.ndarray, W: int, H: int):
    """(uv (M, 2), z (M,), in front of the camera and inside its image (M,) bool)."""
    uv, z = project(points, K, w2c)
    ok = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return uv, z, ok


def _unhidden(uv: np.ndarray, z: np.ndarray, ok: np.ndarray, depth: np.ndarray, tolerance: float) -> np.ndarray:
    """``ok`` less the points the model's surface hides: (M,) bool, true where the point's depth
    ``z`` is at most ``(1 + tolerance)`` x the expected depth ``depth`` (H, W) at its pixel."""
    Hd, Wd = depth.shape
    out = ok.copy()
    idx = np.flatnonzero(ok)
    c = np.clip(uv[idx, 0].astype(np.int64), 0, Wd - 1)
    r = np.clip(uv[idx, 1].astype(np.int64), 0, Hd - 1)
    out[idx] = z[idx] <= np.asarray(depth, np.float64)[r, c] * (1.0 + tolerance)
    return out


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours (M, 3) of float32 ``image`` (H, W, 3) at continuous pixels ``uv`` (M, 2)
    (pixel centres at +0.5); borders replicate."""
    map_x = (uv[:, 0] - 0.5).astype(np.float32).reshape(-1, 1)
    map_y = (uv[:, 1] - 0.5).astype(np.float32).reshape(-1, 1)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]


def seen_before(
    mask: np.ndarray,
    capture_b: np.ndarray,
    render_b: np.ndarray,
    surface: np.ndarray,
    w2c: np.ndarray,
    pre_Ks: np.ndarray,
    pre_w2cs: np.ndarray,
    pre_size: tuple[int, int],
    pre_image_b,
    n_views: int = 3,
    min_view_fraction: float = 0.9,
    pre_depth=None,
    depth_tolerance: float = 0.05,
    partial_view_fraction: float | None = None,
) -> SeenBefore:
    """Compare one change mask of a post-change view with the pre-change captures.

    Args:
        mask: (H, W) bool, in the post view's pixel frame.
        capture_b, render_b: (H, W, 3) blurred capture (exposure-matched to the render) and
            blurred render of that view, any real dtype.
        surface: (H, W, 3) world points of the pre-change model's rendered depth at that view
            (`gscd.cameras.backproject_depth`; computed once per view, shared by its masks).
        w2c: (4, 4) that view's camera.
        pre_Ks, pre_w2cs: (N, 3, 3), (N, 4, 4) the posed pre-change cameras.
        pre_size: (W, H) of the pre-change captures.
        pre_image_b: callable ``j -> (H_j, W_j, 3) float32`` blurred pre-change capture j (called
            only for the views compared; the caller caches).
        n_views: compare with this many captures, the nearest by camera centre among those that
            see at least ``min_view_fraction`` of the mask's points.
        pre_depth: optional callable ``j -> (H_j, W_j)`` expected depth of the pre-change model at
            capture j; given, a point counts as seen by j only where it lies at most
            ``depth_tolerance`` (relative) behind that depth, and colours are compared there only.
            None: the frustum test alone.
        partial_view_fraction: when no capture sees ``min_view_fraction`` of the mask's points,
            compare with the nearest ``n_views`` that see at least this fraction, each on the
            points it sees (None: the ratio is NaN then). Why: a patch at the edge of the
            pre-change coverage is seen whole by the captures together, each showing a part of it
            (held-out insert_only seed 19: a floor patch the model renders as a blur, 0.91 seen,
            no capture over 0.9; ratio 0.18 against the three nearest that see half of it).
    """
    assert mask.ndim == 2 and mask.shape == surface.shape[:2] == capture_b.shape[:2] == render_b.shape[:2]
    assert n_views >= 1 and 0 < min_view_fraction <= 1 and depth_tolerance >= 0
    assert partial_view_fraction is None or 0 < partial_view_fraction <= min_view_fraction, partial_view_fraction
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return SeenBefore(0.0, float("nan"), [])
    X = np.asarray(surface, np.float64)[ys, xs]
    C = np.asarray(capture_b, np.float32)[ys, xs]
    e_render = float(np.abs(C - np.asarray(render_b, np.float32)[ys, xs]).mean())
    dist = np.linalg.norm(camera_center(pre_w2cs) - camera_center(w2c), axis=1)
    seen = np.zeros(len(X), bool)
    errors, used, partial = [], [], []
    Wp, Hp = pre_size

    def error(j, uv, ok):
        return float(np.abs(C[ok] - _sample(pre_image_b(int(j)), uv[ok])).mean())

    for j in np.argsort(dist, kind="stable"):
        uv, z, ok = _in_view(X, pre_Ks[j], pre_w2cs[j], Wp, Hp)
        if pre_depth is not None and ok.any():
            ok = _unhidden(uv, z, ok, pre_depth(int(j)), depth_tolerance)
        seen |= ok
        if len(used) < n_views and ok.mean() >= min_view_fraction:
            errors.append(error(j, uv, ok))
            used.append(int(j))
        elif (partial_view_fraction is not None and len(partial) < n_views
              and ok.mean() >= partial_view_fraction):
            partial.append((int(j), uv, ok))
    if not errors and partial:  # nearest first, as above
        errors = [error(j, uv, ok) for j, uv, ok in partial]
        used = [j for j, _, _ in partial]
    ratio = float(np.median(errors)) / max(e_render, 1e-6) if errors else float("nan")
    return SeenBefore(float(seen.mean()), ratio, used)
