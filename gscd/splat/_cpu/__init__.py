"""Loader and autograd wrapper of the compiled CPU rasterizer (``rasterize.cpp``).

The extension is built on first use with ``torch.utils.cpp_extension.load`` (g++ + ninja,
~30 s once) into torch's per-machine extensions folder, or ``$GSCD_EXT_DIR`` when set; later
processes load the cached build in about a second. The module name carries a hash of the
source, so an edited source never loads a stale build. When the build fails,
``load_extension()`` returns None and ``build_error()`` says why (the renderer then falls back
to the PyTorch backend with a warning).
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

import torch

from ..projection import TILE_SIZE, TileBins

_SOURCE = Path(__file__).with_name("rasterize.cpp")
_build_error: str | None = None


@functools.lru_cache(maxsize=1)
def load_extension():
    """The compiled module, or None when it cannot be built on this machine."""
    global _build_error
    try:
        from torch.utils import cpp_extension

        digest = hashlib.blake2s(_SOURCE.read_bytes(), digest_size=6).hexdigest()
        name = f"gscd_splat_cpu_{digest}"
        build_dir = os.environ.get("GSCD_EXT_DIR")
        if build_dir:
            build_dir = str(Path(build_dir) / name)
            Path(build_dir).mkdir(parents=True, exist_ok=True)
        return cpp_extension.load(
            name=name,
            sources=[str(_SOURCE)],
            build_directory=build_dir,
            extra_cflags=["-O3"],
            verbose=False,
        )
    except Exception as exc:  # any compiler/linker/ninja failure means "not available"
        _build_error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
        return None


def build_error() -> str | None:
    """Why the last ``load_extension()`` failed (None when it succeeded or was not tried)."""
    return _build_error


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height):
        ext = load_extension()
        out, alpha, t_final, last = ext.rasterize_fwd(
            means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height, TILE_SIZE
        )
        ctx.save_for_backward(means2d, conics, colors, opacities, radii, offsets, flat_ids,
                              t_final, last)
        ctx.size = (width, height)
        ctx.mark_non_differentiable(t_final, last)
        return out, alpha

    @staticmethod
    def backward(ctx, v_out, v_alpha):
        means2d, conics, colors, opacities, radii, offsets, flat_ids, t_final, last = ctx.saved_tensors
        width, height = ctx.size
        if v_out is None:
            v_out = torch.zeros(colors.shape[0], height, width, colors.shape[2])
        if v_alpha is None:
            v_alpha = torch.zeros(colors.shape[0], height, width, 1)
        g = load_extension().rasterize_bwd(
            means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height, TILE_SIZE,
            t_final, last, v_out.contiguous().float(), v_alpha.contiguous().float(),
        )
        return g[0], g[1], g[2], g[3], None, None, None, None, None


def rasterize_cpu(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    colors: torch.Tensor,
    opacities: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
    radii: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Same contract as ``_torch_ref.rasterize_torch`` plus ``radii`` (C,N,2) int32 for the
    per-Gaussian pixel boxes; float32 CPU tensors, 1-4 colour channels."""
    C, N, D = colors.shape
    assert means2d.shape == (C, N, 2) and conics.shape == (C, N, 3) and opacities.shape == (C, N)
    assert radii is not None and radii.shape == (C, N, 2), "rasterize_cpu: radii (C,N,2) required"
    f32 = lambda x: x.float().contiguous()  # noqa: E731
    return _RasterizeCPU.apply(
        f32(means2d), f32(conics), f32(colors), f32(opacities), radii.int().contiguous(),
        bins.tile_offsets.contiguous(), bins.flat_ids.contiguous(), width, height,
    )
