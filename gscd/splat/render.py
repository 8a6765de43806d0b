"""The one Gaussian-splatting render function and its backend choice.

``rasterize`` mirrors the subset of gsplat 1.5 ``rasterization()`` that gscd needs, in
"classic" mode with ``packed=False``. Backends:

- ``gsplat``: gsplat 1.5.x on CUDA tensors (optional ``cuda`` extra);
- ``cpu``: a compiled C++ tile rasterizer with a hand-written backward (``_cpu``), built on
  first use with torch's cpp_extension and cached per machine;
- ``torch``: a pure-PyTorch reference (``_torch_ref``), the oracle and the fallback.

``torch`` uses the PyTorch projection/binning (``projection``) and autograd; ``cpu`` uses
their compiled twins with hand-written backwards (``_cpu.project_cpu``/``bin_cpu``, same
maths), falling back to the PyTorch projection only when ``Ks`` requires grad. Gradients
reach means, quats, scales, opacities, colours/SH and viewmats on both.
"""

from __future__ import annotations

import functools
import importlib.util
import warnings

import torch

from . import projection as proj

BACKENDS = ("cpu", "torch", "gsplat")
RENDER_MODES = ("RGB", "ED", "RGB+ED")


@functools.lru_cache(maxsize=1)
def _gsplat_importable() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def available_backends() -> list[str]:
    """Backends usable in this process, fastest first (``cpu`` only if its extension loads)."""
    out = []
    if _gsplat_importable() and torch.cuda.is_available():
        out.append("gsplat")
    from . import _cpu

    if _cpu.load_extension() is not None:
        out.append("cpu")
    out.append("torch")
    return out


def resolve_backend(name: str = "auto", device: torch.device | str | None = None) -> str:
    """Turn a backend request into the backend that will actually run.

    name: "auto" | "cpu" | "torch" | "gsplat". "auto" picks gsplat when it is importable, CUDA
    is available and ``device`` (the tensors' device; None = unknown) is CUDA or None, else
    cpu if its extension builds, else torch. "cpu" falls back to "torch" with a warning when
    the extension cannot be built. "gsplat" without gsplat or CUDA raises ValueError.
    The returned name is what belongs in a cache key.
    """
    if name not in ("auto",) + BACKENDS:
        raise ValueError(f"backend: expected one of auto, {', '.join(BACKENDS)}; got {name!r}")
    on_cuda = device is None or torch.device(device).type == "cuda"
    if name == "gsplat" or (name == "auto" and on_cuda and torch.cuda.is_available()):
        if _gsplat_importable() and torch.cuda.is_available():
            return "gsplat"
        if name == "gsplat":
            raise ValueError(
                "backend='gsplat' needs the gsplat package (pip install 'gscd[cuda]') and a CUDA "
                f"device; gsplat importable={_gsplat_importable()}, cuda={torch.cuda.is_available()}"
            )
    if name == "torch":
        return "torch"
    if device is not None and torch.device(device).type != "cpu":
        return "torch"
    from . import _cpu

    if _cpu.load_extension() is not None:
        return "cpu"
    if name == "cpu":
        warnings.warn(
            f"backend='cpu': the C++ extension could not be built ({_cpu.build_error()}); "
            "using the slower pure-PyTorch renderer",
            RuntimeWarning,
            stacklevel=2,
        )
    return "torch"


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                  render_mode, sh_degree, backgrounds) -> None:
    N = means.shape[0] if means.ndim == 2 else -1
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means: expected (N,3), got {tuple(means.shape)}")
    for arr, what, shape in ((quats, "quats", (N, 4)), (scales, "scales", (N, 3)),
                             (opacities, "opacities", (N,))):
        if tuple(arr.shape) != shape:
            raise ValueError(f"{what}: expected {shape}, got {tuple(arr.shape)}")
    if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4):
        raise ValueError(f"viewmats: expected (C,4,4), got {tuple(viewmats.shape)}")
    C = viewmats.shape[0]
    if tuple(Ks.shape) != (C, 3, 3):
        raise ValueError(f"Ks: expected ({C},3,3) to match viewmats, got {tuple(Ks.shape)}")
    if sh_degree is None:
        if colors.ndim != 2 or colors.shape[0] != N:
            raise ValueError(f"colors: expected (N,D) with N={N} (sh_degree=None), got {tuple(colors.shape)}")
    elif colors.ndim != 3 or colors.shape[0] != N or colors.shape[2] != 3:
        raise ValueError(f"colors: expected SH coefficients (N,K,3) with N={N}, got {tuple(colors.shape)}")
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode: expected one of {RENDER_MODES}, got {render_mode!r}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width/height: expected positive sizes, got {width}x{height}")
    if backgrounds is not None:
        if render_mode == "ED":
            raise ValueError("backgrounds: not used with render_mode='ED' (depth has no background)")
        D = 3 if sh_degree is not None else colors.shape[1]
        if tuple(backgrounds.shape) != (C, D):
            raise ValueError(f"backgrounds: expected ({C},{D}), got {tuple(backgrounds.shape)}")
    for arr, what in ((means, "means"), (quats, "quats"), (scales, "scales"),
                      (opacities, "opacities"), (colors, "colors"), (viewmats, "viewmats"), (Ks, "Ks")):
        if not arr.is_floating_point():
            raise ValueError(f"{what}: expected a floating-point tensor, got {arr.dtype}")


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    backgrounds: torch.Tensor | None = None,
    render_mode: str = "RGB",
    sh_degree: int | None = None,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Render N Gaussians into C pinhole cameras (gsplat 1.5 ``rasterization`` semantics).

    means (N,3); quats (N,4) wxyz, any norm; scales (N,3) positive (not log); opacities (N,)
    in [0,1] (not logit); colors (N,D) or SH coefficients (N,K,3) with ``sh_degree``;
    viewmats (C,4,4) world-to-camera, OpenCV axes; Ks (C,3,3) with pixel centres at +0.5;
    backgrounds (C,D) added behind the colour channels; render_mode "RGB" | "ED" | "RGB+ED"
    (ED = expected depth sum(w z)/sum(w), 0 where alpha is 0, as the last channel).

    Returns (colors (C,H,W,X) float32 with X = D, 1 or D+1; alphas (C,H,W,1); meta) where
    meta holds ``radii`` (C,N,2) int32, ``means2d`` (C,N,2) (grad retained when it requires
    grad: the densification signal), ``depths`` (C,N), ``conics`` (C,N,3), ``opacities``
    (C,N), ``width``, ``height``, ``n_cameras``, ``tile_size``, ``gaussian_ids`` = None and
    ``backend`` (the one that ran). Differentiable w.r.t. all Gaussian inputs and viewmats.
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                  render_mode, sh_degree, backgrounds)
    width, height = int(width), int(height)
    name = resolve_backend(backend, means.device)
    if name == "gsplat":
        from ._gsplat import rasterize_gsplat

        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                near_plane=near_plane, far_plane=far_plane, backgrounds=backgrounds,
                                render_mode=render_mode, sh_degree=sh_degree)

    C, N = viewmats.shape[0], means.shape[0]
    # The compiled projection/binning has no gradient for Ks: use the PyTorch one if asked.
    fused = name == "cpu" and not Ks.requires_grad
    if fused:
        from ._cpu import bin_cpu, project_cpu

        p = project_cpu(means, quats, scales, opacities, viewmats, Ks, width, height,
                        near_plane=near_plane, far_plane=far_plane)
    else:
        p = proj.project_gaussians(means, quats, scales, opacities, viewmats, Ks, width, height,
                                   near_plane=near_plane, far_plane=far_plane)
    if render_mode == "ED":  # depth only: the colours (and their SH evaluation) are not needed
        feats = p.depths[..., None]
    else:
        if sh_degree is None:
            feats = colors[None].expand(C, N, colors.shape[1])
        else:
            # Camera centre from the inverse pose (differentiable in viewmats): c = -R^T t.
            R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
            campos = -(R.transpose(1, 2) @ t[..., None])[..., 0]
            dirs = means[None] - campos[:, None]
            feats = proj.eval_sh(sh_degree, colors[None].expand(C, *colors.shape), dirs)
        if render_mode == "RGB+ED":
            feats = torch.cat([feats, p.depths[..., None]], dim=-1)
    feats = feats.contiguous()
    opac = opacities[None].expand(C, N).contiguous()
    bins = (bin_cpu if fused else proj.bin_gaussians)(p.means2d, p.radii, p.depths, width, height)
    if p.means2d.requires_grad:
        p.means2d.retain_grad()

    if name == "cpu":
        from ._cpu import rasterize_cpu

        render, alphas = rasterize_cpu(p.means2d, p.conics, feats, opac, bins, width, height,
                                       radii=p.radii)
    else:
        from ._torch_ref import rasterize_torch

        render, alphas = rasterize_torch(p.means2d, p.conics, feats, opac, bins, width, height)

    if render_mode != "RGB":
        depth = render[..., -1:] / alphas.clamp_min(1e-10)
        render = render[..., :-1]
    if backgrounds is not None:
        render = render + (1.0 - alphas) * backgrounds[:, None, None, :]
    if render_mode != "RGB":
        render = torch.cat([render, depth], dim=-1) if render_mode == "RGB+ED" else depth
    meta = {
        "radii": p.radii,
        "means2d": p.means2d,
        "depths": p.depths,
        "conics": p.conics,
        "opacities": opac,
        "width": width,
        "height": height,
        "n_cameras": C,
        "tile_size": proj.TILE_SIZE,
        "gaussian_ids": None,
        "backend": name,
    }
    return render, alphas, meta
