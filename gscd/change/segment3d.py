"""Object 3D segmentation by multi-view mask fusion (paper IV.E, method step 7).

Moved and removed objects: the object's template cloud (pre-change world frame) is projected
into every pre-change view; the box of the projection, grown by 5 %, prompts the segmenter; a
view's mask is fused only when the segmenter is confident and the object is barely occluded
there. Inserted objects have no pre-change views: their grid is voted from the post-change
move-in masks over the scene box (`gscd.change.inserted`).

The segmenter enters as a callable so this module runs without a model:
``segment_fn(view_index, boxes (K, 4) float xyxy) -> (masks (K, H, W) bool, scores (K,))``
(a stage wraps ``seg.segment(images[v], boxes, embedding=embeddings[v])``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from gscd.change.voxels import VoxelGrid, expand_box, pixel_index, vote_grid

SegmentFn = Callable[[int, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class Segment3DParams:
    box_grow: float = 0.05
    """Prompt box growth: each dimension of the projected box grows by this fraction (half per edge)."""
    min_score: float = 0.95
    """Keep a view's mask only when the segmenter's predicted score exceeds this."""
    min_in_image: float = 0.8
    """Keep a view only when more than this fraction of the projected template points fall in the image."""
    min_in_mask: float = 0.8
    """... and more than this fraction of those in-image points fall inside the mask (occlusion check)."""
    relative_in_mask: float | None = 0.8
    """When no view passes ``min_in_mask``, keep the views (with the score and in-image checks
    passed) whose in-mask fraction is at least this fraction of the best view's. Why: a template
    cloud that spills past its object (the rendered depth along the outline blends object and
    background) lowers every view's fraction alike, and the object got no 3D mask at all
    (multi_move seed 2: two objects, best views 0.71-0.72, every mask on the object; 0.9 kept 4
    and 8 views, and the 4-view hull was too fat for `pair`; 0.8 keeps 11 and 19). A half-hidden
    object's view still falls below. None = no 3D mask then (authors)."""
    relative_min_best: float = 0.5
    """... and only when that best fraction is at least this (below it the template is not the
    object's, or the object is hidden everywhere)."""
    bbox_expand: float = 1.8
    """The voxel grid spans the template's axis-aligned box scaled by this factor about its centre."""
    resolution: int = 96
    """Voxel nodes per axis. The authors used 300 on a GPU; 96 keeps node spacing near 1 % of the
    grown box (~2 % of the object), about a pixel of a 320x240 view of a table-top object.
    Measured vote cost over 100 views, one core: 64^3 2.9 s CPU, 96^3 12 s, 128^3 30 s; use 64
    when the time budget matters more than ~1 px of mask boundary."""
    vote_threshold: float = 0.95
    """A node is occupied when inside the mask in at least this fraction of the views that see it."""
    min_views: int = 1
    """A node must be seen by at least this many of the fused views to be occupied."""
    vote_hidden_margin: float | None = None
    """Moved and removed objects: a view does not vote on a node outside its mask that lies
    behind the pre-change model's surface there by more than this fraction of its depth (another
    object hides it; `gscd.change.voxels.vote_grid`). None = every view that frames a node votes
    (authors)."""
    vote_max_hidden: float = 0.5
    """... and a node hidden so in more than this fraction of the views framing it is empty."""
    vote_hidden_in_front: bool = True
    """... and only a surface in front of the whole object hides (nearer than the 2nd percentile
    of the template cloud's depth in that view by ``vote_hidden_margin``)."""
    dilation: int = 1
    """Dilation passes (26-neighbourhood) applied to the fused grid."""
    inserted_dilation: int | None = 0
    """Dilation passes of an inserted object's grid (None = ``dilation``, as the authors). Moved
    and removed grids are trimmed by `project`'s depth check; an inserted grid is not, so a pass
    there is a node of fringe around the object in every evaluation view. Measured with 0
    against 1: demo F1 0.840 -> 0.846, insert_only seed 1 0.85 -> 0.89, seed 2 0.87 -> 0.91, no
    scene worse."""
    inserted_samples: int = 200_000
    """Inserted objects: points sampled for the first vote (code: 1e6)."""
    inserted_sampling: str = "rays"
    """Inserted objects: 'rays' samples along the rays of the move-in mask pixels, inside the
    scene box; 'uniform' samples the scene box (authors). Why: an object of a few litres in a
    scene box of several cubic metres receives ~10 of 200,000 uniform samples (demo: 2 passed
    the vote, no hull); on mask rays every sample is in one mask already and a few per cent
    fall in the object."""
    inserted_vote: float = 0.99
    """Inserted objects: a sample is kept when inside the move-in mask in this fraction of the views seeing it."""
    inserted_min_views: int = 3
    """Inserted objects: a sample (and a node) must be seen by at least this many post views (at
    most the object's mask count). Why 3: the masks' cones from two nearby detection views
    intersect in a long sliver along the viewing direction, which projects across the table in
    the evaluation views; a third view cuts it (demo: pooled precision 0.27 -> 0.57 from 2 to 3)."""
    inserted_depth_margin: float | None = 0.02
    """Inserted objects: drop samples and nodes that lie behind the pre-change surface (rendered
    depth at the detection views, given to `segment_inserted`) by more than this fraction of its
    depth. Why: where an inserted object is visible it is in front of what was there before, so
    a point behind that surface is not on it; this cuts the masks' cones where they run on through
    the table or into the floor and walls. None = off (authors). 0.05 was chosen with a rendered
    depth 1.5-5.5 % short; with `render_post.depth_max_scale` the depth is within 0.2 % on
    average and 0.02 keeps the cut where it was (insert_only seed 1 F1 0.884 -> 0.890, seed 2
    0.888 -> 0.902 against 0.05)."""
    inserted_max_hidden: float | None = None
    """Inserted objects (with ``depths`` and ``inserted_depth_margin``): a view does not vote on a
    point outside its mask that lies behind the pre-change surface there by more than
    ``inserted_depth_margin`` (something that was there before and still is, as an unchanged box
    in front, hides it); such a point needs ``inserted_min_views`` views that frame it, two that
    see it, and is empty when hidden in more than this fraction of the views framing it (the
    table's inside). A point behind that surface inside a mask is still dropped. Why: a visual
    hull takes the visible part of each mask for the whole object (held-out insert_only seed 6:
    box_5 is 54 % and 76 % visible in two of its four views, and its grid held 36 % of it).
    None = every view votes, and a point behind the surface in any view is dropped (the
    stage's default is 0.5)."""
    inserted_percentile: float = 80.0
    """Inserted objects: keep the samples within this percentile of distance to their median."""
    inserted_erosion: int = 0
    """Inserted objects: erosion passes (6-neighbourhood) of the grid after the depth test. Why:
    the visual hull of a few views is an outer bound of the object, larger along every edge the
    views do not look along (demo: 1.8 x the inserted box's volume, 1.3 x from its true masks);
    a pass takes the outer node layer, about a pixel at 96 nodes per axis. 0 = the hull
    (authors; the stage's default is 1)."""
    inserted_stereo_margin: float | None = None
    """Inserted objects: carve the hull nodes that a detection view sees through, i.e. that lie
    in front of the depth its capture shows there (plane-sweep stereo of its move-in mask pixels
    against the object's other views, `gscd.change.stereo`) by more than this fraction of that
    depth. Why: the silhouettes bound the object only from outside; wherever no view's outline
    passes, the hull keeps a wedge (demo: the inserted box's hull edges, 906 of 2,224 error
    pixels), and the textured captures show the object's surface behind it. None = off (authors;
    the stage's default is 0.02)."""
    inserted_min_coverage: float | None = None
    """Inserted objects: no grid unless its silhouette covers at least this fraction of one of
    its move-in masks (`mask_coverage`). Why: the hull of one object's masks projects onto each
    of them (0.97-1.0 of some mask on every inserted object of the demo and seeds 1-4); masks
    of different objects grouped together intersect in a phantom that covers only parts of each
    (swap seed 2 with the colour cue: 0.53, 0.36, 0.66), which projects beside the objects in
    new views. None = keep every grid (authors; the stage's default is 0.8)."""
    inserted_median_coverage: float | None = None
    """... and the median of those fractions over its masks must reach this. Why: where the
    cones of one object's masks in two views cross a third view's mask of another object, the
    phantom covers that mask whole and little of the others (swap seed 4: 0.30, 0.97, 0.34),
    while one object's hull covers most of its masks (median 0.95-1.0 over every inserted object
    of seeds 1-4; single masks as low as 0.26 where the object is half hidden). None = off (the
    stage's default is 0.6)."""
    inserted_largest_component: bool = False
    """Inserted objects: keep only the largest 26-connected part of the grid (after the carvings
    and erosion, before the footprint prior). Why: an object is one piece; where cones of its
    masks cross away from it (through the views that abstain on hidden points, or past a
    carving), the grid keeps detached blobs that project beside the object in new views.
    False = every part (authors)."""
    inserted_keep_under: bool = False
    """With ``inserted_largest_component`` and ``up``: also keep the nodes of a piece the erosion
    cut off the largest one that lie under it (in plan along the support normal within its
    convex hull grown by a node spacing, below its top), when the two were one piece before the
    erosion and it holds a tenth of the largest one's node count there (less is the erosion's
    fringe; `pieces_under`). Why: where the stereo carves a neck into an upright object (wrong
    depths near an occluder's edge), the erosion cuts it in two, and the piece the views hide,
    its lower part, loses to the one they see (insert_only seed 0: can_4, behind a box
    in two views, lost its lower half; the lowest quarter of the can 0.85 -> 0.00 inside the
    grid). An object standing on the support is under its own top; the hull's wedge behind it
    is not, and the footprint prior still bounds it. False = the largest piece alone."""
    inserted_footprint_margin: float | None = None
    """Inserted objects: keep only the grid nodes whose projection along the support normal
    falls within this many voxel spacings of the plan convex hull of the nodes the views see
    first (`gscd.change.footprint`; needs ``up``). Why: the views' cones leave a wedge behind
    the object that no view sees into (held-out insert_only seed 5: a thin box's hull 43 mm
    behind its 28 mm half-depth). A shape prior: the object does not reach, in plan, beyond its
    visible surface (views that look down see its top); an object hidden parts of which overhang
    it, as a handle at its back, loses them. None = off (authors)."""
    inserted_footprint_top_layers: float = 0.0
    """Footprint prior: the grid's nodes within this many voxel spacings (along the support
    normal) of its highest node bound the footprint too, beside the visible nodes
    (`gscd.change.footprint.top_slab_nodes`). Why: the stereo-confirmed nodes miss a top
    without texture and the sides no view faces, while no view's cone reaches past the top's
    far rim at the top's own height (the wedge widens only below it). 0 = off."""
    inserted_footprint_erode_px: int = 1
    """Footprint prior: silhouette pixels next to the outline whose first node is not taken as
    visible (a mask wider than the object puts rays past its sides into the wedge)."""
    inserted_footprint_min_elevation: float = 15.0
    """Footprint prior: applied only when some view looks down on the object's centre by at
    least this many degrees (from lower views the visible surface is the front alone, and its
    plan hull is a strip)."""
    inserted_footprint_min_confirmed: float | None = None
    """Footprint prior, with the stereo carving: a view's visible nodes count only when at least
    this fraction of them lie within ``inserted_stereo_margin`` of that view's stereo depth.
    Why: a view from the other side of the object than the rest has no partner whose capture
    shows the same surface; its stereo depth is a mismatch, and its first nodes are the hull's
    front, which reaches along its rays past the object (held-out insert_only seed 0: a can
    seen from opposite sides, 0 of one view's 1,880 first nodes near its depth against 59-62 %
    in the other two views). When no view passes, all count. None = every view (session 17)."""
    inserted_footprint_min_neighbours: int = 0
    """Footprint prior: a visible node counts only when at least this many of its 26 grid
    neighbours are visible too (a surface is a patch; a lone first node is a ray through a gap,
    and one out on the wedge widens the plan hull to it). 0 = every visible node (session 17)."""
    inserted_footprint_cross_angle: float = 90.0
    """Footprint prior with ``inserted_footprint_min_confirmed``: a view its stereo does not
    confirm still counts when another view's rays cross its own, in plan, by at least this many
    degrees (that view's silhouette then bounds the hull along its rays; a view 90 deg away
    whose capture shares no surface with it has no stereo partner, yet its first nodes are the
    object's)."""
    inserted_footprint_per_node: bool = False
    """Footprint prior: a visible node counts only where its view's stereo depth confirms it
    (gscd.change.footprint.confirmed_nodes), instead of whole views by `inserted_footprint_min_confirmed`."""
    inserted_footprint_max_uncover: float | None = None
    """... and when that cut leaves the grid's silhouette covering less than 1 - this of what it
    covered of some view's mask, the view rule cuts instead. None = no check."""
    inserted_footprint_restore: int = 0
    """... else the cut nodes come back, up to this many node layers, where the cut uncovered
    mask pixels (gscd.change.inserted.restore_uncovered). 0 = none."""
    stereo_planes: int = 64
    """Stereo: depth hypotheses per view over the hull's depth range (uniform in inverse depth)."""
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
    stereo_front_range: float | None = None
    """Stereo: also sweep in front of the hull's depths, to 1 - this times their near end (an
    object in front inside a merged mask gets its own depth instead of a wrong one behind;
    gscd.change.stereo.StereoParams.front_range). None = the hull's depths only."""
    stereo_front_planes: int = 64
    """Stereo: planes of that front sweep."""
    stereo_surface_max_seen_through: float | None = None
    """Inserted objects (with ``depths`` and images): sweep the stereo on back to the depth test's
    surface and drop the grid when its views see that surface through more than this fraction of
    its nodes (`gscd.change.stereo.hull_depth_maps_both` with ``surface``): masks on what was there
    before give a hull in front of it whose own depths match nothing. None = off."""
    stereo_back_planes: int = 32
    """Stereo: planes from the hull's far end back to that surface (gscd.change.stereo.hull_depth_maps_both)."""
    stereo_hull_margin: int | None = None
    """Stereo: a plane of the hull's depth range counts for a pixel only inside the hull grown by
    this many nodes (gscd.change.stereo.StereoParams.hull_margin). None = everywhere."""
    stereo_slanted_planes: int = 0
    """Stereo: planes per slanted family (horizontal, and vertical facing the view and 45 deg
    either way; gscd.change.stereo.StereoParams.slanted_planes). 0 = none."""
    seed: int = 0
    """Seed of the inserted-object point sampling."""

    def stereo(self):
        from gscd.change.stereo import StereoParams

        return StereoParams(planes=self.stereo_planes, window=self.stereo_window, min_ncc=self.stereo_min_ncc,
                            top_k=self.stereo_top_k, consistency=self.stereo_consistency, fill=self.stereo_fill,
                            front_range=self.stereo_front_range, front_planes=self.stereo_front_planes,
                            back_planes=self.stereo_back_planes, hull_margin=self.stereo_hull_margin,
                            slanted_planes=self.stereo_slanted_planes)


@dataclass
class ViewCheck:
    """Per pre-change view, why its mask was or was not fused (V = number of views)."""

    boxes: np.ndarray
    """(V, 4) float64 grown prompt boxes xyxy (NaN where the template projects nowhere)."""
    in_image: np.ndarray
    """(V,) fraction of template points in front of the camera and inside the image."""
    in_mask: np.ndarray
    """(V,) fraction of those in-image points that fall inside the mask (0 where not prompted)."""
    scores: np.ndarray
    """(V,) segmenter score (NaN where not prompted)."""
    keep: np.ndarray
    """(V,) bool: the view was fused (it passed all three checks, or the relative in-mask rule)."""


@dataclass
class Segment3DResult:
    """One object's 3D segmentation."""

    grid: VoxelGrid | None
    """The occupancy grid, or None when no view passed the checks (see ``reason``)."""
    views: np.ndarray
    """(F,) int indices of the fused views (into the view list given)."""
    masks: list[np.ndarray] = field(default_factory=list)
    """The F fused (H, W) bool masks (in the same order as ``views``)."""
    check: ViewCheck | None = None
    """Per-view check figures (None for inserted objects)."""
    reason: str = ""
    """Why ``grid`` is None, or how its views were chosen when the relative in-mask rule picked
    them; empty otherwise."""


def grow_box(box: np.ndarray, frac: float, W: int, H: int) -> np.ndarray:
    """(..., 4) xyxy -> same, each dimension grown by ``frac`` (``frac / 2`` per edge, every edge
    once; the public code grows the bottom edge twice), clipped to the W x H image."""
    box = np.asarray(box, np.float64)
    w = box[..., 2] - box[..., 0]
    h = box[..., 3] - box[..., 1]
    out = np.stack(
        [box[..., 0] - frac * w / 2, box[..., 1] - frac * h / 2, box[..., 2] + frac * w / 2, box[..., 3] + frac * h / 2],
        -1,
    )
    return np.clip(out, 0.0, [W, H, W, H])


def project_template(points: np.ndarray, K: np.ndarray, w2c: np.ndarray, W: int, H: int):
    """(M, 3) cloud -> (rows (M,), cols (M,), ok (M,) bool, box (4,) xyxy of the in-image pixels or None)."""
    rows, cols, ok = pixel_index(points, K, w2c, W, H)
    if not ok.any():
        return rows, cols, ok, None
    # The box bounds the pixels the points land in (pixel edges, +0.5 convention).
    box = np.array([cols[ok].min(), rows[ok].min(), cols[ok].max() + 1.0, rows[ok].max() + 1.0])
    return rows, cols, ok, box


def segment_objects(
    templates: Sequence[np.ndarray],
    Ks: np.ndarray,
    w2cs: np.ndarray,
    sizes: np.ndarray,
    segment_fn: SegmentFn,
    params: Segment3DParams = Segment3DParams(),
    depths: Sequence[np.ndarray] | None = None,
    map_fn=map,
) -> list[Segment3DResult]:
    """3D segmentation of moved/removed objects from pre-change views.

    Args:
        templates: K clouds (M_k, 3) in the pre-change world frame.
        Ks: (V, 3, 3), w2cs: (V, 4, 4) pre-change cameras. sizes: (V, 2) int (W, H) per view.
        segment_fn: box-prompted segmenter, called once per view with all objects' boxes there.
        depths: optional V (H_v, W_v) z-depth maps of the pre-change model at the views, used
            by the vote when ``params.vote_hidden_margin`` is set (required then).
        map_fn: ``map_fn(fn, items)`` -> ``fn(item)`` for each item, in order: how the segmenter
            calls of the views run (`gscd.runtime.parallel_map` spreads them over processes).
    Returns:
        K results, in the order of ``templates``.
    """
    V = len(Ks)
    sizes = np.asarray(sizes, np.int64).reshape(V, 2)
    assert np.shape(w2cs) == (V, 4, 4), np.shape(w2cs)
    for k, t in enumerate(templates):
        if np.ndim(t) != 2 or np.shape(t)[1] != 3 or len(t) == 0:
            raise ValueError(f"segment_objects: template {k} must be a non-empty (M, 3) cloud, got {np.shape(t)}")
    nK = len(templates)
    boxes = np.full((nK, V, 4), np.nan)
    in_image = np.zeros((nK, V))
    in_mask = np.zeros((nK, V))
    scores = np.full((nK, V), np.nan)
    candidates: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(nK)]  # score + in-image passed
    prompts = {}
    for v in range(V):
        W, H = (int(x) for x in sizes[v])
        proj = [project_template(t, Ks[v], w2cs[v], W, H) for t in templates]
        prompt = [k for k in range(nK) if proj[k][3] is not None]
        for k in prompt:
            in_image[k, v] = proj[k][2].mean()
            boxes[k, v] = grow_box(proj[k][3], params.box_grow, W, H)
        # Views where no object is visible enough are not worth a segmenter call.
        prompt = [k for k in prompt if in_image[k, v] > params.min_in_image]
        if prompt:
            prompts[v] = prompt
    calls = sorted(prompts)
    answers = map_fn(lambda v: segment_fn(v, boxes[prompts[v], v]), calls)
    for v, (masks, sc) in zip(calls, answers):
        W, H = (int(x) for x in sizes[v])
        prompt = prompts[v]
        # Projected again rather than held for every view (templates x views of pixel indices).
        proj = {k: project_template(templates[k], Ks[v], w2cs[v], W, H) for k in prompt}
        masks, sc = np.asarray(masks).astype(bool), np.asarray(sc, np.float64).reshape(-1)
        if masks.shape != (len(prompt), H, W) or sc.shape != (len(prompt),):
            raise ValueError(
                f"segment_fn(view {v}): expected masks ({len(prompt)}, {H}, {W}) and scores ({len(prompt)},), "
                f"got {masks.shape} and {sc.shape}"
            )
        for j, k in enumerate(prompt):
            rows, cols, ok, _ = proj[k]
            scores[k, v] = sc[j]
            in_mask[k, v] = masks[j][rows[ok], cols[ok]].mean()
            if sc[j] > params.min_score and in_image[k, v] > params.min_in_image:
                candidates[k].append((v, masks[j]))
    results = []
    kept: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(nK)]
    notes = [""] * nK
    for k in range(nK):
        kept[k] = [(v, m) for v, m in candidates[k] if in_mask[k, v] > params.min_in_mask]
        if not kept[k] and candidates[k] and params.relative_in_mask is not None:
            best = max(in_mask[k, v] for v, _ in candidates[k])
            if best >= params.relative_min_best:
                kept[k] = [(v, m) for v, m in candidates[k] if in_mask[k, v] >= params.relative_in_mask * best]
                notes[k] = (f"no view had > {params.min_in_mask:.2f} of the template in the mask; kept those within "
                            f"{params.relative_in_mask:.2f} of the best ({best:.2f})")
    for k, t in enumerate(templates):
        check = ViewCheck(boxes[k], in_image[k], in_mask[k], scores[k], np.zeros(V, bool))
        views = np.array([v for v, _ in kept[k]], np.int64)
        check.keep[views] = True
        if len(views) == 0:
            results.append(Segment3DResult(None, views, [], check, "no pre-change view passed the score/visibility/occlusion checks"))
            continue
        t = np.asarray(t, np.float64)
        lo, hi = expand_box(t.min(0), t.max(0), params.bbox_expand)
        lo, hi = _nondegenerate(lo, hi)
        masks = [m for _, m in kept[k]]
        occl = {}
        if params.vote_hidden_margin is not None:
            if depths is None:
                raise ValueError("segment_objects: vote_hidden_margin needs the views' depth maps (depths)")
            occl = dict(depths=[depths[v] for v in views], hidden_margin=params.vote_hidden_margin,
                        max_hidden=params.vote_max_hidden)
            if params.vote_hidden_in_front:
                occl["near"] = [np.percentile(t @ w2cs[v, 2, :3] + w2cs[v, 2, 3], 2) for v in views]
        grid = vote_grid(
            lo, hi, params.resolution, masks, Ks[views], w2cs[views], params.vote_threshold, params.min_views, params.dilation,
            **occl,
        )
        results.append(Segment3DResult(grid, views, masks, check, notes[k]))
    return results


def gaussians_inside(grid: VoxelGrid, means: np.ndarray) -> np.ndarray:
    """(N, 3) Gaussian means -> (G,) int64 indices of those inside the grid's occupancy (> 0.5)."""
    means = np.asarray(means, np.float64)
    assert means.ndim == 2 and means.shape[1] == 3, means.shape
    return np.flatnonzero(grid.query(means)).astype(np.int64)


def _nondegenerate(lo: np.ndarray, hi: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    # A flat template (e.g. a planar cloud) would give a zero-thickness box: pad it.
    pad = np.maximum(eps, 0.05 * (hi - lo).max()) * ((hi - lo) < eps)
    return lo - pad, hi + pad
