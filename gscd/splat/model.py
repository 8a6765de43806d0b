"""The 3D Gaussian model: parameters in their optimised (unconstrained) form, initialisers, and a
render helper that activates them and calls `gscd.splat.render.rasterize`.

Parameterisation (the INRIA / gsplat convention, so PLY files and gsplat interoperate):
- ``means`` (N, 3) world positions (normalised world frame of the `sfm` stage).
- ``quats`` (N, 4) rotations as quaternions **w, x, y, z**, not necessarily unit (normalised on use).
- ``log_scales`` (N, 3) natural log of the per-axis standard deviations.
- ``logit_opacities`` (N,) logit of the opacity in (0, 1).
- ``sh`` (N, K, 3) real spherical-harmonic colour coefficients, K = (degree + 1)^2, ``sh[:, 0]``
  the DC term; colour = 0.5 + SH(view dir), so a DC-only model of colour c has
  ``sh[:, 0] = (c - 0.5) / SH_C0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

SH_C0 = 0.28209479177387814
"""Value of the degree-0 real spherical harmonic, Y_0^0 = 1 / (2 sqrt(pi))."""

ARRAY_KEYS = ("means", "quats", "log_scales", "logit_opacities", "sh")
"""Keys of the `model` arrays artifact of the `train` stage (docs/architecture.md)."""

PARAM_KEYS = ("means", "quats", "log_scales", "logit_opacities", "sh0", "shN")
"""Keys of the optimised parameter dict (`Gaussians.to_params`): ``sh`` is split into the DC band
``sh0`` (N, 1, 3) and the higher bands ``shN`` (N, K-1, 3), which take different learning rates."""


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Colours in [0, 1] (..., 3) -> DC coefficients (..., 3) that render as those colours."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    """Inverse of `rgb_to_sh_dc`."""
    return dc * SH_C0 + 0.5


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree``: (degree + 1)^2."""
    if not 0 <= degree <= 4:
        raise ValueError(f"sh degree: expected 0..4, got {degree}")
    return (degree + 1) ** 2


def sh_degree_from_bases(k: int) -> int:
    """Inverse of `num_sh_bases`; ValueError when ``k`` is not a square in 1..25."""
    d = int(round(np.sqrt(k))) - 1
    if d < 0 or (d + 1) ** 2 != k or d > 4:
        raise ValueError(f"sh: {k} coefficients per channel is not (degree+1)^2 for a degree 0..4")
    return d


@dataclass
class Gaussians:
    """A set of N 3D Gaussians (torch tensors on one device, float32)."""

    means: torch.Tensor
    """(N, 3) centres in world coordinates."""
    quats: torch.Tensor
    """(N, 4) rotations, quaternion w, x, y, z (unnormalised)."""
    log_scales: torch.Tensor
    """(N, 3) log standard deviations along the rotated axes."""
    logit_opacities: torch.Tensor
    """(N,) logit of the opacity."""
    sh: torch.Tensor
    """(N, K, 3) SH colour coefficients, K = (sh_degree + 1)^2, ``sh[:, 0]`` = DC."""

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expect = {
            "means": (n, 3),
            "quats": (n, 4),
            "log_scales": (n, 3),
            "logit_opacities": (n,),
        }
        for name, shape in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"Gaussians.{name}: expected shape {shape}, got {tuple(t.shape)}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"Gaussians.sh: expected shape ({n}, K, 3), got {tuple(self.sh.shape)}")
        sh_degree_from_bases(self.sh.shape[1])

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        """Largest SH degree the coefficients hold."""
        return sh_degree_from_bases(self.sh.shape[1])

    # ---- activated views -------------------------------------------------------------------
    def unit_quats(self) -> torch.Tensor:
        """(N, 4) normalised quaternions (w, x, y, z)."""
        return torch.nn.functional.normalize(self.quats, dim=-1)

    def scales(self) -> torch.Tensor:
        """(N, 3) standard deviations."""
        return torch.exp(self.log_scales)

    def opacities(self) -> torch.Tensor:
        """(N,) opacities in (0, 1)."""
        return torch.sigmoid(self.logit_opacities)

    # ---- conversion ------------------------------------------------------------------------
    def detach(self) -> "Gaussians":
        """A copy with detached, cloned tensors."""
        return Gaussians(*(getattr(self, k).detach().clone() for k in ARRAY_KEYS))

    def to(self, device) -> "Gaussians":
        return Gaussians(*(getattr(self, k).to(device) for k in ARRAY_KEYS))

    def subset(self, idx) -> "Gaussians":
        """Gaussians ``idx`` (index tensor/array or boolean mask) as a new set."""
        idx = torch.as_tensor(np.asarray(idx)) if not torch.is_tensor(idx) else idx
        return Gaussians(*(getattr(self, k)[idx] for k in ARRAY_KEYS))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The `model` arrays artifact: float32 numpy arrays keyed as `ARRAY_KEYS`."""
        return {k: getattr(self, k).detach().cpu().numpy().astype(np.float32, copy=True) for k in ARRAY_KEYS}

    def to_params(self, device=None) -> dict[str, torch.nn.Parameter]:
        """Trainable leaf copies keyed as `PARAM_KEYS` (contiguous, on ``device``; None: same)."""
        t = {"means": self.means, "quats": self.quats, "log_scales": self.log_scales,
             "logit_opacities": self.logit_opacities, "sh0": self.sh[:, :1], "shN": self.sh[:, 1:]}
        return {k: torch.nn.Parameter(v.detach().clone().to(device).contiguous()) for k, v in t.items()}

    @classmethod
    def from_params(cls, params) -> "Gaussians":
        """Inverse of `to_params`, keeping the autograd graph (detach the result for a snapshot)."""
        return cls(params["means"], params["quats"], params["log_scales"], params["logit_opacities"],
                   torch.cat([params["sh0"], params["shN"]], dim=1))

    @classmethod
    def from_arrays(cls, arrays, device="cpu") -> "Gaussians":
        """Inverse of `to_arrays`; accepts any mapping of array-likes (numpy, zarr).

        Raises ValueError naming a missing key or a wrong shape.
        """
        missing = [k for k in ARRAY_KEYS if k not in arrays]
        if missing:
            raise ValueError(f"model arrays: missing key(s) {missing}; expected {list(ARRAY_KEYS)}")
        tensors = [torch.as_tensor(np.asarray(arrays[k], dtype=np.float32), device=device) for k in ARRAY_KEYS]
        return cls(*tensors)

    # ---- initialisers ----------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        xyz: np.ndarray,
        rgb: np.ndarray,
        sh_degree: int = 3,
        init_opacity: float = 0.1,
        init_scale: float = 1.0,
        knn: int = 3,
        seed: int = 0,
    ) -> "Gaussians":
        """Isotropic Gaussians at points (gsplat's ``init_type="sfm"``).

        xyz: (N, 3) positions; rgb: (N, 3) colours, uint8 (0..255) or float in [0, 1].
        Each scale is ``init_scale`` times the RMS distance to the ``knn`` nearest other points;
        rotations are random (seeded), opacities ``init_opacity``, higher SH bands zero.
        """
        from scipy.spatial import cKDTree

        xyz = np.asarray(xyz, dtype=np.float64)
        rgb = np.asarray(rgb)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] < 2:
            raise ValueError(f"init points: expected xyz of shape (N>=2, 3), got {xyz.shape}")
        if rgb.shape != xyz.shape:
            raise ValueError(f"init colours: expected shape {xyz.shape} matching xyz, got {rgb.shape}")
        if not np.all(np.isfinite(xyz)):
            raise ValueError("init points: xyz has non-finite values")
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f"init_opacity: expected a value in (0, 1), got {init_opacity}")
        rgb = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
        k = min(knn, xyz.shape[0] - 1)
        dist, _ = cKDTree(xyz).query(xyz, k=k + 1)  # column 0 is the point itself
        rms = np.sqrt(np.mean(dist[:, 1:] ** 2, axis=1))
        # Duplicate points give zero distance; floor them so log stays finite.
        positive = rms[rms > 0]
        floor = (np.median(positive) if positive.size else 1.0) * 1e-2
        rms = np.maximum(rms, floor) * init_scale
        return cls._build(xyz, rgb, np.log(rms), sh_degree, init_opacity, seed)

    @classmethod
    def random_in_box(
        cls,
        n: int,
        lo,
        hi,
        sh_degree: int = 3,
        init_opacity: float = 0.1,
        init_scale: float = 1.0,
        seed: int = 0,
    ) -> "Gaussians":
        """``n`` Gaussians uniform in the axis-aligned box [lo, hi] with random colours, for scenes
        where poses are known but no points exist (gsplat's ``init_type="random"``).

        Scales follow `from_points` (kNN distances of the sampled points).
        """
        lo = np.asarray(lo, dtype=np.float64).reshape(3)
        hi = np.asarray(hi, dtype=np.float64).reshape(3)
        if n < 2:
            raise ValueError(f"random init: expected n >= 2 Gaussians, got {n}")
        if not np.all(hi > lo):
            raise ValueError(f"random init: box hi {hi.tolist()} must exceed lo {lo.tolist()} on every axis")
        rng = np.random.default_rng(seed)
        xyz = lo + rng.random((n, 3)) * (hi - lo)
        rgb = rng.random((n, 3))
        return cls.from_points(xyz, rgb, sh_degree, init_opacity, init_scale, seed=seed + 1)

    @classmethod
    def _build(cls, xyz, rgb, log_scale, sh_degree, init_opacity, seed) -> "Gaussians":
        n = xyz.shape[0]
        gen = torch.Generator().manual_seed(int(seed))
        quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
        sh = torch.zeros(n, num_sh_bases(sh_degree), 3)
        sh[:, 0] = rgb_to_sh_dc(torch.as_tensor(rgb, dtype=torch.float32))
        logit = float(np.log(init_opacity / (1.0 - init_opacity)))
        return cls(
            means=torch.as_tensor(xyz, dtype=torch.float32),
            quats=quats,
            log_scales=torch.as_tensor(log_scale, dtype=torch.float32)[:, None].repeat(1, 3),
            logit_opacities=torch.full((n,), logit),
            sh=sh,
        )


def quats_to_rotmats(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions w, x, y, z (normalised here) -> (N, 3, 3) rotation matrices."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*quats.shape[:-1], 3, 3)


def render(
    g: Gaussians,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    sh_degree: int | None = None,
    **kw,
):
    """Render ``g`` at C cameras through `gscd.splat.render.rasterize` with activated parameters.

    viewmats: (C, 4, 4) world-to-camera; Ks: (C, 3, 3) in the +0.5 pixel convention.
    ``sh_degree``: SH bands to use (None: all the model holds; 0 for view-independent colour).
    Other keyword arguments (``render_mode``, ``backgrounds``, ``near_plane``, ``backend``, ...)
    pass through. Returns rasterize's ``(colors (C, H, W, X), alphas (C, H, W, 1), meta)``.
    """
    from gscd.splat.render import rasterize

    assert viewmats.ndim == 3 and viewmats.shape[1:] == (4, 4), f"viewmats: (C,4,4), got {tuple(viewmats.shape)}"
    assert Ks.ndim == 3 and Ks.shape[1:] == (3, 3), f"Ks: (C,3,3), got {tuple(Ks.shape)}"
    degree = g.sh_degree if sh_degree is None else min(int(sh_degree), g.sh_degree)
    return rasterize(
        means=g.means,
        quats=g.unit_quats(),
        scales=g.scales(),
        opacities=g.opacities(),
        colors=g.sh[:, : num_sh_bases(degree)],
        viewmats=viewmats,
        Ks=Ks,
        width=int(width),
        height=int(height),
        sh_degree=degree,
        **kw,
    )
