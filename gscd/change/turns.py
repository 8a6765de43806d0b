"""Turns of a moved object about the support's normal, scanned after refine's descent.

An object standing on a support and turned about its normal (a can about its axis) is fixed only
by its texture: its silhouette does not change, the photometric loss changes by under 0.1 % over
a degree, and the descent's decaying steps move it ~0.2 deg in all. `turn_scan` tries the turns
on a grid instead.

Which loss to scan (`RefineParams.turn_scan_loss`):
- ``photometric``: refine's own loss. Its lowest turn is biased: the pre-change model bakes the
  scene's shading into the object's colours, the shading moves with the object while the light
  stays in the world, and the loss also asks to undo the turn that moved the shading.
- ``texture``: the L1 of high-passed images (`high_pass`: the image minus its Gaussian blur) over
  the object's own pixels (`texture_windows`). Smooth shading lies under the blur and cancels;
  the texture's edges stay. Over the 15 moved cans and boxes of 11 synthetic scenes the lowest
  turn of this loss was 0-0.75 deg from the true turn (photometric: 0-1.75 deg).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from gscd.cameras import crop_intrinsics
from gscd.splat.model import Gaussians, render


def turn_about(dT: np.ndarray, axis: np.ndarray, pivot: np.ndarray, deg: float) -> np.ndarray:
    """(4, 4) ``dT`` followed by a turn of ``deg`` degrees about the unit ``axis`` (3,) through
    ``pivot`` (3,), the moved object's centre."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    th = np.radians(deg)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot - R @ pivot
    return T @ dT


def turn_scan(loss_fn, span_deg: float, step_deg: float) -> tuple[float, float]:
    """Minimise ``loss_fn(deg) -> float`` over turns in [-span, span] at ``step_deg``, then at the
    vertex of the parabola through the best step and its two neighbours (when they bracket a
    minimum). Returns (best turn in degrees, its loss); turn 0 wins ties, so a flat or rising
    landscape leaves the pose as it was."""
    assert span_deg > 0 and step_deg > 0
    n = int(np.floor(span_deg / step_deg + 1e-9))
    offs = step_deg * np.arange(-n, n + 1)
    vals = np.array([loss_fn(float(o)) for o in offs])
    i = int(np.argmin(vals))
    best = (float(offs[i]), float(vals[i]))
    if vals[n] <= best[1]:
        best = (0.0, float(vals[n]))
    if 0 < i < len(offs) - 1:
        y0, y1, y2 = vals[i - 1], vals[i], vals[i + 1]
        curv = y0 - 2 * y1 + y2
        if curv > 0:
            x = float(offs[i] + 0.5 * step_deg * (y0 - y2) / curv)
            v = loss_fn(x)
            if v < best[1]:
                best = (x, float(v))
    return best


def high_pass(images: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """(..., H, W, 3) images minus their Gaussian blur of ``sigma_px`` (borders replicated)."""
    assert images.shape[-1] == 3 and images.ndim >= 3, tuple(images.shape)
    assert sigma_px > 0, sigma_px
    lead, (H, W) = images.shape[:-3], images.shape[-3:-1]
    r = max(1, int(np.ceil(3 * sigma_px)))
    t = torch.arange(-r, r + 1, dtype=images.dtype)
    k = torch.exp(-t ** 2 / (2 * sigma_px ** 2))
    k = (k / k.sum()).repeat(3, 1, 1, 1)  # (3, 1, 1, 2r+1): one kernel per channel
    x = images.reshape(-1, H, W, 3).permute(0, 3, 1, 2)
    b = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k, groups=3)
    b = F.conv2d(F.pad(b, (0, 0, r, r), mode="replicate"), k.transpose(2, 3), groups=3)
    return images - b.permute(0, 2, 3, 1).reshape(*lead, H, W, 3)


@dataclass
class TextureWindow:
    """One view's crop of an object's pixels, with the capture's high-passed crop."""

    view: int
    x0: int
    y0: int
    x1: int
    y1: int
    region: torch.Tensor
    """(y1 - y0, x1 - x0) bool: the object's pixels in the crop."""
    target: torch.Tensor
    """(y1 - y0, x1 - x0, 3) float: `high_pass` of the capture's crop."""


def texture_windows(alpha: torch.Tensor, keep: torch.Tensor | None, images: torch.Tensor, grow_px: int,
                    sigma_px: float) -> list[TextureWindow]:
    """Per view, the object's region and a crop around it that the blur cannot see past.

    Args: alpha: (C, H, W) the object's own render alpha at the scan's start pose; keep: (C, H, W)
        bool pixels refine's loss counts (None: all); images: (C, H, W, 3) float captures in [0, 1];
        grow_px: the region is alpha > 0.5 grown by this many pixels (the turn moves the outline
        by a fraction of a pixel); sigma_px: the high-pass blur.
    Returns: a window per view where the region is not empty.
    """
    C, H, W = alpha.shape
    assert images.shape == (C, H, W, 3), (tuple(images.shape), (C, H, W))
    region = (alpha > 0.5).float()[:, None]
    if grow_px > 0:
        region = F.max_pool2d(region, 2 * grow_px + 1, stride=1, padding=grow_px)
    region = region[:, 0] > 0
    if keep is not None:
        region &= keep.bool()
    pad = int(np.ceil(3 * sigma_px))
    out = []
    for c in range(C):
        ys, xs = torch.nonzero(region[c], as_tuple=True)
        if not len(ys):
            continue
        x0, x1 = max(0, int(xs.min()) - pad), min(W, int(xs.max()) + 1 + pad)
        y0, y1 = max(0, int(ys.min()) - pad), min(H, int(ys.max()) + 1 + pad)
        out.append(TextureWindow(c, x0, y0, x1, y1, region[c, y0:y1, x0:x1].clone(),
                                 high_pass(images[c, y0:y1, x0:x1], sigma_px)))
    return out


@torch.no_grad()
def window_gaussians(g: Gaussians, window: TextureWindow, w2c: torch.Tensor, K: torch.Tensor,
                     margin_px: int = 2) -> torch.Tensor:
    """(M,) int64 indices of the Gaussians of ``g`` that the renderer would draw in the window's
    crop grown by ``margin_px``: those its projection gives a radius there (the same
    opacity-aware 3-sigma boxes as `gscd.splat.projection.project_gaussians`). Rendering only
    them gives the crop's pixels unchanged, and a crop of a 320x240 view holds a few percent of
    the model. w2c (4, 4), K (3, 3): the window's view."""
    from gscd.splat.projection import project_gaussians

    Kc = crop_intrinsics(K.float(), window.x0 - margin_px, window.y0 - margin_px)
    proj = project_gaussians(g.means, g.unit_quats(), g.scales(), g.opacities(), w2c[None].float(), Kc[None],
                             window.x1 - window.x0 + 2 * margin_px, window.y1 - window.y0 + 2 * margin_px)
    return torch.nonzero((proj.radii[0] > 0).any(-1), as_tuple=True)[0]


@torch.no_grad()
def texture_loss(models: list[Gaussians], windows: list[TextureWindow], w2cs: torch.Tensor, Ks: torch.Tensor,
                 sigma_px: float, sh_degree: int | None = None, backend: str = "auto") -> float:
    """Mean absolute difference of the high-passed render and capture over the windows' regions.

    Args: models: per window, the model with the object placed (the whole model, or the
        Gaussians `window_gaussians` keeps for it); windows: `texture_windows`; w2cs (C, 4, 4),
        Ks (C, 3, 3) the views' cameras (+0.5 pixel convention; each window renders as a crop).
    Returns: float (inf when no window)."""
    assert len(models) == len(windows), (len(models), len(windows))
    total, n = 0.0, 0
    for g, w in zip(models, windows):
        K = crop_intrinsics(Ks[w.view], w.x0, w.y0)
        out, _, _ = render(g, w2cs[w.view][None].float(), K[None].float(), w.x1 - w.x0, w.y1 - w.y0,
                           sh_degree=sh_degree, backend=backend)
        d = (high_pass(out[0, ..., :3].clamp(0, 1), sigma_px) - w.target).abs()[w.region]
        total += float(d.sum())
        n += d.numel()
    return total / n if n else float("inf")
