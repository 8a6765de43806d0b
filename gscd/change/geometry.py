"""Geometry helpers shared by association and classification (method steps 5, 6, 8).

Everything here is a pure numpy/scipy function. Conventions are those of `gscd.cameras`:
OpenCV camera axes, ``w2c`` world-to-camera 4x4, z-depth maps, pixel coordinates with the
top-left pixel's centre at (0.5, 0.5). Keypoints from the matchers use the same +0.5 convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.distance import cdist

from gscd.cameras import backproject_depth, invert_rigid

# ----------------------------------------------------------------------------- point clouds


def filter_median_distance(points: np.ndarray, percentile: float = 98.0) -> np.ndarray:
    """Boolean keep-mask (N,) dropping points farther from the median than the given percentile.

    points: (N, 3). The median is the per-axis median; distances are Euclidean. A depth render
    bleeds background depth into object-mask borders; those few far points are what this drops.
    """
    points = np.asarray(points, dtype=np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    if not 0.0 < percentile <= 100.0:
        raise ValueError(f"percentile: expected a value in (0, 100], got {percentile}")
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    dist = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    return dist <= np.percentile(dist, percentile)


def mask_point_cloud(
    depth: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    w2c: np.ndarray,
    percentile: float = 98.0,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """World points (N, 3) float64 of the rendered depth inside a mask, outliers dropped.

    depth: (H, W) float z-depth; mask: (H, W) uint8/bool (non-zero = inside); K: (3, 3);
    w2c: (4, 4). valid: optional (H, W) bool of pixels with a trustworthy depth (e.g. render
    alpha > 0); non-finite or non-positive depths are always skipped.
    """
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    assert depth.ndim == 2 and mask.shape == depth.shape, (depth.shape, mask.shape)
    keep = (mask != 0) & np.isfinite(depth) & (depth > 0)
    if valid is not None:
        assert np.shape(valid) == depth.shape, (np.shape(valid), depth.shape)
        keep &= np.asarray(valid, dtype=bool)
    if not keep.any():
        return np.zeros((0, 3))
    pts = backproject_depth(np.where(keep, depth, 0.0).astype(np.float64), K, w2c)[keep]
    return pts[filter_median_distance(pts, percentile)]


def keypoints_in_mask(keypoints: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Bool (M,) of keypoints (M, 2) (+0.5 convention, u right, v down) that fall inside mask (H, W)."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    H, W = mask.shape
    col = np.floor(kp[:, 0]).astype(np.int64)
    row = np.floor(kp[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out = np.zeros(len(kp), dtype=bool)
    out[inside] = np.asarray(mask)[row[inside], col[inside]] != 0
    return out


def keypoints_to_world(
    keypoints: np.ndarray, depth: np.ndarray, K: np.ndarray, w2c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """3D world positions (M, 3) of keypoints (M, 2) from a z-depth map, and a validity mask (M,).

    The depth is read at the pixel holding each keypoint (nearest, no interpolation across
    object borders); the ray goes through the keypoint's continuous coordinate (+0.5
    convention). Keypoints outside the image or on a non-positive depth are invalid (NaN rows).
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    H, W = depth.shape
    col = np.floor(kp[:, 0]).astype(np.int64)
    row = np.floor(kp[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    z = np.full(len(kp), np.nan)
    z[ok] = np.asarray(depth, dtype=np.float64)[row[ok], col[ok]]
    ok &= np.isfinite(z) & (z > 0)
    xc = np.stack([(kp[:, 0] - K[0, 2]) / K[0, 0] * z, (kp[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    c2w = invert_rigid(w2c)
    world = xc @ c2w[:3, :3].T + c2w[:3, 3]
    world[~ok] = np.nan
    return world, ok


def cloud_distance(a: np.ndarray, b: np.ndarray, mode: str = "min_nn") -> float:
    """Distance between two clouds (Na, 3), (Nb, 3).

    mode "min_nn" (the authors' code): the smallest nearest-neighbour distance between any point
    of b and cloud a (0 when they touch). "hausdorff" (the paper's text): the symmetric Hausdorff
    distance max(max_b d(b, a), max_a d(a, b)). Empty clouds give +inf.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert a.ndim == 2 and a.shape[1] == 3 and b.ndim == 2 and b.shape[1] == 3, (a.shape, b.shape)
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    d_ba, _ = cKDTree(a).query(b)
    if mode == "min_nn":
        return float(d_ba.min())
    if mode == "hausdorff":
        d_ab, _ = cKDTree(b).query(a)
        return float(max(d_ba.max(), d_ab.max()))
    raise ValueError(f"cloud distance mode: expected 'min_nn' or 'hausdorff', got {mode!r}")


def cloud_diameter(points: np.ndarray) -> float:
    """Largest distance between two points of a cloud (N, 3) (0 for fewer than 2 points).

    The farthest pair lies on the convex hull, so only hull vertices are compared; flat or
    collinear clouds (no 3D hull) fall back to all pairs of at most 4000 evenly strided points.
    """
    p = np.asarray(points, dtype=np.float64)
    assert p.ndim == 2 and p.shape[1] == 3, p.shape
    if len(p) < 2:
        return 0.0
    try:
        p = p[ConvexHull(p).vertices]
    except Exception:  # qhull refuses degenerate inputs (planar, collinear, < 4 points)
        p = p[:: max(1, len(p) // 4000)]
    return float(cdist(p, p).max())


# ----------------------------------------------------------------------------- embeddings


def medoid(vectors: np.ndarray) -> np.ndarray:
    """The member of vectors (N, D) with the least summed Euclidean distance to the others: (D,)."""
    v = np.asarray(vectors, dtype=np.float64)
    assert v.ndim == 2 and len(v) > 0, v.shape
    return v[int(np.argmin(cdist(v, v).sum(1)))].copy()


def l1_median(vectors: np.ndarray, iters: int = 200, tol: float = 1e-9) -> np.ndarray:
    """Geometric (L1-) median of vectors (N, D): argmin_m sum_i ||v_i - m||, by Weiszfeld: (D,).

    Uses the Vardi-Zhang modification so an iterate that lands on a data point keeps moving
    when that point is not the median.
    """
    v = np.asarray(vectors, dtype=np.float64)
    assert v.ndim == 2 and len(v) > 0, v.shape
    m = v.mean(0)
    for _ in range(iters):
        d = np.linalg.norm(v - m, axis=1)
        at = d < 1e-12
        w = 1.0 / np.maximum(d[~at], 1e-12)
        if len(w) == 0:
            return m
        t = (w[:, None] * v[~at]).sum(0) / w.sum()
        if at.any():
            r = np.linalg.norm((w[:, None] * (v[~at] - m)).sum(0))
            eta = float(at.sum())
            t = max(0.0, 1 - eta / r) * t + min(1.0, eta / r) * m if r > 0 else m
        if np.linalg.norm(t - m) <= tol * max(1.0, np.linalg.norm(m)):
            return t
        m = t
    return m


def sample_feature_map(feature_map: np.ndarray, uv: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Bilinear samples (M, C) of a dense map (C, h, w) covering an image of (H, W) at pixels uv (M, 2).

    The map's cells tile the image uniformly (align_corners=False); uv use the +0.5 convention,
    so this equals upsampling the map bilinearly to H x W and reading pixel centres.
    """
    fm = np.asarray(feature_map, dtype=np.float32)
    assert fm.ndim == 3, fm.shape
    C, h, w = fm.shape
    H, W = image_size
    x = np.clip(np.asarray(uv, np.float64)[:, 0] * w / W - 0.5, 0, w - 1)
    y = np.clip(np.asarray(uv, np.float64)[:, 1] * h / H - 0.5, 0, h - 1)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    g = lambda yy, xx: fm[:, yy, xx].T  # noqa: E731  (M, C)
    return ((1 - fy) * ((1 - fx) * g(y0, x0) + fx * g(y0, x1)) + fy * ((1 - fx) * g(y1, x0) + fx * g(y1, x1))).astype(
        np.float32
    )


def mask_embedding(
    feature_map: np.ndarray,
    mask: np.ndarray,
    method: str = "medoid",
    n_samples: int = 50,
    seed: int = 0,
) -> np.ndarray:
    """One representative embedding (C,) float32 for a mask (H, W) from a dense map (C, h, w).

    The map must cover exactly the image (crop any padding first). method "medoid" (code): the
    medoid of ``n_samples`` pixels drawn inside the mask with ``seed``; "l1_median" (paper): the
    L1-median of the same samples (all mask pixels when n_samples <= 0).
    """
    mask = np.asarray(mask)
    assert mask.ndim == 2, mask.shape
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        raise ValueError("mask_embedding: the mask is empty")
    if 0 < n_samples < len(rows):
        pick = np.random.default_rng(seed).choice(len(rows), size=n_samples, replace=False)
        rows, cols = rows[pick], cols[pick]
    vecs = sample_feature_map(feature_map, np.stack([cols + 0.5, rows + 0.5], -1), mask.shape)
    if method == "medoid":
        return medoid(vecs).astype(np.float32)
    if method == "l1_median":
        return l1_median(vecs).astype(np.float32)
    raise ValueError(f"mask_embedding method: expected 'medoid' or 'l1_median', got {method!r}")


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine similarities (Na, Nb) between rows of a (Na, D) and b (Nb, D)."""
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return a @ b.T


# ----------------------------------------------------------------------------- matching and PnP


def mutual_nn_match(desc0: np.ndarray, desc1: np.ndarray, min_similarity: float = 0.0) -> np.ndarray:
    """Mutual nearest neighbours (M, 2) int64 between descriptors (N0, D) and (N1, D) by cosine.

    A weights-free matcher for tests and a fallback when no learned matcher is available.
    """
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    s = cosine_similarity(desc0, desc1)
    nn01 = s.argmax(1)
    nn10 = s.argmax(0)
    i = np.arange(len(desc0))
    ok = (nn10[nn01] == i) & (s[i, nn01] > min_similarity)
    return np.stack([i[ok], nn01[ok]], -1).astype(np.int64)


@dataclass
class PnPResult:
    """Outcome of a robust PnP."""

    cam_from_world: np.ndarray | None
    """(4, 4) float64 rigid transform mapping the 3D points into the camera frame; None on failure."""
    inliers: np.ndarray
    """(M,) bool inlier mask over the input correspondences (all False on failure)."""

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def robust_pnp(
    points2d: np.ndarray,
    points3d: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    max_error_px: float = 12.0,
    min_inliers: int = 4,
    backend: str = "pycolmap",
    seed: int = 0,
) -> PnPResult:
    """RANSAC-PnP with refinement: pose of the 3D points (M, 3) seen at pixels (M, 2).

    points2d must be in the same pixel convention as K (the project's +0.5 convention, which
    pycolmap also uses); K (3, 3) pinhole, image_size (H, W). backend "pycolmap" (LO-RANSAC +
    refinement, `estimate_and_refine_absolute_pose`) or "opencv" (`cv2.solvePnPRansac` (EPnP) +
    LM refinement on the inliers). Fewer than ``min_inliers`` inliers counts as failure.
    """
    p2 = np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2)
    p3 = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3)
    if len(p2) != len(p3):
        raise ValueError(f"robust_pnp: {len(p2)} 2D points but {len(p3)} 3D points")
    fail = PnPResult(None, np.zeros(len(p2), dtype=bool))
    if len(p2) < max(4, min_inliers):
        return fail
    H, W = image_size
    if backend == "pycolmap":
        import pycolmap

        cam = pycolmap.Camera(
            model="PINHOLE", width=int(W), height=int(H), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        )
        opts = pycolmap.AbsolutePoseEstimationOptions()
        opts.ransac.max_error = float(max_error_px)
        opts.ransac.random_seed = int(seed)
        ret = pycolmap.estimate_and_refine_absolute_pose(p2, p3, cam, opts)
        if ret is None:
            return fail
        T = np.eye(4)
        T[:3, :] = np.asarray(ret["cam_from_world"].matrix())
        inl = np.asarray(ret["inlier_mask"], dtype=bool).reshape(-1)
    elif backend == "opencv":
        import cv2

        # K and the points share the +0.5 convention; shifting both to OpenCV's integer pixel
        # centres would cancel out, so neither is shifted.
        cv2.setRNGSeed(int(seed))
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            p3, p2, K, None, reprojectionError=float(max_error_px), iterationsCount=10000,
            confidence=0.99999, flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or idx is None:
            return fail
        inl = np.zeros(len(p2), dtype=bool)
        inl[idx.reshape(-1)] = True
        rvec, tvec = cv2.solvePnPRefineLM(p3[inl], p2[inl], K, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.reshape(3)
    else:
        raise ValueError(f"pnp backend: expected 'pycolmap' or 'opencv', got {backend!r}")
    if inl.sum() < min_inliers:
        return fail
    return PnPResult(T, inl)
