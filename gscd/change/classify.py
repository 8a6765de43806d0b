"""Object-level change classification and initial pose changes (method steps 6 and 8, paper IV.D/F).

For every (template, move-in group, view) the move-in features of that view are matched to the
template's 3D features and a RANSAC-PnP (12 px) is run. Then:

- moved: a template with a successful PnP (>= ``min_inliers`` inliers) in some view; the view
  with most inliers gives the initial pose change ``dT`` (``X_new = dT @ X_old``, world frame);
- removed: a template whose PnP fails in every view against every move-in group;
- inserted: a move-in group with fewer than ``min_inliers`` inliers against every template (and
  seen in more than ``inserted_min_view_fraction`` of the views).

Pose change from PnP: the template's 3D points are pre-change world points X_old; PnP in post
view n gives ``cam_from_old`` with ``x_cam = cam_from_old @ X_old``, and the camera sees the moved
object at ``x_cam = w2c_n @ X_new``, so ``dT = inv(w2c_n) @ cam_from_old``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from gscd.cameras import invert_rigid
from gscd.change.associate import Template
from gscd.change.geometry import mutual_nn_match, robust_pnp


class Matcher(Protocol):
    def __call__(
        self,
        kpts0: np.ndarray,
        desc0: np.ndarray,
        size0: tuple[int, int],
        kpts1: np.ndarray,
        desc1: np.ndarray,
        size1: tuple[int, int],
    ) -> np.ndarray:
        """Matches (M, 2) int64 indices (into set 0, into set 1) between keypoint sets
        (N0, 2)/(N0, D) in an image of size0 (H, W) and (N1, 2)/(N1, D) in one of size1."""


def descriptor_matcher(min_similarity: float = 0.8) -> Matcher:
    """A weights-free `Matcher`: mutual nearest neighbours with cosine similarity > min_similarity.

    The threshold matters: mutual nearest neighbours always exist, and a 12 px RANSAC-PnP finds
    4+ "inliers" among ~100 random 2D-3D pairs, so unmatched objects would not be told apart.
    """

    def match(kpts0, desc0, size0, kpts1, desc1, size1):
        return mutual_nn_match(desc0, desc1, min_similarity)

    return match


@dataclass
class ClassifyParams:
    """Parameters of classification and initial pose-change estimation."""

    pnp_max_error_px: float = 12.0
    """RANSAC-PnP inlier threshold in pixels."""
    min_inliers: int = 4
    """PnP with fewer inliers counts as failed (removed / inserted rules)."""
    pnp_backend: Literal["pycolmap", "opencv"] = "pycolmap"
    """RANSAC-PnP implementation: pycolmap's estimate_and_refine_absolute_pose, or OpenCV."""
    inserted_min_view_fraction: float = 0.25
    """A move-in group is reported as inserted only if seen in more than this fraction of the
    detection views (the same visibility rule as for templates)."""
    seed: int = 0
    """RANSAC seed."""
    min_silhouette_iou: float | None = 0.3
    """Geometric verification of each PnP hypothesis: the template cloud placed by the PnP pose
    and projected into the post view must overlap that view's move-in mask with at least this
    IoU. Why: the objects of a scene often share textures, so RANSAC-PnP at a loose pixel
    threshold finds 'consistent' poses between unrelated objects (inliers ~ matches); such a
    pose puts the template somewhere else than the move-in mask. Lenient (0.3) because the
    cloud is only the template's visible side and the mask may be partly occluded. None = off
    (authors). Needs the move-in masks; without them the check is skipped."""
    silhouette_radius_frac: float = 0.01
    """Each projected point is drawn as a disc of this fraction of the image diagonal (pixels
    between sparse projected points are then filled)."""
    max_false_alarms: float | None = 1.0
    """A-contrario check of each PnP (as ORSA): its inliers must be unlikely by chance. A random
    match lands within the threshold of a pose's projection with probability
    p = pi * pnp_max_error_px^2 / (move-in mask area); the expected number of pairs (over all
    pairs tried) reaching the PnP's inlier count by chance, n_pairs * P[Bin(n - 4, p) >= k - 4]
    for k inliers of n matches (4 fix the pose), must stay below this. Why: on a 40-px object a
    12 px threshold makes p ~ 0.2, and 4 of 8 matches fit any pose (demo: a removed can was
    called moved with 4 inliers). None = off (authors)."""


@dataclass
class PairResult:
    """PnP of one template against one move-in group in one view."""

    template: int
    group: int
    view: int
    num_matches: int
    """Distinct move-in keypoints with a match."""
    num_inliers: int
    """Distinct move-in keypoints among the PnP inliers."""
    cam_from_old: np.ndarray | None
    """(4, 4) pose of the template's points in the post camera, None when PnP failed."""
    silhouette_iou: float | None = None
    """IoU of the posed template's footprint with the move-in mask (None: not checked)."""


@dataclass
class ChangedObject:
    """One row of the object table."""

    cls: str
    """'moved', 'removed' or 'inserted'; in classify's table also 'candidate' (a template the view
    rule dropped, kept by `pair` only where it explains an inserted object's group) and 'held' (a
    moved object's move-in group, kept by `pair` as an inserted object only where it reports that
    moved object removed)."""
    dT: np.ndarray
    """(4, 4) initial pose change, X_new = dT @ X_old (identity for removed / inserted)."""
    inliers: int
    """PnP inliers in the best view (0 for removed / inserted)."""
    views: list[int]
    """Detection views supporting the object: successful PnP views (moved), the template's views
    (removed), the group's views (inserted)."""
    template: int
    """Template index, -1 for inserted."""
    move_in_group: int
    """Move-in group index, -1 for removed."""
    best_view: int
    """View giving dT, -1 when none."""


def correspondences(
    template: Template,
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    image_size: tuple[int, int],
    matcher: Matcher,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D-3D correspondences between one move-in mask's features and a template.

    keypoints (N, 2) and descriptors (N, D) of the move-in mask (capture pixels, +0.5
    convention). The move-in features are matched to each template observation separately
    (learned matchers compare two images) and the matches pooled. Returns (M, 2) pixels, (M, 3)
    world points (pre-change positions) and (M,) the index of each pixel among the N keypoints
    (one keypoint may match the same physical point in several template views).
    """
    p2, p3, idx = [], [], []
    for o in template.observations:
        if len(o.keypoints) == 0 or len(keypoints) == 0:
            continue
        m = np.asarray(matcher(o.keypoints, o.descriptors, image_size, keypoints, descriptors, image_size))
        if len(m) == 0:
            continue
        p3.append(o.points3d[m[:, 0]])
        p2.append(keypoints[m[:, 1]])
        idx.append(m[:, 1])
    if not p2:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(p2).astype(np.float64), np.concatenate(p3).astype(np.float64), np.concatenate(idx)


def cloud_silhouette(cloud: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, image_size: tuple[int, int],
                     radius_px: float) -> np.ndarray:
    """(H, W) bool image footprint of world points ``cloud`` (N, 3) seen by a camera with
    intrinsics K (3, 3) and world-to-camera ``cam_from_world`` (4, 4): points in front of the
    camera, each drawn as a disc of ``radius_px`` pixels (+0.5 pixel convention)."""
    import cv2

    H, W = image_size
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    pc = cloud @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    pc = pc[pc[:, 2] > 1e-6]
    out = np.zeros((H, W), np.uint8)
    if len(pc) == 0:
        return out.astype(bool)
    uv = pc[:, :2] / pc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    out[row[ok], col[ok]] = 1
    r = max(1, int(round(radius_px)))
    return cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))).astype(bool)


def chance_inliers(n_matches: int, n_inliers: int, max_error_px: float, area_px: int, sample: int = 4) -> float:
    """P[Bin(n - sample, p) >= k - sample] with p = pi max_error_px^2 / area_px (capped at 1):
    the chance that random matches inside a region of ``area_px`` pixels give ``n_inliers`` of
    ``n_matches`` within ``max_error_px`` of a pose fitted to ``sample`` of them."""
    from scipy.stats import binom

    p = min(1.0, np.pi * max_error_px**2 / max(area_px, 1))
    n, k = n_matches - sample, n_inliers - sample
    if k <= 0:
        return 1.0
    return float(binom.sf(k - 1, n, p))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def pnp_all_pairs(
    templates: list[Template],
    groups: list[Template],
    K: np.ndarray,
    image_size: tuple[int, int],
    matcher: Matcher,
    params: ClassifyParams,
    move_in_masks: dict[tuple[int, int], np.ndarray] | None = None,
) -> list[PairResult]:
    """PnP for every (template, group, view of the group). K: (Nd, 3, 3) per detection view.

    Inliers are counted as distinct move-in keypoints, so a keypoint matched in several template
    views counts once (duplicates would otherwise pass the 4-inlier rule with 2 real points).
    move_in_masks maps (view, mask_index) of a move-in observation to its (H, W) bool mask; with
    it and ``params.min_silhouette_iou``, a pose whose projected template misses the mask fails.
    """
    H, W = image_size
    radius = params.silhouette_radius_frac * float(np.hypot(H, W))
    n_pairs = len(templates) * sum(len(g.observations) for g in groups)
    out = []
    for ti, t in enumerate(templates):
        for gi, g in enumerate(groups):
            for o in g.observations:
                p2, p3, idx = correspondences(t, o.keypoints, o.descriptors, image_size, matcher)
                res = robust_pnp(
                    p2, p3, K[o.view], image_size, params.pnp_max_error_px, params.min_inliers,
                    params.pnp_backend, params.seed,
                )
                n_match, n_inl = len(np.unique(idx)), len(np.unique(idx[res.inliers]))
                pose = res.cam_from_world if n_inl >= params.min_inliers else None
                iou = None
                mask = None if move_in_masks is None else move_in_masks.get((o.view, o.mask_index))
                if pose is not None and params.max_false_alarms is not None and mask is not None:
                    nfa = n_pairs * chance_inliers(n_match, n_inl, params.pnp_max_error_px, int(mask.sum()))
                    if nfa >= params.max_false_alarms:
                        pose = None
                if pose is not None and params.min_silhouette_iou is not None and mask is not None:
                    iou = _iou(cloud_silhouette(t.cloud, K[o.view], pose, image_size, radius), mask)
                    if iou < params.min_silhouette_iou:
                        pose = None
                out.append(PairResult(ti, gi, o.view, n_match, n_inl, pose, iou))
    return out


def classify_changes(
    templates: list[Template],
    groups: list[Template],
    K: np.ndarray,
    w2c: np.ndarray,
    image_size: tuple[int, int],
    params: ClassifyParams,
    matcher: Matcher | None = None,
    n_views: int | None = None,
    move_in_masks: dict[tuple[int, int], np.ndarray] | None = None,
) -> tuple[list[ChangedObject], list[PairResult]]:
    """Classify templates and move-in groups into moved / removed / inserted objects.

    K (Nd, 3, 3) and w2c (Nd, 4, 4) are the post detection cameras (indexed by the observations'
    ``view``); image_size (H, W). matcher defaults to `descriptor_matcher()`. n_views (default Nd)
    is the detection-view count for the inserted-visibility rule. move_in_masks: see
    `pnp_all_pairs` (geometric verification). Returns the objects (moved and
    removed in template order, then inserted in group order) and every PnP tried.
    """
    K = np.asarray(K, np.float64).reshape(-1, 3, 3)
    w2c = np.asarray(w2c, np.float64).reshape(-1, 4, 4)
    if len(K) != len(w2c):
        raise ValueError(f"classify_changes: {len(K)} intrinsics but {len(w2c)} poses")
    n_views = len(w2c) if n_views is None else n_views
    matcher = matcher or descriptor_matcher()
    pairs = pnp_all_pairs(templates, groups, K, image_size, matcher, params, move_in_masks)
    ok = [p for p in pairs if p.cam_from_old is not None and p.num_inliers >= params.min_inliers]

    objects, explained = [], set()
    for ti, t in enumerate(templates):
        mine = [p for p in ok if p.template == ti]
        if not mine:
            objects.append(ChangedObject("removed", np.eye(4), 0, t.views, ti, -1, -1))
            continue
        best, dT = None, None
        for cand in sorted(mine, key=lambda p: (-p.num_inliers, p.view)):
            dT_c = invert_rigid(w2c[cand.view]) @ cand.cam_from_old
            if _explains_group(t, groups[cand.group], dT_c, K, w2c, image_size, params, move_in_masks):
                best, dT = cand, dT_c
                break
        if best is None:
            objects.append(ChangedObject("removed", np.eye(4), 0, t.views, ti, -1, -1))
            continue
        views = sorted({p.view for p in mine if p.group == best.group})
        objects.append(ChangedObject("moved", dT, best.num_inliers, views, ti, best.group, best.view))
        explained.add(best.group)
    for gi, g in enumerate(groups):
        if gi not in explained and len(g.views) > params.inserted_min_view_fraction * n_views:
            objects.append(ChangedObject("inserted", np.eye(4), 0, g.views, -1, gi, -1))
    return objects, pairs


def _explains_group(template: Template, group: Template, dT: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                    image_size: tuple[int, int], params: ClassifyParams,
                    move_in_masks: dict[tuple[int, int], np.ndarray] | None) -> bool:
    """Multi-view check of a pose change found by PnP in one view: one rigid motion of a real
    moved object explains its move-in masks in every view, so the template cloud moved by dT
    (4, 4) must overlap the group's mask with median IoU >= ``params.min_silhouette_iou`` over
    the group's views. A chance PnP pose between similar-looking objects fits one view only.
    True when the check is off or no mask is available."""
    if params.min_silhouette_iou is None or move_in_masks is None:
        return True
    H, W = image_size
    radius = params.silhouette_radius_frac * float(np.hypot(H, W))
    ious = []
    for o in group.observations:
        mask = move_in_masks.get((o.view, o.mask_index))
        if mask is not None:
            sil = cloud_silhouette(template.cloud, K[o.view], w2c[o.view] @ dT, image_size, radius)
            ious.append(_iou(sil, mask))
    return not ious or float(np.median(ious)) >= params.min_silhouette_iou


def objects_table(objects: list[ChangedObject]):
    """The object table (pyarrow, schema metadata ``gscd.schema = gscd.objects``).

    Columns: id int64, class string, dT fixed_size_list<float64>[16] (row-major 4x4,
    X_new = dT @ X_old), inliers int64, views list<int64>, template int64, move_in_group int64,
    best_view int64.
    """
    import pyarrow as pa

    n = len(objects)
    dT = np.stack([o.dT for o in objects]).reshape(n * 16) if n else np.zeros(0)
    cols = {
        "id": pa.array(np.arange(n), pa.int64()),
        "class": pa.array([o.cls for o in objects], pa.string()),
        "dT": pa.FixedSizeListArray.from_arrays(pa.array(dT, pa.float64()), 16),
        "inliers": pa.array([o.inliers for o in objects], pa.int64()),
        "views": pa.array([list(map(int, o.views)) for o in objects], pa.list_(pa.int64())),
        "template": pa.array([o.template for o in objects], pa.int64()),
        "move_in_group": pa.array([o.move_in_group for o in objects], pa.int64()),
        "best_view": pa.array([o.best_view for o in objects], pa.int64()),
    }
    return pa.table(cols, metadata={"gscd.schema": "gscd.objects", "gscd.schema_version": "1"})


def read_objects(table) -> list[ChangedObject]:
    """Inverse of `objects_table`. Raises ValueError naming a missing column."""
    need = ["class", "dT", "inliers", "views", "template", "move_in_group", "best_view"]
    missing = [c for c in need if c not in table.column_names]
    if missing:
        raise ValueError(f"objects table: missing column(s) {missing}; has {table.column_names}")
    d = table.to_pydict()
    return [
        ChangedObject(d["class"][i], np.asarray(d["dT"][i], np.float64).reshape(4, 4), d["inliers"][i],
                      list(d["views"][i]), d["template"][i], d["move_in_group"][i], d["best_view"][i])
        for i in range(table.num_rows)
    ]

