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

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from gscd.change.geometry import (
    cloud_diameter,
    cloud_distance,
    cosine_similarity,
    keypoints_in_mask,
    keypoints_to_world,
    mask_embedding,
    mask_point_cloud,
)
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


@dataclass
class MaskObservation:
    """One mask in one detection view, with everything association and classification need."""

    view: int
    """Detection-view index (row in the detection camera table)."""
    mask_index: int
    """Index of the mask among that view's move-out (or move-in) masks."""
    embedding: np.ndarray
    """(C,) float32 representative embedding of the mask."""
    keypoints: np.ndarray
    """(M, 2) float32 keypoints inside the mask (+0.5 pixel convention)."""
    descriptors: np.ndarray
    """(M, D) float32 their descriptors."""
    cloud: np.ndarray | None = None
    """(N, 3) float64 world points from the rendered depth (move-out only)."""
    points3d: np.ndarray | None = None
    """(M, 3) float64 world positions of the keypoints (move-out only)."""
    mask: np.ndarray | None = None
    """(H, W) bool the mask itself (move-out; the reprojection cost needs it)."""
    K: np.ndarray | None = None
    """(3, 3) intrinsics of its view (move-out)."""
    w2c: np.ndarray | None = None
    """(4, 4) world-to-camera of its view (move-out)."""


@dataclass
class Template:
    """An object template (move-out) or a move-in group: observations of one object across views."""

    observations: list[MaskObservation] = field(default_factory=list)

    @property
    def views(self) -> list[int]:
        """Sorted distinct detection views the object was seen in."""
        return sorted({o.view for o in self.observations})

    @property
    def embeddings(self) -> np.ndarray:
        """(n_obs, C) the member embeddings."""
        return np.stack([o.embedding for o in self.observations])

    @property
    def cloud(self) -> np.ndarray:
        """(N, 3) union of the member clouds."""
        clouds = [o.cloud for o in self.observations if o.cloud is not None]
        return np.concatenate(clouds) if clouds else np.zeros((0, 3))

    @property
    def keypoints(self) -> np.ndarray:
        return _cat([o.keypoints for o in self.observations], (0, 2))

    @property
    def descriptors(self) -> np.ndarray:
        d = self.observations[0].descriptors.shape[1] if self.observations else 0
        return _cat([o.descriptors for o in self.observations], (0, d))

    @property
    def points3d(self) -> np.ndarray:
        return _cat([o.points3d for o in self.observations if o.points3d is not None], (0, 3))

    @property
    def feature_views(self) -> np.ndarray:
        """(M,) int view of each feature in `keypoints` / `descriptors` / `points3d`."""
        return np.concatenate([np.full(len(o.keypoints), o.view) for o in self.observations] or [np.zeros(0, int)])


def _cat(arrays: list[np.ndarray], empty_shape: tuple[int, int]) -> np.ndarray:
    return np.concatenate(arrays) if arrays else np.zeros(empty_shape)


def select_features(
    keypoints: np.ndarray, descriptors: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Features of one image inside a mask: keypoints (M, 2) and descriptors (M, D) of the inputs
    (N, 2), (N, D) whose keypoint (+0.5 convention) falls inside mask (H, W)."""
    keypoints = np.asarray(keypoints, np.float32).reshape(-1, 2)
    descriptors = np.asarray(descriptors, np.float32)
    assert len(descriptors) == len(keypoints), (descriptors.shape, keypoints.shape)
    inside = keypoints_in_mask(keypoints, mask)
    return keypoints[inside], descriptors[inside]


def depth_consistent(mask: np.ndarray, depth: np.ndarray, k: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Pixels of ``mask`` (H, W) bool whose ``depth`` (H, W) lies within k * 1.4826 * MAD of the
    median depth over the mask (and ``valid``). The MAD is floored at 0.1 % of the median so a
    fronto-parallel flat mask is not cut to a single depth. Returns (H, W) bool."""
    mask = np.asarray(mask, bool)
    assert mask.shape == depth.shape, (mask.shape, depth.shape)
    sel = mask & np.isfinite(depth) & (depth > 0)
    if valid is not None:
        sel &= np.asarray(valid, bool)
    if sel.sum() < 10:
        return mask
    d = depth[sel]
    med = float(np.median(d))
    mad = max(float(np.median(np.abs(d - med))), 1e-3 * abs(med))
    return sel & (np.abs(depth - med) <= k * 1.4826 * mad)


def move_out_observation(
    view: int,
    mask_index: int,
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    w2c: np.ndarray,
    feature_map: np.ndarray,
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    params: AssociationParams,
    valid: np.ndarray | None = None,
) -> MaskObservation:
    """Observation of one move-out mask (H, W) on the render of detection view ``view``.

    depth (H, W) rendered z-depth; K (3, 3); w2c (4, 4); feature_map (C, h, w) the render's dense
    segmenter embedding covering the image; keypoints (N, 2) / descriptors (N, D) of the whole
    render; valid (H, W) optional pixels with trustworthy depth. Features whose depth is invalid
    are dropped.
    """
    full_mask = mask
    if params.depth_mad_k is not None:
        mask = depth_consistent(mask, depth, params.depth_mad_k, valid)
    cloud = mask_point_cloud(depth, mask, K, w2c, params.cloud_percentile, valid)
    kp, desc = select_features(keypoints, descriptors, mask)
    pts, ok = keypoints_to_world(kp, depth, K, w2c)
    if valid is not None:
        ok &= keypoints_in_mask(kp, valid)
    emb = mask_embedding(feature_map, mask, params.mask_embedding, params.embedding_samples, params.seed)
    return MaskObservation(view, mask_index, emb, kp[ok], desc[ok], cloud=cloud, points3d=pts[ok],
                           mask=np.asarray(full_mask, bool), K=np.asarray(K, np.float64), w2c=np.asarray(w2c, np.float64))


def move_in_observation(
    view: int,
    mask_index: int,
    mask: np.ndarray,
    feature_map: np.ndarray,
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    params: AssociationParams,
) -> MaskObservation:
    """Observation of one move-in mask (H, W) on the capture of detection view ``view``
    (feature_map (C, h, w), keypoints (N, 2), descriptors (N, D) of the whole capture)."""
    kp, desc = select_features(keypoints, descriptors, mask)
    emb = mask_embedding(feature_map, mask, params.mask_embedding, params.embedding_samples, params.seed)
    return MaskObservation(view, mask_index, emb, kp, desc)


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


# ----------------------------------------------------------------------------- artifacts


def templates_to_arrays(templates: list[Template], prefix: str = "t") -> dict[str, np.ndarray]:
    """Flatten templates into an `arrays` artifact, keys ``{prefix}{k}.{field}``.

    Fields: ``cloud`` (N, 3) float32 (move-out only), ``keypoints`` (M, 2) float32,
    ``descriptors`` (M, D) float32, ``points3d`` (M, 3) float32 (move-out only), ``feature_views``
    (M,) int32 (view of each feature), ``embeddings`` (n_obs, C) float32, ``views`` (n_obs,) int32
    and ``mask_index`` (n_obs,) int32 (which mask of that view each observation is).
    """
    out: dict[str, np.ndarray] = {}
    for k, t in enumerate(templates):
        key = f"{prefix}{k}."
        has_3d = any(o.points3d is not None for o in t.observations)
        out[key + "keypoints"] = t.keypoints.astype(np.float32)
        out[key + "descriptors"] = t.descriptors.astype(np.float32)
        out[key + "feature_views"] = t.feature_views.astype(np.int32)
        out[key + "embeddings"] = t.embeddings.astype(np.float32)
        out[key + "views"] = np.array([o.view for o in t.observations], np.int32)
        out[key + "mask_index"] = np.array([o.mask_index for o in t.observations], np.int32)
        if has_3d:
            out[key + "cloud"] = t.cloud.astype(np.float32)
            out[key + "points3d"] = t.points3d.astype(np.float32)
    return out


def templates_from_arrays(arrays, prefix: str = "t") -> list[Template]:
    """Inverse of `templates_to_arrays` (clouds are not split back per observation: the whole
    cloud goes to the first observation). ``arrays`` maps key -> array-like (e.g. zarr arrays)."""
    keys = set(arrays.keys())
    n = 0
    while f"{prefix}{n}.views" in keys:
        n += 1
    out = []
    for k in range(n):
        key = f"{prefix}{k}."
        get = lambda f: np.asarray(arrays[key + f]) if key + f in keys else None  # noqa: E731
        kp, desc, fv, embs = get("keypoints"), get("descriptors"), get("feature_views"), get("embeddings")
        pts, cloud, views, midx = get("points3d"), get("cloud"), get("views"), get("mask_index")
        if any(a is None for a in (kp, desc, fv, embs)):
            raise ValueError(f"templates artifact: {key}* is missing one of keypoints/descriptors/feature_views/embeddings")
        obs = []
        for i, (v, j) in enumerate(zip(views.tolist(), midx.tolist())):
            sel = fv == v
            obs.append(MaskObservation(
                v, j, embs[i], kp[sel], desc[sel],
                cloud=(cloud.astype(np.float64) if i == 0 else np.zeros((0, 3))) if cloud is not None else None,
                points3d=pts[sel].astype(np.float64) if pts is not None else None,
            ))
        out.append(Template(obs))
    return out
