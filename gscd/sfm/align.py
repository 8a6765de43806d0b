"""Similarity alignment of estimated cameras to reference cameras, and pose-error metrics.

Used by tests and benchmarks to compare SfM output (arbitrary gauge) with ground truth.
"""

from __future__ import annotations

import numpy as np

from gscd.cameras import CameraSet, camera_center
from gscd.sfm.normalize import transform_cameras


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991). src, dst: (N, 3), N >= 3.

    Returns (R (3, 3), t (3,), s).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    assert src.shape == dst.shape and src.ndim == 2 and src.shape[1] == 3, (src.shape, dst.shape)
    if len(src) < 3:
        raise ValueError(f"umeyama: need >= 3 point pairs, got {len(src)}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    if var <= 0:
        raise ValueError("umeyama: source points are all identical")
    s = float(np.trace(np.diag(S) @ D) / var)
    return R, md - s * R @ ms, s


def align_cameras(est: CameraSet, ref: CameraSet, fit: np.ndarray | None = None) -> tuple[CameraSet, tuple]:
    """Map ``est`` into ``ref``'s world frame by the similarity fitted to the camera centres.

    fit: optional bool mask (N,) of rows used for the fit (default: rows posed in both).
    Returns (aligned cameras, (R, t, s)).
    """
    both = est.has_pose & ref.has_pose if fit is None else np.asarray(fit, bool)
    R, t, s = umeyama(camera_center(est.w2c[both]), camera_center(ref.w2c[both]))
    return transform_cameras(est, R, t, s), (R, t, s)


def pose_errors(est: CameraSet, ref: CameraSet) -> tuple[np.ndarray, np.ndarray]:
    """Per-row rotation error (deg) and camera-centre distance (ref units); NaN where unposed.

    Both sets must be in the same world frame (see `align_cameras`).
    """
    assert len(est) == len(ref), (len(est), len(ref))
    Rrel = np.einsum("nij,nkj->nik", est.w2c[:, :3, :3], ref.w2c[:, :3, :3])
    cos = np.clip((np.trace(Rrel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    rot = np.degrees(np.arccos(cos))
    ctr = np.linalg.norm(camera_center(est.w2c) - camera_center(ref.w2c), axis=1)
    bad = ~(est.has_pose & ref.has_pose)
    rot[bad] = np.nan
    ctr[bad] = np.nan
    return rot, ctr


def scene_extent(ref: CameraSet, points: np.ndarray | None = None) -> float:
    """Scene size used to express centre errors relatively: the diagonal of the bounding box of
    the reference camera centres (and ``points`` (M, 3) if given)."""
    P = camera_center(ref.w2c[ref.has_pose])
    if points is not None and len(points):
        P = np.concatenate([P, np.asarray(points, np.float64).reshape(-1, 3)])
    return float(np.linalg.norm(P.max(0) - P.min(0)))
