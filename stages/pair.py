"""Stage `pair`: a removed and an inserted object that are one object moved become one moved object.

Classification calls an object moved only when its template features match the move-in
features; a small or weakly textured object that moved comes out as *removed* at its old place
and *inserted* at its new one. Here each such pair is tested by shape and appearance
(`gscd.change.pairing`, its searches run as jobs by `gscd.change.pair_search`): the removed
object's voxel grid is turned about the support-plane normal and slid until its silhouettes
cover the inserted object's move-in masks, and its
Gaussians, moved there, must explain the captures inside those masks much better than the model
without them, no worse than their mean colour, and with a texture that correlates with theirs
(`max_flat_ratio`, `min_texture_correlation`). An accepted pair becomes a moved object (the removed row, with the pose change
found and the inserted row's move-in group); the inserted row goes. The 3DGS-CD paper has no
such step (method notes step 6): ``enabled = false`` tests no pair and no pose.

Each moved object's PnP pose change is checked the same way (``check_moved``): a fresh search
from where PnP puts the object (and, when that explains the captures badly too, from its masks'
centre: ``check_moved_from_masks``) replaces it when it explains the captures clearly better. A
moved object explained badly at both poses offers its move-in group to the removed objects
(``offer_unexplained``), as an inserted object does, and is itself tried on the inserted
objects' groups (``unexplained_take_inserted``) and those of the other badly explained moved
objects (``unexplained_trade``): one that fits takes that group and pose.
A moved object that neither cue supports at any pose and that took no other group is reported
removed (``demote_unsupported``), unless its group with one view left out fits it
(``leave_one_view_out``); its move-in group then becomes an inserted object, with the 3D mask
segment3d carved for classify's ``held`` row of it. Inserted objects segment3d gave no 3D mask
that pair with nothing leave the table (``drop_maskless_inserted``), and so do removed objects whose old place
still shows them at the detection views (``removed_min_changed``, `gscd.change.old_place`).
Last, each moved object's turn about the support's normal is scanned on refine's texture loss
(``turn_scan_deg``, `stages.refine.texture_turns`): the appearance ratio leaves a can's turn
about its own axis a degree or two off.
Classify's candidate rows (templates seen in too few views, `associate.candidates`) are tried on
the inserted objects' groups as removed objects are; one that pairs becomes a moved object, the
others leave the table (they are not objects, and with ``enabled = false`` none is kept).

Outputs: ``objects`` (the `gscd.objects` schema of `classify.objects`, ids kept; a group a
moved object gave up is a new inserted row, with the next free id), ``pairs`` (one
row per pair tried), ``pose_checks`` (one row per moved object checked), ``old_places`` (per
removed object and detection view, its visible old place and how much of it changed), ``stats``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages import library_params, support_up


@dataclass
class PairStageParams:
    enabled: bool = True
    """Test removed / inserted pairs and moved objects' poses (False: classify's objects pass
    through, as the authors, but for the candidate rows and `removed_min_changed`)."""
    min_silhouette_iou: float = 0.5
    """Median IoU of the moved grid's silhouettes with the inserted object's move-in masks."""
    max_appearance_ratio: float = 0.65
    """Mask-pixel colour error with the moved object over the error without it (lower = better
    explained). Measured on mix seed 1: the right object at the right pose 0.46-0.53, another
    object or pose 0.78-0.93."""
    max_flat_ratio: float | None = 1.0
    """A pair must also explain the captures inside its masks better than a flat patch of
    their colour: err(with the object, exposure-matched) / err(the captures' mean colour) at
    most this (`gscd.change.pairing.AppearanceScore.flat_ratio`). Why: the appearance ratio
    compares with the model without the object, i.e. the background behind, and any object of
    like colours lowers it; only the right object's texture beats a flat patch. Held-out mix
    seed 13: a removed can and an inserted can, two different cans, paired as one moved can at
    silhouette IoU 0.57, appearance ratio 0.63 and flat ratio 1.15. Measured in 21 scenes (mix,
    swap, multi_move): right pairs 0.30-0.79, wrong ones whose silhouettes fit (IoU >= 0.5)
    0.98-1.49. The bound was 0.9 (sessions 26-33) until held-out multi_move seed 18's can_3,
    the right object at its true pose, came out at 0.901 (its render keeps less contrast than
    its captures: error 16-24 against the flat patch's 20-26 per view); 1.0, where an object
    explains its masks no better than their mean colour, now pairs with
    `min_texture_correlation`. None: not asked (before session 26)."""
    min_texture_correlation: float | None = 0.5
    """... and its texture must correlate with the captures' inside the masks at least this
    much (`gscd.change.pairing.AppearanceScore.texture_correlation`: blind to exposure and to
    how much contrast the model's render keeps). Measured over the 43 pair searches of the 13
    scenes here that have any (swap seeds 1-18, multi_move seeds 1-18, held-out mix seed 13;
    session 34): right pairs 0.59-0.94 (multi_move seed 18's can_3 0.589, the next 0.738),
    wrong ones 0.00-0.43 (those whose silhouettes and appearance fit: multi_move seed 4's can_1
    on can_3's place 0.339, flat ratio 1.046; mix seed 13's two cans 0.348, flat ratio 1.134),
    a look-alike that traded places aside (0.835). None: not asked (before session 34)."""
    check_moved: bool = True
    """Also test each moved object's PnP pose change against a fresh search from its new centre
    and keep the search's pose when it explains the captures clearly better (multi_move seed 1:
    a 38 deg / 50 mm PnP pose, ratio 0.80, becomes 1 deg / 12 mm, ratio 0.51). As a pair's, the
    search's pose counts only where its silhouettes fit (median IoU >= `min_silhouette_iou`):
    the ratio reads only the mask pixels the object covers (held-out swap seed 5: 0.30 at IoU 0)."""
    check_moved_from_masks: bool = True
    """When the search from where PnP puts a moved object does not explain its masks either
    (ratio > `max_appearance_ratio`), search again from the masks' ray centre, as a removed
    object is placed (with `restart_fitting_silhouettes`' leave-one-out starts); its result
    counts only where its silhouettes fit (median IoU >= `min_silhouette_iou`). Why: PnP
    between look-alike faces can put the object far from its masks (swap seed 1 on one
    machine's models: box_2 at 69 deg / 173 mm from 25 inliers, and the search from there stops
    at ratio 0.81), and its right pose is then found from the masks alone. False: the search
    starts only from the PnP pose."""
    min_improvement: float = 0.1
    """... by at least this much lower appearance ratio (and within max_appearance_ratio)."""
    offer_unexplained: bool = True
    """A moved object whose template explains its move-in masks worse than
    `max_appearance_ratio` both at its PnP pose and after the pose check's search was placed by
    matches between look-alikes; its move-in group is offered to the removed objects as an
    inserted one's is. A removed object that pairs with it takes the group and the moved object
    becomes removed (its old place did change). False: moved objects keep their groups.
    Measured after the check: right PnP poses 0.31-0.45, wrong ones 0.89-1.01 (swap seeds 1 and
    4, multi_move seed 4, where a can sat at another can's new place, 31.7 deg / 786 mm off)."""
    unexplained_take_inserted: bool = True
    """... and such a moved object is itself tried on the inserted objects' groups, as a removed
    object is; one that pairs takes that group and pose, and the group it held becomes an
    inserted object (with no grid: segment3d has run). Why: between look-alike objects PnP can
    hand a template the other object's place while its own new place is left as an inserted
    object (swap seed 3: can_1's grid fits the inserted group at silhouette IoU 0.94 and ratio
    0.45, its own at 0.99 / 0.84). False: unexplained moved objects only give their groups away."""
    unexplained_trade: bool = True
    """... and on the groups of the other moved objects explained badly at both poses: an accepted
    pair takes that group and pose, and two such objects may trade groups. Why: where two
    look-alike objects traded places, PnP can match each template with the other object at the
    template's own old place (held-out swap seed 5: a box and a can of one size, 12 and 9
    inliers, 80 and 113 deg off), and neither group is an inserted one. False: such objects try
    the inserted groups only."""
    demote_unsupported: bool = True
    """A moved object whose template explains its move-in masks badly (ratio above
    `max_appearance_ratio`) at its PnP pose and after the search, whose silhouettes fit its masks
    at neither pose (median IoU below `min_silhouette_iou`), and that took no other group, is
    reported removed: its old place did change, but no cue supports where PnP put it. Its group
    becomes the inserted object classify would have made of it had PnP failed (classify's
    ``held`` row of it, with the 3D mask segment3d carved; without one, or where another object
    holds the group or is seen again there (`given_up_covered`), it leaves the table as
    `drop_maskless_inserted` says; before session 31 it always did). Why: a few PnP matches
    between look-alike faces can give a wrong pose whose masks are then projected in the
    evaluation views (swap seed 2 with `change2d.min_pixel_change`: box_1 112 deg / 78 mm off from
    6 inliers, on a group whose view-0 mask is the other box: F1 0.920, 0.975 with it). Both cues are
    asked so that a right pose under changed lighting (a poor appearance ratio, fitting
    silhouettes) stays. False: such an object stays moved at its PnP pose."""
    leave_one_view_out: bool = True
    """Before `demote_unsupported` reports a moved object removed, search its group again with each
    view left out of the silhouettes and the start (`gscd.change.pairing.best_pose_leaving_views_out`,
    groups of three or more views); a pose whose kept views' silhouettes fit and that explains the
    captures (ratio <= `max_appearance_ratio`) keeps it moved there. Why: one view's mask in its
    group can be another object in front of it (swap seed 2: box_1's group shares two views' masks
    with box_2, one of them box_2 alone; with that view left out the search lands 0.13 deg /
    0.8 mm from the truth at ratio 0.34). False: such objects are demoted."""
    restart_fitting_silhouettes: bool = True
    """When a pair's silhouettes fit (median IoU >= `min_silhouette_iou`) but its appearance does
    not, search again from the masks' centre with each view left out in turn (groups of three
    or more views) and keep the best. Why: the silhouette score is piecewise constant in the
    translation and its descent stops where no step changes a pixel, so a start biased by one
    view's mask that merges two objects can end beside the right pose (swap seed 1: box_2 on its
    true new place at IoU 0.54 / ratio 0.83 from all masks' centre, 0.91 / 0.45 with the merged
    view left out). Costs a search per view only on such pairs (none on the demo)."""
    drop_maskless_inserted: bool = True
    """Leave out of the table the inserted objects segment3d gave no 3D mask (their masks are not
    of one object, or no sampled point agrees with them) that pair with nothing, and the group a
    moved object gives up when another object holds that group too. Why: such a row has no place
    to project or export; every one in seeds 1-4 was a phantom or a duplicate (swap seed 4: a
    phantom and can_2's own group, counted as two false objects). `stats` lists them. False:
    they stay, as classify (and the give-up) made them."""
    given_up_covered: float | None = 0.5
    """With `drop_maskless_inserted`, also leave out a group a moved object gave up when the grid
    of another moved object, at its pose, covers a median of at least this fraction of the
    group's masks: the same object's new place, seen again in views that association kept
    apart (held-out swap seed 8: box_2's new place formed a group of views 0 and 1, which
    box_2 took, and one of view 3, where PnP had put box_1; box_1 took its own place's group and
    gave that one up, a maskless phantom). None: such groups stay inserted objects (before
    session 26)."""
    removed_min_changed: float | None = 0.9
    """A removed object stays in the table only when at least this fraction of its old place's
    visible pixels at the detection views (pooled; its grid projected with the occlusion check
    against `render_post.depth`) differ between render and capture by `removed_pixel_change`.
    Where it was, a removed object's captures show what was behind it (98.9-100 % changed in six
    scenes); an object still there that something new covers where change detection saw it
    shows itself wherever nothing covers it (held-out mix seed 8: a flat disk under an inserted
    box, 86 % pooled, 2 % in one view). None = keep every removed object (authors)."""
    removed_pixel_change: float = 8.0
    """... the mean absolute RGB difference (0-255) of the blurred, exposure-matched images that
    counts as changed (as `change2d.min_pixel_change`)."""
    removed_min_visible: float = 0.002
    """... and the test decides only when that old place shows in at least this fraction of one
    view's pixels, pooled over the views (fewer: no evidence, the object stays)."""
    final_polish_below: float = 0.8
    """Polish a best pose whose appearance ratio is below this once more, with diagonal
    translation steps and half-degree turns (`gscd.change.pairing.PairParams.final_polish_steps`):
    a pose off along a detection camera's ray sits in a valley that axis steps cannot descend
    (multi_move seed 2's box_2: 40 mm off before, 4.8 mm with them), and 1-degree turns leave a
    can up to a degree off. 0: no final polish."""
    yaw_steps: int = 24
    """Turns about the support-plane normal tried from scratch."""
    max_points: int = 4000
    """Surface nodes of a grid projected per silhouette."""
    turn_scan_deg: float = 3.0
    """Last, try turns of each moved object about the support's normal within +- this many
    degrees on refine's texture loss (`stages.refine.texture_turns`, at the localised detection
    cameras) and keep the lowest (0: off). Why: the appearance ratio fixes a can's turn about its
    own axis only to a degree or two (mix seed 11's can 2.33 deg, seed 10's 1.90), and the scan
    is what refine runs after its descent (session 27). Over the 29 synthetic scenes with moved
    objects (session 28), the worst object per scene before refine: largest 2.33 -> 1.59 deg (mix
    seed 11 2.33 -> 1.34, seed 10 1.90 -> 0.43, seed 14 1.79 -> 0.86; mix seed 2's small can 0.84
    -> 1.59, the demo's box 0.06 -> 0.30); after refine, summed 13.5 -> 12.1 deg, largest 1.48 ->
    1.20 (mix seed 11), the demo 0.22 -> 0.55; F1 within 0.001."""
    backend: str = "auto"
    """Renderer backend (gscd.splat.render.rasterize)."""


@stage(
    name="pair",
    version="27",
    params=PairStageParams,
    inputs={
        "objects": "classify.objects", "grids": "segment3d.grids", "gaussians": "segment3d.gaussians",
        "move_in_groups": "associate.move_in_groups", "move_in": "change2d.move_in", "masks": "change2d.masks",
        "post_cameras": "localize.cameras", "post_images": "ingest.post_images", "model": "train.model",
        "pre_cameras": "sfm.cameras", "points": "sfm.points", "render_rgb": "render_post.rgb",
        "render_depth": "render_post.depth", "change_stats": "change2d.stats",
    },
    outputs={"objects": "table", "pairs": "table", "pose_checks": "table", "old_places": "table", "stats": "json"},
    env=("torch_threads", "renderer"),
)
def pair(ctx: Ctx, params: PairStageParams, objects, grids, gaussians, move_in_groups, move_in, masks,
         post_cameras, post_images, model, pre_cameras, points, render_rgb, render_depth, change_stats) -> dict:
    import pyarrow as pa

    from gscd.cameras import CameraSet
    from gscd.change import pairing as pg
    from gscd.change.classify import objects_table, read_objects
    from gscd.change.pair_outcome import OutcomeRules, covered_by_moved, decide
    from gscd.change.pair_scene import PairScene
    from gscd.change.pair_search import PairSearch, SearchRules, run_searches
    from gscd.runtime import configure_threads, parallel_map
    from stages.associate import masks_per_view
    from stages.segment3d import read_grids

    configure_threads(import_torch=True)
    if not 0 < params.min_silhouette_iou <= 1 or params.max_appearance_ratio <= 0:
        raise InputError(f"pair: min_silhouette_iou {params.min_silhouette_iou} must be in (0, 1] and "
                         f"max_appearance_ratio {params.max_appearance_ratio} > 0")
    if params.removed_min_changed is not None and not 0 < params.removed_min_changed <= 1:
        raise InputError(f"pair.removed_min_changed: {params.removed_min_changed}; expected in (0, 1] or None")
    if not 0 <= params.removed_pixel_change <= 255 or not 0 < params.removed_min_visible <= 1:
        raise InputError(f"pair.removed_pixel_change / removed_min_visible: {params.removed_pixel_change} / "
                         f"{params.removed_min_visible}; expected in [0, 255] / (0, 1]")
    if params.given_up_covered is not None and not 0 < params.given_up_covered <= 1:
        raise InputError(f"pair.given_up_covered: {params.given_up_covered}; expected in (0, 1] or None")
    if params.max_flat_ratio is not None and not params.max_flat_ratio > 0:
        raise InputError(f"pair.max_flat_ratio: {params.max_flat_ratio}; expected > 0 or None")
    if params.min_texture_correlation is not None and not -1 <= params.min_texture_correlation <= 1:
        raise InputError(f"pair.min_texture_correlation: {params.min_texture_correlation}; expected in [-1, 1] or None")
    if params.turn_scan_deg < 0:
        raise InputError(f"pair.turn_scan_deg: expected >= 0, got {params.turn_scan_deg}")
    if params.yaw_steps < 1 or params.max_points < 8:
        raise InputError(f"pair: yaw_steps {params.yaw_steps} must be >= 1 and max_points {params.max_points} >= 8")
    try:
        objs = read_objects(objects)
    except ValueError as e:
        raise InputError(f"classify.objects: {e}") from None
    ids = [int(i) for i in objects.column("id").to_pylist()]
    removed = [k for k, o in enumerate(objs) if o.cls == "removed" and f"o{ids[k]}" in gaussians]
    candidates = [k for k, o in enumerate(objs) if o.cls == "candidate" and f"o{ids[k]}" in gaussians]
    inserted = [k for k, o in enumerate(objs) if o.cls == "inserted"]
    moved = [k for k, o in enumerate(objs) if o.cls == "moved" and f"o{ids[k]}" in gaussians and o.move_in_group >= 0]
    results, checks, search = [], [], None
    up = None  # the support's normal, once needed
    gr = read_grids(grids, ids) if params.enabled else {}
    lib = pg.PairParams(params.min_silhouette_iou, params.max_appearance_ratio,
                        final_polish_below=params.final_polish_below,
                        align=pg.AlignParams(yaw_steps=params.yaw_steps), max_flat_ratio=params.max_flat_ratio,
                        min_texture_correlation=params.min_texture_correlation)
    if params.enabled and (((removed or candidates) and inserted) or (params.check_moved and moved)):
        cams = CameraSet.from_table(post_cameras)
        det = [k for k, s in enumerate(cams.split) if s == "det"]
        if len(post_images) != len(cams):
            raise InputError(f"ingest.post_images has {len(post_images)} frames, localize.cameras {len(cams)} rows")
        per_view = masks_per_view(move_in, masks, "move_in", len(det))
        up = support_up(pre_cameras, points)
        scene = PairScene(model, cams, det, post_images, params.backend)

        for k, o in enumerate(objs):  # every group a search may read
            if o.move_in_group >= 0 and f"g{o.move_in_group}.views" not in move_in_groups:
                raise InputError(f"associate.move_in_groups: no g{o.move_in_group}.views (object {ids[k]})")
        search = PairSearch(objs, ids, gr, gaussians, move_in_groups, per_view, cams, det, scene, up, lib,
                            SearchRules(params.check_moved_from_masks, params.min_improvement,
                                        params.restart_fitting_silhouettes, params.max_points))

        def sources_after(checks):
            """(row, rows whose groups it tries) of every pair search, given the pose checks."""
            # Moved objects explained badly at both poses: their groups are offered like inserted ones.
            bad = [c.row for c in checks if min(c.appearance_pnp, c.appearance_fit) > params.max_appearance_ratio]
            targets = inserted + (bad if params.offer_unexplained else [])
            # A badly explained moved object tries the inserted groups (its own group is its bad fit)
            # and, trading, the other badly explained moved objects' groups.
            takers = bad if params.unexplained_take_inserted else []
            sources = [(kr, targets) for kr in removed + candidates]
            sources += [(km, inserted + ([b for b in bad if b != km] if params.unexplained_trade else []))
                        for km in takers]
            return [(k, tried) for k, tried in sources if tried]

        # Objects and pairs are independent searches, each in a worker process; the pairs that do
        # not depend on the pose checks run beside them.
        lines, checks, results = run_searches(
            search, moved if params.check_moved else [], [(kr, inserted) for kr in removed + candidates if inserted],
            sources_after, parallel_map, lambda it, total: ctx.progress(it, total=total, desc="pair"))
        for line in lines:
            ctx.log(line)
        for r in results:
            kr, ki, flat, corr = r.removed, r.inserted, r.flat, r.correlation
            ctx.log(f"{objs[kr].cls} {ids[kr]} + {objs[ki].cls} {ids[ki]}'s group: silhouette IoU {r.silhouette:.3f}, "
                    f"appearance ratio {r.appearance:.3f}" + ("" if flat is None else f", flat ratio {flat:.3f}")
                    + ("" if corr is None else f", texture correlation {corr:.3f}"))
        pg.greedy_pairs(results, lib)
    has_mask = {i for i, g in gr.items() if g.occupancy.any()} if params.enabled else None

    def group_views(g):
        return [int(v) for v in move_in_groups[f"g{g}.views"]]

    def leave_one_out(km):
        sc = search.scores(km, objs[km].move_in_group)
        return None if sc is None else pg.best_pose_leaving_views_out(sc[0], sc[1], sc[2], up, lib)

    def covered(e, kept):
        return covered_by_moved(e, kept, gr, cams, det, per_view, move_in_groups, params.given_up_covered, ctx.log)

    oc = decide(objs, ids, results, checks, library_params(params, OutcomeRules), group_views, ctx.log,
                leave_one_out if params.leave_one_view_out else None, has_mask, covered)
    out, drop, extra = oc.objects, oc.drop, oc.extra
    places = {}
    if params.removed_min_changed is not None:
        from gscd.change.old_place import still_there

        rows = [k for k, o in enumerate(out) if k not in drop and o.cls == "removed"]
        grids_of = gr if params.enabled else read_grids(grids, [ids[k] for k in rows])
        places = _old_places(rows, ids, grids_of, post_cameras, post_images, render_rgb, render_depth, change_stats,
                             params)
        min_pixels = max(1, int(params.removed_min_visible * render_depth.shape[1] * render_depth.shape[2]))
        for k, pl in places.items():
            if still_there(pl, params.removed_min_changed, min_pixels):
                drop.add(k)
                vis, ch = sum(p.visible for p in pl), sum(p.changed for p in pl)
                ctx.log(f"removed object {ids[k]}: {ch / vis:.2f} of its old place's {vis} visible pixels changed "
                        f"(below {params.removed_min_changed}): still there, left out")
    still = [ids[k] for k in places if k in drop]
    keep = [k for k in range(len(out)) if k not in drop]
    turns = {}
    if params.enabled and params.turn_scan_deg > 0:
        if up is None:
            up = support_up(pre_cameras, points)
        turns = _scan_turns(out, keep, ids, model, gaussians, gr, post_cameras, post_images, up, params, ctx)
    table = objects_table([out[k] for k in keep] + extra)
    new_ids = list(range(max(ids, default=-1) + 1, max(ids, default=-1) + 1 + len(extra)))
    table = table.set_column(0, "id", pa.array([ids[k] for k in keep] + new_ids, pa.int64()))
    pairs = pa.table({
        "removed": pa.array([ids[r.removed] for r in results], pa.int64()),
        "inserted": pa.array([ids[r.inserted] for r in results], pa.int64()),
        "silhouette_iou": pa.array([r.silhouette for r in results], pa.float64()),
        "appearance_ratio": pa.array([r.appearance for r in results], pa.float64()),
        "flat_ratio": pa.array([np.nan if r.flat is None else r.flat for r in results], pa.float64()),
        "texture_correlation": pa.array([np.nan if r.correlation is None else r.correlation for r in results],
                                        pa.float64()),
        "accepted": pa.array([r.accepted for r in results], pa.bool_()),
        "dT": pa.FixedSizeListArray.from_arrays(
            pa.array(np.stack([r.dT for r in results]).reshape(-1) if results else np.zeros(0), pa.float64()), 16),
    })
    pose_checks = pa.table({
        "id": pa.array([ids[c.row] for c in checks], pa.int64()),
        "appearance_pnp": pa.array([c.appearance_pnp for c in checks], pa.float64()),
        "appearance_search": pa.array([c.appearance_search for c in checks], pa.float64()),
        "silhouette_iou_search": pa.array([c.silhouette_search for c in checks], pa.float64()),
        "silhouette_iou_pnp": pa.array([c.silhouette_pnp for c in checks], pa.float64()),
        "replaced": pa.array([c.replaced for c in checks], pa.bool_()),
    })
    old_places = pa.table({
        "id": pa.array([ids[k] for k, pl in places.items() for _ in pl], pa.int64()),
        "view": pa.array([v for pl in places.values() for v in range(len(pl))], pa.int64()),
        "visible": pa.array([p.visible for pl in places.values() for p in pl], pa.int64()),
        "changed": pa.array([p.changed for pl in places.values() for p in pl], pa.int64()),
    })
    return {"objects": table, "pairs": pairs, "pose_checks": pose_checks, "old_places": old_places,
            "stats": {"enabled": params.enabled, "tried": len(results), "accepted": int(sum(r.accepted for r in results)),
                      "poses_replaced": int(sum(c.replaced for c in checks)), "demoted": len(oc.demoted),
                      "groups_given_up": len(extra), "unsupported_moved": oc.lost,
                      "kept_by_views_left_out": oc.kept_by_views, "inserted_without_mask": oc.maskless,
                      "candidates_left_out": oc.unpaired, "inserted_from_held_groups": oc.from_held,
                      "removed_still_there": still, "turn_scan_deg": {str(i): t for i, t in turns.items()}}}


def _scan_turns(out, keep, ids, model, gaussians, grids, post_cameras, post_images, up: np.ndarray,
                params: PairStageParams, ctx) -> dict:
    """`PairStageParams.turn_scan_deg`: the moved rows ``keep`` selects of ``out`` get their
    scanned pose changes (in place), turned about ``up`` (3,); returns {id: turn in degrees}."""
    from dataclasses import replace

    from gscd.cameras import CameraSet
    from stages.refine import RefineStageParams, texture_turns

    rows = [k for k in keep if out[k].cls == "moved"]
    if not rows:
        return {}
    cams = CameraSet.from_table(post_cameras)
    det = [k for k, s in enumerate(cams.split) if s == "det"]
    images = np.stack([np.asarray(post_images[k]) for k in det])
    dTs, turns = texture_turns(model, {ids[k]: out[k].cls for k in keep}, {ids[k]: out[k].dT for k in rows},
                               gaussians, grids, cams.subset(det), images, up,
                               RefineStageParams(backend=params.backend), params.turn_scan_deg)
    for k in rows:
        out[k] = replace(out[k], dT=dTs[ids[k]])
    ctx.log(f"turn scan about the support normal: {({i: round(t, 3) for i, t in turns.items()})} deg")
    return turns


def _old_places(rows, ids, grids: dict, post_cameras, post_images, render_rgb, render_depth, change_stats,
                params) -> dict:
    """{row: [OldPlace per detection view]} of the removed objects ``rows`` that have a grid
    (``grids``: {object id: VoxelGrid})."""
    from gscd.change.old_place import old_place
    from stages import detection_change_maps

    gr = {k: grids[ids[k]] for k in rows if ids[k] in grids}
    if not gr:
        return {}
    det, maps = detection_change_maps(post_cameras, render_rgb, render_depth, post_images, change_stats,
                                      params.removed_pixel_change)
    return {k: old_place(g, det.K, det.w2c, maps) for k, g in gr.items()}
