"""Stage `project`: occlusion-aware change masks at every evaluation view (method step 10, paper IV.H).

Move-out masks: the occupied voxels of moved and removed objects at their old location, checked
against the pre-change model's depth. Move-in masks: moved objects' voxels moved by the refined
pose change, checked against the moved model's depth (removed objects dropped, moved objects'
Gaussians moved). Inserted objects are not in any model, so a depth check would drop them
everywhere: their move-in mask is the voxel projection, minus pixels where the moved model
has a surface in front of the object's nearest voxel.

The single output ``masks`` is a folder in the 3DGS-CD output layout: per evaluation frame
number N (the number in its file name) ``masks_new/mask_%05d.png`` (move-out) and
``masks_new/mask_new_%05d.png`` (move-in), uint8 0/255, so that
``gscd artifact export SCENE:project OUT`` gives exactly that folder.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages import library_params


@dataclass
class ProjectStageParams:
    check_dilation: int = 5
    """Extra 26-neighbourhood dilation passes of the 3D mask used by the occlusion check
    (authors: 1 at 300 nodes per axis). Why more: in evaluation views far from the detection
    views the rendered pre-change depth of an object lands a few nodes off its carved grid (demo:
    median 4-8 nodes for the removed can, 0 in the view beside the detection views), and the
    check then drops the object's own pixels. 5 nodes at 96 per axis are ~9 % of the object's
    box; an occluder in front lies farther. Measured with 4 over a once-dilated grid (the same
    reach as 5 over the undilated grid `segment3d.dilation` = 0 gives now): demo F1 0.73 -> 0.84,
    mix seed 1 0.83 -> 0.89, multi_move seed 1 0.86 -> 0.94, swap seed 1 0.87 -> 0.85 (a wrong
    pose grows), seed 2 all equal or better."""
    occlusion_check: bool = True
    """Apply the depth check; False writes the voxel-projection masks."""
    fill_holes: bool = True
    """Fill the holes enclosed by each moved/removed object's checked mask (authors: no): they
    are the object's own pixels whose rendered depth strayed from the carved grid."""
    footprint_scale: float = 1.0
    """Each projected node covers a square of this many projected voxel spacings."""
    footprint_closed: bool = True
    """Moved and removed objects: close the gaps between the projected nodes' pixels and grow the
    outline by half a footprint rounded, instead of growing every node's pixel by half a
    footprint rounded up (gscd.change.project.initial_mask; False until session 33). Why: the
    growth jumped from none to a pixel all round as a node's footprint passed 1 px, and the
    depth check keeps that fringe where the background lies within its reach. Over the 16 mix,
    swap and multi_move scenes: 10 higher by 0.001-0.007 (swap seed 8 0.971 -> 0.978, swap seed
    2 0.976 -> 0.981, mix seed 3 0.963 -> 0.969), the demo 0.9571 -> 0.9568 (P 0.956 -> 0.964,
    R 0.958 -> 0.950), 5 equal; held-out swap and multi_move seed 18 0.966 -> 0.969, 0.905 ->
    0.909. Inserted grids keep the growth: they are eroded a node layer, and closed they lost
    recall (insert_only seeds 3, 6, 8 -0.012..-0.017, seeds 0, 10 +0.003, +0.012)."""
    inserted_depth_margin: float = 0.02
    """Inserted objects: a pixel is occluded when the moved model's depth is nearer than the
    object's nearest projected voxel by more than this (normalised units)."""
    covered_weight: float | None = 0.5
    """Add back the pixels within `covered_reach_px` of a moved/removed object's checked mask
    where the rendered weight of the objects' own Gaussians (those inside their grids) exceeds
    this (None: off, authors). Why: along an object's outline the expected depth blends the
    object and what lies behind it, lands outside the grid, and the depth check drops the
    object's own outline pixels (demo: 653 of 8,844 move-out pixels missed, 496 of them on the
    outline; with the check off, 231). An occluder in front takes the weight, so it stays out."""
    covered_reach_px: int = 2
    """How far (pixels) from the checked mask `covered_weight` may add pixels."""
    backend: str = "auto"
    """Renderer backend of the depth maps."""
    depth_max_scale: float | None = 0.1
    """Depth maps from the Gaussians no larger than this x the scene scale where they cover a
    pixel (as `render_post.depth_max_scale`: large faint Gaussians pull the expected depth
    towards the camera); None = all."""


def frame_number(name: str) -> int:
    """Frame id N of a camera name: the last number in its file stem (``rgb_new/frame_00003.png`` -> 3)."""
    m = re.findall(r"\d+", Path(name).stem)
    if not m:
        raise InputError(f"camera name {name!r}: no frame number in the file name (expected e.g. frame_00001.png)")
    return int(m[-1])


def read_masks(folder: Path, numbers) -> tuple[np.ndarray, np.ndarray]:
    """`project.masks` folder -> move-out (V, H, W) bool, move-in (V, H, W) bool for frame ``numbers``."""
    import cv2

    outs, ins = [], []
    for n in numbers:
        for name, dst in ((f"mask_{n:05d}.png", outs), (f"mask_new_{n:05d}.png", ins)):
            p = Path(folder) / "masks_new" / name
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{p}: missing or unreadable mask (expected a 0/255 PNG)")
            dst.append(img > 0)
    return np.stack(outs), np.stack(ins)


def inserted_mask(grid, K, w2c, W, H, depth, params: ProjectStageParams) -> np.ndarray:
    """(H, W) bool: an inserted object's voxel projection where nothing of the moved model is in front."""
    from gscd.change.project import initial_mask
    from gscd.change.voxels import pixel_index

    init = initial_mask(grid, None, K, w2c, W, H, params.footprint_scale)
    if not params.occlusion_check or not init.any():
        return init
    pts = grid.occupied_points()
    rows, cols, ok = pixel_index(pts, K, w2c, W, H)
    z = pts @ w2c[2, :3] + w2c[2, 3]
    near = np.full((H, W), np.inf)
    np.minimum.at(near, (rows[ok], cols[ok]), z[ok])
    # Pixels of the footprint dilation have no node of their own: take the nearest voxel depth overall.
    near = np.where(np.isfinite(near), near, z[ok].min() if ok.any() else np.inf)
    return init & ~(depth < near - params.inserted_depth_margin)


def member_weights(g, members: np.ndarray, cams, backend: str = "auto") -> np.ndarray:
    """(C, H, W) float32: the rendered weight sum_i(alpha_i T_i) of the Gaussians ``members``
    ((N,) bool) of model ``g`` (gscd.splat.model.Gaussians) at cameras ``cams``: the share of each
    pixel they explain, in front of and behind the rest of the model."""
    import torch

    from gscd.splat.render import rasterize

    members = np.asarray(members, bool)
    assert members.shape == (len(g),), (members.shape, len(g))
    out = np.zeros((len(cams), int(cams.height.max(initial=0)), int(cams.width.max(initial=0))), np.float32)
    if not members.any():
        return out
    feature = torch.from_numpy(members.astype(np.float32))[:, None].repeat(1, 3)
    for c in range(len(cams)):
        W, H = int(cams.width[c]), int(cams.height[c])
        img, _, _ = rasterize(g.means, g.unit_quats(), g.scales(), g.opacities(), feature,
                              torch.as_tensor(cams.w2c[c:c + 1], dtype=torch.float32),
                              torch.as_tensor(cams.K[c:c + 1], dtype=torch.float32), W, H, backend=backend)
        out[c, :H, :W] = img[0, ..., 0].numpy()
    return out


@stage(
    name="project",
    version="5",
    params=ProjectStageParams,
    inputs={"model": "train.model", "grids": "segment3d.grids", "gaussians": "segment3d.gaussians",
            "objects": "refine.objects", "cameras": "refine.cameras", "pre_cameras": "sfm.cameras"},
    outputs={"masks": "dir"},
    env=("torch_threads", "renderer"),
)
def project(ctx: Ctx, params: ProjectStageParams, model, grids, gaussians, objects, cameras, pre_cameras) -> dict:
    import cv2

    from gscd.cameras import CameraSet
    from gscd.change.project import ProjectParams, add_covered, project_masks
    from gscd.splat.model import Gaussians
    from stages.refine import moved_model
    from stages.render_post import RenderPostParams, check_depth_max_scale, model_scene_scale, render_views
    from stages.segment3d import read_grids

    check_depth_max_scale(params.depth_max_scale, "project")
    if params.covered_weight is not None and not (0 < params.covered_weight < 1 and params.covered_reach_px >= 0):
        raise InputError(f"project.covered_weight {params.covered_weight} must be in (0, 1) or None, "
                         f"covered_reach_px {params.covered_reach_px} >= 0")

    d = objects.to_pydict()
    ids = [int(i) for i in d["id"]]
    cls = dict(zip(ids, d["class"]))
    dT = {i: np.asarray(t, np.float64).reshape(4, 4) for i, t in zip(ids, d["dT"])}
    gr = read_grids(grids, ids)
    cams = CameraSet.from_table(cameras)
    ev = [k for k, s in enumerate(cams.split) if s == "eval"]
    if not ev:
        raise InputError("refine.cameras: no post-change camera has split 'eval' (evaluation view)")
    ecams = cams.subset(ev)
    numbers = [frame_number(n) for n in ecams.names]
    if len(set(numbers)) != len(numbers):
        raise InputError(f"refine.cameras: evaluation frame numbers {numbers} are not unique")
    rp = RenderPostParams(backend=params.backend, depth_max_scale=params.depth_max_scale)
    scale = model_scene_scale(pre_cameras)
    _, depth_pre, _ = render_views(model, ecams, rp, scene_scale=scale)
    gm, keep, moved_masks = moved_model(model, cls, {i: dT[i] for i in ids if cls[i] == "moved"}, gaussians)
    arrays = {k: getattr(gm, k).numpy() for k in ("means", "quats", "log_scales", "logit_opacities", "sh")}
    _, depth_moved, _ = render_views(arrays, ecams, rp, scene_scale=scale)
    lib = library_params(params, ProjectParams)
    out_ids = [i for i in ids if cls[i] in ("moved", "removed") and i in gr]
    in_ids = [i for i in ids if cls[i] == "moved" and i in gr]
    new_ids = [i for i in ids if cls[i] == "inserted" and i in gr]
    w_out = w_in = None
    if params.covered_weight is not None:
        # The moved objects' Gaussians in the moved model; with the removed ones (those the moved
        # model left out), the gone objects' Gaussians in the pre-change model.
        moved_members = np.zeros(len(gm), bool)
        for m in moved_masks.values():
            moved_members |= m
        gone = ~keep
        gone[np.flatnonzero(keep)[moved_members]] = True
        w_out = member_weights(Gaussians.from_arrays(model), gone, ecams, params.backend)
        w_in = member_weights(gm, moved_members, ecams, params.backend)
    folder = ctx.out_dir("masks") / "masks_new"
    folder.mkdir(parents=True, exist_ok=True)
    for v in range(len(ecams)):
        W, H, K, w2c = int(ecams.width[v]), int(ecams.height[v]), ecams.K[v], ecams.w2c[v]
        mo = project_masks([gr[i] for i in out_ids], [None] * len(out_ids), K, w2c, W, H, depth_pre[v], lib).mask
        mi = project_masks([gr[i] for i in in_ids], [dT[i] for i in in_ids], K, w2c, W, H, depth_moved[v], lib).mask
        if w_out is not None:
            mo = add_covered(mo, w_out[v, :H, :W], params.covered_weight, params.covered_reach_px)
            mi = add_covered(mi, w_in[v, :H, :W], params.covered_weight, params.covered_reach_px)
        for i in new_ids:
            mi |= inserted_mask(gr[i], K, w2c, W, H, depth_moved[v], params)
        cv2.imwrite(str(folder / f"mask_{numbers[v]:05d}.png"), mo.astype(np.uint8) * 255)
        cv2.imwrite(str(folder / f"mask_new_{numbers[v]:05d}.png"), mi.astype(np.uint8) * 255)
        ctx.log(f"{ecams.names[v]}: move-out {int(mo.sum())} px, move-in {int(mi.sum())} px")
    return {"masks": None}
