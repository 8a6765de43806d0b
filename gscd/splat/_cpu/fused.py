"""Loader and autograd wrappers of the compiled CPU backend (``splat.cpp`` + ``project.h``).

Three compiled stages, each with a hand-written backward where it has one:

- ``project_cpu``: gsplat-classic projection (means2d, conics, depths, radii), differentiable
  w.r.t. means, quats, scales and viewmats (the same maths as ``projection.project_gaussians``),
  its forward on the rasterizer's threads (below), its backward on torch's;
- ``bin_cpu``: depth-sorted tile lists (a counting sort by tile over a radix sort of depths),
  identical to ``projection.bin_gaussians``;
- ``rasterize_cpu``: the tile rasterizer (same contract as ``_torch_ref.rasterize_torch``), on
  `gscd.runtime.render_threads` threads of its own: its results are the same bits at any count.

The extension is built on first use with ``torch.utils.cpp_extension.load`` (g++ + ninja,
~30-40 s once) into torch's per-machine extensions folder, or ``$GSCD_EXT_DIR`` when set, under
a name carrying a hash of the sources, so an edited source never loads a stale build. When
the build fails ``load_extension()`` returns None and ``build_error()`` says why.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from pathlib import Path

import torch

from ...runtime import render_threads
from ..projection import TILE_SIZE, Projected, TileBins

_SOURCES = (Path(__file__).with_name("splat.cpp"), Path(__file__).with_name("project.h"))
_build_error: str | None = None


def _cflags() -> list[str]:
    """-O3, plus AVX2/FMA when this CPU has them (part of the build name, so a machine without
    them builds its own copy instead of loading one it cannot run)."""
    flags = ["-O3"]
    try:
        cpu_flags = next((line.split(":", 1)[1].split() for line in
                          Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), [])
    except OSError:
        cpu_flags = []
    if {"avx2", "fma"} <= set(cpu_flags):
        flags += ["-mavx2", "-mfma"]
    return flags


@functools.lru_cache(maxsize=1)
def load_extension():
    """The compiled module, or None when it cannot be built on this machine.

    Built with OpenMP when the compiler has it: without it ATen's parallel_for in the kernels
    runs on one thread whatever torch.get_num_threads() is (with it, 2 threads render about 2x
    faster; 1 thread gives bit-identical results either way). A compiler without OpenMP gets
    the single-threaded build.
    """
    global _build_error
    from torch.utils import cpp_extension

    for openmp in (True, False):
        flags = _cflags() + (["-fopenmp"] if openmp else [])
        h = hashlib.blake2s(" ".join(flags).encode(), digest_size=6)
        for src in _SOURCES:
            h.update(src.read_bytes())
        name = f"gscd_splat_cpu_{h.hexdigest()}"
        build_dir = os.environ.get("GSCD_EXT_DIR")
        build_dir = str(Path(build_dir) / name) if build_dir else cpp_extension._get_build_directory(name, False)
        Path(build_dir).mkdir(parents=True, exist_ok=True)
        try:
            with _build_lock(build_dir):
                module = cpp_extension.load(
                    name=name,
                    sources=[str(_SOURCES[0])],
                    extra_include_paths=[str(_SOURCES[0].parent)],
                    build_directory=build_dir,
                    extra_cflags=flags,
                    extra_ldflags=["-fopenmp"] if openmp else [],
                    verbose=False,
                )
            _build_error = None
            return module
        except Exception as exc:  # any compiler/linker/ninja failure means "not available"
            _build_error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
    return None


@contextlib.contextmanager
def _build_lock(build_dir: str):
    """Hold a lock on ``build_dir`` that the OS frees when the holder dies, and clear torch's own
    baton file there. Why: torch marks a build in progress with a plain ``lock`` file; a build
    killed midway (Ctrl-C during the first run) leaves it, and every later process waits on it
    forever. Under this lock no other process of ours is building, so a baton there is stale."""
    from filelock import FileLock

    with FileLock(str(Path(build_dir).with_suffix(".gscd-build.lock"))):
        baton = Path(build_dir) / "lock"
        if baton.exists():
            baton.unlink()
        yield


def build_error() -> str | None:
    """Why the last ``load_extension()`` failed (None when it succeeded or was not tried)."""
    return _build_error


class _ProjectCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, viewmats, opacities, Ks, width, height, near, far, eps2d):
        means2d, conics, depths, radii = load_extension().project_fwd(
            means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d, render_threads())
        ctx.save_for_backward(means, quats, scales, viewmats, Ks)
        ctx.args = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, radii

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_radii):
        means, quats, scales, viewmats, Ks = ctx.saved_tensors
        g = load_extension().project_bwd(
            means, quats, scales, viewmats, Ks, *ctx.args,
            v_means2d.float().contiguous(), v_conics.float().contiguous(), v_depths.float().contiguous())
        return g[0], g[1], g[2], g[3], None, None, None, None, None, None, None


def project_cpu(means, quats, scales, opacities, viewmats, Ks, width, height,
                near_plane=0.01, far_plane=1e10, eps2d=0.3) -> Projected:
    """``projection.project_gaussians`` in C++ (float32 outputs; Ks and opacities get no grad).

    means (N,3), quats (N,4) wxyz, scales (N,3), opacities (N,), viewmats (C,4,4), Ks (C,3,3).
    """
    f32 = lambda x: x.float().contiguous()  # noqa: E731
    means2d, conics, depths, radii = _ProjectCPU.apply(
        f32(means), f32(quats), f32(scales), f32(viewmats), f32(opacities.detach()),
        f32(Ks.detach()), int(width), int(height), float(near_plane), float(far_plane), float(eps2d))
    return Projected(means2d=means2d, conics=conics, depths=depths, radii=radii)


@torch.no_grad()
def bin_cpu(means2d, radii, depths, width, height, tile_size=TILE_SIZE) -> TileBins:
    """``projection.bin_gaussians`` in C++: means2d (C,N,2), radii (C,N,2) int, depths (C,N)."""
    offsets, ids = load_extension().bin_tiles(
        means2d.detach().float().contiguous(), radii.int().contiguous(),
        depths.detach().float().contiguous(), int(width), int(height), int(tile_size))
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    return TileBins(offsets, ids, tiles_x, tiles_y)


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height):
        out, alpha, t_final, last = load_extension().rasterize_fwd(
            means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height, TILE_SIZE,
            render_threads())
        ctx.save_for_backward(means2d, conics, colors, opacities, radii, offsets, flat_ids,
                              t_final, last)
        ctx.size = (width, height)
        ctx.mark_non_differentiable(t_final, last)
        return out, alpha

    @staticmethod
    def backward(ctx, v_out, v_alpha):
        means2d, conics, colors, opacities, radii, offsets, flat_ids, t_final, last = ctx.saved_tensors
        width, height = ctx.size
        g = load_extension().rasterize_bwd(
            means2d, conics, colors, opacities, radii, offsets, flat_ids, width, height, TILE_SIZE,
            t_final, last, v_out.contiguous().float(), v_alpha.contiguous().float(), render_threads())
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
