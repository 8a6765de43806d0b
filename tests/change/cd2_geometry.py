"""Analytic test geometry for the change-detection II tests: cameras, box masks, ray-cast depth."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from gscd.cameras import look_at_w2c, make_K  # look_at_w2c is re-exported for the tests


def orbit_cameras(n: int, radius: float, heights, target=(0.0, 0.0, 0.0), W=96, H=72, f=80.0):
    """n cameras per height on circles around target. Returns (Ks (V,3,3), w2cs (V,4,4))."""
    target = np.asarray(target, np.float64)
    w2cs = []
    for k, h in enumerate(heights):
        for i in range(n):
            a = 2 * np.pi * (i + 0.5 * k) / n
            eye = target + [radius * np.cos(a), radius * np.sin(a), h]
            w2cs.append(look_at_w2c(eye, target))
    V = len(w2cs)
    Ks = np.repeat(make_K(f, f, W / 2, H / 2)[None], V, 0)
    return Ks, np.stack(w2cs)


def box_corners(bmin, bmax) -> np.ndarray:
    bmin, bmax = np.asarray(bmin, float), np.asarray(bmax, float)
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(idx == 0, bmin, bmax)


def box_mask(bmin, bmax, K, w2c, W, H) -> np.ndarray:
    """Exact silhouette of a box at pixel centres: the convex hull of its projected corners."""
    c = box_corners(bmin, bmax)
    Xc = c @ w2c[:3, :3].T + w2c[:3, 3]
    assert np.all(Xc[:, 2] > 0), "box must be in front of the camera"
    uv = Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    eq = ConvexHull(uv).equations
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    p = np.stack([u.ravel(), v.ravel()], 1)
    return np.all(p @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1).reshape(H, W)


def ray_box_t(origin, dirs, bmin, bmax) -> np.ndarray:
    """Slab test: (3,), (N,3) -> (N,) entry distance along dirs (inf on a miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (np.asarray(bmin) - origin) * inv
        t1 = (np.asarray(bmax) - origin) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = (tmax >= np.maximum(tmin, 0)) & (tmax > 0)
    return np.where(hit, np.maximum(tmin, 0), np.inf)


def raycast_boxes_depth(boxes, K, w2c, W, H, background: float = 50.0) -> np.ndarray:
    """Z-depth (H, W) of a scene made of axis-aligned boxes [(bmin, bmax), ...] seen by one camera."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, t = w2c[:3, :3], w2c[:3, 3]
    origin = -R.T @ t
    dw = dc @ R  # rows: R^T d_cam; z-depth = t along dc because dc has z = 1
    t_best = np.full(len(dw), np.inf)
    for bmin, bmax in boxes:
        t_best = np.minimum(t_best, ray_box_t(origin, dw, bmin, bmax))
    return np.where(np.isfinite(t_best), t_best, background).reshape(H, W)


def rot(axis, deg) -> np.ndarray:
    """3x3 rotation of ``deg`` degrees about ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def rigid(R, t) -> np.ndarray:
    """4x4 rigid transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T
