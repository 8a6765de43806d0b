"""Projection of 3D Gaussians to screen space, SH colour evaluation and tile binning.

Shared by every CPU-side backend (``torch`` and ``cpu``); written in plain PyTorch so that
autograd carries gradients from the 2D quantities back to means, quats, scales and viewmats.
The formulas mirror gsplat 1.5 "classic" mode (``fully_fused_projection`` + ``isect_tiles``):

- covariance ``Sigma = R S S^T R^T`` from the normalised quaternion (w, x, y, z),
- EWA perspective Jacobian with the camera-space x/y clamped to 1.3x the field of view,
- ``eps2d`` added to the 2D covariance (no compensation), conic = inverse 2D covariance,
- opacity-aware 3-sigma box: ``extend = min(3.33, sqrt(2 ln(255 o)))``, per-axis radius
  ``ceil(extend * sqrt(cov2d_axis))``; culled (radius 0) when z is outside [near, far], the 2D
  covariance is degenerate, the opacity is below 1/255 or the box misses the image.

Pixel centres are at +0.5 (see ``gscd.cameras``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

ALPHA_THRESHOLD = 1.0 / 255.0
"""Alphas below this are skipped (gsplat ``ALPHA_THRESHOLD``)."""
ALPHA_MAX = 0.999
"""Alpha clamp, ``alpha = min(ALPHA_MAX, o exp(-q/2))``; gsplat 1.5 CUDA kernels use 0.999."""
T_MIN = 1e-4
"""A pixel stops when its transmittance would fall to or below this (the Gaussian that would
push it there is excluded, as in gsplat)."""
MAX_EXTEND = 3.33
"""Screen-space box half-size in standard deviations."""
TILE_SIZE = 16

_SH_C0 = 0.28209479177387814
_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
          0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


@dataclass
class Projected:
    """Screen-space Gaussians for C cameras and N Gaussians (all differentiable unless noted)."""

    means2d: torch.Tensor
    """(C, N, 2) pixel coordinates of the projected centres."""
    conics: torch.Tensor
    """(C, N, 3) upper triangle (a, b, c) of the inverse 2D covariance."""
    depths: torch.Tensor
    """(C, N) camera-frame z."""
    radii: torch.Tensor
    """(C, N, 2) int32 box half-sizes in pixels (x, y); 0 = culled. Not differentiable."""


def quat_scale_to_covar(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(N,4) wxyz quaternions (any norm) and (N,3) positive scales -> (N,3,3) covariances."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)
    M = R * scales[..., None, :]
    return M @ M.transpose(-1, -2)


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> Projected:
    """Project N Gaussians into C pinhole cameras (gsplat classic EWA projection).

    means (N,3), quats (N,4) wxyz, scales (N,3), opacities (N,), viewmats (C,4,4)
    world-to-camera, Ks (C,3,3). Returns a ``Projected``; culled entries keep finite values
    (their radii are 0) so that gradients stay finite.
    """
    R = viewmats[:, None, :3, :3]  # (C,1,3,3)
    t = viewmats[:, None, :3, 3]  # (C,1,3)
    mean_c = (R @ means[None, :, :, None])[..., 0] + t  # (C,N,3)
    cov_c = R @ quat_scale_to_covar(quats, scales)[None] @ R.transpose(-1, -2)  # (C,N,3,3)

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # (C,1)
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    x, y, z = mean_c.unbind(-1)
    in_range = (z >= near_plane) & (z <= far_plane)
    # Culled Gaussians may sit at z <= 0: substitute a safe z so nothing becomes inf/nan.
    z_safe = torch.where(in_range, z, torch.ones_like(z))
    rz = 1.0 / z_safe
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z_safe * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z_safe * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    zeros = torch.zeros_like(rz)
    J = torch.stack(
        [fx * rz, zeros, -fx * tx * rz * rz, zeros, fy * rz, -fy * ty * rz * rz], dim=-1
    ).reshape(*rz.shape, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2)  # (C,N,2,2)
    a = cov2d[..., 0, 0] + eps2d
    b = cov2d[..., 0, 1]
    c = cov2d[..., 1, 1] + eps2d
    det = a * c - b * b
    ok = in_range & (det > 0)
    det_safe = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)

    with torch.no_grad():
        o = opacities.detach()[None].expand_as(z)
        ok = ok & (o >= ALPHA_THRESHOLD)
        extend = torch.clamp(
            torch.sqrt(2.0 * torch.log(torch.clamp(o, min=ALPHA_THRESHOLD) / ALPHA_THRESHOLD)),
            max=MAX_EXTEND,
        )
        rx = torch.ceil(extend * torch.sqrt(torch.clamp(a.detach(), min=0)))
        ry = torch.ceil(extend * torch.sqrt(torch.clamp(c.detach(), min=0)))
        mx, my = means2d.detach().unbind(-1)
        ok = ok & ~((rx <= 0) & (ry <= 0))
        ok = ok & (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        ok = ok & torch.isfinite(rx) & torch.isfinite(ry) & torch.isfinite(mx) & torch.isfinite(my)
        radii = torch.stack([rx, ry], dim=-1)
        radii = torch.where(ok[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return Projected(means2d=means2d, conics=conics, depths=z, radii=radii)


def eval_sh(sh_degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics colour, gsplat convention (``+0.5`` then clamp at 0).

    sh_degree in 0..3, coeffs (..., K, 3) with K >= (sh_degree+1)^2, dirs (..., 3) viewing
    directions (Gaussian centre minus camera centre, any length). Returns (..., 3).
    """
    if not 0 <= sh_degree <= 3:
        raise ValueError(f"sh_degree: expected 0..3, got {sh_degree}")
    need = (sh_degree + 1) ** 2
    if coeffs.shape[-2] < need:
        raise ValueError(f"colors: sh_degree {sh_degree} needs {need} coefficients, got {coeffs.shape[-2]}")
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    out = _SH_C0 * coeffs[..., 0, :]
    if sh_degree >= 1:
        out = out + _SH_C1 * (-y * coeffs[..., 1, :] + z * coeffs[..., 2, :] - x * coeffs[..., 3, :])
    if sh_degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out = (
            out
            + _SH_C2[0] * xy * coeffs[..., 4, :]
            + _SH_C2[1] * yz * coeffs[..., 5, :]
            + _SH_C2[2] * (2 * zz - xx - yy) * coeffs[..., 6, :]
            + _SH_C2[3] * xz * coeffs[..., 7, :]
            + _SH_C2[4] * (xx - yy) * coeffs[..., 8, :]
        )
        if sh_degree >= 3:
            out = (
                out
                + _SH_C3[0] * y * (3 * xx - yy) * coeffs[..., 9, :]
                + _SH_C3[1] * xy * z * coeffs[..., 10, :]
                + _SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[..., 11, :]
                + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[..., 12, :]
                + _SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[..., 13, :]
                + _SH_C3[5] * z * (xx - yy) * coeffs[..., 14, :]
                + _SH_C3[6] * x * (xx - 3 * yy) * coeffs[..., 15, :]
            )
    return torch.clamp_min(out + 0.5, 0.0)


@dataclass
class TileBins:
    """Per-(camera, tile) depth-sorted Gaussian lists in CSR form."""

    tile_offsets: torch.Tensor
    """(C * tiles_y * tiles_x + 1,) int64: list of tile t is ``flat_ids[off[t]:off[t+1]]``."""
    flat_ids: torch.Tensor
    """(n_isects,) int64 Gaussian index in [0, N), front to back within each tile."""
    tiles_x: int
    tiles_y: int


@torch.no_grad()
def bin_gaussians(
    means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor, width: int, height: int,
    tile_size: int = TILE_SIZE,
) -> TileBins:
    """Assign each visible Gaussian to the tiles its box touches, sorted by depth per tile.

    means2d (C,N,2), radii (C,N,2) int, depths (C,N). Same tile ranges as gsplat
    ``isect_tiles``: [floor((m - r)/ts), ceil((m + r)/ts)) clamped to the grid.
    """
    C, N = depths.shape
    dev = depths.device
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    m = means2d.detach()
    r = radii.to(m.dtype)
    vis = (radii > 0).all(-1)
    x0 = torch.clamp(torch.floor((m[..., 0] - r[..., 0]) / tile_size), 0, tiles_x).long()
    x1 = torch.clamp(torch.ceil((m[..., 0] + r[..., 0]) / tile_size), 0, tiles_x).long()
    y0 = torch.clamp(torch.floor((m[..., 1] - r[..., 1]) / tile_size), 0, tiles_y).long()
    y1 = torch.clamp(torch.ceil((m[..., 1] + r[..., 1]) / tile_size), 0, tiles_y).long()
    nx = torch.where(vis, x1 - x0, 0)
    ny = torch.where(vis, y1 - y0, 0)
    counts = (nx * ny).reshape(-1)  # (C*N,)
    n_tiles = tiles_x * tiles_y
    total = int(counts.sum())
    if total == 0:
        return TileBins(torch.zeros(C * n_tiles + 1, dtype=torch.int64, device=dev),
                        torch.zeros(0, dtype=torch.int64, device=dev), tiles_x, tiles_y)
    src = torch.repeat_interleave(torch.arange(C * N, device=dev), counts)  # flat (cam, gaussian) per pair
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=dev) - starts[src]
    nx_f = nx.reshape(-1)[src]
    tx = x0.reshape(-1)[src] + local % nx_f
    ty = y0.reshape(-1)[src] + local // nx_f
    cam = src // N
    gid = src % N
    # Depth rank within each camera (stable), then one int64 key (camera, tile, rank).
    order = torch.argsort(depths.detach(), dim=1, stable=True)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(N, device=dev).expand(C, N).contiguous())
    tile_id = cam * n_tiles + ty * tiles_x + tx
    key = tile_id * N + rank[cam, gid]
    perm = torch.argsort(key)
    flat_ids = gid[perm]
    tile_counts = torch.bincount(tile_id, minlength=C * n_tiles)
    offsets = torch.zeros(C * n_tiles + 1, dtype=torch.int64, device=dev)
    offsets[1:] = torch.cumsum(tile_counts, 0)
    return TileBins(offsets, flat_ids.contiguous(), tiles_x, tiles_y)
