"""Pure-PyTorch tile rasterizer: the test oracle and the fallback when no compiler works.

Per 16x16 tile, the tile's depth-sorted Gaussian list (from ``projection.bin_gaussians``) is
padded to the longest list of a group of tiles and every (pixel, Gaussian) alpha is evaluated
at once; transmittance is a cumulative product in float64 (float32 loses the 1e-4 stop
threshold's accuracy after a few hundred Gaussians). Autograd provides the backward pass.
Memory is bounded by evaluating groups of tiles of at most ``_PAIR_BUDGET`` pairs.
"""

from __future__ import annotations

import torch

from .projection import ALPHA_MAX, ALPHA_THRESHOLD, T_MIN, TILE_SIZE, TileBins

_PAIR_BUDGET = 1 << 21
"""Largest number of (pixel, Gaussian) pairs evaluated in one group (bounds peak memory)."""


def _tile_groups(counts: list[int], per_tile_pixels: int) -> list[tuple[int, int, int]]:
    """Split consecutive tiles into groups (start, stop, longest list) under the pair budget."""
    groups, start, longest = [], 0, 0
    for i, n in enumerate(counts):
        new_longest = max(longest, n)
        if i > start and (i - start + 1) * new_longest * per_tile_pixels > _PAIR_BUDGET:
            groups.append((start, i, longest))
            start, new_longest = i, n
        longest = new_longest
    groups.append((start, len(counts), longest))
    return groups


def rasterize_torch(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    colors: torch.Tensor,
    opacities: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Alpha-composite front to back (gsplat classic rules), background excluded.

    means2d (C,N,2), conics (C,N,3), colors (C,N,D), opacities (C,N), ``bins`` for the same
    C cameras. Returns (render (C,H,W,D) float32, alphas (C,H,W,1) float32).
    """
    C, N, D = colors.shape
    assert means2d.shape == (C, N, 2) and conics.shape == (C, N, 3) and opacities.shape == (C, N)
    ts = TILE_SIZE
    dev = means2d.device
    n_tiles = bins.tiles_x * bins.tiles_y
    offsets = bins.tile_offsets
    # Pixel centres of one tile, (ts*ts, 2), then every tile's origin.
    iy, ix = torch.meshgrid(torch.arange(ts, device=dev), torch.arange(ts, device=dev), indexing="ij")
    local = torch.stack([ix.reshape(-1), iy.reshape(-1)], -1).to(means2d.dtype) + 0.5
    tile_ids = torch.arange(n_tiles, device=dev)
    origin = torch.stack([tile_ids % bins.tiles_x, tile_ids // bins.tiles_x], -1).to(means2d.dtype) * ts

    cams_out, cams_alpha = [], []
    for c in range(C):
        off = offsets[c * n_tiles:(c + 1) * n_tiles + 1]
        counts = (off[1:] - off[:-1]).tolist()
        tile_rgb, tile_a = [], []
        for start, stop, longest in _tile_groups(counts, ts * ts):
            B = stop - start
            if longest == 0:
                tile_rgb.append(colors.new_zeros(B, ts * ts, D))
                tile_a.append(colors.new_zeros(B, ts * ts))
                continue
            slot = torch.arange(longest, device=dev)
            first = off[start:stop, None]
            valid = slot[None] < (off[start + 1:stop + 1, None] - first)  # (B,M)
            gids = bins.flat_ids[torch.clamp(first + slot[None], max=max(len(bins.flat_ids) - 1, 0))]
            gids = torch.where(valid, gids, 0)
            pix = origin[start:stop, None, :] + local[None]  # (B,P,2)
            delta = means2d[c][gids][:, None, :, :] - pix[:, :, None, :]  # (B,P,M,2)
            con = conics[c][gids][:, None]  # (B,1,M,3)
            sigma = (
                0.5 * (con[..., 0] * delta[..., 0] ** 2 + con[..., 2] * delta[..., 1] ** 2)
                + con[..., 1] * delta[..., 0] * delta[..., 1]
            )
            alpha = torch.clamp(opacities[c][gids][:, None] * torch.exp(-sigma), max=ALPHA_MAX)
            keep = valid[:, None] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
            alpha = torch.where(keep, alpha, torch.zeros_like(alpha)).double()
            t_after = torch.cumprod(1.0 - alpha, dim=-1)
            t_before = torch.cat([torch.ones_like(t_after[..., :1]), t_after[..., :-1]], -1)
            # Exclusive stop: the Gaussian that would bring T to <= T_MIN and all after it are
            # dropped; T is non-increasing so this is a prefix test.
            weight = alpha * t_before * (t_after > T_MIN)
            rgb = torch.einsum("bpm,bmd->bpd", weight, colors[c][gids].double())
            tile_rgb.append(rgb.float())
            tile_a.append(weight.sum(-1).float())
        rgb = torch.cat(tile_rgb, 0).reshape(bins.tiles_y, bins.tiles_x, ts, ts, D)
        a = torch.cat(tile_a, 0).reshape(bins.tiles_y, bins.tiles_x, ts, ts)
        rgb = rgb.permute(0, 2, 1, 3, 4).reshape(bins.tiles_y * ts, bins.tiles_x * ts, D)
        a = a.permute(0, 2, 1, 3).reshape(bins.tiles_y * ts, bins.tiles_x * ts)
        cams_out.append(rgb[:height, :width])
        cams_alpha.append(a[:height, :width, None])
    return torch.stack(cams_out), torch.stack(cams_alpha)
