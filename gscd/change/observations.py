"""What association works on: one mask's observation in one detection view (`MaskObservation`,
built by `move_out_observation` / `move_in_observation`), an object's observations across views
(`Template`), and templates as an `arrays` artifact (`templates_to_arrays` and back).
`gscd.change.associate` groups them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from gscd.change.geometry import keypoints_in_mask, keypoints_to_world, mask_embedding, mask_point_cloud

if TYPE_CHECKING:
    from gscd.change.associate import AssociationParams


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
