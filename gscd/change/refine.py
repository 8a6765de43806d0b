"""Global pose refinement by analysis-by-synthesis (paper IV.G, method step 9).

The Gaussians inside each object's 3D mask are moved by the object's pose change; every Gaussian
parameter is frozen; a 6-DoF update per object and per post-change camera is optimised so the
renders match the captured post images, outside the objects' old-location (move-out) masks,
whose content the pre-change model never saw. ``refine_cameras`` is the camera-only variant the
authors run on the evaluation views before projecting masks.

Parametrisation (gscd.splat.transforms twists ``xi = (v, w)``):
- object k: ``dT_k = C_k exp(xi_k) C_k^-1 dT0_k`` with ``C_k`` the translation to the object's
  moved centroid, so rotation updates turn the object about itself instead of the world origin;
- camera c: ``w2c_c = exp(xi_c) w2c0_c`` (a perturbation in the camera's own frame).
One epoch is one Adam step on the loss of all views at once (``batch``), or one step per view in
a seeded random order; the epoch's loss is measured with the parameters it starts from, and the
parameters of the best epoch are returned. Per-view steps leave the cameras not rendered in a
step with a zero gradient that Adam's momentum still moves them by, hence ``batch``.

The learning rate decays exponentially from ``lr`` to ``lr_final`` over ``epochs``. Adam's first
steps are about ``lr`` in every coordinate whatever the gradient: at the authors' 1e-3 a twist
step moves a 320x240 image of an object 0.3 units away by about a pixel, more than the error of
a well-localised start (the first epoch doubled the demo's loss), and a constant rate never
improved on epoch 0 there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from gscd.change.turns import texture_loss, texture_windows, turn_about, turn_scan, window_gaussians
from gscd.splat.losses import photometric_loss
from gscd.splat.model import Gaussians, render
from gscd.splat.transforms import apply_rigid, se3_exp


@dataclass
class RefineParams:
    lr: float = 2e-4
    """Adam learning rate of the twists at the first epoch (the authors' ``pose_refine_lr`` is 1e-3)."""
    lr_final: float | None = 2e-5
    """Learning rate at the last epoch, reached by exponential decay (None: constant ``lr``, the authors')."""
    object_lr_scale: float = 1.0
    """The objects' twists learn at this multiple of the cameras' rate (1: one rate for all, the authors')."""
    batch: bool = True
    """One Adam step per epoch on all views (True), or one per view in a seeded random order (False)."""
    epochs: int = 20
    """Largest number of epochs (the authors' ``pose_refine_epochs`` is 50)."""
    patience: int = 20
    """Stop after this many epochs without a lower epoch loss (``pose_refine_patience``)."""
    ssim_lambda: float = 0.2
    """Loss = (1 - l) L1 + l (1 - SSIM)."""
    refine_objects: bool = True
    """Optimise the objects' pose changes."""
    refine_cameras: bool = True
    """Optimise the cameras."""
    backend: str = "auto"
    """Renderer backend (gscd.splat.render.rasterize)."""
    sh_degree: int | None = None
    """SH bands to render with (None: all the model holds)."""
    seed: int = 0
    """Seed of the per-epoch view order."""
    turn_scan_deg: float = 0.0
    """After the descent, try turns of each moved object about ``up`` through its centre within
    +- this many degrees (0: off), cameras fixed, and keep the lowest loss (`turn_scan`)."""
    turn_scan_step_deg: float = 0.25
    """Step of that scan; a parabola through the best step and its neighbours refines it."""
    turn_scan_loss: str = "photometric"
    """The loss the scan minimises: ``photometric`` (the descent's) or ``texture`` (high-passed
    images over the object's pixels, blind to shading baked into the model; `gscd.change.turns`)."""
    turn_scan_sigma_px: float = 1.5
    """``texture``: the blur the high pass subtracts, in pixels."""
    turn_scan_grow_px: int = 4
    """``texture``: the object's region is its own render's alpha > 0.5 at the scan's start,
    grown by this many pixels."""


@dataclass
class RefineResult:
    dTs: np.ndarray
    """(K, 4, 4) float64 refined pose changes (X_new = dT X_old)."""
    w2cs: np.ndarray
    """(C, 4, 4) float64 refined world-to-camera poses."""
    loss_curve: np.ndarray
    """(E,) float64 mean loss of each epoch run (before that epoch's steps were applied)."""
    best_epoch: int
    """Index into ``loss_curve`` of the epoch whose parameters are returned."""
    final_loss: float
    """Loss of the returned parameters, evaluated after optimisation."""
    turns_deg: np.ndarray | None = None
    """(K,) turn about ``up`` each object's scan added (None: no scan ran)."""


class Adam:
    """Adam over a few small tensors, the update of ``torch.optim.Adam`` with its defaults (no
    weight decay, no amsgrad); ``lr`` may change between steps.

    Why not torch.optim: its first use imports torch._dynamo, 1.1-1.3 s of a 20 s refine stage on
    the 2-core machine. ``tests/change/test_refine.py`` checks the two take the same steps.
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float, betas=(0.9, 0.999), eps: float = 1e-8,
                 scales: Sequence[float] | None = None) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        # Per-tensor multiples of ``lr`` (torch.optim's parameter groups with lr = scale * lr).
        self.scales = [1.0] * len(self.params) if scales is None else [float(x) for x in scales]
        assert len(self.scales) == len(self.params), "Adam: one scale per parameter tensor"
        self.t = 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        bc1, bc2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for p, m, v, scale in zip(self.params, self.m, self.v, self.scales):
            if p.grad is None:
                continue
            g = p.grad
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v.sqrt() / bc2 ** 0.5).add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lr * scale / bc1)


def move_gaussians(g: Gaussians, object_masks: Sequence[torch.Tensor], dTs: torch.Tensor) -> Gaussians:
    """The model with the Gaussians of object k (``object_masks[k]`` (N,) bool) moved by ``dTs[k]`` (4, 4)."""
    means, quats = g.means, g.quats
    for mask, T in zip(object_masks, dTs):
        means, quats = apply_rigid(means, quats, T.to(means.dtype), mask)
    return Gaussians(means, quats, g.log_scales, g.logit_opacities, g.sh)


def _as_images(images) -> torch.Tensor:
    im = torch.as_tensor(np.asarray(images))
    if im.ndim != 4 or im.shape[-1] != 3:
        raise ValueError(f"images: expected (C, H, W, 3), got {tuple(im.shape)}")
    return im.float() / 255.0 if im.dtype == torch.uint8 else im.float()


def refine_poses(
    g: Gaussians,
    object_masks: Sequence[np.ndarray],
    dTs: np.ndarray,
    w2cs: np.ndarray,
    Ks: np.ndarray,
    images: np.ndarray,
    loss_masks: np.ndarray | None = None,
    params: RefineParams = RefineParams(),
    progress=None,
    up: np.ndarray | None = None,
) -> RefineResult:
    """Jointly refine K object pose changes and C camera poses against C post-change images.

    Args:
        g: the frozen pre-change model (N Gaussians).
        object_masks: K (N,) bool: the Gaussians inside each object's 3D mask (pre-change frame).
        dTs: (K, 4, 4) initial pose changes. w2cs: (C, 4, 4), Ks: (C, 3, 3) post cameras.
        images: (C, H, W, 3) uint8 or float in [0, 1].
        loss_masks: (C, H, W) bool, True where a pixel counts (outside the old-location masks);
            None = every pixel.
        progress: optional wrapper ``progress(iterable, total=..., desc=...)`` (e.g. ``ctx.progress``).
        up: (3,) the support's normal, the axis of `RefineParams.turn_scan_deg` (None: no scan).
    """
    if params.turn_scan_loss not in ("photometric", "texture"):
        raise ValueError(f"turn_scan_loss: expected 'photometric' or 'texture', got {params.turn_scan_loss!r}")
    N = len(g)
    K_obj = len(object_masks)
    dT0 = torch.as_tensor(np.asarray(dTs, np.float64).reshape(K_obj, 4, 4))
    w2c0 = torch.as_tensor(np.asarray(w2cs, np.float64))
    C = w2c0.shape[0]
    if w2c0.shape != (C, 4, 4) or np.shape(Ks) != (C, 3, 3):
        raise ValueError(f"refine_poses: w2cs {tuple(w2c0.shape)} and Ks {np.shape(Ks)} must be (C,4,4) and (C,3,3)")
    imgs = _as_images(images)
    if imgs.shape[0] != C:
        raise ValueError(f"refine_poses: {imgs.shape[0]} images for {C} cameras")
    H, W = imgs.shape[1:3]
    masks_t = []
    for k, m in enumerate(object_masks):
        m = np.asarray(m)
        if m.shape != (N,) or m.dtype != bool:
            raise ValueError(f"refine_poses: object_masks[{k}] must be ({N},) bool, got {m.shape} {m.dtype}")
        masks_t.append(torch.from_numpy(m))
    lm = None
    if loss_masks is not None:
        lm = torch.as_tensor(np.asarray(loss_masks))
        if lm.shape != (C, H, W):
            raise ValueError(f"refine_poses: loss_masks must be ({C}, {H}, {W}), got {tuple(lm.shape)}")
        lm = lm.bool()
    Ks_t = torch.as_tensor(np.asarray(Ks), dtype=torch.float32)

    g = g.detach()
    # Object centroids at their initial moved place: the pivot of each object's rotation update.
    pivots = [_moved_centre(g, m, T) for m, T in zip(masks_t, dT0)]
    pivots = torch.stack(pivots) if pivots else torch.zeros(0, 3, dtype=torch.float64)

    xi_obj = torch.zeros(K_obj, 6, dtype=torch.float64, requires_grad=True)
    xi_cam = torch.zeros(C, 6, dtype=torch.float64, requires_grad=True)
    groups = ((xi_obj, params.object_lr_scale, params.refine_objects and K_obj > 0), (xi_cam, 1.0, params.refine_cameras))
    train = [p for p, _, on in groups if on]
    scales = [s for _, s, on in groups if on]

    def current_poses():
        dT = dT0.clone()
        if K_obj:
            Tc = torch.eye(4, dtype=torch.float64).repeat(K_obj, 1, 1)
            Tc[:, :3, 3] = pivots
            Tci = torch.eye(4, dtype=torch.float64).repeat(K_obj, 1, 1)
            Tci[:, :3, 3] = -pivots
            dT = Tc @ se3_exp(xi_obj) @ Tci @ dT0
        return dT, se3_exp(xi_cam) @ w2c0

    def view_loss(dT, w2c, views):
        moved = move_gaussians(g, masks_t, dT.float())
        out, _, _ = render(moved, w2c[views].float(), Ks_t[views], W, H, sh_degree=params.sh_degree,
                           backend=params.backend)
        mask = None if lm is None else lm[views]
        loss, _ = photometric_loss(out[..., :3].clamp(0, 1), imgs[views], params.ssim_lambda, mask)
        return loss

    curve: list[float] = []
    best = (float("inf"), -1, xi_obj.detach().clone(), xi_cam.detach().clone())
    if train:
        opt = Adam(train, lr=params.lr, scales=scales)
        rng = np.random.default_rng(params.seed)
        epochs = range(params.epochs)
        if progress is not None:
            epochs = progress(epochs, total=params.epochs, desc="pose refinement")
        for epoch in epochs:
            if params.lr_final is not None and params.epochs > 1:
                opt.lr = params.lr * (params.lr_final / params.lr) ** (epoch / (params.epochs - 1))
            snapshot = (xi_obj.detach().clone(), xi_cam.detach().clone())
            losses = []
            for views in ([list(range(C))] if params.batch else [[int(v)] for v in rng.permutation(C)]):
                opt.zero_grad()
                dT, w2c = current_poses()
                loss = view_loss(dT, w2c, views)
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
            curve.append(float(np.mean(losses)))
            # The epoch's losses were measured with the parameters it started from.
            if curve[-1] < best[0]:
                best = (curve[-1], epoch, *snapshot)
            elif epoch - best[1] >= params.patience:
                break
        # The parameters after the last epoch may beat every earlier start: compare once more.
        with torch.no_grad():
            dT, w2c = current_poses()
            last = float(view_loss(dT, w2c, list(range(C))))
        if last < best[0]:
            best = (last, len(curve), xi_obj.detach().clone(), xi_cam.detach().clone())
    with torch.no_grad():
        xi_obj.copy_(best[2])
        xi_cam.copy_(best[3])
        dT, w2c = current_poses()
        # A batch epoch's loss is the loss of the parameters it started from, on every view: the
        # render would give best[0] again. Per-view epochs mix parameter states, so they render.
        final = best[0] if train and params.batch else float(view_loss(dT, w2c, list(range(C))))
        turns = None
        if params.turn_scan_deg > 0 and up is not None and K_obj and params.refine_objects:
            if params.turn_scan_loss == "texture":
                dT, turns = scan_texture_turns(g, masks_t, dT, w2c, Ks_t, imgs, lm, up, params)
                if turns.any():
                    final = float(view_loss(dT, w2c, list(range(C))))
            else:
                dT, final, turns = _scan_turns(g, masks_t, dT, w2c, view_loss, C, up, params, final)
    return RefineResult(dT.numpy().copy(), w2c.numpy().copy(), np.asarray(curve), int(best[1]), final, turns)


def _moved_centre(g: Gaussians, mask: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """(3,) float64 centroid of the Gaussians ``mask`` (N,) bool selects, moved by ``T`` (4, 4):
    the pivot an object turns about (the origin moved by T when the mask is empty)."""
    c = g.means[mask].double().mean(0) if mask.any() else torch.zeros(3, dtype=torch.float64)
    return T[:3, :3] @ c + T[:3, 3]


def _scan_turns(g, masks_t, dT, w2c, view_loss, C, up, params, final):
    """`turn_scan` of each moved object in turn (the others at their current pose)."""
    dT = dT.clone()
    turns = np.zeros(len(masks_t))
    views = list(range(C))
    for k, m in enumerate(masks_t):
        if not m.any():
            continue
        pivot = _moved_centre(g, m, dT[k]).numpy()
        base = dT[k].numpy().copy()

        def loss_of(deg, k=k, base=base, pivot=pivot):
            trial = dT.clone()
            trial[k] = torch.from_numpy(turn_about(base, up, pivot, deg))
            return float(view_loss(trial, w2c, views))

        deg, val = turn_scan(loss_of, params.turn_scan_deg, params.turn_scan_step_deg)
        if deg != 0.0 and val < final:
            dT[k] = torch.from_numpy(turn_about(base, up, pivot, deg))
            turns[k], final = deg, val
    return dT, final, turns


def scan_texture_turns(g: Gaussians, masks_t: Sequence[torch.Tensor], dT: torch.Tensor, w2c: torch.Tensor,
                       Ks: torch.Tensor, imgs: torch.Tensor, lm: torch.Tensor | None, up: np.ndarray,
                       params: RefineParams) -> tuple[torch.Tensor, np.ndarray]:
    """`turn_scan` of each moved object in turn on `texture_loss` (the others at their current
    pose), each over its own pixels at its pose before the scan, each window rendering only the
    Gaussians that reach it (`window_gaussians`) and the object's. Cameras stay fixed.

    Args: g: the model, objects not yet moved; masks_t: per object an (N,) bool selection of
        ``g``; dT: (K, 4, 4) float64 their pose changes; w2c (C, 4, 4), Ks (C, 3, 3) float32 the
        views; imgs: (C, H, W, 3) float captures in [0, 1]; lm: (C, H, W) bool pixels that may
        count (None: all); up: (3,) the turn axis; params: ``turn_scan_deg`` / ``_step_deg`` /
        ``_sigma_px`` / ``_grow_px``, ``sh_degree``, ``backend``.
    Returns: ((K, 4, 4) float64 pose changes, (K,) turns applied in degrees).
    """
    assert dT.shape == (len(masks_t), 4, 4), (tuple(dT.shape), len(masks_t))
    assert imgs.shape[0] == len(w2c) == len(Ks), (tuple(imgs.shape), len(w2c), len(Ks))
    dT = dT.clone()
    turns = np.zeros(len(masks_t))
    for k, m in enumerate(masks_t):
        if not m.any():
            continue
        with torch.no_grad():
            start = move_gaussians(g, masks_t, dT.float())
            _, alpha, _ = render(start.subset(m), w2c.float(), Ks, imgs.shape[2], imgs.shape[1],
                                 sh_degree=params.sh_degree, backend=params.backend)
        windows = texture_windows(alpha[..., 0], lm, imgs, params.turn_scan_grow_px, params.turn_scan_sigma_px)
        if not windows:
            continue
        subs = []
        for w in windows:
            idx = window_gaussians(start, w, w2c[w.view], Ks[w.view])
            idx = torch.unique(torch.cat([idx, torch.nonzero(m, as_tuple=True)[0]]))
            subs.append((start.subset(idx), m[idx]))
        pivot = _moved_centre(g, m, dT[k]).numpy()

        def loss_of(deg, subs=subs, pivot=pivot):
            turn = torch.from_numpy(turn_about(np.eye(4), up, pivot, deg)).float()[None]
            return texture_loss([move_gaussians(sub, [own], turn) for sub, own in subs], windows, w2c, Ks,
                                params.turn_scan_sigma_px, params.sh_degree, params.backend)

        deg, _ = turn_scan(loss_of, params.turn_scan_deg, params.turn_scan_step_deg)
        if deg != 0.0:
            dT[k] = torch.from_numpy(turn_about(dT[k].numpy(), up, pivot, deg))
            turns[k] = deg
    return dT, turns


def refine_cameras(
    g: Gaussians,
    w2cs: np.ndarray,
    Ks: np.ndarray,
    images: np.ndarray,
    loss_masks: np.ndarray | None = None,
    params: RefineParams = RefineParams(),
    progress=None,
) -> RefineResult:
    """Camera-only refinement (e.g. the evaluation views against the moved model ``g``).

    Shapes as in `refine_poses`; the result's ``dTs`` is (0, 4, 4).
    """
    p = RefineParams(**{**params.__dict__, "refine_objects": False, "refine_cameras": True})
    return refine_poses(g, [], np.zeros((0, 4, 4)), w2cs, Ks, images, loss_masks, p, progress)
