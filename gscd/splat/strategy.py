"""Adaptive density control of 3DGS training: clone, split, prune and opacity reset.

Our own implementation of the schedule of gsplat's ``DefaultStrategy`` (classic 3DGS, Kerbl et
al. 2023), operating on a dict of parameters with one Adam optimiser each:

- Every step before ``refine_stop``: accumulate, per visible Gaussian, the norm of the gradient of
  its projected centre ``means2d`` scaled to NDC (pixels times W/2, H/2 and the camera count).
- Every ``refine_every`` steps after ``refine_start``: Gaussians whose mean accumulated gradient
  is >= ``grow_grad2d`` are *cloned* when small (largest scale <= ``grow_scale3d`` x scene scale)
  and *split* in two when large (children sampled from the parent's distribution, scales / 1.6,
  parent removed); then Gaussians with opacity < ``prune_opacity`` are pruned, plus (after the
  first opacity reset) those larger than ``prune_scale3d`` x scene scale; the statistics reset.
- Every ``reset_every`` steps (before ``refine_stop``): opacities are clamped to at most
  2 x ``prune_opacity`` and their Adam moments zeroed.

New rows get zero Adam moments, as in gsplat. Parameter names the strategy reads: ``means``,
``quats``, ``log_scales``, ``logit_opacities``; every other entry (e.g. ``sh0``, ``shN``) is
carried along row by row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from gscd.splat.model import quats_to_rotmats

SPLIT_SCALE_DIVISOR = 1.6
"""Children of a split get the parent's scales / 1.6 (0.8 x 2 in the INRIA code)."""


@dataclass
class DensifyConfig:
    """Densification schedule (defaults: the 30k-step reference of gsplat / splatfacto)."""

    refine_start: int = 500
    """First step at which Gaussians are grown and pruned (strictly after this step)."""
    refine_stop: int = 15_000
    """No statistics, growth, pruning or opacity reset from this step on."""
    refine_every: int = 100
    """Grow and prune every this many steps."""
    reset_every: int = 3000
    """Clamp opacities every this many steps (step > 0, step < refine_stop)."""
    grow_grad2d: float = 2e-4
    """Threshold on the mean NDC-space gradient norm of ``means2d`` for growing a Gaussian."""
    grow_scale3d: float = 0.01
    """Gaussians with largest scale <= this x scene scale are cloned, larger ones split."""
    prune_opacity: float = 0.005
    """Gaussians with opacity below this are pruned."""
    prune_scale3d: float = 0.1
    """After the first opacity reset, Gaussians with largest scale > this x scene scale are pruned."""
    max_gaussians: int = 0
    """Upper bound on the Gaussian count (0: none). When growth would exceed it, only the
    highest-gradient candidates grow (a CPU budget; gsplat has no such cap)."""
    seed: int = 0
    """Seed of the split samples."""

    def __post_init__(self) -> None:
        if self.refine_every < 1 or self.reset_every < 1:
            raise ValueError("densify: refine_every and reset_every must be >= 1")
        if not 0 <= self.prune_opacity < 0.5:
            raise ValueError(f"densify: prune_opacity must be in [0, 0.5), got {self.prune_opacity}")

    def scaled(self, iterations: int, reference: int = 30_000) -> "DensifyConfig":
        """This schedule fitted to a run of ``iterations`` steps instead of ``reference``.

        ``refine_start`` and ``refine_stop`` scale with the run. ``refine_every`` is a statistics
        window (each Gaussian's gradient is averaged over that many views), so it stays at its
        value unless that leaves fewer than 5 refinements, then shrinks (>= 10 steps).
        ``reset_every`` scales but never below 1000 steps: opacities need a fixed number of Adam
        steps to recover from a reset (short runs get no reset at all).
        """
        f = iterations / reference
        start, stop = int(round(self.refine_start * f)), int(round(self.refine_stop * f))
        every = self.refine_every
        if (stop - start) / every < 5:
            every = max(10, (stop - start) // 5)
        return DensifyConfig(
            refine_start=start,
            refine_stop=stop,
            refine_every=every,
            reset_every=max(1000, int(round(self.reset_every * f))),
            grow_grad2d=self.grow_grad2d,
            grow_scale3d=self.grow_scale3d,
            prune_opacity=self.prune_opacity,
            prune_scale3d=self.prune_scale3d,
            max_gaussians=self.max_gaussians,
            seed=self.seed,
        )


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class DensifyStrategy:
    """Stateful densification. Per step: render, `step_pre_backward(meta)`, ``loss.backward()``,
    the optimisers' steps, then `step_post_backward(...)` (gsplat's order)."""

    def __init__(self, config: DensifyConfig, scene_scale: float):
        if not scene_scale > 0:
            raise ValueError(f"densify: scene_scale must be > 0, got {scene_scale}")
        self.cfg = config
        self.scene_scale = float(scene_scale)
        self.grad2d: torch.Tensor | None = None
        """(N,) accumulated NDC gradient norms since the last refinement."""
        self.count: torch.Tensor | None = None
        """(N,) number of renders in which each Gaussian was visible since the last refinement."""
        self._gen = torch.Generator().manual_seed(int(config.seed))

    # ---- hooks -----------------------------------------------------------------------------
    def step_pre_backward(self, meta: dict) -> None:
        """Keep the gradient of ``meta["means2d"]`` (it is a non-leaf tensor)."""
        if meta["means2d"].requires_grad:
            meta["means2d"].retain_grad()

    @torch.no_grad()
    def step_post_backward(self, params: dict, optimizers: dict, meta: dict, step: int, width: int, height: int) -> dict:
        """Update statistics and apply the schedule at ``step`` (0-based, the step just taken).

        params: name -> (N, ...) leaf Parameter, edited in place (entries replaced when N
        changes); optimizers: name -> Adam over exactly that parameter; meta: the renderer's
        meta with ``means2d`` (C, N, 2) or (N, 2) holding ``.grad`` and ``radii`` (C, N[, 2]).
        Returns counts ``{"cloned", "split", "pruned", "reset"}`` for logging.
        """
        cfg = self.cfg
        out = {"cloned": 0, "split": 0, "pruned": 0, "reset": 0}
        if step >= cfg.refine_stop:
            return out
        self._update_state(params, meta, width, height)
        if step > cfg.refine_start and step % cfg.refine_every == 0:
            out["cloned"], out["split"] = self._grow(params, optimizers)
            out["pruned"] = self._prune(params, optimizers, step)
            self.grad2d.zero_()
            self.count.zero_()
        if step % cfg.reset_every == 0 and step > 0:
            self._reset_opacity(params, optimizers)
            out["reset"] = 1
        return out

    # ---- statistics ------------------------------------------------------------------------
    def _update_state(self, params: dict, meta: dict, width: int, height: int) -> None:
        n = params["means"].shape[0]
        if self.grad2d is None or self.grad2d.shape[0] != n:
            self.grad2d = torch.zeros(n, device=params["means"].device)
            self.count = torch.zeros(n, device=params["means"].device)
        means2d = meta["means2d"]
        if means2d.grad is None:
            return
        grads = means2d.grad.detach().reshape(-1, n, 2).clone()
        n_cameras = grads.shape[0]
        grads[..., 0] *= width / 2.0 * n_cameras
        grads[..., 1] *= height / 2.0 * n_cameras
        radii = meta["radii"].detach()
        radii = radii.reshape(n_cameras, n, -1)
        visible = (radii > 0).all(dim=-1)  # (C, N)
        cam_idx, gs_idx = torch.where(visible)
        self.grad2d.index_add_(0, gs_idx, grads[cam_idx, gs_idx].norm(dim=-1))
        self.count.index_add_(0, gs_idx, torch.ones_like(gs_idx, dtype=self.count.dtype))

    # ---- structural edits ------------------------------------------------------------------
    def _grow(self, params: dict, optimizers: dict) -> tuple[int, int]:
        cfg = self.cfg
        n = params["means"].shape[0]
        mean_grad = self.grad2d / self.count.clamp_min(1)
        high = mean_grad >= cfg.grow_grad2d
        small = torch.exp(params["log_scales"]).max(dim=-1).values <= cfg.grow_scale3d * self.scene_scale
        if cfg.max_gaussians > 0:
            high = self._cap(high, small, mean_grad, n)
        clone = high & small
        split = high & ~small
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if n_clone:
            idx = torch.where(clone)[0]
            _edit(params, optimizers, lambda name, p: torch.cat([p, p[idx]]), n_new=n_clone, keep=None)
            split = torch.cat([split, torch.zeros(n_clone, dtype=torch.bool, device=split.device)])
        if n_split:
            self._split(params, optimizers, split)
        self.grad2d = torch.zeros(params["means"].shape[0], device=self.grad2d.device)
        self.count = torch.zeros_like(self.grad2d)
        return n_clone, n_split

    def _cap(self, high: torch.Tensor, small: torch.Tensor, mean_grad: torch.Tensor, n: int) -> torch.Tensor:
        # A clone adds one Gaussian and a split adds one net (two children replace the parent).
        budget = self.cfg.max_gaussians - n
        if budget <= 0:
            return torch.zeros_like(high)
        if int(high.sum()) <= budget:
            return high
        cand = torch.where(high)[0]
        keep = cand[torch.argsort(mean_grad[cand], descending=True, stable=True)[:budget]]
        capped = torch.zeros_like(high)
        capped[keep] = True
        return capped

    def _split(self, params: dict, optimizers: dict, sel: torch.Tensor) -> None:
        idx = torch.where(sel)[0]
        rest = torch.where(~sel)[0]
        m = idx.shape[0]
        scales = torch.exp(params["log_scales"][idx])  # (M, 3)
        rot = quats_to_rotmats(params["quats"][idx])  # (M, 3, 3)
        noise = torch.randn(2, m, 3, generator=self._gen).to(scales.device)
        samples = torch.einsum("mij,smj->smi", rot, scales * noise) + params["means"][idx]  # (2, M, 3)

        def fn(name, p):
            if name == "means":
                new = samples.reshape(2 * m, 3)
            elif name == "log_scales":
                new = torch.log(scales / SPLIT_SCALE_DIVISOR).repeat(2, 1)
            else:
                new = p[idx].repeat(2, *([1] * (p.ndim - 1)))
            return torch.cat([p[rest], new.to(p.dtype)])

        _edit(params, optimizers, fn, n_new=2 * m, keep=rest)

    def _prune(self, params: dict, optimizers: dict, step: int) -> int:
        cfg = self.cfg
        prune = torch.sigmoid(params["logit_opacities"]) < cfg.prune_opacity
        if step > cfg.reset_every:
            prune |= torch.exp(params["log_scales"]).max(dim=-1).values > cfg.prune_scale3d * self.scene_scale
        n_prune = int(prune.sum())
        if n_prune:
            keep = torch.where(~prune)[0]
            _edit(params, optimizers, lambda name, p: p[keep], n_new=0, keep=keep)
            self.grad2d = self.grad2d[keep]
            self.count = self.count[keep]
        return n_prune

    def _reset_opacity(self, params: dict, optimizers: dict) -> None:
        p = params["logit_opacities"]
        p.data.clamp_(max=_logit(self.cfg.prune_opacity * 2.0))
        state = optimizers["logit_opacities"].state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key].zero_()


def _edit(params: dict, optimizers: dict, fn, n_new: int, keep: torch.Tensor | None) -> None:
    """Replace every parameter by ``fn(name, p)`` (kept rows, then ``n_new`` new rows) and move
    its Adam moments along: kept rows keep theirs, new rows start at zero."""
    for name in list(params):
        old = params[name]
        new = torch.nn.Parameter(fn(name, old.detach()).contiguous(), requires_grad=old.requires_grad)
        opt = optimizers.get(name)
        if opt is not None:
            state = opt.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    if key in state:
                        v = state[key]
                        kept = v if keep is None else v[keep]
                        zeros = torch.zeros((n_new, *v.shape[1:]), dtype=v.dtype, device=v.device)
                        state[key] = torch.cat([kept, zeros])
                opt.state[new] = state
            opt.param_groups[0]["params"] = [new]
        params[name] = new
