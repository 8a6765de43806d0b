"""Photometric losses of 3DGS training and pose refinement, and PSNR.

Images are (..., H, W, 3) float tensors in [0, 1] (the renderer's channel-last layout).
"""

from __future__ import annotations

import math

import torch


def _to_bchw(img: torch.Tensor) -> torch.Tensor:
    assert img.ndim in (3, 4) and img.shape[-1] == 3, f"image: expected (H,W,3) or (B,H,W,3), got {tuple(img.shape)}"
    return (img[None] if img.ndim == 3 else img).permute(0, 3, 1, 2)


def ssim(pred: torch.Tensor, target: torch.Tensor, window_size: int = 11, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM (kornia, Gaussian window ``window_size``, sigma 1.5) of (..., H, W, 3) images.

    mask: optional (..., H, W) or (..., H, W, 1) weights; the SSIM map is averaged over it.
    """
    import kornia

    assert pred.shape == target.shape, f"ssim: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}"
    ssim_map = kornia.metrics.ssim(_to_bchw(pred), _to_bchw(target), window_size)  # (B, 3, H, W)
    if mask is None:
        return ssim_map.mean()
    m = mask.reshape(ssim_map.shape[0], 1, *ssim_map.shape[2:]).to(ssim_map.dtype)
    return (ssim_map * m).sum() / (m.sum() * 3).clamp_min(1e-12)


def photometric_loss(
    pred: torch.Tensor, target: torch.Tensor, ssim_lambda: float = 0.2, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """The 3DGS loss ``(1 - l) L1 + l (1 - SSIM)`` with l = ``ssim_lambda`` (0.2 in the reference).

    pred, target: (..., H, W, 3) in [0, 1]; mask: optional (..., H, W) weights (1 = counts).
    Returns (scalar loss, {"l1": ..., "ssim": ...} as floats for logging).
    """
    assert pred.shape == target.shape, f"loss: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}"
    if mask is None:
        l1 = (pred - target).abs().mean()
    else:
        m = mask.reshape(*pred.shape[:-1], 1).to(pred.dtype)
        l1 = ((pred - target).abs() * m).sum() / (m.sum() * 3).clamp_min(1e-12)
    s = ssim(pred, target, mask=mask)
    loss = (1.0 - ssim_lambda) * l1 + ssim_lambda * (1.0 - s)
    return loss, {"l1": float(l1.detach()), "ssim": float(s.detach())}


def psnr(pred, target, max_value: float = 1.0) -> float:
    """PSNR in dB of images with values in [0, ``max_value``] (torch tensors or numpy arrays);
    the mean squared error is pooled over all pixels and channels."""
    pred = torch.as_tensor(pred, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    assert pred.shape == target.shape, f"psnr: shapes differ {tuple(pred.shape)} vs {tuple(target.shape)}"
    mse = float(((pred - target) ** 2).mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(max_value**2 / mse)
