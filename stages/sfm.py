"""Stage ``sfm``: pre-change camera poses and sparse points with pycolmap (method step 1), in a
normalised frame (X_norm = s (X_in - c)), recorded as the ``normalization`` artifact.

Extra output beyond docs/architecture.md: ``model`` (dir) holds the COLMAP database (keypoints,
descriptors) and the binary sparse model in the normalised frame, which ``localize`` needs to
lift post-image matches to 3D.
"""

from __future__ import annotations

from dataclasses import dataclass

from gscd.engine import Ctx, InputError, stage


@dataclass
class SfmParams:
    poses: str = "auto"
    """'auto' (keep the scene's poses when every pre frame has one, else estimate), 'estimate'
    (SfM from scratch) or 'known' (keep the poses; only triangulate points)."""
    matcher: str = "auto"
    """Pair selection: 'auto' (exhaustive up to `exhaustive_max` images, else sequential),
    'exhaustive' or 'sequential'."""
    exhaustive_max: int = 80
    """Largest image count matched exhaustively in 'auto' mode."""
    sequential_overlap: int = 15
    """Neighbours matched per image in sequential mode (frames must be in capture order)."""
    max_num_features: int = 4096
    """Most SIFT features per image."""
    peak_threshold: float = 0.0067
    """SIFT peak threshold (COLMAP's default)."""
    upsample: float = 0.0
    """SIFT runs on frames upsampled by this integer factor (finer keypoints; 0: auto, so that the
    longer side reaches 640 px: 2x at 320x240, 4x at 160x120)."""
    max_point_std: float = 0.0
    """Drop output points whose std per pixel of keypoint noise exceeds this fraction of the
    camera extent (far, weakly triangulated points); 0 keeps all. Default 0: the points
    initialise the 3DGS model (train), and the far ones are the walls and floor, which are
    otherwise missing from the initialisation and end up smeared (demo: 0.015 dropped 40 % of
    the points and cost 1.2 dB held-out). Set e.g. 0.015 where only accurate points matter."""
    min_registered_ratio: float = 0.9
    """Fail when fewer than this fraction of the pre frames register."""
    num_threads: int = 1
    """CPU threads for pycolmap (-1: all cores). 1 keeps the result bit-identical run to run:
    with 2 threads the 24-view tiny scene triangulated 690 or 689 points, and every model and
    mask downstream then differs; with 1 the points and the trained 3DGS were identical."""
    seed: int = 0
    """Seed of pycolmap's RANSAC and mapper."""


def _config(p: SfmParams):
    from gscd.sfm.colmap_db import SiftConfig
    from gscd.sfm.reconstruct import SfmConfig

    return SfmConfig(
        sift=SiftConfig(max_num_features=p.max_num_features, peak_threshold=p.peak_threshold,
                        num_threads=p.num_threads, upsample=p.upsample),
        max_point_std=p.max_point_std,
        matcher=p.matcher, exhaustive_max=p.exhaustive_max, sequential_overlap=p.sequential_overlap,
        min_registered_ratio=p.min_registered_ratio, seed=p.seed,
    )


def quiet_pycolmap() -> None:
    """Keep pycolmap's per-image INFO lines off stderr (warnings still show)."""
    import pycolmap

    pycolmap.logging.minloglevel = 1


@stage(
    name="sfm",
    version="2",
    params=SfmParams,
    inputs={"images": "ingest.pre_images", "cameras": "ingest.pre_cameras"},
    outputs={"cameras": "table", "points": "table", "normalization": "json", "stats": "json", "model": "dir"},
)
def sfm(ctx: Ctx, params: SfmParams, images, cameras) -> dict:
    from gscd.cameras import CameraSet
    from gscd.sfm.pipeline import sfm_pre

    quiet_pycolmap()
    if params.matcher not in ("auto", "exhaustive", "sequential"):
        raise InputError(f"sfm.matcher: {params.matcher!r}; expected 'auto', 'exhaustive' or 'sequential'")
    if params.poses not in ("auto", "estimate", "known"):
        raise InputError(f"sfm.poses: {params.poses!r}; expected 'auto', 'estimate' or 'known'")
    if not 0 < params.min_registered_ratio <= 1:
        raise InputError(f"sfm.min_registered_ratio: {params.min_registered_ratio}; expected in (0, 1]")
    try:
        cams = CameraSet.from_table(cameras)
        model = sfm_pre(images, cams, ctx.tmp, ctx.out_dir("model"), _config(params), params.poses)
    except ValueError as e:
        raise InputError(f"sfm (ingest.pre_images / ingest.pre_cameras): {e}") from e
    ctx.log(f"sfm: {model.stats['num_registered']}/{len(cams)} registered ({model.stats['mode']}),"
            f" {len(model.points)} points, {model.stats['mean_reprojection_error_px']:.2f} px")
    stats = dict(model.stats)
    stats["normalization_scale"] = model.normalization.scale
    return {
        "cameras": model.cameras.to_table(),
        "points": model.points.to_table(),
        "normalization": model.normalization.to_json(),
        "stats": stats,
    }
