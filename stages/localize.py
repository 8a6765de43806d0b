"""Stage ``localize``: post-change cameras in the pre model's normalised frame (method step 3).

Each post image is registered by retrieval (top-k pre images), verified SIFT matches lifted to
2D-3D, and pycolmap's LO-RANSAC PnP + refinement; known post poses are just normalised.
"""

from __future__ import annotations

from dataclasses import dataclass

from gscd.engine import Ctx, InputError, stage


@dataclass
class LocalizeParams:
    poses: str = "auto"
    """'auto' (keep the scene's post poses when every post frame has one, else localize),
    'estimate' (always localize) or 'known' (keep the poses)."""
    num_retrieved: int = 10
    """Pre images matched per post image (the paper's code: top 10)."""
    ransac_max_error: float = 12.0
    """RANSAC-PnP inlier threshold in pixels (the paper's code: 12)."""
    min_inliers: int = 20
    """Fewest PnP inliers for an image to count as registered."""
    max_num_features: int = 4096
    """Most SIFT features per post image (keep equal to sfm's)."""
    peak_threshold: float = 0.0067
    """SIFT peak threshold (keep equal to sfm's)."""
    upsample: float = 0.0
    """SIFT upsampling factor, 0 auto (keep equal to sfm's)."""
    num_threads: int = 2
    """CPU threads for pycolmap (-1: all cores)."""
    seed: int = 0
    """Seed of RANSAC and the retrieval subsample."""


@stage(
    name="localize",
    version="2",
    params=LocalizeParams,
    inputs={
        "sfm_cameras": "sfm.cameras", "points": "sfm.points", "normalization": "sfm.normalization",
        "model": "sfm.model", "pre_images": "ingest.pre_images", "post_images": "ingest.post_images",
        "post_cameras": "ingest.post_cameras",
    },
    outputs={"cameras": "table", "stats": "table"},
)
def localize(ctx: Ctx, params: LocalizeParams, sfm_cameras, points, normalization, model, pre_images,
             post_images, post_cameras) -> dict:
    import pyarrow as pa

    from gscd.cameras import CameraSet
    from gscd.sfm.colmap_db import SiftConfig
    from gscd.sfm.localize import LocalizeConfig
    from gscd.sfm.normalize import Normalization
    from gscd.sfm.pipeline import localize_post
    from stages.sfm import quiet_pycolmap

    quiet_pycolmap()
    if params.poses not in ("auto", "estimate", "known"):
        raise InputError(f"localize.poses: {params.poses!r}; expected 'auto', 'estimate' or 'known'")
    if params.min_inliers < 4 or params.ransac_max_error <= 0 or params.num_retrieved < 1:
        raise InputError("localize: min_inliers >= 4, ransac_max_error > 0 and num_retrieved >= 1 expected; got"
                         f" {params.min_inliers}, {params.ransac_max_error}, {params.num_retrieved}")
    cfg = LocalizeConfig(
        sift=SiftConfig(max_num_features=params.max_num_features, peak_threshold=params.peak_threshold,
                        num_threads=params.num_threads, upsample=params.upsample),
        num_retrieved=params.num_retrieved, ransac_max_error=params.ransac_max_error,
        min_inliers=params.min_inliers, seed=params.seed,
    )
    try:
        post = CameraSet.from_table(post_cameras)
        norm = Normalization.from_json(normalization)
        cams, rows = localize_post(model, post_images, post, norm, ctx.tmp / "localize", cfg, params.poses)
    except ValueError as e:
        raise InputError(f"localize (ingest.post_images / sfm.model): {e}") from e
    for r in rows:
        ctx.log(f"localize: {r['name']}: {r['method']}, {r['inliers']} inliers, {r['reprojection_error']:.2f} px")
    cams.split = list(post.split)
    stats = pa.table({k: [r[k] for r in rows] for k in ("name", "inliers", "correspondences", "reprojection_error",
                                                         "method")})
    return {"cameras": cams.to_table(), "stats": stats}
