"""Stage `classify`: moved / removed / inserted objects and initial pose changes (steps 6, 8).

The candidate templates of `associate` (flagged ``t<k>.candidate``) are not classified: each
becomes a ``candidate`` row after the others, which segment3d segments as a removed object's
and `pair` keeps only where it explains an inserted object's group. With ``held_groups``, each
moved object's move-in group also gets a ``held`` row after those, which segment3d carves as an
inserted object's and `pair` keeps, as an inserted object, only where it reports that moved
object removed (no cue supports its PnP pose): the group is then what classify would have made
of it had PnP failed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages import library_params


@dataclass
class ClassifyStageParams:
    pnp_max_error_px: float = 12.0
    """RANSAC-PnP inlier threshold in pixels."""
    min_inliers: int = 4
    """PnP with fewer inliers counts as failed (removed / inserted rules)."""
    pnp_backend: Literal["pycolmap", "opencv"] = "pycolmap"
    """RANSAC-PnP implementation."""
    inserted_min_view_fraction: float = 0.25
    """A move-in group is reported as inserted only if seen in more than this fraction of views."""
    matcher: Literal["xfeat_lighterglue", "aliked_lightglue"] = "xfeat_lighterglue"
    """Must be the matcher `associate` extracted the features with."""
    seed: int = 0
    """RANSAC seed."""
    min_silhouette_iou: float | None = 0.3
    """A PnP pose counts only if the template cloud it places, projected into the post view,
    overlaps the view's move-in mask with this IoU; rejects the chance poses RANSAC finds between
    differently-placed objects sharing a texture. None = off (authors)."""
    silhouette_radius_frac: float = 0.01
    """Disc radius of each projected template point, as a fraction of the image diagonal."""
    max_false_alarms: float | None = 1.0
    """A PnP counts only if its inlier count is unlikely by chance (a-contrario, as ORSA): the
    expected number of pairs reaching it with random matches in the move-in mask must stay below
    this. None = off (authors)."""
    held_groups: bool = True
    """Add a ``held`` row per moved object's move-in group: segment3d carves it as an inserted
    object's, and pair keeps it, as an inserted object, only where it reports that moved object
    removed for want of support. Why: PnP can match a
    removed object's template with an inserted object's masks (held-out mix seed 11 on session
    31's host: can_2, removed, 10 inliers in one view on box_6's group); pair reports the can
    removed, as no cue supports that pose, and box_6's group, a moved object's at segment3d's
    time and so without a 3D mask, left the table (box_6 missed, F1 0.737). False: no such rows
    (before session 31)."""


def learned_matcher(name: str):
    """A `gscd.change.classify.Matcher` backed by `gscd.models.features` (LightGlue)."""
    from gscd.models.features import Features, get_matcher

    m = get_matcher(name)

    def match(kpts0, desc0, size0, kpts1, desc1, size1):
        f0 = Features(np.asarray(kpts0, np.float32), np.asarray(desc0, np.float32), np.ones(len(kpts0), np.float32))
        f1 = Features(np.asarray(kpts1, np.float32), np.asarray(desc1, np.float32), np.ones(len(kpts1), np.float32))
        return m.match(f0, f1, tuple(size0), tuple(size1))[0]

    return match


@stage(
    name="classify",
    version="6",
    params=ClassifyStageParams,
    inputs={"templates": "associate.templates", "move_in_groups": "associate.move_in_groups",
            "post_cameras": "localize.cameras", "move_in": "change2d.move_in", "masks": "change2d.masks"},
    outputs={"objects": "table", "pnp": "table", "stats": "json"},
    env=("torch_threads",),
)
def classify(ctx: Ctx, params: ClassifyStageParams, templates, move_in_groups, post_cameras, move_in, masks) -> dict:
    import pyarrow as pa

    from gscd.change.associate import templates_from_arrays
    from gscd.change.classify import ChangedObject, ClassifyParams, classify_changes, objects_table
    from stages.associate import detection_cameras, masks_per_view

    if params.min_inliers < 4:
        raise InputError(f"classify.min_inliers: {params.min_inliers}; PnP needs at least 4")
    if params.pnp_max_error_px <= 0:
        raise InputError(f"classify.pnp_max_error_px: {params.pnp_max_error_px} must be > 0")
    from gscd.cameras import CameraSet

    n = sum(s == "det" for s in CameraSet.from_table(post_cameras).split)
    cams, _ = detection_cameras(post_cameras, n, "localize.cameras")
    if len(set(zip(cams.width.tolist(), cams.height.tolist()))) != 1:
        raise InputError("localize.cameras: detection views of different image sizes are not supported")
    size = (int(cams.height[0]), int(cams.width[0]))
    try:
        ts = templates_from_arrays(templates, "t")
        gs = templates_from_arrays(move_in_groups, "g")
    except ValueError as e:
        raise InputError(str(e)) from None
    keys = set(templates.keys())
    is_candidate = [f"t{k}.candidate" in keys for k in range(len(ts))]
    n_kept = is_candidate.index(True) if any(is_candidate) else len(ts)
    if any(is_candidate[n_kept:]) and not all(is_candidate[n_kept:]):
        raise InputError("associate.templates: candidate templates (t<k>.candidate) must follow the kept ones")
    if params.max_false_alarms is not None and params.max_false_alarms <= 0:
        raise InputError(f"classify.max_false_alarms: {params.max_false_alarms} must be > 0 or None")
    if params.min_silhouette_iou is not None and not 0 <= params.min_silhouette_iou <= 1:
        raise InputError(f"classify.min_silhouette_iou: {params.min_silhouette_iou} must be in [0, 1] or None")
    lib = library_params(params, ClassifyParams)
    per_view = masks_per_view(move_in, masks, "move_in", n)
    in_masks = {(v, j): m for v, stack in enumerate(per_view) for j, m in enumerate(stack)}
    objects, pairs = classify_changes(ts[:n_kept], gs, cams.K, cams.w2c, size, lib, learned_matcher(params.matcher),
                                      n, in_masks)
    objects += [ChangedObject("candidate", np.eye(4), 0, ts[k].views, k, -1, -1) for k in range(n_kept, len(ts))]
    if params.held_groups:
        objects += [ChangedObject("held", np.eye(4), 0, gs[o.move_in_group].views, -1, o.move_in_group, -1)
                    for o in objects if o.cls == "moved" and o.move_in_group >= 0]
    for o in objects:
        ctx.log(f"{o.cls}: template {o.template}, move-in group {o.move_in_group}, {o.inliers} inliers, views {o.views}")
    pnp = pa.table({
        "template": [p.template for p in pairs], "move_in_group": [p.group for p in pairs],
        "view": [p.view for p in pairs], "matches": [p.num_matches for p in pairs],
        "inliers": [p.num_inliers for p in pairs], "success": [p.cam_from_old is not None for p in pairs],
        "silhouette_iou": pa.array([p.silhouette_iou for p in pairs], pa.float64()),
    })
    counts = {c: sum(o.cls == c for o in objects) for c in ("moved", "removed", "inserted", "candidate", "held")}
    return {"objects": objects_table(objects), "pnp": pnp, "stats": {"n_views": n, **counts}}
