"""Stage render_post: RGB, expected depth and alpha of the pre-change model at every post-change
detection view (split 'det'), the inputs of 2D change detection and association."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gscd.engine import Ctx, InputError, stage


@dataclass
class RenderPostParams:
    backend: str = "auto"
    """Rasterizer backend for gscd.splat.render.rasterize: auto, cpu, torch or gsplat."""
    background: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """RGB background in [0, 1] composited behind the Gaussians (match the training background)."""
    empty_alpha: float = 1e-4
    """Pixels with alpha below this get the image's maximum depth (as the authors' code does)."""
    depth_max_scale: float | None = 0.1
    """Expected depth from the Gaussians whose largest scale is at most this x the scene scale
    (gsplat's, from the pre-change cameras), wherever they cover the pixel (alpha >
    ``depth_cover_alpha``); elsewhere from all. Why: the short training leaves large, faint
    Gaussians near the cameras (the reference recipe prunes those larger than 0.1 x the scene
    scale after its first opacity reset, which 1,200 steps never reach); over a whole view they
    pull the expected depth 1.5-5.5 % towards the camera (against the synthetic scenes' true
    depth, seed 3 and the demo), so one object's clouds from two views land a can's width
    apart. With them left out the bias is -0.1 to -0.2 % and the median error 1.2-1.4 % (from
    3.8-4.8 %). None = all Gaussians (authors)."""
    depth_cover_alpha: float = 0.5
    """... the alpha of those Gaussians above which their depth is used."""


def render_views(arrays, cams, params: RenderPostParams, progress=lambda it, **k: it, scene_scale: float | None = None,
                 depth_only: bool = False):
    """Render the Gaussian model arrays at cameras.

    Args: arrays: mapping with means (N,3), quats (N,4) wxyz, log_scales (N,3), logit_opacities (N,),
        sh (N,K,3); cams: gscd.cameras.CameraSet; scene_scale: the model's scene scale (needed
        when ``params.depth_max_scale`` is set).
    Returns: rgb (C,H,W,3) uint8 (None with ``depth_only``), depth (C,H,W) float32, alpha (C,H,W)
        float32 (of all Gaussians).
    Raises ValueError naming a missing array or a wrong shape.
    """
    import torch

    from gscd.splat.model import Gaussians, render

    g = Gaussians.from_arrays(arrays)
    surface = None
    if params.depth_max_scale is not None:
        if scene_scale is None or not scene_scale > 0:
            raise ValueError(f"depth_max_scale {params.depth_max_scale} needs a positive scene scale, got {scene_scale}")
        keep = g.scales().max(dim=-1).values <= params.depth_max_scale * scene_scale
        surface = g.subset(keep) if not bool(keep.all()) else None
    bg = torch.tensor([params.background], dtype=torch.float32)
    rgbs, depths, alphas = [], [], []
    for i in progress(range(len(cams)), total=len(cams), desc="render_post"):
        W, H = int(cams.width[i]), int(cams.height[i])
        w2c = torch.as_tensor(cams.w2c[i:i + 1], dtype=torch.float32)
        K = torch.as_tensor(cams.K[i:i + 1], dtype=torch.float32)
        if depth_only:
            out, alpha, _ = render(g, w2c, K, W, H, render_mode="ED", backend=params.backend)
            rgb, depth = None, out[0, ..., 0].numpy().astype(np.float32)
        else:
            out, alpha, _ = render(g, w2c, K, W, H, backgrounds=bg, render_mode="RGB+ED", backend=params.backend)
            rgb = out[0, ..., :3].clamp(0, 1).numpy()
            depth = out[0, ..., 3].numpy().astype(np.float32)
        a = alpha[0, ..., 0].numpy().astype(np.float32)
        if surface is not None and len(surface.means):
            d2, a2, _ = render(surface, w2c, K, W, H, render_mode="ED", backend=params.backend)
            covered = a2[0, ..., 0].numpy() > params.depth_cover_alpha
            depth = np.where(covered, d2[0, ..., 0].numpy(), depth).astype(np.float32)
        empty = a < params.empty_alpha
        if empty.any():
            depth = depth.copy()
            depth[empty] = depth[~empty].max() if (~empty).any() else 0.0
        if rgb is not None:
            rgbs.append(np.round(rgb * 255).astype(np.uint8))
        depths.append(depth)
        alphas.append(a)
    if not depths:
        return np.zeros((0, 0, 0, 3), np.uint8), np.zeros((0, 0, 0), np.float32), np.zeros((0, 0, 0), np.float32)
    return (None if depth_only else np.stack(rgbs)), np.stack(depths), np.stack(alphas)


def check_depth_max_scale(value, stage_name: str) -> None:
    """InputError unless a stage's ``depth_max_scale`` is None or > 0."""
    if value is not None and not value > 0:
        raise InputError(f"{stage_name}.depth_max_scale: {value}; expected > 0 or None")


def model_scene_scale(pre_cameras) -> float:
    """sfm.cameras -> gsplat's scene scale of the posed pre-change cameras (`train` takes it over
    its training split, which differs by the held-out views only)."""
    from gscd.cameras import CameraSet
    from gscd.splat.train import scene_scale

    pre = CameraSet.from_table(pre_cameras)
    posed = np.flatnonzero(pre.has_pose)
    if not len(posed):
        raise InputError("sfm.cameras: no posed pre-change camera; the scene scale needs one")
    return scene_scale(pre.subset(posed))


@stage(
    name="render_post",
    version="2",
    params=RenderPostParams,
    inputs={"model": "train.model", "cameras": "localize.cameras", "pre_cameras": "sfm.cameras"},
    outputs={"rgb": "array", "depth": "array", "alpha": "array"},
    env=("torch_threads", "renderer"),
)
def render_post(ctx: Ctx, params: RenderPostParams, model, cameras, pre_cameras) -> dict:
    from gscd.cameras import CameraSet

    if len(params.background) != 3:
        raise InputError(f"render_post.background: expected 3 values (RGB in [0, 1]), got {params.background}")
    check_depth_max_scale(params.depth_max_scale, "render_post")
    if not 0 < params.depth_cover_alpha < 1:
        raise InputError(f"render_post.depth_cover_alpha: {params.depth_cover_alpha}; expected in (0, 1)")
    cams = CameraSet.from_table(cameras)
    det = [i for i, s in enumerate(cams.split) if s == "det"]
    if not det:
        raise InputError("localize.cameras: no post-change camera has split 'det' (detection view)")
    cams = cams.subset(det)
    if not cams.has_pose.all():
        bad = [n for n, ok in zip(cams.names, cams.has_pose) if not ok]
        raise InputError(f"localize.cameras: detection views without a pose: {bad}")
    try:
        rgb, depth, alpha = render_views(model, cams, params, ctx.progress, model_scene_scale(pre_cameras))
    except ValueError as e:
        raise InputError(f"train.model: {e}") from None
    ctx.log(f"rendered {len(cams)} detection views at {rgb.shape[2]}x{rgb.shape[1]}")
    return {"rgb": rgb, "depth": depth, "alpha": alpha}


def depth_without(model, drop: np.ndarray, cams, backend: str, depth_max_scale: float | None,
                  scene_scale: float) -> np.ndarray:
    """(C, H, W) z-depth at ``cams`` of the model arrays without the Gaussians ``drop`` (int
    indices): what the pre-change scene shows once its moved and removed objects are gone."""
    keep = np.ones(len(model["means"]), bool)
    keep[np.asarray(drop, np.int64)] = False
    rp = RenderPostParams(backend=backend, depth_max_scale=depth_max_scale)
    return render_views({key: np.asarray(model[key])[keep] for key in model}, cams, rp, scene_scale=scene_scale)[1]
