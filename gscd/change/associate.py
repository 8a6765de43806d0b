"""Change-aware object association across post-change detection views (method step 5, paper IV.D).

Move-out masks (on the renders of the pre-change model) become object *templates*: a dense
point cloud from the rendered depth, sparse features with 3D positions, and per-view mask
embeddings. Templates grow view by view with a Hungarian assignment, each template also owning
a "new object" option, and a match is kept only when the mask embeddings agree. The cost is how
badly the template's cloud and the mask's cloud land in each other's masks (default), or, as
the authors, a cloud distance with the template's own size as its "new object" cost. Move-in
masks (on the captures, no depth) are grouped across views by embedding similarity alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from gscd.change.geometry import cloud_diameter, cloud_distance, cosine_similarity
# Observations, templates and their artifact form live in gscd.change.observations; re-exported
# here, where callers know them.
from gscd.change.observations import (MaskObservation, Template, depth_consistent,  # noqa: F401
                                      move_in_observation, move_out_observation, select_features,
                                      templates_from_arrays, templates_to_arrays)
from gscd.change.voxels import pixel_index


@dataclass
class AssociationParams:
    """Parameters of the move-out / move-in association."""

    cloud_distance: Literal["reprojection", "min_nn", "hausdorff"] = "reprojection"
    """Template-to-mask cost: 'min_nn' = smallest nearest-neighbour distance between the clouds
    (authors' code), 'hausdorff' = symmetric Hausdorff distance (paper's text), 'reprojection' =
    1 - how well each side's cloud lands in the other side's masks (`reprojection_cost`). Why
    the last: two look-alike objects a few centimetres apart have clouds that nearly touch
    (the blended depth along an outline puts points in the gap); projected, a can's cloud lands
    on its own mask, not its neighbour's. With the depth 1.5-5.5 % short (before
    `render_post.depth_max_scale`), 'min_nn' joined two cans into one template in mix and
    multi_move seed 3 (1-10 % of one member's points in another member's mask); with the depth
    fixed it gives the same templates as 'reprojection' on every scene measured."""
    min_overlap: float = 0.3
    """reprojection: a template takes a mask only when their mean overlap exceeds this (the
    "new object" column costs 1 - min_overlap)."""
    min_similarity: float = 0.4
    """A geometric match is accepted only if the embedding cosine similarity exceeds this."""
    min_view_fraction: float = 0.25
    """Templates seen in this fraction of the detection views or fewer are dropped."""
    hidden_fraction: float | None = None
    """A detection view where at least this fraction of a template's cloud (of its points that
    land in the image) falls inside that view's move-in masks does not count in the views
    ``min_view_fraction`` divides: something new stands in front of the object's old place
    there, so the capture cannot show whether it left (`hidden_views`). None = every detection
    view counts (authors)."""
    cloud_percentile: float = 98.0
    """Per-mask clouds keep points within this percentile of distance to their median."""
    depth_mad_k: float | None = 3.0
    """Before building a move-out mask's cloud and 3D features, drop mask pixels whose rendered
    depth is more than this many robust standard deviations (1.4826 MAD) from the mask's median
    depth. Why: a mask that spills past the object's silhouette, and the blended depth at its
    edges, put background points metres behind the object into the template; the percentile
    filter alone keeps 98 % of them. None = off (authors)."""
    mask_embedding: Literal["medoid", "l1_median"] = "medoid"
    """Per-mask embedding: medoid of sampled vectors (code) or their L1-median (paper)."""
    embedding_samples: int = 50
    """Embedding vectors sampled inside each mask (<= 0: all mask pixels)."""
    max_cloud_points: int = 20000
    """Template clouds are strided down to at most this many points for distance queries
    (the distances change by at most the point spacing; memory and time stay bounded)."""
    seed: int = 0
    """Seed of the embedding sampling."""


def _strided(points: np.ndarray, n_max: int) -> np.ndarray:
    return points if len(points) <= n_max else points[:: int(np.ceil(len(points) / n_max))]


def _max_similarity(template: Template, emb: np.ndarray) -> float:
    # A template keeps every member embedding; its best agreement with the new mask counts, so a
    # view-dependent appearance change of one member does not block the match.
    return float(cosine_similarity(template.embeddings, emb[None]).max())


def _assign_view(
    templates: list[Template],
    observations: list[MaskObservation],
    cost: np.ndarray,
    null_cost: np.ndarray,
    min_similarity: float,
) -> None:
    """Hungarian step for one view: extend ``templates`` in place.

    cost (T, M) template-to-mask cost; null_cost (T,) each template's "new object" cost. The
    cost matrix is (T, M + T): every template may take any of T extra columns at its null cost.
    """
    T, M = cost.shape
    new_templates = []
    assigned = set()
    if T and M:
        full = np.concatenate([cost, np.repeat(null_cost[:, None], T, axis=1)], axis=1)
        rows, cols = linear_sum_assignment(full)
        for r, c in zip(rows, cols):
            # The public code reads the similarity before checking that c is a real mask.
            if c >= M:
                continue
            assigned.add(c)
            if _max_similarity(templates[r], observations[c].embedding) > min_similarity:
                templates[r].observations.append(observations[c])
            else:
                new_templates.append(Template([observations[c]]))
    for j, obs in enumerate(observations):
        if j not in assigned:
            new_templates.append(Template([obs]))
    templates.extend(new_templates)


def mask_overlap(points: np.ndarray, obs: MaskObservation, min_points: int = 10) -> float | None:
    """Fraction of ``points`` (N, 3) in front of ``obs``'s camera and inside its image that land
    in its mask; None when fewer than ``min_points`` land in the image (no evidence)."""
    if obs.mask is None or obs.K is None or obs.w2c is None:
        raise ValueError(f"mask_overlap: observation of view {obs.view} mask {obs.mask_index} has no mask/camera")
    H, W = obs.mask.shape
    rows, cols, ok = pixel_index(points, obs.K, obs.w2c, W, H)
    if ok.sum() < min_points:
        return None
    return float(obs.mask[rows[ok], cols[ok]].mean())


def reprojection_cost(template: Template, obs: MaskObservation, n_max: int) -> float:
    """1 - mean of (the template's cloud landing in ``obs``'s mask) and (``obs``'s cloud landing
    in the template members' masks, averaged over members); 1 without evidence either way.
    Where an object is partly hidden in one view the overlap drops for its own masks and its
    neighbours' alike, so the Hungarian step still prefers its own."""
    fwd = mask_overlap(_strided(template.cloud, n_max), obs)
    pts = _strided(obs.cloud, n_max)
    back = [b for b in (mask_overlap(pts, m) for m in template.observations) if b is not None]
    parts = ([fwd] if fwd is not None else []) + ([float(np.mean(back))] if back else [])
    return 1.0 - float(np.mean(parts)) if parts else 1.0


def keep_frequent(templates: list[Template], n_views: int, min_view_fraction: float,
                  hidden: list[list[int]] | None = None) -> list[int]:
    """Indices of templates seen in more than ``min_view_fraction`` of the distinct views that
    could show them: ``n_views`` less the views ``hidden[i]`` (None: none) where template i is
    hidden."""
    hidden = hidden or [[] for _ in templates]
    return [i for i, t in enumerate(templates) if len(t.views) > min_view_fraction * (n_views - len(hidden[i]))]


def hidden_views(template: Template, move_in: list[tuple[np.ndarray, np.ndarray, np.ndarray]], min_hidden: float,
                 n_max: int = 20000, min_points: int = 20) -> list[int]:
    """Detection views, other than the template's own, whose move-in masks cover its old place.

    Args:
        template: a move-out template (its ``cloud`` in world coordinates).
        move_in: per detection view, (masks (L, H, W) bool, K (3, 3), w2c (4, 4)).
        min_hidden: fraction of the cloud's in-image points that must fall inside the union of
            a view's move-in masks for it to be covered there.
    Returns:
        Sorted view indices; none unless one of the template's own views shows its place
        uncovered. Why: an object that left from behind where a new object now stands shows as
        a move-out mask only in the views that see past the newcomer (mix seed 2: a can moved
        away from behind an inserted can, its move-out in one view of four); in the others it
        cannot be told from an unchanged object hidden behind it, so they neither confirm nor
        deny it. A move-out mask covered by a move-in mask in its own view too is more likely
        what the newcomer hides there (insert_only seed 4: a patch of table behind an inserted
        box), and keeps the plain rule.
    """
    pts = _strided(template.cloud, n_max)
    if len(pts) == 0:
        return []
    own = set(template.views)
    covered = {}
    for v, (masks, K, w2c) in enumerate(move_in):
        masks = np.asarray(masks, bool)
        if masks.ndim != 3 or not len(masks):
            covered[v] = False
            continue
        H, W = masks.shape[1:]
        rows, cols, ok = pixel_index(pts, K, w2c, W, H)
        if ok.sum() < min_points:
            covered[v] = False
            continue
        covered[v] = bool(masks.any(0)[rows[ok], cols[ok]].mean() >= min_hidden)
    if all(covered.get(v, False) for v in own):
        return []
    return [v for v in range(len(move_in)) if v not in own and covered[v]]


def associate_move_out(
    observations: list[list[MaskObservation]], params: AssociationParams,
    move_in: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> tuple[list[Template], list[Template]]:
    """Associate move-out masks across views into object templates.

    observations: per detection view (in order), that view's move-out observations (may be
    empty). move_in: per detection view (move-in masks (L, H, W), K, w2c), used with
    ``params.hidden_fraction`` (`hidden_views`). Returns (kept templates, all templates before
    the visibility filter). With a single view every mask is its own template and is kept.
    """
    n_views = len(observations)
    if n_views == 0:
        raise ValueError("associate_move_out: no detection views")
    templates: list[Template] = []
    for obs in observations:
        for o in obs:
            if o.cloud is None or len(o.cloud) == 0:
                raise ValueError(f"associate_move_out: view {o.view} mask {o.mask_index} has an empty point cloud")
        if params.cloud_distance == "reprojection":
            cost = np.array([[reprojection_cost(t, o, params.max_cloud_points) for o in obs] for t in templates])
            cost = cost.reshape(len(templates), len(obs))
            null_cost = np.full(len(templates), 1.0 - params.min_overlap)
        else:
            clouds = [_strided(t.cloud, params.max_cloud_points) for t in templates]
            cost = np.array(
                [[cloud_distance(c, o.cloud, params.cloud_distance) for o in obs] for c in clouds]
            ).reshape(len(templates), len(obs))
            null_cost = np.array([cloud_diameter(c) for c in clouds])
        _assign_view(templates, obs, cost, null_cost, params.min_similarity)
    hidden = None
    if params.hidden_fraction is not None and move_in is not None:
        if len(move_in) != n_views:
            raise ValueError(f"associate_move_out: move-in masks of {len(move_in)} views for {n_views} views")
        hidden = [hidden_views(t, move_in, params.hidden_fraction, params.max_cloud_points) for t in templates]
    kept = keep_frequent(templates, n_views, params.min_view_fraction, hidden)
    return [templates[i] for i in kept], templates


def associate_move_in(observations: list[list[MaskObservation]], params: AssociationParams) -> list[Template]:
    """Group move-in masks across views by embedding similarity alone (no depth after the change).

    observations: per detection view, that view's move-in observations. Cost = 1 - cosine
    similarity (best over the group's members); the "new group" option costs 1 - min_similarity,
    so a match needs similarity > min_similarity. All groups are returned (the visibility rule
    for inserted objects is applied by classification).
    """
    groups: list[Template] = []
    for obs in observations:
        if groups and obs:
            embs = np.stack([o.embedding for o in obs])
            cost = np.stack([1.0 - cosine_similarity(g.embeddings, embs).max(0) for g in groups])
        else:
            cost = np.zeros((len(groups), len(obs)))
        null_cost = np.full(len(groups), 1.0 - params.min_similarity)
        _assign_view(groups, obs, cost, null_cost, params.min_similarity)
    return groups
