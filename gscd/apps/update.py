"""Fast sparse-view 3DGS update (paper VI.C): bring the pre-change model to the post-change scene.

1. `edit_model`: the Gaussians inside each moved object's 3D mask are moved by its refined pose
   change; those of removed objects are deleted.
2. `reveal_candidates` / `duplicate`: the space a moved or removed object used to fill is now
   visible (the table under it, the wall behind it). The Gaussians *near* that space (within
   ``reveal_radius`` of the object's old 3D mask, outside every object) are similar in position
   and colour to the missing surface, so copies of them initialise the fill-in.
   `inserted_gaussians` adds Gaussians at the nodes of each inserted object's 3D mask.
3. `optimise_new`: every pre-trained Gaussian is frozen (rendered but never written; they are
   kept outside the optimiser); only the new ones are optimised on the post-change detection
   views, ``iterations`` steps (paper: 1000) with the adaptive density control of
   `gscd.splat.strategy` every ``refine_every`` steps (paper: 100) acting on the new ones only.
4. `region_scores`: PSNR / SSIM inside the move-in and move-out regions of evaluation views.

All poses and points are in the normalised world frame of the `sfm` stage.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from gscd.splat.losses import photometric_loss, psnr, ssim
from gscd.splat.model import Gaussians, num_sh_bases, render, rgb_to_sh_dc
from gscd.splat.strategy import DensifyConfig, DensifyStrategy
from gscd.splat.train import adam_optimizers
from gscd.splat.transforms import apply_rigid


@dataclass
class UpdateParams:
    iterations: int = 1000
    """Optimisation steps of the new Gaussians, one detection view each (paper: 1000)."""
    refine_every: int = 100
    """Clone / split / prune the new Gaussians every this many steps (paper: 100)."""
    reveal_radius: float = 0.03
    """Pre-trained Gaussians within this distance (normalised units) of a moved / removed
    object's old 3D mask, and outside every object, are duplicated."""
    max_duplicates: int = 20_000
    """Cap on the duplicated Gaussians (the nearest to the revealed space are kept)."""
    inserted_max: int = 5_000
    """Cap on the Gaussians added per inserted object (a seeded subsample of its mask nodes)."""
    init_opacity: float = 0.1
    """Opacity of the Gaussians added for inserted objects."""
    lr_means: float = 1.6e-4
    """Adam learning rate of the new means, times the scene scale."""
    lr_scales: float = 5e-3
    """Adam learning rate of the new log scales."""
    lr_quats: float = 1e-3
    """Adam learning rate of the new quaternions."""
    lr_opacities: float = 5e-2
    """Adam learning rate of the new logit opacities."""
    lr_sh0: float = 2.5e-3
    """Adam learning rate of the new DC colours."""
    lr_shN: float = 2.5e-3 / 20
    """Adam learning rate of the new higher SH bands."""
    ssim_lambda: float = 0.2
    """Loss = (1 - l) L1 + l (1 - SSIM)."""
    grow_grad2d: float = 2e-4
    """Densification gradient threshold (as in training)."""
    prune_opacity: float = 0.005
    """New Gaussians below this opacity are pruned at each refinement."""
    max_new: int = 60_000
    """Cap on the new Gaussians during densification (0: none)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Background colour (RGB in [0, 1]); must match the pre-change training."""
    backend: str = "auto"
    """Renderer backend (gscd.splat.render.rasterize)."""
    seed: int = 0
    """Seed of the view order, the subsamples and the split samples."""

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.refine_every < 1:
            raise ValueError(f"update: iterations >= 0 and refine_every >= 1 expected, got {self.iterations}, {self.refine_every}")
        if not self.reveal_radius >= 0:
            raise ValueError(f"update.reveal_radius: expected >= 0, got {self.reveal_radius}")


# ---- 1. move / delete ----------------------------------------------------------------------------
def _check_mask(m, n: int, what: str) -> np.ndarray:
    m = np.asarray(m)
    if m.shape != (n,) or m.dtype != bool:
        raise ValueError(f"{what}: expected a ({n},) bool mask over the Gaussians, got {m.shape} {m.dtype}")
    return m


def edit_model(g: Gaussians, moved_masks: Sequence[np.ndarray], dTs: np.ndarray,
               removed_masks: Sequence[np.ndarray] = ()) -> tuple[Gaussians, np.ndarray]:
    """Move object k's Gaussians (``moved_masks[k]`` (N,) bool) by ``dTs[k]`` (4, 4) and delete the
    Gaussians of removed objects (``removed_masks``, (N,) bool each).

    Returns (edited model (N', ...), kept (N',) int64 indices into ``g``); a Gaussian in several
    moved masks moves with the first.
    """
    n = len(g)
    dTs = np.asarray(dTs, np.float64).reshape(-1, 4, 4)
    if len(dTs) != len(moved_masks):
        raise ValueError(f"edit_model: {len(moved_masks)} moved masks but {len(dTs)} pose changes")
    taken = np.zeros(n, bool)
    means, quats = g.means.detach(), g.quats.detach()
    for k, (m, T) in enumerate(zip(moved_masks, dTs)):
        m = _check_mask(m, n, f"moved_masks[{k}]") & ~taken
        taken |= m
        means, quats = apply_rigid(means, quats, torch.as_tensor(T, dtype=torch.float64), torch.from_numpy(m))
    drop = np.zeros(n, bool)
    for k, m in enumerate(removed_masks):
        drop |= _check_mask(m, n, f"removed_masks[{k}]")
    drop &= ~taken
    keep = np.flatnonzero(~drop).astype(np.int64)
    moved = Gaussians(means.float(), quats.float(), g.log_scales.detach(), g.logit_opacities.detach(), g.sh.detach())
    return moved.subset(keep).detach(), keep


# ---- 2. new Gaussians -----------------------------------------------------------------------------
def reveal_candidates(means: np.ndarray, old_regions: Sequence[np.ndarray], radius: float,
                      exclude: np.ndarray | None = None, max_count: int = 0) -> np.ndarray:
    """Gaussians near the space objects left.

    Args:
        means: (N, 3) means of the (pre-change, unedited) model.
        old_regions: R point sets (M_r, 3): the old 3D masks (e.g. occupied voxel nodes) of the
            moved and removed objects.
        radius: largest distance of a selected mean to a region point.
        exclude: (N,) bool Gaussians never selected (those of the objects themselves).
        max_count: keep at most this many, the nearest first (0: all).
    Returns:
        (G,) int64 sorted indices into ``means``.
    """
    from scipy.spatial import cKDTree

    means = np.asarray(means, np.float64)
    assert means.ndim == 2 and means.shape[1] == 3, means.shape
    regions = [np.asarray(r, np.float64).reshape(-1, 3) for r in old_regions]
    regions = [r for r in regions if len(r)]
    if not regions or len(means) == 0:
        return np.zeros(0, np.int64)
    dist, _ = cKDTree(np.concatenate(regions)).query(means, k=1, distance_upper_bound=radius * (1 + 1e-12) + 1e-12)
    near = np.isfinite(dist)
    if exclude is not None:
        near &= ~_check_mask(exclude, len(means), "exclude")
    idx = np.flatnonzero(near)
    if max_count and len(idx) > max_count:
        idx = idx[np.argsort(dist[idx], kind="stable")[:max_count]]
    return np.sort(idx).astype(np.int64)


def duplicate(g: Gaussians, idx: np.ndarray) -> Gaussians:
    """Copies (cloned tensors, same values) of Gaussians ``idx`` (G,) of ``g``."""
    return g.subset(torch.as_tensor(np.asarray(idx, np.int64))).detach()


def inserted_gaussians(points: np.ndarray, spacing: float, sh_degree: int, max_count: int = 5000,
                       init_opacity: float = 0.1, seed: int = 0) -> Gaussians:
    """Isotropic grey Gaussians of std ``spacing`` at (a seeded subsample of) the nodes (M, 3) of an
    inserted object's 3D mask; colours are learnt from the post views."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("inserted_gaussians: the object's 3D mask has no occupied nodes")
    if not spacing > 0:
        raise ValueError(f"inserted_gaussians: spacing must be > 0, got {spacing}")
    if max_count and len(pts) > max_count:
        pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), max_count, replace=False))]
    n = len(pts)
    sh = torch.zeros(n, num_sh_bases(sh_degree), 3)
    sh[:, 0] = rgb_to_sh_dc(torch.full((n, 3), 0.5))
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    return Gaussians(torch.as_tensor(pts, dtype=torch.float32), quats, torch.full((n, 3), math.log(spacing)),
                     torch.full((n,), math.log(init_opacity / (1 - init_opacity))), sh)


def concat(*gs: Gaussians) -> Gaussians:
    """Gaussian sets joined in order (same SH degree)."""
    return Gaussians(*(torch.cat([getattr(g, k) for g in gs]) for k in ("means", "quats", "log_scales", "logit_opacities", "sh")))


# ---- 3. optimise the new ones ---------------------------------------------------------------------
@dataclass
class OptimiseResult:
    new: Gaussians
    """The optimised new Gaussians (N_new after densification), detached, CPU."""
    log: list[dict] = field(default_factory=list)
    """One row per 50 steps: step, view, loss, psnr, n_new, cloned, split, pruned."""
    seconds: float = 0.0
    """Wall time of the optimisation loop."""


def _new_part_meta(meta: dict, n_frozen: int) -> dict:
    """The slice of the renderer's meta that belongs to the new Gaussians (those after the first
    ``n_frozen``), in the shape `DensifyStrategy` reads: ``means2d`` (C, N_new, 2) with its
    ``.grad``, ``radii`` (C, N_new, 2)."""
    m2d = meta["means2d"]
    part = m2d.detach()[..., n_frozen:, :].clone()
    if m2d.grad is not None:
        part.grad = m2d.grad[..., n_frozen:, :].clone()
    return {"means2d": part, "radii": meta["radii"][..., n_frozen:, :]}


def optimise_new(frozen: Gaussians, new: Gaussians, images: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor,
                 width: int, height: int, scene_scale: float, params: UpdateParams = UpdateParams(),
                 progress: Callable[..., Iterable] | None = None) -> OptimiseResult:
    """Optimise only ``new`` against V post-change views while ``frozen`` renders unchanged.

    Args:
        frozen: the edited pre-trained Gaussians (never modified: they stay out of the optimiser).
        new: the duplicates and inserted-object Gaussians (initial values).
        images: (V, H, W, 3) float in [0, 1]. viewmats: (V, 4, 4). Ks: (V, 3, 3) at W x H.
        scene_scale: the training scene scale (learning rate of means, densification scales).
    """
    V = images.shape[0]
    assert images.shape == (V, height, width, 3) and viewmats.shape == (V, 4, 4) and Ks.shape == (V, 3, 3), (
        tuple(images.shape), tuple(viewmats.shape), tuple(Ks.shape))
    if frozen.sh.shape[1] != new.sh.shape[1]:
        raise ValueError(f"optimise_new: SH bands differ (frozen {frozen.sh.shape[1]}, new {new.sh.shape[1]})")
    t0 = time.perf_counter()
    fz = frozen.detach()
    n_frozen = len(fz)
    P, opts, _ = adam_optimizers(new, params, scene_scale)
    cfg = DensifyConfig(refine_start=0, refine_stop=max(params.iterations, 1), refine_every=params.refine_every,
                        reset_every=max(params.iterations, 1), grow_grad2d=params.grow_grad2d,
                        prune_opacity=params.prune_opacity, max_gaussians=params.max_new, seed=params.seed)
    strategy = DensifyStrategy(cfg, scene_scale)
    bg = torch.tensor([params.background], dtype=torch.float32)
    rng = np.random.default_rng(params.seed)
    order: list[int] = []
    log: list[dict] = []
    counts = {"cloned": 0, "split": 0, "pruned": 0}
    steps: Iterable[int] = range(params.iterations)
    if progress is not None:
        steps = progress(steps, total=params.iterations, desc=f"3DGS update {width}x{height}")
    for step in steps:
        if not order:
            order = rng.permutation(V).tolist()
        i = order.pop()
        if P["means"].shape[0] == 0:
            break
        g = concat(fz, Gaussians.from_params(P))
        rgb, _, meta = render(g, viewmats[i:i + 1], Ks[i:i + 1], width, height, backgrounds=bg, backend=params.backend)
        strategy.step_pre_backward(meta)
        loss, _ = photometric_loss(rgb[0], images[i], params.ssim_lambda)
        loss.backward()
        for opt in opts.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        edits = strategy.step_post_backward(P, opts, _new_part_meta(meta, n_frozen), step, width, height)
        for k in counts:
            counts[k] += edits[k]
        if step % 50 == 0 or step == params.iterations - 1:
            mse = float(((rgb[0].detach().clamp(0, 1) - images[i]) ** 2).mean())
            log.append({"step": step, "view": int(i), "loss": float(loss.detach()),
                        "psnr": 10 * math.log10(1 / max(mse, 1e-12)), "n_new": int(P["means"].shape[0]), **counts})
    out = Gaussians.from_params({k: p.detach() for k, p in P.items()})
    return OptimiseResult(out, log, time.perf_counter() - t0)


# ---- 4. evaluation -------------------------------------------------------------------------------
def region_scores(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """PSNR (dB) and SSIM of (H, W, 3) float [0, 1] images inside an (H, W) bool region:
    MSE pooled over the region's pixels; SSIM map (11x11 Gaussian window) averaged over it.
    (nan, nan) for an empty region."""
    pred, target, mask = np.asarray(pred, np.float64), np.asarray(target, np.float64), np.asarray(mask, bool)
    assert pred.shape == target.shape and pred.shape[:2] == mask.shape and pred.shape[2] == 3, (pred.shape, target.shape, mask.shape)
    if not mask.any():
        return float("nan"), float("nan")
    p = psnr(pred[mask], target[mask])
    s = float(ssim(torch.as_tensor(pred, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32),
                   mask=torch.as_tensor(mask)))
    return float(p), s


@torch.no_grad()
def evaluate_regions(models: dict[str, Gaussians], images: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor,
                     width: int, height: int, regions: dict[str, np.ndarray], background=(0.0, 0.0, 0.0),
                     backend: str = "auto") -> list[dict]:
    """Per model, view and region: {"model", "view", "region", "pixels", "psnr", "ssim"} rows.

    images (V, H, W, 3) float [0, 1]; regions: name -> (V, H, W) bool (e.g. "move_in", "move_out").
    """
    bg = torch.tensor([background], dtype=torch.float32)
    rows = []
    for name, g in models.items():
        for v in range(images.shape[0]):
            rgb, _, _ = render(g, viewmats[v:v + 1], Ks[v:v + 1], width, height, backgrounds=bg, backend=backend)
            pred = rgb[0].clamp(0, 1).numpy()
            for region, masks in regions.items():
                m = np.asarray(masks[v], bool)
                p, s = region_scores(pred, images[v].numpy(), m)
                rows.append({"model": name, "view": v, "region": region, "pixels": int(m.sum()), "psnr": p, "ssim": s})
    return rows


def summarise(rows: list[dict]) -> dict:
    """{model: {region: {"psnr": mean over views with a non-empty region, "ssim": ..., "views": n}}}."""
    out: dict = {}
    for r in rows:
        if r["pixels"] == 0:
            continue
        out.setdefault(r["model"], {}).setdefault(r["region"], []).append((r["psnr"], r["ssim"]))
    return {m: {reg: {"psnr": float(np.mean([a for a, _ in v])), "ssim": float(np.mean([b for _, b in v])), "views": len(v)}
                for reg, v in regs.items()} for m, regs in out.items()}
