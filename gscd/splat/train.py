"""3DGS training on posed images (step 2 of the method): the reference recipe of gsplat's
``simple_trainer`` / splatfacto, with iteration count and resolution sized for CPUs.

``train_gaussians`` takes images, cameras (`gscd.cameras.CameraSet`) and initial points and returns
the trained `Gaussians`, a log (one dict per logged step) and metrics including PSNR on held-out
pre-change views (every ``holdout_every``-th view is never trained on).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import numpy as np
import torch

from gscd.cameras import CameraSet, camera_center
from gscd.splat.losses import photometric_loss, psnr, ssim
from gscd.splat.model import Gaussians, render
from gscd.splat.strategy import DensifyConfig, DensifyStrategy

REFERENCE_ITERATIONS = 30_000
"""Length of the reference schedule that step-valued defaults are scaled from."""


@dataclass
class TrainConfig:
    """3DGS training settings. Step-valued fields left at None are the reference (30k-step)
    values scaled to ``iterations``."""

    iterations: int = 1200
    """Optimisation steps (one training view per step). Reference: 30000; 1200 is sized for a
    CPU (demo, 52 views at 320x240 with coarse_fraction 0.6: 28.7 dB held-out, ~270 s CPU)."""
    resolution_scale: float = 1.0
    """Images and intrinsics are resized by this factor before training (0.5: 320x240 inputs
    train at 160x120). Held-out PSNR is always measured at the native size, the one
    downstream renders use."""
    coarse_fraction: float = 0.6
    """The first this fraction of the steps trains at ``coarse_scale`` x ``resolution_scale``
    (coarse-to-fine, like splatfacto's resolution schedule): cheaper steps while the geometry
    and densification settle, full detail afterwards (0: all steps at ``resolution_scale``)."""
    coarse_scale: float = 0.5
    """Resolution factor of the coarse steps, relative to ``resolution_scale``."""
    sh_degree: int = 3
    """Largest spherical-harmonic degree of the colours (0..3)."""
    sh_degree_every: int | None = None
    """Steps between SH degree increases (reference 1000 of 30000; None: scaled)."""
    n_random: int = 20_000
    """Gaussians of the random initialisation (used only when no initial points are given)."""
    random_extent: float = 1.0
    """Half-size of the random-initialisation cube, in units of the scene scale, around the
    centroid of the training cameras."""
    init_opacity: float = 0.1
    """Initial opacity of every Gaussian."""
    init_scale: float = 1.0
    """Initial scales are this times the RMS distance to the 3 nearest initial points."""
    lr_means: float = 1.6e-4
    """Adam learning rate of the means, times the scene scale; decays exponentially."""
    lr_means_final_factor: float = 0.01
    """The means learning rate ends at this fraction of its start (1.6e-4 -> 1.6e-6)."""
    lr_scales: float = 5e-3
    """Adam learning rate of the log scales."""
    lr_quats: float = 1e-3
    """Adam learning rate of the quaternions."""
    lr_opacities: float = 5e-2
    """Adam learning rate of the logit opacities."""
    lr_sh0: float = 2.5e-3
    """Adam learning rate of the DC colour coefficients."""
    lr_shN: float = 2.5e-3 / 20
    """Adam learning rate of the higher SH coefficients (reference: DC rate / 20)."""
    ssim_lambda: float = 0.2
    """Loss = (1 - ssim_lambda) L1 + ssim_lambda (1 - SSIM)."""
    refine_start: int | None = None
    """Densification starts after this step (reference 500; None: scaled)."""
    refine_stop: int | None = None
    """Densification and opacity resets stop at this step (reference 15000; None: scaled)."""
    refine_every: int | None = None
    """Steps between densifications (reference 100; None: 100, fewer when that leaves < 5 rounds)."""
    reset_every: int | None = None
    """Steps between opacity resets (reference 3000; None: scaled, at least 1000)."""
    grow_grad2d: float = 2e-4
    """Mean NDC gradient norm above which a Gaussian is cloned or split."""
    grow_scale3d: float = 0.01
    """Clone (<=) / split (>) boundary on the largest scale, in units of the scene scale."""
    prune_opacity: float = 0.005
    """Gaussians with opacity below this are pruned."""
    prune_scale3d: float = 0.1
    """Gaussians larger than this times the scene scale are pruned after the first reset."""
    max_gaussians: int = 30_000
    """Cap on the Gaussian count during densification (0: none), a CPU time budget."""
    holdout_every: int = 8
    """Every k-th pre view (indices 0, k, 2k, ...) is held out for PSNR (0: none held out)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Background colour behind the Gaussians (RGB in [0, 1])."""
    log_every: int = 50
    """A log row every this many steps (and at the last step)."""
    backend: str = "auto"
    """Renderer backend: 'auto', 'cpu', 'torch' or 'gsplat' (see `gscd.splat.render`)."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA if available), 'cpu' or 'cuda'."""
    seed: int = 0
    """Seed of the initialisation, the view order and the split samples."""

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise ValueError(f"iterations: expected >= 1, got {self.iterations}")
        if not 0 < self.resolution_scale <= 4:
            raise ValueError(f"resolution_scale: expected a value in (0, 4], got {self.resolution_scale}")
        if not 0 <= self.coarse_fraction <= 1:
            raise ValueError(f"coarse_fraction: expected a value in [0, 1], got {self.coarse_fraction}")
        if not 0 < self.coarse_scale <= 1:
            raise ValueError(f"coarse_scale: expected a value in (0, 1], got {self.coarse_scale}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f"sh_degree: expected 0..3, got {self.sh_degree}")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ValueError(f"holdout_every: expected 0 or >= 2, got {self.holdout_every}")

    def densify_config(self) -> DensifyConfig:
        """The densification schedule: reference values scaled to ``iterations``, then overrides."""
        cfg = DensifyConfig(
            grow_grad2d=self.grow_grad2d, grow_scale3d=self.grow_scale3d, prune_opacity=self.prune_opacity,
            prune_scale3d=self.prune_scale3d, max_gaussians=self.max_gaussians, seed=self.seed,
        ).scaled(self.iterations, REFERENCE_ITERATIONS)
        for name in ("refine_start", "refine_stop", "refine_every", "reset_every"):
            if getattr(self, name) is not None:
                setattr(cfg, name, int(getattr(self, name)))
        return cfg

    def sh_interval(self) -> int:
        if self.sh_degree_every is not None:
            return max(1, int(self.sh_degree_every))
        return max(1, round(1000 * self.iterations / REFERENCE_ITERATIONS))


def split_holdout(n: int, holdout_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, held-out indices) of n views: every k-th view (0, k, 2k, ...) held out."""
    idx = np.arange(n)
    if holdout_every == 0:
        return idx, idx[:0]
    held = idx % holdout_every == 0
    return idx[~held], idx[held]


def scene_scale(cameras: CameraSet) -> float:
    """gsplat's scene scale: 1.1 x the largest distance of a camera centre from their mean
    (1.0 for a single camera)."""
    centers = camera_center(cameras.w2c)
    if len(centers) < 2:
        return 1.0
    d = float(np.linalg.norm(centers - centers.mean(0), axis=1).max())
    return 1.1 * d if d > 0 else 1.0


def prepare_views(images, cameras: CameraSet, scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int]:
    """Images (N, H, W, 3) uint8 (numpy or zarr) -> (images (N, h, w, 3) float32 in [0, 1],
    viewmats (N, 4, 4), Ks (N, 3, 3), w, h) at ``scale`` times the input size."""
    import cv2

    n = len(cameras)
    if len(images) != n:
        raise ValueError(f"images: {len(images)} frames for {n} cameras")
    if n == 0:
        raise ValueError("images: no views to train on")
    if not np.all(cameras.has_pose):
        raise ValueError(f"cameras: {int((~cameras.has_pose).sum())} views have no pose; training needs all poses")
    first = np.asarray(images[0])
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ValueError(f"images: expected uint8 frames (H, W, 3), got {first.dtype} {first.shape}")
    H, W = first.shape[:2]
    if np.any(cameras.width != W) or np.any(cameras.height != H):
        raise ValueError(f"cameras: width/height must equal the image size {W}x{H} for every view")
    w, h = max(1, round(W * scale)), max(1, round(H * scale))
    out = np.empty((n, h, w, 3), np.float32)
    for i in range(n):
        img = np.asarray(images[i])
        if (w, h) != (W, H):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out[i] = img.astype(np.float32) / 255.0
    K = cameras.K.copy()
    # With pixel centres at +0.5 a resize scales continuous coordinates: u' = u * w / W.
    K[:, 0, :] *= w / W
    K[:, 1, :] *= h / H
    return (torch.from_numpy(out), torch.tensor(np.array(cameras.w2c), dtype=torch.float32),
            torch.tensor(K, dtype=torch.float32), w, h)


def initial_gaussians(init_points, init_colors, cameras: CameraSet, config: TrainConfig) -> Gaussians:
    """From the SfM points (N, 3) and colours (N, 3) when given, else random in the scene box."""
    if init_points is not None and len(init_points) >= 2:
        if init_colors is None:
            init_colors = np.full((len(init_points), 3), 0.5)
        return Gaussians.from_points(init_points, init_colors, config.sh_degree, config.init_opacity,
                                     config.init_scale, seed=config.seed)
    centre = camera_center(cameras.w2c).mean(0)
    half = config.random_extent * scene_scale(cameras)
    return Gaussians.random_in_box(config.n_random, centre - half, centre + half, config.sh_degree,
                                   config.init_opacity, config.init_scale, seed=config.seed)


def adam_optimizers(g: Gaussians, config, scene_scale: float, device=None):
    """Trainable leaf copies of ``g`` (`Gaussians.to_params`) with one Adam each (eps 1e-15, as gsplat).

    ``config`` holds the rates ``lr_means`` (times ``scene_scale``), ``lr_quats``, ``lr_scales``,
    ``lr_opacities``, ``lr_sh0`` and ``lr_shN`` (`TrainConfig`, `gscd.apps.update.UpdateParams`).
    Returns (params, optimizers, learning rates), all keyed as `PARAM_KEYS`.
    """
    params = g.to_params(device)
    lrs = {"means": config.lr_means * scene_scale, "quats": config.lr_quats, "log_scales": config.lr_scales,
           "logit_opacities": config.lr_opacities, "sh0": config.lr_sh0, "shN": config.lr_shN}
    optimizers = {k: torch.optim.Adam([p], lr=lrs[k], eps=1e-15) for k, p in params.items()}
    return params, optimizers, lrs


@torch.no_grad()
def evaluate(g: Gaussians, images: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor, w: int, h: int,
             background=(0.0, 0.0, 0.0), backend: str = "auto") -> dict:
    """Render each view and compare: {"psnr": mean of per-view PSNR, "psnr_views": [...],
    "ssim": mean SSIM, "l1": mean L1}. images (V, h, w, 3) float in [0, 1]."""
    bg = torch.tensor([background], dtype=torch.float32, device=g.means.device)
    rows = []
    for i in range(images.shape[0]):
        rgb, _, _ = render(g, viewmats[i:i + 1], Ks[i:i + 1], w, h, backgrounds=bg, backend=backend)
        pred = rgb[0].clamp(0, 1)
        gt = images[i].to(pred.device)
        rows.append((psnr(pred, gt), float(ssim(pred, gt)), float((pred - gt).abs().mean())))
    if not rows:
        return {"psnr": None, "psnr_views": [], "ssim": None, "l1": None}
    a = np.array(rows)
    return {"psnr": float(a[:, 0].mean()), "psnr_views": a[:, 0].tolist(), "ssim": float(a[:, 1].mean()),
            "l1": float(a[:, 2].mean())}


def evaluate_views(g: Gaussians, images, cameras: CameraSet, views: np.ndarray, background=(0.0, 0.0, 0.0),
                   backend: str = "auto") -> dict:
    """`evaluate` on the views ``views`` (indices into images (N, H, W, 3) uint8 and ``cameras``) at
    their native resolution: the one that downstream stages (render_post, change detection)
    render and compare at, whatever resolution training used."""
    views = np.asarray(views, dtype=np.int64)
    if len(views) == 0:
        return evaluate(g, torch.zeros(0, 1, 1, 3), torch.zeros(0, 4, 4), torch.zeros(0, 3, 3), 1, 1)
    frames = np.stack([np.asarray(images[int(j)]) for j in views])
    imgs, viewmats, Ks, w, h = prepare_views(frames, cameras.subset(views), 1.0)
    device = g.means.device
    return evaluate(g, imgs.to(device), viewmats.to(device), Ks.to(device), w, h, background, backend)


def train_gaussians(
    images,
    cameras: CameraSet,
    init_points: np.ndarray | None,
    init_colors: np.ndarray | None,
    config: TrainConfig,
    progress: Callable[..., Iterable] | None = None,
    on_log: Callable[[dict], None] | None = None,
) -> tuple[Gaussians, list[dict], dict]:
    """Train a 3DGS model of the views; every ``config.holdout_every``-th view is held out.

    images: (N, H, W, 3) uint8, frame i seen by camera i of ``cameras`` (all posed).
    init_points: (M, 3) world points or None (random initialisation in the scene box);
    init_colors: (M, 3) uint8 or float [0, 1] colours (None: grey).
    progress: ``progress(iterable, total=, desc=)`` wrapper, e.g. ``ctx.progress``.
    on_log: called with every log row (dict of step, loss, l1, ssim, psnr, n_gaussians, ...).
    Returns (Gaussians on the CPU, log rows, metrics dict with ``holdout_psnr`` and timings).
    """
    from gscd.runtime import choose_device
    from gscd.splat.render import resolve_backend

    t_start = time.perf_counter()
    device = torch.device(choose_device(config.device))
    backend = resolve_backend(config.backend, device)
    imgs, viewmats, Ks, w, h = prepare_views(images, cameras, config.resolution_scale)
    train_idx, held_idx = split_holdout(len(cameras), config.holdout_every)
    if len(train_idx) == 0:
        raise ValueError(f"holdout_every={config.holdout_every} leaves no training view of {len(cameras)}")
    train_cams = cameras.subset(train_idx)
    extent = scene_scale(train_cams)
    g0 = initial_gaussians(init_points, init_colors, train_cams, config)
    params, optimizers, lrs = adam_optimizers(g0, config, extent, device)
    strategy = DensifyStrategy(config.densify_config(), extent)
    bg = torch.tensor([config.background], dtype=torch.float32, device=device)
    imgs, viewmats, Ks = imgs.to(device), viewmats.to(device), Ks.to(device)
    n_coarse = int(round(config.coarse_fraction * config.iterations)) if config.coarse_scale < 1 else 0
    if n_coarse:
        c_imgs, _, c_Ks, c_w, c_h = prepare_views(images, cameras, config.resolution_scale * config.coarse_scale)
        c_imgs, c_Ks = c_imgs.to(device), c_Ks.to(device)
    held_init = evaluate_views(g0.to(device), images, cameras, held_idx, config.background, backend)

    rng = np.random.default_rng(config.seed)
    order: list[int] = []
    steps: Iterable[int] = range(config.iterations)
    if progress is not None:
        steps = progress(steps, total=config.iterations, desc=f"3DGS {w}x{h} [{backend}]")
    gamma = config.lr_means_final_factor ** (1.0 / config.iterations)
    sh_every = config.sh_interval()
    log: list[dict] = []
    counts = {"cloned": 0, "split": 0, "pruned": 0}
    t_loop = time.perf_counter()
    for step in steps:
        if not order:
            order = rng.permutation(train_idx).tolist()
        i = order.pop()
        degree = min(step // sh_every, config.sh_degree)
        g = Gaussians.from_params(params)
        s_imgs, s_Ks, s_w, s_h = (c_imgs, c_Ks, c_w, c_h) if step < n_coarse else (imgs, Ks, w, h)
        rgb, _, meta = render(g, viewmats[i:i + 1], s_Ks[i:i + 1], s_w, s_h, sh_degree=degree, backgrounds=bg,
                              backend=backend)
        strategy.step_pre_backward(meta)
        loss, parts = photometric_loss(rgb[0], s_imgs[i], config.ssim_lambda)
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        optimizers["means"].param_groups[0]["lr"] = lrs["means"] * gamma ** (step + 1)
        edits = strategy.step_post_backward(params, optimizers, meta, step, s_w, s_h)
        for k in counts:
            counts[k] += edits[k]
        if step % config.log_every == 0 or step == config.iterations - 1:
            mse = float(((rgb[0].detach().clamp(0, 1) - s_imgs[i]) ** 2).mean())
            row = {"step": step, "view": int(i), "loss": float(loss.detach()), "l1": parts["l1"],
                   "ssim": parts["ssim"], "width": s_w, "psnr": 10 * math.log10(1 / max(mse, 1e-12)),
                   "n_gaussians": int(params["means"].shape[0]), "sh_degree": degree,
                   "lr_means": optimizers["means"].param_groups[0]["lr"], **counts,
                   "elapsed_s": time.perf_counter() - t_start}
            log.append(row)
            if on_log is not None:
                on_log(row)
    t_train = time.perf_counter() - t_loop

    model = Gaussians.from_params({k: p.detach() for k, p in params.items()})
    held = evaluate_views(model, images, cameras, held_idx, config.background, backend)
    held_train_res = evaluate(model, imgs[held_idx], viewmats[held_idx], Ks[held_idx], w, h, config.background,
                              backend)
    sample = train_idx[:: max(1, len(train_idx) // 8)]
    train_eval = evaluate_views(model, images, cameras, sample, config.background, backend)
    metrics = {
        "holdout_psnr": held["psnr"], "holdout_psnr_init": held_init["psnr"], "holdout_ssim": held["ssim"], "holdout_l1": held["l1"],
        "holdout_psnr_views": held["psnr_views"], "holdout_psnr_train_res": held_train_res["psnr"], "holdout_views": [cameras.names[j] for j in held_idx],
        "train_psnr": train_eval["psnr"], "n_train_views": int(len(train_idx)), "n_holdout_views": int(len(held_idx)),
        "n_gaussians": len(model), "n_initial": len(g0),
        "init": "points" if init_points is not None and len(init_points) >= 2 else "random", "iterations": config.iterations,
        "width": int(cameras.width[0]), "height": int(cameras.height[0]), "train_width": w, "train_height": h,
        "coarse_steps": n_coarse, "coarse_width": c_w if n_coarse else None, "coarse_height": c_h if n_coarse else None,
        "train_seconds": t_train, "seconds_per_iteration": t_train / config.iterations,
        "total_seconds": time.perf_counter() - t_start, "scene_scale": extent, "backend": backend,
        "device": str(device), "torch_threads": torch.get_num_threads(), **counts,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
    }
    return model.to("cpu"), log, metrics

