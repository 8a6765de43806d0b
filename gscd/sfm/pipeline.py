"""End-to-end `sfm` and `localize` steps in the normalised frame (what the stages call).

``sfm_pre``: estimate (or keep) pre poses, triangulate, normalise, and save a reusable model
folder (COLMAP database with keypoints/descriptors + binary sparse model, normalised frame) so
`localize_post` can lift post-image matches to 3D without re-matching the pre images.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet
from gscd.sfm import colmap_db
from gscd.sfm.localize import LocalizeConfig, localize_images
from gscd.sfm.model import SparsePoints
from gscd.sfm.normalize import Normalization, centers_of, compute_normalization
from gscd.sfm.reconstruct import SfmConfig, run_sfm, triangulate_known

MODEL_DB = "database.db"
MODEL_SPARSE = "sparse"


def resolve_pose_mode(poses: str, cams: CameraSet) -> str:
    """'auto' -> 'known' when every frame has a pose, else 'estimate'. Validates the value."""
    if poses not in ("auto", "estimate", "known"):
        raise ValueError(f"poses: expected 'auto', 'estimate' or 'known', got {poses!r}")
    if poses == "auto":
        return "known" if len(cams) and bool(np.all(cams.has_pose)) else "estimate"
    return poses


@dataclass
class PreModel:
    """Output of `sfm_pre`, all in the normalised frame."""

    cameras: CameraSet
    """(N) pre cameras, split 'pre'."""
    points: SparsePoints
    """Sparse points."""
    normalization: Normalization
    """norm_from_input similarity."""
    stats: dict
    """Registration counts, reprojection error, timings."""


def sfm_pre(images, cams: CameraSet, work: Path, model_dir: Path, cfg: SfmConfig, poses: str = "auto") -> PreModel:
    """Reconstruct the pre images (N, H, W, 3) uint8 and write the model folder ``model_dir``."""
    import pycolmap

    mode = resolve_pose_mode(poses, cams)
    work = Path(work)
    res = (triangulate_known if mode == "known" else run_sfm)(images, cams, work / "sfm", cfg)
    norm = compute_normalization(res.points.xyz, centers_of(res.cameras))
    cams_n = norm.cameras(res.cameras)
    cams_n.split = ["pre"] * len(cams_n)
    pts = SparsePoints(norm.points(res.points.xyz), res.points.rgb, res.points.track_length, res.points.error)
    rec = res.reconstruction
    rec.transform(pycolmap.Sim3d(norm.scale, pycolmap.Rotation3d(), -norm.scale * norm.center))
    model_dir = Path(model_dir)
    (model_dir / MODEL_SPARSE).mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(model_dir / MODEL_SPARSE))
    shutil.copy(res.database, model_dir / MODEL_DB)
    colmap_db.drop_matches(model_dir / MODEL_DB)
    stats = dict(res.stats)
    stats["num_points"] = len(pts)
    return PreModel(cams_n, pts, norm, stats)


def localize_post(
    model_dir: Path, post_images, post_cams: CameraSet, norm: Normalization, work: Path,
    cfg: LocalizeConfig, poses: str = "auto",
) -> tuple[CameraSet, list[dict]]:
    """Post cameras in the normalised frame and one stats row per image.

    'known' mode (or 'auto' with every post pose given): the input poses, normalised, method
    'known'. Otherwise every image is localized; ValueError lists all images that failed.
    """
    import pycolmap

    mode = resolve_pose_mode(poses, post_cams)
    if mode == "known":
        out = norm.cameras(post_cams)
        rows = [{"name": n, "inliers": 0, "correspondences": 0, "reprojection_error": float("nan"),
                 "method": "known"} for n in post_cams.names]
        return out, rows
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    model_dir = Path(model_dir)
    if not (model_dir / MODEL_DB).is_file() or not (model_dir / MODEL_SPARSE).is_dir():
        raise ValueError(f"sfm model folder {model_dir}: expected {MODEL_DB} and {MODEL_SPARSE}/")
    db = work / MODEL_DB
    shutil.copy(model_dir / MODEL_DB, db)  # the cached artifact stays untouched
    rec = pycolmap.Reconstruction(str(model_dir / MODEL_SPARSE))
    results = localize_images(rec, db, post_images, post_cams, work, cfg)
    failed = [r for r in results if r.w2c is None]
    if failed:
        listed = "; ".join(f"{r.name}: {r.inliers} inliers of {r.correspondences} 2D-3D matches" for r in failed)
        raise ValueError(f"post images: {len(failed)} of {len(results)} could not be registered"
                         f" (need >= {cfg.min_inliers} PnP inliers): {listed}")
    out = post_cams.subset(np.arange(len(post_cams)))
    out.w2c = np.stack([r.w2c for r in results])
    out.has_pose = np.ones(len(out), bool)
    if not colmap_db.intrinsics_known(post_cams):
        from gscd.sfm.model import camera_K

        K = camera_K(next(iter(rec.cameras.values())))
        out.K = np.tile(K, (len(out), 1, 1))
    rows = [{"name": r.name, "inliers": r.inliers, "correspondences": r.correspondences,
             "reprojection_error": r.reprojection_error, "method": "pnp"} for r in results]
    return out, rows
