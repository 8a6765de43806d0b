"""Stage `associate`: object templates from move-out masks, move-in groups (method step 5).

Outputs: ``templates`` (`gscd.change.associate.templates_to_arrays`, keys ``t<k>.*``: the kept
templates, then the candidates the view rule dropped, each flagged by a ``t<k>.candidate``
key), ``move_in_groups`` (keys ``g<k>.*``), ``observations`` (one row per mask of each template,
candidate and group), ``stats``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages import library_params


@dataclass
class AssociateParams:
    cloud_distance: Literal["reprojection", "min_nn", "hausdorff"] = "reprojection"
    """Template-to-mask cost: 'reprojection' 1 - how much of each side's cloud lands in the other
    side's masks (two look-alike objects a few cm apart have nearly touching clouds), 'min_nn'
    smallest nearest-neighbour distance (authors' code) or 'hausdorff' (paper's text)."""
    min_overlap: float = 0.3
    """reprojection: the overlap a template must exceed to take a mask."""
    min_similarity: float = 0.4
    """Embedding cosine similarity a geometric match must exceed (also groups move-in masks)."""
    min_view_fraction: float = 0.25
    """Templates seen in this fraction of detection views or fewer are dropped."""
    candidates: bool = True
    """Templates the view rule (``min_view_fraction``) drops are passed on as candidates:
    segment3d gives them a grid and `pair` keeps one only where it explains an inserted object's
    move-in group (silhouettes and appearance, as a removed object's); the others are left out.
    Why: where two objects traded places, one's old place is now covered by the other, and its
    move-out shows in one view of four (held-out swap seed 6's small box: dropped, and its new
    place was reported inserted). False: dropped templates go (authors)."""
    hidden_fraction: float | None = 0.8
    """A view where this fraction of a template's cloud falls inside its move-in masks does not
    count in that fraction's views: a new object hides whether the old one left (mix seed 2: a
    can moved from behind an inserted can shows its move-out in one view of four). None =
    every detection view counts (authors)."""
    foreign_depth_tolerance: float | None = 0.03
    """Drop from each template's cloud the points another of its views sees (z-depth within this
    fraction of the rendered depth there) inside a different move-out mask of that view and
    outside the template's own (`gscd.change.foreign_points`). Why: a mask that merges two
    changed objects in one view puts part of the other object into the template, and
    segment3d's prompt box then spans both (swap seed 3: two cans side by side in view 0, apart
    in view 1). None = keep the clouds whole (authors)."""
    cloud_percentile: float = 98.0
    """Per-mask clouds keep points within this percentile of distance to their median."""
    depth_mad_k: float | None = 3.0
    """Drop move-out mask pixels whose rendered depth is more than this many robust sigmas
    (1.4826 MAD) from the mask's median depth before building its cloud and 3D features, so
    background seen through a spilling mask stays out of the template. None = off (authors)."""
    mask_embedding: Literal["medoid", "l1_median"] = "medoid"
    """Per-mask embedding: medoid of sampled vectors (code) or their L1-median (paper)."""
    embedding_samples: int = 50
    """Embedding vectors sampled inside each mask (<= 0: all)."""
    embedding_cell_px: int = 8
    """Pixel size of the dense embedding grid the samples are read from (the encoder map has
    16 px cells; 8 keeps it lossless without a full-resolution 256-channel map)."""
    min_alpha: float = 0.5
    """Rendered depth counts only where the render's alpha exceeds this (elsewhere it is the
    filled-in maximum depth)."""
    segmenter: Literal["mobilesam", "efficientsam"] = "mobilesam"
    """Segmenter whose encoder gives the mask embeddings."""
    segmenter_checkpoint: str | None = None
    """mobilesam: optional path of another mobile_sam.pt."""
    efficientsam_encoder: str | None = None
    """efficientsam: path of efficient_sam_vitt_encoder.onnx."""
    efficientsam_decoder: str | None = None
    """efficientsam: path of efficient_sam_vitt_decoder.onnx."""
    matcher: Literal["xfeat_lighterglue", "aliked_lightglue"] = "xfeat_lighterglue"
    """Sparse features inside the masks (classification must use the same)."""
    max_keypoints: int = 2048
    """Keypoints detected per image."""
    seed: int = 0
    """Seed of the embedding sampling."""
    move_in_grouping: Literal["geometry", "embedding"] = "geometry"
    """'geometry': group move-in masks by the 3D consistency of their viewing cones
    (`gscd.change.grouping`), the masks it leaves by embedding; 'embedding': by embedding
    similarity alone (authors)."""
    group_min_hit_fraction: float = 0.75
    """geometry: fraction of the views seeing a point whose move-in masks it must fall in."""
    group_depth_tolerance: float = 0.03
    """geometry: a point beyond (1 + this) x the pre-change depth of its pixel is hidden."""
    group_min_signature_fraction: float = 0.05
    """geometry: mask combinations holding fewer points than this fraction of the largest are
    ignored."""
    group_min_visible_share: float = 0.3
    """geometry: a mask two groups share stays in one only where that group is in front on at
    least this share of the pixels it reaches."""


def masks_per_view(stack, table, kind: str, n_views: int) -> list[np.ndarray]:
    """change2d's mask stack (Nm, H, W) + its ``masks`` table -> per view a (K, H, W) bool stack.

    Row ``index`` of the table (with ``kind`` = 'move_out' / 'move_in') describes ``stack[index]``
    and names its detection ``view``; masks keep the table's order within a view.
    """
    need = {"index", "view", "kind"}
    if not need <= set(table.column_names):
        raise InputError(f"change2d.masks: missing column(s) {sorted(need - set(table.column_names))}")
    d = table.to_pydict()
    rows = [(v, i) for v, i, k in zip(d["view"], d["index"], d["kind"]) if k == kind]
    if rows and (max(i for _, i in rows) >= len(stack) or max(v for v, _ in rows) >= n_views):
        raise InputError(f"change2d.masks: {kind} rows point past the {len(stack)} masks / {n_views} views")
    shape = tuple(stack.shape[1:])
    out = []
    for view in range(n_views):
        idx = [i for v, i in rows if v == view]
        out.append(np.stack([np.asarray(stack[i]) != 0 for i in idx]) if idx else np.zeros((0, *shape), bool))
    return out


def detection_cameras(cameras_table, n_views: int, what: str):
    from gscd.cameras import CameraSet

    cams = CameraSet.from_table(cameras_table)
    det = [i for i, s in enumerate(cams.split) if s == "det"]
    if len(det) != n_views:
        raise InputError(f"{what}: {len(det)} cameras with split 'det' but {n_views} rendered detection views")
    cams = cams.subset(det)
    if not cams.has_pose.all():
        raise InputError(f"{what}: detection view(s) {np.flatnonzero(~cams.has_pose).tolist()} have no pose")
    return cams, det


def check_grouping(params: AssociateParams) -> None:
    if params.move_in_grouping not in ("geometry", "embedding"):
        raise InputError(f"associate.move_in_grouping: {params.move_in_grouping!r} is not 'geometry' or 'embedding'")
    for name in ("group_min_hit_fraction", "group_min_visible_share", "group_min_signature_fraction"):
        if not 0.0 <= getattr(params, name) <= 1.0:
            raise InputError(f"associate.{name}: {getattr(params, name)} must be in [0, 1]")
    if params.group_depth_tolerance < 0:
        raise InputError(f"associate.group_depth_tolerance: {params.group_depth_tolerance} must be >= 0")
    if params.foreign_depth_tolerance is not None and params.foreign_depth_tolerance < 0:
        raise InputError(f"associate.foreign_depth_tolerance: {params.foreign_depth_tolerance} must be >= 0 or None")


def covered_depth(depth, alpha, min_alpha: float) -> np.ndarray:
    """(H, W) float64 rendered depth, inf where the render's alpha is at most ``min_alpha``
    (nothing of the model there to bound a ray)."""
    d = np.asarray(depth, np.float64).copy()
    d[np.asarray(alpha) <= min_alpha] = np.inf
    return d


def geometric_groups(obs_in, ins, render_depth, render_alpha, cams, params: AssociateParams):
    """Move-in observations grouped by `gscd.change.grouping.group_move_in` -> Templates.

    obs_in: per view its observations (row j is mask j); ins: per view (K, H, W) masks. The
    pre-change depth counts only where the render's alpha exceeds min_alpha (else unbounded).
    """
    from gscd.change.associate import Template
    from gscd.change.grouping import GroupingParams, ViewData, group_move_in

    check_grouping(params)
    gp = GroupingParams(min_hit_fraction=params.group_min_hit_fraction, depth_tolerance=params.group_depth_tolerance,
                        min_signature_fraction=params.group_min_signature_fraction,
                        min_visible_share=params.group_min_visible_share)
    views = [ViewData(ins[v], covered_depth(render_depth[v], render_alpha[v], params.min_alpha), cams.K[v], cams.w2c[v])
             for v in range(len(ins))]
    return [Template([obs_in[v][j] for v, j in members]) for members in group_move_in(views, gp)]


@stage(
    name="associate",
    version="10",
    params=AssociateParams,
    inputs={
        "move_out": "change2d.move_out",
        "move_in": "change2d.move_in",
        "masks": "change2d.masks",
        "render_rgb": "render_post.rgb",
        "render_depth": "render_post.depth",
        "render_alpha": "render_post.alpha",
        "render_embeddings": "change2d.render_embeddings", "capture_embeddings": "change2d.capture_embeddings",
        "post_images": "ingest.post_images",
        "post_cameras": "localize.cameras",
    },
    outputs={"templates": "arrays", "move_in_groups": "arrays", "observations": "table", "stats": "json"},
    env=("torch_threads",),
)
def associate(ctx: Ctx, params: AssociateParams, move_out, move_in, masks, render_rgb, render_depth, render_alpha,
              render_embeddings, capture_embeddings, post_images, post_cameras) -> dict:
    import pyarrow as pa

    from gscd.change.associate import (
        AssociationParams, associate_move_in, associate_move_out, move_in_observation, move_out_observation,
        templates_to_arrays,
    )
    from gscd.models.features import get_matcher
    from gscd.models.segmenter import get_segmenter

    if not 0.0 <= params.min_view_fraction < 1.0:
        raise InputError(f"associate.min_view_fraction: {params.min_view_fraction} must be in [0, 1)")
    if params.hidden_fraction is not None and not 0.0 < params.hidden_fraction <= 1.0:
        raise InputError(f"associate.hidden_fraction: {params.hidden_fraction} must be in (0, 1] or None")
    if not -1.0 <= params.min_similarity <= 1.0:
        raise InputError(f"associate.min_similarity: {params.min_similarity} must be in [-1, 1]")
    n = len(render_depth)
    cams, det = detection_cameras(post_cameras, n, "localize.cameras")
    if len(post_images) < max(det) + 1:
        raise InputError(f"ingest.post_images: {len(post_images)} images, camera table has {max(det) + 1}")
    outs = masks_per_view(move_out, masks, "move_out", n)
    ins = masks_per_view(move_in, masks, "move_in", n)
    if not 0.0 <= params.min_overlap < 1.0:
        raise InputError(f"associate.min_overlap: {params.min_overlap} must be in [0, 1)")
    if params.depth_mad_k is not None and params.depth_mad_k <= 0:
        raise InputError(f"associate.depth_mad_k: {params.depth_mad_k} must be > 0 or None")
    check_grouping(params)
    lib = library_params(params, AssociationParams)
    seg = get_segmenter(params.segmenter, params.segmenter_checkpoint, params.efficientsam_encoder,
                        params.efficientsam_decoder)
    matcher = get_matcher(params.matcher)

    if len(render_embeddings) != n or len(capture_embeddings) != n:
        raise InputError(f"change2d embeddings: {len(render_embeddings)} render / {len(capture_embeddings)} capture "
                         f"frames for {n} detection views")

    def dense(image, embedding):
        # change2d embedded the same sharp image with the same segmenter; reuse it.
        import torch

        H, W = image.shape[:2]
        h, w = -(-H // params.embedding_cell_px), -(-W // params.embedding_cell_px)
        return seg.dense_embedding(torch.from_numpy(np.asarray(embedding, np.float32)), h, w).numpy()

    obs_out, obs_in = [], []
    for v in ctx.progress(range(n), desc="associate: masks"):
        rgb, capture = np.asarray(render_rgb[v]), np.asarray(post_images[det[v]])
        depth, alpha = np.asarray(render_depth[v]), np.asarray(render_alpha[v])
        if outs[v].shape[1:] != depth.shape or ins[v].shape[1:] != depth.shape:
            raise InputError(f"change2d masks of view {v}: shape {outs[v].shape[1:]} differs from depth {depth.shape}")
        row = []
        if len(outs[v]):
            f, emb = matcher.extract(rgb, params.max_keypoints), dense(rgb, render_embeddings[v])
            for j, m in enumerate(outs[v]):
                o = move_out_observation(v, j, m, depth, cams.K[v], cams.w2c[v], emb, f.keypoints, f.descriptors,
                                         lib, valid=alpha > params.min_alpha)
                if len(o.cloud):
                    row.append(o)
                else:
                    ctx.log(f"view {v}: move-out mask {j} has no valid rendered depth; skipped")
        obs_out.append(row)
        row = []
        if len(ins[v]):
            f, emb = matcher.extract(capture, params.max_keypoints), dense(capture, capture_embeddings[v])
            row = [move_in_observation(v, j, m, emb, f.keypoints, f.descriptors, lib) for j, m in enumerate(ins[v])]
        obs_in.append(row)

    kept, every = associate_move_out(obs_out, lib, [(ins[v], cams.K[v], cams.w2c[v]) for v in range(n)])
    dropped = [t for t in every if not any(t is k for k in kept)]
    dropped_views = [t.views for t in dropped]
    candidates = dropped if params.candidates else []
    n_foreign = 0
    if params.foreign_depth_tolerance is not None:
        from gscd.change.foreign_points import drop_foreign_points

        depths = [covered_depth(render_depth[v], render_alpha[v], params.min_alpha) for v in range(n)]
        carved = []
        for t in kept + candidates:
            t2, k = drop_foreign_points(t, obs_out, depths, params.foreign_depth_tolerance)
            if k:
                ctx.log(f"template seen in views {t.views}: {k} cloud points another of its views shows in a "
                        f"different move-out mask dropped")
            n_foreign += k
            carved.append(t2)
        kept, candidates = carved[:len(kept)], carved[len(kept):]
    for t in candidates:
        ctx.log(f"template seen in views {t.views} only: a candidate (pair keeps it if it explains a move-in group)")
    for t in kept:
        if len(t.views) <= params.min_view_fraction * n:
            ctx.log(f"template seen in views {t.views} only kept: move-in masks cover its place in the others")
    n_geometric = 0
    if params.move_in_grouping == "geometry":
        groups = geometric_groups(obs_in, ins, render_depth, render_alpha, cams, params)
        n_geometric = len(groups)
        grouped = {(o.view, o.mask_index) for g in groups for o in g.observations}
        groups += associate_move_in([[o for o in row if (o.view, o.mask_index) not in grouped] for row in obs_in], lib)
    else:
        groups = associate_move_in(obs_in, lib)
    rows = {"kind": [], "index": [], "view": [], "mask_index": [], "n_points": [], "n_features": []}
    for kind, ts, first in (("template", kept, 0), ("candidate", candidates, len(kept)), ("move_in", groups, 0)):
        for k, t in enumerate(ts):
            for o in t.observations:
                rows["kind"].append(kind)
                rows["index"].append(first + k)
                rows["view"].append(o.view)
                rows["mask_index"].append(o.mask_index)
                rows["n_points"].append(0 if o.cloud is None else len(o.cloud))
                rows["n_features"].append(len(o.keypoints))
    ctx.log(f"{len(kept)} templates kept of {len(every)} ({len(candidates)} candidates), {len(groups)} move-in "
            f"groups ({n_geometric} by geometry) over {n} views")
    stats = {"n_views": n, "templates_before_filter": len(every), "templates": len(kept),
             "candidates": len(candidates), "dropped_views": dropped_views, "foreign_points_dropped": n_foreign,
             "move_in_groups": len(groups), "geometric_groups": n_geometric}
    arrays = templates_to_arrays(kept + candidates, "t")
    for k in range(len(kept), len(kept) + len(candidates)):
        arrays[f"t{k}.candidate"] = np.ones(1, np.uint8)
    return {
        "templates": arrays,
        "move_in_groups": templates_to_arrays(groups, "g"),
        "observations": pa.table(rows, metadata={"gscd.schema": "gscd.observations"}),
        "stats": stats,
    }
