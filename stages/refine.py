"""Stage `refine`: global pose refinement of the objects and post cameras (method step 9, paper IV.G).

The Gaussians inside each moved object's 3D mask are moved by its initial pose change, removed
objects' Gaussians are dropped, every Gaussian parameter is frozen, and a 6-DoF update per moved
object and per detection camera is optimised through the renderer (gscd.change.refine). The
loss ignores the objects' old-location regions (the pre-change model never saw what they hid)
and inserted objects (the model does not hold them): both are the voxel grids projected into
each view; the old-location pixels a moved object now covers stay in it
(``keep_moved_footprints``). Then the evaluation cameras alone are refined against the moved
model, as the authors' protocol does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages import library_params, support_up


@dataclass
class RefineStageParams:
    lr: float = 2e-4
    """Adam learning rate of the twists at the first epoch (authors: 1e-3, constant). At 1e-3
    Adam's first steps move a 320x240 image by about a pixel, more than a localised start is off:
    the first epoch doubled the demo's loss."""
    lr_final: float | None = 2e-5
    """Learning rate at the last epoch, decayed exponentially from `lr` (None: constant, the authors')."""
    object_lr_scale: float = 3.0
    """The moved objects' twists learn at this multiple of `lr` (1: one rate, the authors'). Why:
    Adam steps each coordinate by about the rate, and the localised cameras sit within ~3e-5 of
    their optimum (the demo's loss rises 0.6 % at 1e-4 steps), while a moved object starts up
    to a degree or 5 mm off; at one rate 20 decaying epochs move it at most ~0.1 deg. 5 gave
    multi_move seed 2 0.36 deg (0.51 at 1) but swap seed 1 0.43 (0.12): noisier at the end."""
    batch: bool = True
    """One Adam step per epoch on all views at once (False: one step per view, in a seeded order)."""
    epochs: int = 12
    """Largest number of epochs of the joint refinement (authors: 50). With `object_lr_scale` 3,
    12 epochs leave the moved objects as close as 20 at one rate did (over the 13 synthetic
    scenes with moved objects: summed worst rotation errors 4.15 against 4.21 deg, translations
    10.3 against 9.4 mm, F1 within 0.001) in 60 % of the time."""
    patience: int = 20
    """Stop after this many epochs without a lower epoch loss."""
    ssim_lambda: float = 0.2
    """Loss = (1 - l) L1 + l (1 - SSIM)."""
    eval_epochs: int = 12
    """Largest number of epochs of the evaluation-camera refinement (0: keep localize's poses; 20
    before: F1 within 0.001 on all 17 synthetic scenes)."""
    refine_objects: bool = True
    """Optimise the moved objects' pose changes (False: keep classify's)."""
    refine_cameras: bool = True
    """Optimise the detection cameras jointly with the objects."""
    ignore_dilation_px: int = 2
    """Grow the ignored (old-location / inserted) image regions by this many pixels."""
    keep_moved_footprints: bool = True
    """Keep in the loss the old-location pixels a moved object covers at its new pose (its own
    Gaussians' alpha > 0.5 there, eroded by ``ignore_dilation_px``). Why: where objects trade
    places each one's new place is the other's old one, and the loss ignored every pixel of it
    (swap seed 2's box_1: 0 of its 5,212 footprint pixels in the loss); Adam's normalised steps
    then moved it on noise, 0.8 -> 6.0 mm. False: the whole old-location regions are ignored
    (authors)."""
    backend: str = "auto"
    """Renderer backend (gscd.splat.render.rasterize)."""
    seed: int = 0
    """Seed of the per-epoch view order."""
    turn_scan_deg: float = 3.0
    """After the joint descent, try turns of each moved object about the support's normal (the
    dominant plane of the SfM points, as in `pair`) within +- this many degrees, cameras fixed,
    and keep the lowest `turn_scan_loss` (0: off, the authors'). Why: a can turned about its own
    axis is fixed only by its texture; the loss changes there by under 0.1 % over a degree and
    the descent's decaying steps move it ~0.2 deg in all. On refine's own loss (session 18) the
    lowest turn was not the true one (swap seed 4 0.58 -> 1.55 deg); on the texture loss
    (session 27), over the 25 synthetic scenes with moved objects, the worst object per scene
    summed 15.9 -> 11.4 deg, the largest 2.23 -> 1.48 deg (mix seed 11), and the scenes above
    1 deg were 5 -> 1 (mix seeds 7, 10, 13, 14: 1.41, 1.76, 1.01, 1.61 -> 0.92, 0.17, 0.41,
    0.70); multi_move seed 4 0.24 -> 0.72, swap seed 6 0.56 -> 0.76: the texture loss's lowest
    turn is within about half a degree of the true one. 3: the errors it corrects reach 2.3."""
    turn_scan_step_deg: float = 0.25
    """Step of that scan (a parabola through the best step and its neighbours refines it)."""
    turn_scan_loss: str = "texture"
    """The loss the scan minimises: ``photometric`` (the descent's) or ``texture``: the L1 of
    high-passed render and capture over the object's own pixels (`gscd.change.turns`). Why
    texture: the model bakes the scene's shading into the object's colours, the shading turns with
    the object while the light stays put, and the photometric loss also asks to undo that."""
    turn_scan_sigma_px: float = 1.5
    """``texture``: the blur the high pass subtracts, in pixels."""
    turn_scan_grow_px: int = 4
    """``texture``: the object's pixels are its own render's alpha > 0.5 grown by this many."""


def moved_model(model, objects_cls: dict, dTs: dict, gaussians):
    """The pre-change model with moved objects' Gaussians moved and removed objects' dropped.

    Args: model: `train.model` arrays; objects_cls: {id: class}; dTs: {id: (4, 4)} for moved
        objects; gaussians: `segment3d.gaussians` ({"o<id>": (G,) int64}).
    Returns: (gscd.splat.model.Gaussians, keep (N,) bool, {id: (N_kept,) bool} moved-object masks).
    """
    import torch

    from gscd.change.refine import move_gaussians
    from gscd.splat.model import Gaussians

    g = Gaussians.from_arrays(model)
    N = len(g)
    keep = np.ones(N, bool)
    for i, c in objects_cls.items():
        if c == "removed" and f"o{i}" in gaussians:
            keep[np.asarray(gaussians[f"o{i}"], np.int64)] = False
    masks = {}
    for i, c in objects_cls.items():
        if c == "moved" and f"o{i}" in gaussians:
            m = np.zeros(N, bool)
            m[np.asarray(gaussians[f"o{i}"], np.int64)] = True
            masks[i] = m[keep]
    sel = torch.from_numpy(np.flatnonzero(keep))
    g = Gaussians(g.means[sel], g.quats[sel], g.log_scales[sel], g.logit_opacities[sel], g.sh[sel])
    if masks and dTs:
        ids = [i for i in masks if i in dTs]
        g = move_gaussians(g, [torch.from_numpy(masks[i]) for i in ids],
                           torch.as_tensor(np.stack([dTs[i] for i in ids]), dtype=torch.float32))
    return g, keep, masks


def ignore_masks(grids: dict, objects_cls: dict, cams, dilation_px: int,
                 shown: np.ndarray | None = None) -> np.ndarray:
    """(C, H, W) bool: the old-location regions of moved/removed objects and the regions of
    inserted objects, projected from their voxel grids (no occlusion check), at cameras ``cams``,
    grown by ``dilation_px``. ``shown``: optional (C, H, W) bool pixels a moved object covers at
    its new pose (`moved_footprints`); old-location pixels under them stay in the loss (that
    object, not the unknown background, is what the capture shows there)."""
    from scipy.ndimage import binary_dilation

    from gscd.change.project import initial_mask

    H, W = int(cams.height[0]), int(cams.width[0])
    out = np.zeros((len(cams), H, W), bool)
    for c in range(len(cams)):
        old, new = np.zeros((H, W), bool), np.zeros((H, W), bool)
        for i, grid in grids.items():
            if objects_cls.get(i) in ("moved", "removed"):
                old |= initial_mask(grid, None, cams.K[c], cams.w2c[c], W, H)
            elif objects_cls.get(i) == "inserted":
                new |= initial_mask(grid, None, cams.K[c], cams.w2c[c], W, H)
        if dilation_px > 0:
            old = binary_dilation(old, iterations=dilation_px) if old.any() else old
            new = binary_dilation(new, iterations=dilation_px) if new.any() else new
        if shown is not None:
            old &= ~shown[c]
        out[c] = old | new
    return out


def moved_footprints(g, masks: list, dTs: np.ndarray, cams, erosion_px: int,
                     backend: str = "auto") -> np.ndarray:
    """(C, H, W) bool pixels where the moved objects' own Gaussians (``masks``: per object an (N,)
    bool selection of ``g``), moved by ``dTs`` (K, 4, 4), render with alpha > 0.5 at ``cams``,
    eroded by ``erosion_px`` (their outline shows what is behind them)."""
    import torch
    from scipy.ndimage import binary_erosion

    from gscd.change.refine import move_gaussians
    from gscd.splat.model import render

    H, W = int(cams.height[0]), int(cams.width[0])
    out = np.zeros((len(cams), H, W), bool)
    if not len(masks):
        return out
    sel = np.flatnonzero(np.any(np.stack(masks), 0))
    sub = g.subset(sel)
    moved = move_gaussians(sub, [torch.from_numpy(np.asarray(m)[sel]) for m in masks],
                           torch.as_tensor(np.asarray(dTs), dtype=torch.float32))
    with torch.no_grad():
        _, alpha, _ = render(moved, torch.as_tensor(cams.w2c, dtype=torch.float32), torch.as_tensor(cams.K, dtype=torch.float32),
                             W, H, backgrounds=torch.zeros(len(cams), 3), backend=backend)
    out = alpha[..., 0].numpy() > 0.5
    if erosion_px > 0:
        out = np.stack([binary_erosion(o, iterations=erosion_px) for o in out])
    return out


def loss_pixels(g, masks: dict, moved: list, dTs: dict, grids: dict, objects_cls: dict, cams,
                params: RefineStageParams) -> np.ndarray:
    """(C, H, W) bool pixels refine's loss counts at ``cams``: outside `ignore_masks`, with the
    old-location pixels the ``moved`` objects (Gaussians ``masks`` {id: (N,) bool} of ``g``, at
    pose changes ``dTs``) cover kept when ``params.keep_moved_footprints`` (`moved_footprints`)."""
    shown = None
    if params.keep_moved_footprints and moved:
        shown = moved_footprints(g, [masks[i] for i in moved], np.stack([dTs[i] for i in moved]), cams,
                                 params.ignore_dilation_px, params.backend)
    return ~ignore_masks(grids, objects_cls, cams, params.ignore_dilation_px, shown)


def texture_turns(model, objects_cls: dict, dTs: dict, gaussians, grids: dict, cams, images: np.ndarray,
                  up: np.ndarray, params: RefineStageParams, deg: float) -> tuple[dict, dict]:
    """Texture turn scans (`gscd.change.refine.scan_texture_turns`) of the moved objects at pose
    changes ``dTs`` ({id: (4, 4)}), within +- ``deg``, at fixed cameras ``cams`` (a
    `gscd.cameras.CameraSet`) against ``images`` (C, H, W, 3) uint8, over the pixels refine's
    loss counts there (`ignore_masks`, with `moved_footprints` when ``keep_moved_footprints``).
    ``params`` gives the scan's step, blur, region growth and the renderer. Returns ({id: (4, 4)
    pose change after the scan}, {id: turn in degrees})."""
    import torch

    from gscd.change.refine import RefineParams, scan_texture_turns

    g, _, masks = moved_model(model, objects_cls, {}, gaussians)
    ids = [i for i in dTs if objects_cls.get(i) == "moved" and i in masks and masks[i].any()]
    if not ids:
        return dict(dTs), {}
    start = np.stack([dTs[i] for i in ids])
    keep_px = loss_pixels(g, masks, ids, dTs, grids, objects_cls, cams, params)
    scan = RefineParams(backend=params.backend, turn_scan_deg=deg, turn_scan_step_deg=params.turn_scan_step_deg,
                        turn_scan_loss="texture", turn_scan_sigma_px=params.turn_scan_sigma_px,
                        turn_scan_grow_px=params.turn_scan_grow_px)
    out, turns = scan_texture_turns(
        g, [torch.from_numpy(masks[i]) for i in ids], torch.as_tensor(start, dtype=torch.float64),
        torch.as_tensor(cams.w2c, dtype=torch.float32), torch.as_tensor(cams.K, dtype=torch.float32),
        torch.from_numpy(np.asarray(images)).float() / 255.0, torch.from_numpy(keep_px), up, scan)
    result = dict(dTs)
    result.update({i: out[j].numpy().copy() for j, i in enumerate(ids)})
    return result, {i: float(t) for i, t in zip(ids, turns)}


@stage(
    name="refine",
    version="5",
    params=RefineStageParams,
    inputs={
        "model": "train.model", "grids": "segment3d.grids", "gaussians": "segment3d.gaussians",
        "objects": "pair.objects", "post_cameras": "localize.cameras", "post_images": "ingest.post_images",
        "pre_cameras": "sfm.cameras", "points": "sfm.points",
    },
    outputs={"objects": "table", "cameras": "table", "loss": "table", "stats": "json"},
    env=("torch_threads", "renderer"),
)
def refine(ctx: Ctx, params: RefineStageParams, model, grids, gaussians, objects, post_cameras, post_images,
           pre_cameras, points) -> dict:
    import pyarrow as pa

    from gscd.cameras import CameraSet
    from gscd.change.classify import read_objects
    from gscd.change.refine import RefineParams, refine_cameras, refine_poses
    from gscd.runtime import configure_threads
    from stages.segment3d import read_grids

    configure_threads(import_torch=True)
    if params.lr <= 0 or params.epochs < 0 or params.eval_epochs < 0 or params.patience < 1:
        raise InputError(f"refine: lr {params.lr} must be > 0, epochs {params.epochs}/{params.eval_epochs} >= 0, "
                         f"patience {params.patience} >= 1")
    if not params.object_lr_scale > 0:
        raise InputError(f"refine.object_lr_scale: expected > 0, got {params.object_lr_scale}")
    if params.turn_scan_deg < 0 or not params.turn_scan_step_deg > 0:
        raise InputError(f"refine: turn_scan_deg {params.turn_scan_deg} must be >= 0 and turn_scan_step_deg "
                         f"{params.turn_scan_step_deg} > 0")
    if params.turn_scan_loss not in ("photometric", "texture"):
        raise InputError(f"refine.turn_scan_loss: expected 'photometric' or 'texture', got {params.turn_scan_loss!r}")
    if not params.turn_scan_sigma_px > 0 or params.turn_scan_grow_px < 0:
        raise InputError(f"refine: turn_scan_sigma_px {params.turn_scan_sigma_px} must be > 0 and turn_scan_grow_px "
                         f"{params.turn_scan_grow_px} >= 0")
    if params.lr_final is not None and not params.lr_final > 0:
        raise InputError(f"refine.lr_final: expected > 0 or None, got {params.lr_final}")
    try:
        objs = read_objects(objects)
    except ValueError as e:
        raise InputError(f"pair.objects: {e}") from None
    ids = [int(i) for i in objects.column("id").to_pylist()]
    cls = dict(zip(ids, [o.cls for o in objs]))
    dT0 = {i: o.dT for i, o in zip(ids, objs)}
    cams = CameraSet.from_table(post_cameras)
    if len(post_images) != len(cams):
        raise InputError(f"ingest.post_images has {len(post_images)} frames, localize.cameras {len(cams)} rows")
    if not cams.has_pose.all():
        raise InputError(f"localize.cameras: post views {[n for n, ok in zip(cams.names, cams.has_pose) if not ok]} have no pose")
    if len(set(zip(cams.width.tolist(), cams.height.tolist()))) != 1:
        raise InputError("localize.cameras: post views of different image sizes are not supported")
    gr = read_grids(grids, ids)
    det = [k for k, s in enumerate(cams.split) if s == "det"]
    ev = [k for k, s in enumerate(cams.split) if s == "eval"]
    lib = library_params(params, RefineParams)  # eval_epochs and ignore_dilation_px are the stage's own

    # Joint refinement at the detection views: the model with removed objects dropped and moved
    # objects' Gaussians selected (not yet moved: refine_poses applies the pose changes itself).
    g, keep, masks = moved_model(model, cls, {}, gaussians)
    moved = [i for i in ids if cls[i] == "moved" and i in masks and masks[i].any()]
    dcams = cams.subset(det)
    images = np.stack([np.asarray(post_images[k]) for k in det])
    keep_px = loss_pixels(g, masks, moved, dT0, gr, cls, dcams, params)
    used = keep_px.reshape(len(det), -1).mean(1)
    ctx.log(f"detection views: fraction of pixels in the loss {np.round(used, 3).tolist()}")
    if (used < 0.05).any():
        # An oversized 3D mask (e.g. a template cloud with background points) hides the whole
        # view: the loss has no gradient there and the poses stay where they started.
        ctx.log(f"warning: detection views {np.flatnonzero(used < 0.05).tolist()} have < 5 % of pixels in the loss")
    up = None
    if moved and params.turn_scan_deg > 0:
        up = support_up(pre_cameras, points)
    res = refine_poses(g, [masks[i] for i in moved], np.stack([dT0[i] for i in moved]) if moved else np.zeros((0, 4, 4)),
                       dcams.w2c, dcams.K, images, keep_px, lib, progress=ctx.progress, up=up)
    if res.turns_deg is not None:
        ctx.log(f"turn scan about the support normal: {dict(zip(moved, np.round(res.turns_deg, 3).tolist()))} deg")
    dT = dict(dT0)
    dT.update({i: res.dTs[j] for j, i in enumerate(moved)})
    w2c = cams.w2c.copy()
    w2c[det] = res.w2cs
    ctx.log(f"joint refinement: {len(res.loss_curve)} epochs, best {res.best_epoch}, final loss {res.final_loss:.4f}")
    curve = [("joint", e, float(v)) for e, v in enumerate(res.loss_curve)]

    # Evaluation cameras alone, against the moved model.
    ev_final = None
    if ev and params.eval_epochs > 0:
        gm, _, _ = moved_model(model, cls, {i: dT[i] for i in moved}, gaussians)
        ecams = cams.subset(ev)
        images = np.stack([np.asarray(post_images[k]) for k in ev])
        pe = RefineParams(**{**lib.__dict__, "epochs": params.eval_epochs})
        # Old locations (revealed background) and inserted objects are unknown to the moved model.
        keep_px = loss_pixels(g, masks, moved, dT, gr, cls, ecams, params)
        er = refine_cameras(gm, ecams.w2c, ecams.K, images, keep_px, pe, progress=ctx.progress)
        w2c[ev] = er.w2cs
        ev_final = er.final_loss
        curve += [("eval", e, float(v)) for e, v in enumerate(er.loss_curve)]
        ctx.log(f"evaluation cameras: {len(er.loss_curve)} epochs, final loss {er.final_loss:.4f}")

    out_cams = CameraSet(cams.names, cams.width, cams.height, cams.K, w2c, cams.has_pose, cams.split, cams.distortion)
    n = len(ids)
    flat = lambda d: pa.FixedSizeListArray.from_arrays(  # noqa: E731
        pa.array(np.stack([d[i] for i in ids]).reshape(n * 16) if n else np.zeros(0), pa.float64()), 16)
    table = pa.table({"id": pa.array(ids, pa.int64()), "class": pa.array([cls[i] for i in ids], pa.string()),
                      "dT": flat(dT), "dT_initial": flat(dT0),
                      "refined": pa.array([i in moved for i in ids], pa.bool_())},
                     metadata={"gscd.schema": "gscd.refined_objects", "gscd.schema_version": "1"})
    loss = pa.table({"phase": [c[0] for c in curve], "epoch": pa.array([c[1] for c in curve], pa.int64()),
                     "loss": pa.array([c[2] for c in curve], pa.float64())})
    stats = {"joint_epochs": len(res.loss_curve), "joint_best_epoch": res.best_epoch, "joint_final_loss": res.final_loss,
             "eval_final_loss": ev_final, "n_gaussians": int(keep.sum()), "refined_objects": moved,
             "turn_scan_deg": None if res.turns_deg is None else dict(zip(map(str, moved), res.turns_deg.tolist()))}
    return {"objects": table, "cameras": out_cams.to_table(), "loss": loss, "stats": stats}

