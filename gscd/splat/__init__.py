"""3D Gaussian splatting: model, PLY I/O, differentiable renderers and training.

Kept light on purpose (importing ``gscd.splat`` loads no torch extension): use
``gscd.splat.render.rasterize`` for rendering and ``gscd.splat.transforms`` for rigid
transforms of Gaussian subsets. See docs/renderer.md.
"""
