"""Stage ``update``: fast sparse-view 3DGS update (paper VI.C) of the pre-change model.

Moves the Gaussians of each moved object (`segment3d.gaussians` ``o<id>``) by its refined pose
change (`refine.objects`), deletes those of removed objects, freezes every pre-trained Gaussian,
duplicates those near the moved/removed objects' old 3D masks (`segment3d.grids`), adds
Gaussians at the nodes of inserted objects' masks, and optimises only the new ones on the
post-change detection views (gscd.apps.update). Evaluation: PSNR / SSIM inside the move-in and
move-out regions of the evaluation views for the updated and the unchanged pre-change model;
regions are the scene's ground truth (``gt/move_in_%05d.png`` / ``gt/move_out_%05d.png`` by
post frame number, synthetic scenes); without them the metrics are skipped.

Costs ~1-3 min on one CPU core for a 60k-Gaussian model at 160x120 (1000 steps), so it is not in
the default stage list of workflows/cd.toml: add ``"update"`` there, or run it explicitly.
Outputs: ``model`` arrays (the updated model; ``gscd artifact export SCENE:update/model x.ply``),
``log`` table, ``metrics`` json.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, InputError, exporter, stage
from stages import library_params
from stages.reset_plan import apply_refined, read_object_grids, read_objects
from stages.train import write_model_ply


@dataclass
class UpdateStageParams:
    iterations: int = 1000
    """Optimisation steps of the new Gaussians (paper: 1000)."""
    refine_every: int = 100
    """Densify / prune the new Gaussians every this many steps (paper: 100)."""
    reveal_radius: float = 0.03
    """Pre-trained Gaussians within this distance (normalised units) of a moved / removed object's
    old 3D mask, outside every object, are duplicated."""
    max_duplicates: int = 20_000
    """Cap on the duplicated Gaussians (nearest first)."""
    inserted_max: int = 5_000
    """Cap on the Gaussians added per inserted object."""
    resolution_scale: float = 0.5
    """Optimise and evaluate at this fraction of the post image size (as `train`)."""
    max_new: int = 60_000
    """Cap on the new Gaussians during densification (0: none)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Background colour; must match `train.background`."""
    backend: str = "auto"
    """Renderer backend: 'auto', 'cpu', 'torch' or 'gsplat'."""
    seed: int = 0
    """Seed of the view order and the subsamples."""


def gt_regions(scene_path, names: list[str], size: tuple[int, int]) -> dict | None:
    """(V, h, w) bool move-in / move-out masks of the evaluation views from the scene's ``gt/``
    (by the frame number in each camera name), resized to ``size`` (w, h); None when absent."""
    import cv2

    from gscd.scene.loader import frame_number

    if scene_path is None:
        return None
    out = {"move_in": [], "move_out": []}
    for n in names:
        j = frame_number(n)
        for region in out:
            p = Path(scene_path) / "gt" / f"{region}_{j:05d}.png" if j is not None else None
            if p is None or not p.is_file():
                return None
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            out[region].append(cv2.resize((m > 127).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0)
    return {k: np.stack(v) for k, v in out.items()} if names else None


@stage(
    name="update",
    version="1",
    params=UpdateStageParams,
    inputs={"model": "train.model", "objects": "pair.objects", "refined": "?refine.objects",
            "grids": "segment3d.grids", "gaussians": "segment3d.gaussians", "post_cameras": "localize.cameras",
            "refined_cameras": "?refine.cameras", "post_images": "ingest.post_images", "pre_cameras": "sfm.cameras",
            "scene": "scene"},
    outputs={"model": "arrays", "log": "table", "metrics": "json"},
    env=("torch_threads", "renderer"),
)
def update(ctx: Ctx, params: UpdateStageParams, model, objects, refined, grids, gaussians, post_cameras,
           refined_cameras, post_images, pre_cameras, scene) -> dict:
    import pyarrow as pa

    from gscd.apps.update import (UpdateParams, concat, duplicate, edit_model, evaluate_regions, inserted_gaussians,
                                  optimise_new, reveal_candidates, summarise)
    from gscd.cameras import CameraSet
    from gscd.runtime import configure_threads
    from gscd.splat.model import Gaussians
    from gscd.splat.train import prepare_views, scene_scale

    configure_threads(import_torch=True)
    t0 = time.perf_counter()
    try:
        lib = library_params(params, UpdateParams)
        g = Gaussians.from_arrays(model)
    except ValueError as e:
        raise InputError(f"update: {e}") from None
    objs = apply_refined(read_objects(objects), refined, "refine.objects")
    grid_of = read_object_grids(grids, objs)
    n = len(g)

    def mask_of(oid: int) -> np.ndarray:
        m = np.zeros(n, bool)
        if f"o{oid}" in gaussians:
            idx = np.asarray(gaussians[f"o{oid}"], np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise InputError(f"segment3d.gaussians: o{oid} indexes outside the {n} Gaussians of train.model")
            m[idx] = True
        return m

    moved = [o for o in objs if o["cls"] == "moved"]
    removed = [o for o in objs if o["cls"] == "removed"]
    inserted = [o for o in objs if o["cls"] == "inserted" and o["id"] in grid_of]
    moved_masks = [mask_of(o["id"]) for o in moved]
    removed_masks = [mask_of(o["id"]) for o in removed]
    edited, _ = edit_model(g, moved_masks, np.stack([o["dT"] for o in moved]) if moved else np.zeros((0, 4, 4)),
                           removed_masks)
    in_objects = np.zeros(n, bool)
    for m in moved_masks + removed_masks:
        in_objects |= m
    old = [grid_of[o["id"]].occupied_points() for o in moved + removed if o["id"] in grid_of]
    dup_idx = reveal_candidates(g.means.numpy(), old, lib.reveal_radius, in_objects, lib.max_duplicates)
    parts = [duplicate(g, dup_idx)]
    for k, o in enumerate(inserted):
        gr = grid_of[o["id"]]
        pts = gr.occupied_points()
        if len(pts):
            parts.append(inserted_gaussians(pts, float(gr.spacing.max()), g.sh_degree, lib.inserted_max,
                                            seed=lib.seed + k))
    new = concat(*parts)
    ctx.log(f"{sum(int(m.sum()) for m in moved_masks)} Gaussians moved, {sum(int(m.sum()) for m in removed_masks)} "
            f"deleted, {len(dup_idx)} duplicated near revealed regions, {len(new) - len(dup_idx)} for inserted objects")

    cams = CameraSet.from_table(refined_cameras if refined_cameras is not None else post_cameras)
    if len(cams) != len(post_images):
        raise InputError(f"ingest.post_images: {len(post_images)} frames but the post cameras have {len(cams)} rows")
    det = [i for i, s in enumerate(cams.split) if s == "det"]
    ev = [i for i, s in enumerate(cams.split) if s == "eval"]
    if not det:
        raise InputError("localize.cameras: no detection ('det') views to update the model with")
    try:
        imgs, viewmats, Ks, w, h = prepare_views(np.stack([np.asarray(post_images[i]) for i in det]), cams.subset(det),
                                                 params.resolution_scale)
    except ValueError as e:
        raise InputError(f"update: {e}") from None
    extent = scene_scale(CameraSet.from_table(pre_cameras))
    res = optimise_new(edited, new, imgs, viewmats, Ks, w, h, extent, lib, progress=ctx.progress)
    updated = concat(edited, res.new)
    seconds = time.perf_counter() - t0
    metrics = {"seconds": seconds, "optimise_seconds": res.seconds, "n_pretrained": len(edited), "n_new_initial": len(new),
               "n_new": len(res.new), "n_duplicated": int(len(dup_idx)), "width": w, "height": h,
               "iterations": lib.iterations, "scene_scale": extent, "regions": None}
    if ev:
        ecams = cams.subset(ev)
        try:
            eimgs, evm, eKs, _, _ = prepare_views(np.stack([np.asarray(post_images[i]) for i in ev]), ecams,
                                                  params.resolution_scale)
        except ValueError as e:
            raise InputError(f"update: evaluation views: {e}") from None
        regions = gt_regions(getattr(scene, "path", None), list(ecams.names), (w, h))
        if regions is not None:
            rows = evaluate_regions({"updated": updated, "pre": g}, eimgs, evm, eKs, w, h, regions, lib.background, lib.backend)
            metrics["regions"] = summarise(rows)
            metrics["region_rows"] = rows
            for name, regs in metrics["regions"].items():
                ctx.log(f"{name}: " + ", ".join(f"{r} PSNR {v['psnr']:.2f} dB SSIM {v['ssim']:.3f}" for r, v in regs.items()))
        else:
            ctx.log("no ground-truth move-in / move-out masks for the evaluation views: region metrics skipped")
    ctx.log(f"update: {len(res.new)} new Gaussians, {seconds:.1f} s")
    log = res.log or [{"step": 0, "view": 0, "loss": float("nan"), "psnr": float("nan"), "n_new": len(new),
                       "cloned": 0, "split": 0, "pruned": 0}]
    table = pa.table({k: [row[k] for row in log] for k in log[0]})
    return {"model": updated.to_arrays(), "log": table, "metrics": metrics}


@exporter("update", "model")
def export_updated_ply(value, out_path: Path) -> list[Path]:
    """Write the updated model as a 3DGS PLY (INRIA layout) at ``out_path``."""
    return write_model_ply(value, out_path, "update.model")
