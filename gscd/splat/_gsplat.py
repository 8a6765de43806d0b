"""gsplat 1.5.x CUDA backend: a thin call of ``gsplat.rasterization`` with gscd's settings.

gsplat is the optional ``cuda`` extra (``pip install 'gscd[cuda]'``); it imports without CUDA
but cannot rasterize CPU tensors in any release, so ``render.resolve_backend`` only picks this
backend when CUDA is available. Settings fixed here so every backend renders the same image:
classic mode, eps2d 0.3, 16-pixel tiles, ``packed=False`` (the layout gsplat's
``DefaultStrategy`` expects with ``gaussian_ids`` None).
"""

from __future__ import annotations


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height, *,
                     near_plane, far_plane, backgrounds, render_mode, sh_degree):
    """Same contract as ``gscd.splat.render.rasterize`` (tensors on one CUDA device)."""
    try:
        from gsplat import rasterization
    except ImportError as exc:  # pragma: no cover - only without the cuda extra
        raise ValueError("backend='gsplat': gsplat is not installed (pip install 'gscd[cuda]')") from exc
    if means.device.type != "cuda":
        raise ValueError(f"backend='gsplat': tensors must be on a CUDA device, got {means.device}")
    render, alphas, meta = rasterization(
        means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
        viewmats=viewmats, Ks=Ks, width=width, height=height, near_plane=near_plane,
        far_plane=far_plane, eps2d=0.3, sh_degree=sh_degree, packed=False, tile_size=16,
        backgrounds=backgrounds, render_mode=render_mode, rasterize_mode="classic",
    )
    if meta["means2d"].requires_grad:
        meta["means2d"].retain_grad()
    meta["backend"] = "gsplat"
    return render.float(), alphas.float(), meta
