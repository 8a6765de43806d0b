"""Stage `associate`: object templates from move-out masks, move-in groups (method step 5)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gscd.engine import Ctx, InputError, stage


@dataclass
class AssociateParams:
    cloud_distance: Literal["min_nn", "hausdorff"] = "min_nn"
    """Template-to-mask cost: 'min_nn' smallest nearest-neighbour distance (authors' code) or
    'hausdorff' (paper's text)."""
    min_similarity: float = 0.4
    """Embedding cosine similarity a geometric match must exceed (also groups move-in masks)."""
    min_view_fraction: float = 0.25
    """Templates seen in this fraction of detection views or fewer are dropped."""
    cloud_percentile: float = 98.0
    """Per-mask clouds keep points within this percentile of distance to their median."""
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


def masks_per_view(value, n_views: int, what: str) -> list[np.ndarray]:
    """change2d's masks -> per view a (K, H, W) bool stack.

    Accepts an `arrays` mapping keyed by view (any key ending in the view index, e.g. ``v3`` or
    ``3``, value (K, H, W)), an `array` (Nd, K, H, W) with empty masks as padding, or an `array`
    (Nd, H, W) label map (0 = none, k = mask k).
    """
    if hasattr(value, "keys") and not hasattr(value, "shape"):
        by_view: dict[int, np.ndarray] = {}
        for key in value.keys():
            m = re.search(r"(\d+)$", key)
            if not m:
                raise InputError(f"{what}: key {key!r} does not end in a view index")
            by_view[int(m.group(1))] = np.asarray(value[key]).astype(bool)
        if by_view and max(by_view) >= n_views:
            raise InputError(f"{what}: view {max(by_view)} but only {n_views} detection views")
        out = []
        for v in range(n_views):
            a = by_view.get(v)
            out.append(a.reshape(-1, *a.shape[-2:]) if a is not None else None)
        shape = next((a.shape[-2:] for a in out if a is not None), (0, 0))
        return [a if a is not None else np.zeros((0, *shape), bool) for a in out]
    a = np.asarray(value)
    if len(a) != n_views:
        raise InputError(f"{what}: {len(a)} frames but {n_views} detection views")
    if a.ndim == 4:
        return [s[s.reshape(len(s), -1).any(1)].astype(bool) for s in a]
    if a.ndim == 3:
        return [np.stack([lab == k for k in range(1, int(lab.max()) + 1)]) if lab.max() > 0
                else np.zeros((0, *lab.shape), bool) for lab in a]
    raise InputError(f"{what}: expected (Nd, K, H, W) masks or (Nd, H, W) labels, got shape {a.shape}")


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


@stage(
    name="associate",
    version="1",
    params=AssociateParams,
    inputs={
        "move_out": "change2d.move_out",
        "move_in": "change2d.move_in",
        "render_rgb": "render_post.rgb",
        "render_depth": "render_post.depth",
        "render_alpha": "render_post.alpha",
        "post_images": "ingest.post_images",
        "post_cameras": "localize.cameras",
    },
    outputs={"templates": "arrays", "move_in_groups": "arrays", "observations": "table", "stats": "json"},
    env=("torch_threads",),
)
def associate(ctx: Ctx, params: AssociateParams, move_out, move_in, render_rgb, render_depth, render_alpha,
              post_images, post_cameras) -> dict:
    import pyarrow as pa

    from gscd.change.associate import (
        AssociationParams, associate_move_in, associate_move_out, move_in_observation, move_out_observation,
        templates_to_arrays,
    )
    from gscd.models.features import get_matcher
    from gscd.models.segmenter import get_segmenter

    if not 0.0 <= params.min_view_fraction < 1.0:
        raise InputError(f"associate.min_view_fraction: {params.min_view_fraction} must be in [0, 1)")
    if not -1.0 <= params.min_similarity <= 1.0:
        raise InputError(f"associate.min_similarity: {params.min_similarity} must be in [-1, 1]")
    n = len(render_depth)
    cams, det = detection_cameras(post_cameras, n, "localize.cameras")
    if len(post_images) < max(det) + 1:
        raise InputError(f"ingest.post_images: {len(post_images)} images, camera table has {max(det) + 1}")
    outs = masks_per_view(move_out, n, "change2d.move_out")
    ins = masks_per_view(move_in, n, "change2d.move_in")
    lib = AssociationParams(params.cloud_distance, params.min_similarity, params.min_view_fraction,
                            params.cloud_percentile, params.mask_embedding, params.embedding_samples,
                            seed=params.seed)
    seg = get_segmenter(params.segmenter, params.segmenter_checkpoint, params.efficientsam_encoder,
                        params.efficientsam_decoder)
    matcher = get_matcher(params.matcher)

    def dense(image):
        H, W = image.shape[:2]
        h, w = -(-H // params.embedding_cell_px), -(-W // params.embedding_cell_px)
        return seg.dense_embedding(seg.embed(image), h, w).numpy()

    obs_out, obs_in = [], []
    for v in ctx.progress(range(n), desc="associate: masks"):
        rgb, capture = np.asarray(render_rgb[v]), np.asarray(post_images[det[v]])
        depth, alpha = np.asarray(render_depth[v]), np.asarray(render_alpha[v])
        if outs[v].shape[1:] != depth.shape or ins[v].shape[1:] not in (depth.shape, (0, 0)):
            raise InputError(f"change2d masks of view {v}: shape {outs[v].shape[1:]} differs from depth {depth.shape}")
        row = []
        if len(outs[v]):
            f, emb = matcher.extract(rgb, params.max_keypoints), dense(rgb)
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
            f, emb = matcher.extract(capture, params.max_keypoints), dense(capture)
            row = [move_in_observation(v, j, m, emb, f.keypoints, f.descriptors, lib) for j, m in enumerate(ins[v])]
        obs_in.append(row)

    kept, every = associate_move_out(obs_out, lib)
    groups = associate_move_in(obs_in, lib)
    rows = {"kind": [], "index": [], "view": [], "mask_index": [], "n_points": [], "n_features": []}
    for kind, ts in (("template", kept), ("move_in", groups)):
        for k, t in enumerate(ts):
            for o in t.observations:
                rows["kind"].append(kind)
                rows["index"].append(k)
                rows["view"].append(o.view)
                rows["mask_index"].append(o.mask_index)
                rows["n_points"].append(0 if o.cloud is None else len(o.cloud))
                rows["n_features"].append(len(o.keypoints))
    ctx.log(f"{len(kept)} templates kept of {len(every)}, {len(groups)} move-in groups over {n} views")
    stats = {"n_views": n, "templates_before_filter": len(every), "templates": len(kept),
             "dropped_views": [t.views for t in every if not any(t is k for k in kept)], "move_in_groups": len(groups)}
    return {
        "templates": templates_to_arrays(kept, "t"),
        "move_in_groups": templates_to_arrays(groups, "g"),
        "observations": pa.table(rows, metadata={"gscd.schema": "gscd.observations"}),
        "stats": stats,
    }
