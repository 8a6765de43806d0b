"""Pre-change reconstruction: SIFT + matching + incremental mapping, or known-pose triangulation.

Both entry points take an image stack and its CameraSet, run pycolmap in a scratch workspace
and return a `SfmResult` in the *input* frame; `gscd.sfm.normalize` maps it to the normalised
frame afterwards.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet, camera_center
from gscd.sfm import colmap_db
from gscd.sfm.colmap_db import SiftConfig
from gscd.sfm.model import SparsePoints, cameras_from_reconstruction, point_position_std, points_from_reconstruction


@dataclass
class SfmConfig:
    """Settings of the pre-change reconstruction."""

    sift: SiftConfig = field(default_factory=SiftConfig)
    """Feature extraction / matching settings."""
    matcher: str = "auto"
    """'auto' (exhaustive up to `exhaustive_max` images, else sequential), 'exhaustive', 'sequential'."""
    exhaustive_max: int = 80
    """Largest image count matched exhaustively in 'auto' mode."""
    sequential_overlap: int = 15
    """Neighbours matched per image in sequential mode (images must be in capture order)."""
    min_images: int = 3
    """Fewer input images is an error."""
    min_keypoints: int = 50
    """An image with fewer SIFT keypoints is called textureless."""
    min_registered_ratio: float = 0.9
    """Fail when the largest model registers fewer than this fraction of the images."""
    init_min_num_inliers: int = 50
    """Verified matches the initial image pair needs (COLMAP's 100 is too many for small images)."""
    abs_pose_min_num_inliers: int = 20
    """2D-3D inliers a frame needs to register during mapping."""
    seed: int = 0
    """Random seed for pycolmap's RANSAC and mapper."""
    max_point_std: float = 0.015
    """Drop output points whose position std along their worst direction, per pixel of keypoint
    noise, exceeds this fraction of the camera-centre extent (0: keep all). Far, weakly
    triangulated points (room walls 3-5 m away at 320x240: ~1 cm error) go; on the synthetic
    scenes this keeps ~50 % of the points and halves their median error to the GT surface.
    Only the `points` output is filtered; the model used by localization keeps every point."""


@dataclass
class SfmResult:
    """A reconstruction in the input frame."""

    cameras: CameraSet
    """Input frames in order, with estimated (or kept) K and w2c; has_pose False if unregistered."""
    points: SparsePoints
    """Sparse points."""
    stats: dict
    """Counts, reprojection error (px) and timings (s)."""
    reconstruction: object
    """The pycolmap Reconstruction (workspace image names), for localization."""
    database: Path
    """The workspace's COLMAP database (keypoints, descriptors, matches)."""
    image_names: list[str]
    """Workspace names of the input frames, in order."""


def output_points(rec, cams: CameraSet, cfg: SfmConfig) -> tuple[SparsePoints, int]:
    """The reconstruction's points less those `cfg.max_point_std` rejects; (points, number dropped)."""
    pts = points_from_reconstruction(rec)
    if cfg.max_point_std <= 0 or len(pts) == 0:
        return pts, 0
    centres = camera_center(cams.w2c[cams.has_pose])
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) if len(centres) > 1 else 0.0
    if extent <= 0:
        return pts, 0
    keep = point_position_std(rec) <= cfg.max_point_std * extent
    return SparsePoints(pts.xyz[keep], pts.rgb[keep], pts.track_length[keep], pts.error[keep]), int((~keep).sum())


def choose_matcher(cfg: SfmConfig, n_images: int) -> str:
    """The pair-selection method for ``n_images`` under ``cfg.matcher``."""
    if cfg.matcher == "auto":
        return "exhaustive" if n_images <= cfg.exhaustive_max else "sequential"
    if cfg.matcher not in ("exhaustive", "sequential"):
        raise ValueError(f"matcher: expected 'auto', 'exhaustive' or 'sequential', got {cfg.matcher!r}")
    return cfg.matcher


def check_images(images, cams: CameraSet, cfg: SfmConfig) -> None:
    """Reject inputs no SfM can use, before spending time on them (ValueError naming the problem)."""
    n = len(images)
    if n != len(cams):
        raise ValueError(f"images: {n} frames but {len(cams)} cameras; expected one camera row per frame")
    if n < cfg.min_images:
        raise ValueError(f"images: {n} frame(s); SfM needs at least {cfg.min_images}")
    first = np.asarray(images[0])
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ValueError(f"images: expected uint8 (N, H, W, 3), got {first.dtype} {first.shape}")
    if np.any(cams.width != first.shape[1]) or np.any(cams.height != first.shape[0]):
        raise ValueError(f"cameras: width/height disagree with the images ({first.shape[1]}x{first.shape[0]})")
    # Near-identical frames give no baseline; mapping would fail obscurely, so say it here.
    small = np.stack([np.asarray(images[i])[::4, ::4].astype(np.float32) for i in range(n)])
    spread = np.abs(small - small.mean(0)).mean()
    if spread < 0.5:
        raise ValueError(f"images: all {n} frames are (nearly) identical (mean deviation {spread:.2f} grey levels);"
                         " SfM needs views from different positions")


def _check_keypoints(database: Path, names: list[str], cams: CameraSet, cfg: SfmConfig) -> np.ndarray:
    counts = colmap_db.keypoint_counts(database, names)
    poor = np.flatnonzero(counts < cfg.min_keypoints)
    if len(cams) - len(poor) < cfg.min_images:
        listed = ", ".join(f"{cams.names[i]} ({counts[i]})" for i in poor[:5])
        raise ValueError(
            f"images: {len(poor)} of {len(cams)} frames have fewer than {cfg.min_keypoints} SIFT keypoints"
            f" (textureless?), e.g. {listed}; need at least {cfg.min_images} textured frames"
        )
    return counts


def _mapper_options(cfg: SfmConfig, fix_intrinsics: bool):
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = cfg.sift.num_threads
    o.random_seed = cfg.seed
    o.multiple_models = True
    o.min_model_size = cfg.min_images
    o.ba_refine_focal_length = not fix_intrinsics
    o.ba_refine_principal_point = False
    o.ba_refine_extra_params = False
    o.mapper.abs_pose_refine_focal_length = not fix_intrinsics
    o.mapper.abs_pose_refine_extra_params = False
    o.mapper.random_seed = cfg.seed
    o.mapper.init_min_num_inliers = cfg.init_min_num_inliers
    o.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
    o.triangulation.random_seed = cfg.seed
    return o


def _workspace(tmp: Path) -> tuple[Path, Path]:
    tmp.mkdir(parents=True, exist_ok=True)
    image_dir, database = tmp / "images", tmp / "database.db"
    if database.exists():
        raise ValueError(f"workspace {tmp} already holds a database; use a fresh folder")
    return image_dir, database


def _features(images, cams, image_dir, database, known_K, cfg, timings):
    t = time.perf_counter()
    names = colmap_db.write_images(image_dir, images, "pre")
    up_dir = colmap_db.write_upsampled(images, cams, image_dir, "pre", cfg.sift)
    colmap_db.extract(database, image_dir, names, cams, known_K, cfg.sift, upsampled_dir=up_dir)
    counts = _check_keypoints(database, names, cams, cfg)
    timings["extract_s"] = time.perf_counter() - t
    method = choose_matcher(cfg, len(cams))
    t = time.perf_counter()
    colmap_db.match(database, method, cfg.sift, cfg.sequential_overlap)
    timings["match_s"] = time.perf_counter() - t
    return names, counts, method


def _stats(rec, n, counts, method, timings, mode):
    return {
        "mode": mode, "matcher": method, "num_images": n, "num_registered": int(rec.num_reg_images()),
        "num_points": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_keypoints": float(np.mean(counts)), "timings_s": timings,
    }


def run_sfm(images, cams: CameraSet, tmp: Path, cfg: SfmConfig, known_intrinsics: bool | None = None) -> SfmResult:
    """Estimate poses (and intrinsics if unknown) of images (N, H, W, 3) uint8 with pycolmap.

    ``known_intrinsics`` None: decided by `colmap_db.intrinsics_known(cams)`; when known they are
    held fixed. Raises ValueError for degenerate input or when under
    ``cfg.min_registered_ratio`` of the frames register.
    """
    import pycolmap

    check_images(images, cams, cfg)
    known_K = colmap_db.intrinsics_known(cams) if known_intrinsics is None else known_intrinsics
    image_dir, database = _workspace(Path(tmp))
    pycolmap.set_random_seed(cfg.seed)
    timings: dict[str, float] = {}
    names, counts, method = _features(images, cams, image_dir, database, known_K, cfg, timings)
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, image_dir, Path(tmp) / "sparse", _mapper_options(cfg, known_K))
    timings["map_s"] = time.perf_counter() - t
    if not models:
        raise ValueError(
            f"images: pycolmap found no initial pair among {len(cams)} frames ({method} matching,"
            f" mean {np.mean(counts):.0f} keypoints/frame); too little texture or overlap"
        )
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    n_reg = rec.num_reg_images()
    if n_reg < cfg.min_registered_ratio * len(cams):
        raise ValueError(
            f"images: only {n_reg} of {len(cams)} frames registered in the largest model ({len(models)} model(s));"
            f" expected >= {cfg.min_registered_ratio:.0%}. Too little overlap or texture between views?"
        )
    out = cameras_from_reconstruction(rec, names, cams.names, cams.split)
    pts, dropped = output_points(rec, out, cfg)
    stats = _stats(rec, len(cams), counts, method, timings, "estimate") | {"num_points_dropped_uncertain": dropped}
    return SfmResult(out, pts, stats, rec, database, names)


def _known_pose_reconstruction(database: Path, names: list[str], cams: CameraSet):
    """A pycolmap Reconstruction holding the database's cameras and images at the given poses."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    index = {n: i for i, n in enumerate(names)}
    with pycolmap.Database.open(database) as db:
        for cam in db.read_all_cameras():
            rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        images = {im.image_id: im for im in db.read_all_images()}
        frames = db.read_all_frames()
        for frame in frames:
            (data_id,) = frame.image_ids  # trivial rigs: one image per frame
            image_id = data_id.id
            w2c = cams.w2c[index[images[image_id].name]]
            frame.rig_from_world = pycolmap.Rigid3d(w2c[:3, :4])
            rec.add_frame(frame)
        for image_id, im in images.items():
            kp = db.read_keypoints(image_id)[:, :2].astype(np.float64)
            new = pycolmap.Image(name=im.name, keypoints=kp, camera_id=im.camera_id, image_id=image_id)
            new.frame_id = im.frame_id
            rec.add_image(new)
        for frame in frames:
            rec.register_frame(frame.frame_id)
    return rec


def triangulate_known(images, cams: CameraSet, tmp: Path, cfg: SfmConfig) -> SfmResult:
    """Keep the given poses and intrinsics (all frames must have ``has_pose``); triangulate points.

    The returned cameras are the input cameras unchanged; pycolmap's point triangulator holds
    poses and intrinsics constant during its bundle adjustment.
    """
    import pycolmap

    if not np.all(cams.has_pose):
        bad = [cams.names[i] for i in np.flatnonzero(~cams.has_pose)[:5]]
        raise ValueError(f"cameras: known-pose mode needs a pose for every frame; missing e.g. {bad}")
    if not colmap_db.intrinsics_known(cams):
        raise ValueError("cameras: known-pose mode needs known intrinsics (fx, fy > 0) for every frame")
    check_images(images, cams, cfg)
    image_dir, database = _workspace(Path(tmp))
    pycolmap.set_random_seed(cfg.seed)
    timings: dict[str, float] = {}
    names, counts, method = _features(images, cams, image_dir, database, True, cfg, timings)
    t = time.perf_counter()
    rec = _known_pose_reconstruction(database, names, cams)
    out_dir = Path(tmp) / "triangulated"
    out_dir.mkdir()
    rec = pycolmap.triangulate_points(rec, database, image_dir, out_dir, clear_points=True,
                                      options=_mapper_options(cfg, True), refine_intrinsics=False)
    rec.extract_colors_for_all_images(str(image_dir))
    timings["triangulate_s"] = time.perf_counter() - t
    if rec.num_points3D() < 10:
        raise ValueError(f"images: only {rec.num_points3D()} points triangulated from {len(cams)} posed frames;"
                         " too little texture or overlap, or wrong poses")
    out = cams.subset(np.arange(len(cams)))
    pts, dropped = output_points(rec, out, cfg)
    stats = _stats(rec, len(cams), counts, method, timings, "known") | {"num_points_dropped_uncertain": dropped}
    return SfmResult(out, pts, stats, rec, database, names)
