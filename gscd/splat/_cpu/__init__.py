"""Compiled CPU backend: projection, binning and tile rasterizer (see ``fused``).

Re-exports the public pieces of ``fused`` so that callers use ``gscd.splat._cpu`` only.
"""

from .fused import bin_cpu, build_error, load_extension, project_cpu, rasterize_cpu

__all__ = ["bin_cpu", "build_error", "load_extension", "project_cpu", "rasterize_cpu"]
