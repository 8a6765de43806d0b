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


def render_views(arrays, cams, params: RenderPostParams, progress=lambda it, **k: it):
    """Render the Gaussian model arrays at cameras.

    Args: arrays: mapping with means (N,3), quats (N,4) wxyz, log_scales (N,3), logit_opacities (N,),
        sh (N,K,3); cams: gscd.cameras.CameraSet.
    Returns: rgb (C,H,W,3) uint8, depth (C,H,W) float32, alpha (C,H,W) float32.
    Raises ValueError naming a missing array or a wrong shape.
    """
    import torch

    from gscd.splat.model import Gaussians, render

    g = Gaussians.from_arrays(arrays)
    bg = torch.tensor([params.background], dtype=torch.float32)
    rgbs, depths, alphas = [], [], []
    for i in progress(range(len(cams)), total=len(cams), desc="render_post"):
        W, H = int(cams.width[i]), int(cams.height[i])
        out, alpha, _ = render(
            g, torch.as_tensor(cams.w2c[i:i + 1], dtype=torch.float32), torch.as_tensor(cams.K[i:i + 1], dtype=torch.float32),
            W, H, backgrounds=bg, render_mode="RGB+ED", backend=params.backend,
        )
        rgb = out[0, ..., :3].clamp(0, 1).numpy()
        depth = out[0, ..., 3].numpy().astype(np.float32)
        a = alpha[0, ..., 0].numpy().astype(np.float32)
        empty = a < params.empty_alpha
        if empty.any():
            depth = depth.copy()
            depth[empty] = depth[~empty].max() if (~empty).any() else 0.0
        rgbs.append(np.round(rgb * 255).astype(np.uint8))
        depths.append(depth)
        alphas.append(a)
    if not rgbs:
        return np.zeros((0, 0, 0, 3), np.uint8), np.zeros((0, 0, 0), np.float32), np.zeros((0, 0, 0), np.float32)
    return np.stack(rgbs), np.stack(depths), np.stack(alphas)


@stage(
    name="render_post",
    version="1",
    params=RenderPostParams,
    inputs={"model": "train.model", "cameras": "localize.cameras"},
    outputs={"rgb": "array", "depth": "array", "alpha": "array"},
    env=("torch_threads", "renderer"),
)
def render_post(ctx: Ctx, params: RenderPostParams, model, cameras) -> dict:
    from gscd.cameras import CameraSet

    if len(params.background) != 3:
        raise InputError(f"render_post.background: expected 3 values (RGB in [0, 1]), got {params.background}")
    cams = CameraSet.from_table(cameras)
    det = [i for i, s in enumerate(cams.split) if s == "det"]
    if not det:
        raise InputError("localize.cameras: no post-change camera has split 'det' (detection view)")
    cams = cams.subset(det)
    if not cams.has_pose.all():
        bad = [n for n, ok in zip(cams.names, cams.has_pose) if not ok]
        raise InputError(f"localize.cameras: detection views without a pose: {bad}")
    try:
        rgb, depth, alpha = render_views(model, cams, params, ctx.progress)
    except ValueError as e:
        raise InputError(f"train.model: {e}") from None
    ctx.log(f"rendered {len(cams)} detection views at {rgb.shape[2]}x{rgb.shape[1]}")
    return {"rgb": rgb, "depth": depth, "alpha": alpha}
