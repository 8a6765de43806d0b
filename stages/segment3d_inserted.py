"""The inserted-object half of stage `segment3d` (not a stage of its own): its params, and the
jobs the stage carves an inserted object's grid from (`gscd.change.inserted.segment_inserted`).

An inserted object has no Gaussians in the pre-change model, so its 3D mask comes from its
move-in masks alone: they vote a grid over the scene box in the post-change detection views,
cut where it lies behind the scene as it is without the moved and removed objects, where a
detection view's stereo depth of its capture sees through it (gscd.change.stereo), and to the
footprint of its visible surface (gscd.change.footprint).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.engine import InputError
from stages import check_ranges


@dataclass
class InsertedStageParams:
    inserted_dilation: int | None = 0
    """Dilation passes of an inserted object's grid (None = ``dilation``, authors; an inserted
    grid is not trimmed by project's depth check, so a pass is a node of fringe)."""
    inserted_samples: int = 200_000
    """Inserted objects: points sampled for the first vote."""
    inserted_sampling: str = "rays"
    """Inserted objects: 'rays' samples along the move-in mask pixels' rays inside the scene box
    (an object of a few litres gets ~10 of 200,000 uniform samples); 'uniform' = the scene box (authors)."""
    inserted_vote: float = 0.99
    """Inserted objects: a sample is kept when inside the move-in mask in this fraction of the views seeing it."""
    inserted_min_views: int = 3
    """Inserted objects: a sample (and a node) must be seen by at least this many post views (at
    most the object's mask count); two nearby views leave a long sliver along their rays."""
    inserted_depth_margin: float | None = 0.02
    """Inserted objects: drop points behind the pre-change surface seen at the detection views
    (rendered depth) by more than this fraction of its depth; where the object is visible it is in
    front of what was there. None = off (authors)."""
    inserted_max_hidden: float | None = 0.5
    """Inserted objects: a detection view does not vote on a point outside the object's mask that
    lies behind the pre-change surface there by ``inserted_depth_margin`` (an unchanged object in
    front hides it); a point hidden in more than this fraction of the views framing it is empty.
    None = every view votes and a point behind that surface in any view goes (authors' vote;
    the default until session 21). 0.5 keeps the hidden parts of a new object behind an
    unchanged one: session 21's host, insert_only seed 0 0.837 -> 0.891, seed 6 0.849 -> 0.917,
    the demo 0.956 -> 0.961; seed 3 and mix seed 3 -0.003 (more hull let through); the scenes
    and figures of the change are in docs/change-detection.md (session 21). Session 17's host:
    insert_only seed 6 0.846 -> 0.914, six of sixteen scenes 0.001-0.008 lower."""
    inserted_percentile: float = 80.0
    """Inserted objects: keep the samples within this percentile of distance to their median."""
    inserted_erosion: int = 1
    """Inserted objects: erosion passes (6-neighbourhood) of the grid: a few views' hull is an
    outer bound, larger than the object along every edge the views do not look along (0 = the
    hull, authors). 1 against 0: insert_only seeds 1-4 F1 0.890 -> 0.914, 0.902 -> 0.930, 0.944
    -> 0.958, 0.904 -> 0.923, demo 0.928 -> 0.935; 2 gained another 0.00-0.01 but a pass is a
    node (~a pixel) and an object a few nodes thin would go."""
    inserted_depth_without_old: bool = True
    """Inserted objects: the depth test runs against the pre-change model rendered at the
    detection views without the Gaussians of the moved and removed objects (False: render_post's
    depth, with them). Why: an inserted object may stand behind where a moved or removed one
    stood (demo: the moved box's old place is in front of the inserted box in two views, and the
    test hollowed the inserted grid out, 7 % of its core left)."""
    inserted_stereo_margin: float | None = 0.005
    """Inserted objects: carve the hull nodes a detection view sees through (in front of the
    plane-sweep stereo depth of its capture inside the move-in mask, by more than this fraction
    of that depth; gscd.change.stereo). The silhouettes leave wedges along the edges no view's
    outline passes. None = off (authors). 0.005 (5 mm at 1 m, where the stereo puts 80-90 % of
    its depths) against 0.02: the wedges thinner than 2 cm went too, insert_only seeds 1-4
    0.937 -> 0.954, 0.931 -> 0.940, 0.962 -> 0.964, 0.927 -> 0.931; 0.0025 carved tunnels
    where depths were wrong (seed 3 0.958)."""
    inserted_min_coverage: float | None = 0.8
    """Inserted objects: no grid unless its silhouette covers at least this fraction of one of its
    move-in masks (masks of different objects grouped together intersect in a phantom that
    covers only parts of each). None = keep every grid (authors)."""
    inserted_median_coverage: float | None = 0.6
    """... and at least this fraction of half of them (the median): a phantom where two views'
    cones of one object cross a third view's mask of another covers that mask whole and little
    of the others. None = off (authors)."""
    inserted_largest_component: bool = True
    """Inserted objects: keep only the grid's largest connected part (an object is one piece;
    where views abstain on hidden points, cones can cross in detached blobs: with
    ``inserted_max_hidden`` 0.5 and without this the demo fell to 0.929). With
    ``inserted_max_hidden``, the part with the most nodes no view hides: on session 20's host
    the erosion cut insert_only seed 0's can in two and the larger part was a hidden-side
    extension (F1 0.672). False = all (authors)."""
    inserted_keep_under: bool = True
    """Inserted objects, with the largest part: also keep the nodes of a part the erosion cut off
    it that lie under it (in plan within its outline, below its top) when the two were one
    before the erosion: a neck the stereo carved into an upright object, whose hidden lower part
    lost the vote (insert_only seed 0's can_4 lost its lower half). False = the largest
    part alone."""
    inserted_footprint_margin: float | None = 1.0
    """Inserted objects: keep only the grid nodes within this many voxel spacings, in plan along
    the support normal, of the convex hull of the nodes the views see first (a shape prior: the
    object does not reach beyond its visible surface seen from above; the views' cones leave a
    wedge behind it that no view sees into; gscd.change.footprint). None = off (authors)."""
    inserted_footprint_top_layers: float = 2.0
    """Footprint prior: the grid's nodes within this many voxel spacings (along the support
    normal) of its highest node bound the footprint too, beside the visible nodes
    (gscd.change.footprint.top_slab_nodes): a top without texture gives stereo nothing to
    confirm, and no view's rays reach past its far rim at its own height. 0 = off (until
    session 33). 2 against 0 over the 14 insert_only scenes: 7 higher by 0.002-0.006 (seed 7
    0.944 -> 0.950, seed 4 0.950 -> 0.954), seed 11 0.957 -> 0.954 (the slab's own plan reaches
    2 % past its box), the rest equal; mix seed 11 0.965 -> 0.963, the other 5 mix and the 10
    swap and multi_move scenes equal; held-out insert_only seeds 18 and 19 0.963 -> 0.962 and
    0.962 -> 0.969. 3 gained more on some (seed 5 0.930 -> 0.947) and lost more on others (seed
    14 0.950 -> 0.934, seed 6 0.953 -> 0.945): a layer further down the hull's wedge begins."""
    inserted_footprint_erode_px: int = 1
    """Footprint prior: silhouette pixels next to the outline whose first node is not visible
    surface (rays past the object's sides reach into the wedge)."""
    inserted_footprint_min_elevation: float = 15.0
    """Footprint prior: only when some view looks down on the object by at least this (degrees)."""
    inserted_footprint_min_confirmed: float | None = 0.2
    """Footprint prior: a view's visible nodes count only when at least this fraction of them
    lie within ``inserted_stereo_margin`` of its stereo depth (a view from the far side of the
    object has no partner view for its stereo, and its first nodes are the hull's front, which
    reaches past the object along its rays; gscd.change.footprint.confirmed_views). None =
    every view (session 17)."""
    inserted_footprint_min_neighbours: int = 3
    """Footprint prior: a visible node counts only when at least this many of its 26 grid
    neighbours are visible too (a lone first node is a ray through a gap; one out on the wedge
    widens the plan hull to it; gscd.change.footprint.surface_patch_nodes). 0 = every one."""
    inserted_footprint_cross_angle: float = 60.0
    """Footprint prior: a view whose stereo does not confirm its visible nodes still counts when
    another view's rays cross its own, in plan, by at least this many degrees (its hull is then
    bounded along its rays; gscd.change.footprint.crossed_views)."""
    inserted_footprint_per_node: bool = True
    """Footprint prior: a visible node counts only where its view's stereo depth puts it on the
    surface (within ``inserted_stereo_margin``; gscd.change.footprint.confirmed_nodes), in every
    view, instead of whole views passing ``inserted_footprint_min_confirmed`` (False, until
    session 25). Why: a view that passes the view rule lends all its first nodes, and where the
    views stand in two opposite pairs its first nodes include the hull's front corners (held-out
    insert_only seed 9: the box's plan hull a parallelogram 16 % larger than the box, a wedge
    towards the can in one evaluation view). With `stereo_slanted_planes` and
    `inserted_footprint_restore` (the three together, session 25's tables in
    docs/change-detection.md): insert_only seed 9 0.917 -> 0.954, seed 1 0.948 -> 0.961, seed 6
    0.940 -> 0.951, seed 3 0.961 -> 0.955. Alone (fronto-parallel stereo) seed 9 fell to 0.605: too
    few confirmed nodes, in one corner."""
    inserted_footprint_max_uncover: float | None = 0.25
    """Footprint prior with ``inserted_footprint_per_node``: when the cut leaves the grid's
    silhouette covering less than 1 - this of what it covered of some view's mask (relative), it
    is taken back and the view rule cuts instead: a footprint of a few confirmed nodes in one
    corner of the object uncovers masks the object fills. None = no check."""
    inserted_footprint_restore: int = 3
    """Footprint prior with ``inserted_footprint_per_node``: the cut nodes next to the grid come
    back, a node layer at a time and up to this many, where the cut uncovered pixels of a mask
    (gscd.change.inserted.restore_uncovered): the hull's wedge projects inside the object's own
    silhouette in every view, a cut into its side does not (a face no stereo confirms,
    insert_only seeds 3 and 5: 0.961 / 0.937 -> 0.939 / 0.917 with the per-node cut alone,
    0.955 / 0.938 with 3 layers; restoring every cut node on the uncovered pixels' rays brought
    the wedges back along them: seed 5 0.825, seed 6 0.875). 0 = none."""
    stereo_planes: int = 64
    """Stereo: depth hypotheses per view over the hull's depth range."""
    stereo_window: int = 7
    """Stereo: side (pixels, odd) of the correlated colour windows."""
    stereo_min_ncc: float = 0.8
    """Stereo: a pixel gets a depth only when its best correlation reaches this."""
    stereo_top_k: int = 1
    """Stereo: correlations of the best this many other views are averaged per depth."""
    stereo_consistency: float | None = None
    """Stereo: a pixel's depth is kept only where another view's depth map agrees within this
    fraction (None = no check; 0.01 lowered 6 of 16 scenes by up to 0.003, raised none)."""
    stereo_fill: int = 3
    """Stereo: mask pixels without a depth take the nearest one's within this many pixels."""
    stereo_front_range: float | None = 0.5
    """Stereo: also sweep in front of the hull's depths, to 1 - this times their near end: an
    object in front inside a move-in mask that merges two changed objects gets its own depth
    instead of a wrong one behind, which carved the hidden part of the object behind
    (gscd.change.stereo.StereoParams.front_range; demo: the inserted box lost 24 % of its
    surface, 0.727 -> 0.766 with the merged pixels' carving gone). Against None on this
    session's machine: demo 0.9499 -> 0.9513, insert_only seeds 0/1/6 +0.0014-0.0019, mix seed 3
    -0.0024 (its false object's grid grew), nine other scenes within 0.0007. None = the hull's
    depths only."""
    stereo_front_planes: int = 64
    """Stereo: planes of that front sweep."""
    stereo_surface_max_seen_through: float | None = 0.9
    """Inserted objects: sweep the stereo on back to the surface that was there before (the
    depth test's surface) and drop the grid when the views see that surface through more than
    this fraction of its nodes: its masks are on what was there before, and where two nearby
    views' cones cross in front of it the hull's own depths match nothing to carve with
    (multi_move seed 4 on session 20's machine: a sliver of two false masks on an unchanged box,
    floating half way to the cameras, seen through 1.00; F1 0.895 -> 0.974, no false object).
    True inserted groups of nine scenes: 0.02-0.53. Only the decision uses that sweep; the grid is
    carved with the hull's depths as before. None = off."""
    stereo_back_planes: int = 32
    """Stereo: planes of that sweep from the hull's far end back to the surface."""
    stereo_hull_margin: int | None = None
    """Stereo: a plane of the hull's depth range counts for a mask pixel only where the pixel's
    point on it lies inside the hull grown by this many nodes (gscd.change.stereo.StereoParams.hull_margin).
    None = every plane counts everywhere."""
    stereo_slanted_planes: int = 64
    """Stereo: planes per slanted family swept after the fronto-parallel ones (horizontal, and
    vertical facing the view and 45 deg either way); with them every plane of the hull's range
    counts only inside the hull grown by ``stereo_hull_margin`` nodes (2 when None)
    (gscd.change.stereo.StereoParams.slanted_planes). Why: the detection views stand 45-90 deg
    apart, and on held-out insert_only seed 9 the best fronto-parallel correlation at the true
    depth had a median of 0.41-0.63 per view; 4-24 % of the mask pixels got a depth, 20-96 % of
    those from the front sweep, 20-60 % in front of the surface. One view of its box: 143 depths
    within 1 % of the truth out of 1,155 mask pixels, against 1. 0 = none (until session 25)."""
    scene_box_percentile: float = 1.0
    """Inserted objects: the scene box spans the sfm points between this percentile and 100 minus it."""
    seed: int = 0
    """Seed of the inserted-object point sampling."""


RULES = {
    "inserted_dilation": ">= 0 or None", "inserted_samples": ">= 1", "inserted_vote": "in (0, 1]",
    "inserted_min_views": ">= 1", "inserted_depth_margin": ">= 0 or None", "inserted_max_hidden": "in [0, 1] or None",
    "inserted_percentile": "in (0, 100]", "inserted_erosion": ">= 0", "inserted_stereo_margin": "in [0, 1) or None",
    "inserted_min_coverage": "in [0, 1] or None", "inserted_median_coverage": "in [0, 1] or None",
    "inserted_footprint_margin": ">= 0 voxel spacings or None",
    "inserted_footprint_top_layers": ">= 0 voxel spacings", "inserted_footprint_erode_px": ">= 0 pixels",
    "inserted_footprint_min_elevation": "in [-90, 90] degrees",
    "inserted_footprint_min_confirmed": "in [0, 1] or None", "inserted_footprint_min_neighbours": "in [0, 26]",
    "inserted_footprint_cross_angle": "in [0, 90] degrees", "inserted_footprint_max_uncover": "in (0, 1] or None",
    "inserted_footprint_restore": ">= 0 node layers", "stereo_planes": ">= 2", "stereo_min_ncc": "in [-1, 1]",
    "stereo_top_k": ">= 1", "stereo_consistency": "> 0 or None", "stereo_fill": ">= 0 pixels",
    "stereo_front_range": "in (0, 1) or None", "stereo_front_planes": ">= 0", "stereo_back_planes": ">= 0",
    "stereo_surface_max_seen_through": "in (0, 1] or None", "stereo_hull_margin": ">= 0 nodes or None",
    "scene_box_percentile": "in [0, 50)",
}
"""The range of every numeric param (`stages.check_ranges`)."""


def check_inserted(params: InsertedStageParams) -> None:
    """Raise InputError naming the first inserted-object param out of its range."""
    check_ranges("segment3d", params, RULES)
    if params.inserted_sampling not in ("rays", "uniform"):
        raise InputError(f"segment3d.inserted_sampling: {params.inserted_sampling!r}; expected 'rays' or 'uniform'")
    if params.stereo_slanted_planes < 0 or params.stereo_slanted_planes == 1:
        raise InputError(f"segment3d.stereo_slanted_planes: {params.stereo_slanted_planes}; expected 0 (none) or >= 2")
    if params.stereo_window < 3 or params.stereo_window % 2 == 0:
        raise InputError(f"segment3d.stereo_window: {params.stereo_window}; expected an odd size >= 3")


def scene_box(points, percentile: float) -> tuple[np.ndarray, np.ndarray]:
    """sfm.points table -> (3,), (3,) robust box of the points, grown 10 %."""
    xyz = np.stack([points.column(c).to_numpy() for c in "xyz"], 1).astype(np.float64)
    if len(xyz) < 4:
        raise InputError(f"sfm.points: {len(xyz)} points; an inserted object needs a scene box from >= 4 points")
    lo, hi = np.percentile(xyz, percentile, 0), np.percentile(xyz, 100 - percentile, 0)
    c, h = (lo + hi) / 2, (hi - lo) / 2 * 1.1
    return c - h, c + h


def inserted_jobs(params: InsertedStageParams, objs, ids, move_in_groups, move_in, masks, post_cameras, post_images,
                  render_depth, model, pre_cameras, gone: np.ndarray, backend: str, depth_max_scale: float | None):
    """(CameraSet of the detection views, one (masks, views, depths, images) job per inserted
    object ``objs`` (ChangedObject rows, ``ids`` theirs)): the object's move-in masks and the
    detection views (indices) they lie in, the pre-change surface there the depth test cuts at
    (without the Gaussians ``gone`` with `inserted_depth_without_old`, rendered with ``backend``
    and ``depth_max_scale`` as render_post's; None with the test off) and the captures the
    stereo carving reads (None with it off)."""
    from gscd.cameras import CameraSet
    from stages.associate import detection_cameras, masks_per_view
    from stages.render_post import depth_without, model_scene_scale

    n_det = sum(s == "det" for s in CameraSet.from_table(post_cameras).split)
    det, det_rows = detection_cameras(post_cameras, n_det, "localize.cameras")
    per_view = masks_per_view(move_in, masks, "move_in", n_det)
    surface = None  # no render when the depth test is off
    if params.inserted_depth_margin is not None:
        surface = render_depth
        if params.inserted_depth_without_old:
            surface = depth_without(model, gone, det, backend, depth_max_scale,
                                    model_scene_scale(pre_cameras))
    jobs = []
    for o, oid in zip(objs, ids):
        g = o.move_in_group
        if f"g{g}.views" not in move_in_groups:
            raise InputError(f"associate.move_in_groups: no g{g}.views for {o.cls} object {oid}")
        views = np.asarray(move_in_groups[f"g{g}.views"]).astype(int)
        midx = np.asarray(move_in_groups[f"g{g}.mask_index"]).astype(int)
        ms = [per_view[v][j] for v, j in zip(views, midx)]
        depths = None if surface is None else [np.asarray(surface[v]) for v in views]
        imgs = None
        if params.inserted_stereo_margin is not None:
            imgs = [np.asarray(post_images[det_rows[v]]) for v in views]
            for v, im, m in zip(views, imgs, ms):
                if im.shape[:2] != m.shape or im.ndim != 3:
                    raise InputError(f"ingest.post_images frame {det_rows[v]}: shape {im.shape}, but its move-in "
                                     f"masks are {m.shape}; expected an (H, W, 3) image of the mask's size")
        jobs.append((ms, views, depths, imgs))
    return det, jobs
