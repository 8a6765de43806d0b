"""Register post-change images against the pre-change model (2D-2D -> 2D-3D -> RANSAC-PnP).

For each post image: retrieve the pre images sharing the most SIFT nearest-neighbour votes,
match and geometrically verify against those (pycolmap), lift the inlier matches to 2D-3D
through the pre images' triangulated keypoints, then `pycolmap.estimate_and_refine_absolute_pose`
(LO-RANSAC + refinement). Intrinsics stay fixed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet
from gscd.sfm import colmap_db
from gscd.sfm.colmap_db import SiftConfig
from gscd.sfm.model import rigid_to_matrix


@dataclass
class LocalizeConfig:
    """Settings of post-change localization."""

    sift: SiftConfig = field(default_factory=SiftConfig)
    """Feature extraction / matching settings (use the same as the pre model's)."""
    num_retrieved: int = 10
    """Pre images matched per post image (the paper's code retrieves the top 10)."""
    ransac_max_error: float = 12.0
    """RANSAC-PnP inlier threshold in pixels (the paper's code: 12 px)."""
    min_inliers: int = 20
    """Fewer PnP inliers means the image is not registered (an error)."""
    retrieval_features: int = 1024
    """Post-image descriptors used for retrieval votes (subsampled for speed)."""
    seed: int = 0
    """Seed for RANSAC and the retrieval subsample."""


@dataclass
class PostPose:
    """Localization result of one post image."""

    name: str
    """Frame name."""
    w2c: np.ndarray | None
    """(4, 4) world-to-camera in the model's frame, or None when not registered."""
    inliers: int
    """PnP inliers (0 when no pose could be estimated)."""
    correspondences: int
    """2D-3D correspondences offered to RANSAC."""
    reprojection_error: float
    """Mean reprojection error of the inliers in pixels (NaN when unregistered)."""


def _descriptors(db, image_id: int) -> np.ndarray:
    return np.asarray(db.read_descriptors(image_id).data, np.float32)


def retrieve(db, post_id: int, pre_ids: list[int], k: int, n_feat: int, rng) -> list[int]:
    """The ``k`` pre image ids with most ratio-test nearest-neighbour matches to the post image."""
    q = _descriptors(db, post_id)
    if len(q) > n_feat:
        q = q[np.sort(rng.choice(len(q), n_feat, replace=False))]
    votes = []
    for pid in pre_ids:
        d = _descriptors(db, pid)
        if len(d) < 2 or len(q) == 0:
            votes.append(0)
            continue
        # uint8 SIFT in the database: squared L2 via the dot-product expansion
        dist = (q ** 2).sum(1)[:, None] + (d ** 2).sum(1)[None] - 2 * q @ d.T
        two = np.partition(dist, 1, axis=1)[:, :2]
        votes.append(int(np.sum(two[:, 0] < 0.64 * two[:, 1])))  # ratio 0.8 on distances
    order = np.argsort(-np.asarray(votes), kind="stable")
    return [pre_ids[i] for i in order[:k]]


def _correspondences(db, rec, post_id: int, pre_ids: list[int], post_kp: np.ndarray):
    pts2d, pts3d, seen = [], [], set()
    for pid in pre_ids:
        if not db.exists_two_view_geometry(post_id, pid):
            continue
        m = np.asarray(db.read_two_view_geometry(post_id, pid).inlier_matches)
        if len(m) == 0:
            continue
        pre_img = rec.images[pid]
        for i_post, i_pre in m:
            p2 = pre_img.points2D[int(i_pre)]
            if not p2.has_point3D():
                continue
            key = (int(i_post), int(p2.point3D_id))
            if key in seen:
                continue
            seen.add(key)
            pts2d.append(post_kp[int(i_post)])
            pts3d.append(rec.points3D[p2.point3D_id].xyz)
    return np.asarray(pts2d, np.float64).reshape(-1, 2), np.asarray(pts3d, np.float64).reshape(-1, 3)


def localize_images(
    rec, database: Path, post_images, post_cams: CameraSet, tmp: Path, cfg: LocalizeConfig,
    known_intrinsics: bool | None = None,
) -> list[PostPose]:
    """Localize post images (M, H, W, 3) uint8 against ``rec`` (a pycolmap Reconstruction whose
    images are in ``database``, which gets the post images' features added: pass a copy).

    Post intrinsics: the post cameras' own K when known, else the model's (single) camera.
    Returns one `PostPose` per post frame, in order; never raises for an unregistered frame
    (the caller decides), but raises ValueError for unusable inputs.
    """
    import pycolmap

    if len(post_images) != len(post_cams):
        raise ValueError(f"post images: {len(post_images)} frames but {len(post_cams)} cameras")
    if len(post_cams) == 0:
        return []
    known_K = colmap_db.intrinsics_known(post_cams) if known_intrinsics is None else known_intrinsics
    existing = -1
    if not known_K:
        if rec.num_cameras() != 1:
            raise ValueError("post cameras: intrinsics unknown and the pre model has several cameras to choose from")
        existing = int(next(iter(rec.cameras.keys())))
    tmp = Path(tmp)
    image_dir = tmp / "images"
    names = colmap_db.write_images(image_dir, post_images, "post")
    up_dir = colmap_db.write_upsampled(post_images, post_cams, image_dir, "post", cfg.sift)
    colmap_db.extract(database, image_dir, names, post_cams, known_K, cfg.sift, existing_camera_id=existing,
                      upsampled_dir=up_dir)
    rng = np.random.default_rng(cfg.seed)
    with pycolmap.Database.open(database) as db:
        by_name = {im.name: im for im in db.read_all_images()}
        pre_ids = sorted(i for i in rec.reg_image_ids())
        retrieved = {n: retrieve(db, by_name[n].image_id, pre_ids, cfg.num_retrieved, cfg.retrieval_features, rng)
                     for n in names}
    pairs = [(n, rec.images[p].name) for n in names for p in retrieved[n]]
    colmap_db.match_pairs(database, pairs, tmp / "pairs.txt", cfg.sift)

    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = cfg.ransac_max_error
    est.ransac.random_seed = cfg.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    out = []
    with pycolmap.Database.open(database) as db:
        for i, n in enumerate(names):
            im = by_name[n]
            camera = db.read_camera(im.camera_id)
            kp = np.asarray(db.read_keypoints(im.image_id))[:, :2].astype(np.float64)
            p2, p3 = _correspondences(db, rec, im.image_id, retrieved[n], kp)
            res = pycolmap.estimate_and_refine_absolute_pose(p2, p3, camera, est, ref) if len(p2) >= 4 else None
            if res is None:
                out.append(PostPose(post_cams.names[i], None, 0, len(p2), float("nan")))
                continue
            w2c = rigid_to_matrix(res["cam_from_world"])
            mask = np.asarray(res["inlier_mask"], bool)
            Xc = p3[mask] @ w2c[:3, :3].T + w2c[:3, 3]
            uv = np.asarray(camera.img_from_cam(Xc)) if len(Xc) else np.zeros((0, 2))
            err = float(np.linalg.norm(uv - p2[mask], axis=1).mean()) if len(uv) else float("nan")
            n_in = int(res["num_inliers"])
            out.append(PostPose(post_cams.names[i], w2c if n_in >= cfg.min_inliers else None, n_in, len(p2), err))
    return out
