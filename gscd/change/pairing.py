"""Silhouette alignment of an object's 3D mask to move-in masks: pose changes without features.

Why: classification (`gscd.change.classify`) finds a moved object only when its template
features match the move-in features. Small, weakly textured or far objects give too few
matches, so a moved object comes out twice: its old place as *removed* and its new place as
*inserted*. Both halves carry a shape: the removed object's voxel grid (fused from many
pre-change views) and the inserted object's move-in masks at the detection views. A rigid motion
that makes the grid's projected silhouettes cover those masks is a pose change, and a good fit
in every view at once is strong evidence that the two are one object moved.

Search (`best_pose`): turns about the support-plane normal (objects are moved on a surface) in
``yaw_steps`` steps, each with a translation descent of the silhouette score (median over views
of the IoU of silhouette and mask) from the masks' centre. A few views' silhouettes fit many
turns about equally well, so the candidates are ranked by appearance (`AppearanceScore`: the
object's Gaussians rendered there against the captures), and the best is polished on it. The
two scores: `gscd.change.pair_scores`.

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4, +0.5 pixel centres).
``X_new = dT @ X_old``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from gscd.cameras import camera_center
# The scores of a placed object live in gscd.change.pair_scores; re-exported here, where callers know them.
from gscd.change.pair_scores import (AppearanceScore, SilhouetteScore, footprint_radius, silhouette,  # noqa: F401
                                     surface_points)


@dataclass
class AlignParams:
    """Parameters of the silhouette alignment."""

    yaw_steps: int = 24
    """Rotations about the up axis tried from scratch (360 / yaw_steps degrees apart)."""
    step_fractions: tuple[float, ...] = (0.2, 0.1, 0.05, 0.02)
    """Translation steps of the descent, as fractions of the object's size (its node-box diagonal)."""
    max_iterations: int = 20
    """Descent passes per step size."""


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about unit-normalised ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _about(R: np.ndarray, c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """dT rotating by R about point c, then translating by t: X -> R (X - c) + c + t."""
    dT = np.eye(4)
    dT[:3, :3] = R
    dT[:3, 3] = c - R @ c + t
    return dT


def _descend(score: SilhouetteScore, R: np.ndarray, t: np.ndarray, c: np.ndarray, size: float, steps,
             max_iter: int):
    """Coordinate descent of the translation t (rotation R about c fixed), shrinking steps."""
    best = score(_about(R, c, t))
    for frac in steps:
        step = frac * size
        for _ in range(max_iter):
            improved = False
            for m in (a * s for a in np.eye(3) for s in (step, -step)):
                val = score(_about(R, c, t + m))
                if val > best + 1e-6:
                    best, t, improved = val, t + m, True
            if not improved:
                break
    return best, R, t


def ray_center(masks: np.ndarray, Ks: np.ndarray, w2cs: np.ndarray) -> np.ndarray:
    """(3,) least-squares closest point to the rays through the centroids of (V, H, W) masks
    seen by cameras Ks (V, 3, 3), w2cs (V, 4, 4): where the object is, from its masks alone
    (an inserted object's voted grid may be empty when its masks disagree). Needs V >= 2."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for m, K, w2c in zip(masks, Ks, w2cs):
        ys, xs = np.nonzero(m)
        if not len(xs):
            continue
        uv1 = np.array([xs.mean() + 0.5, ys.mean() + 0.5, 1.0])
        d = w2c[:3, :3].T @ np.linalg.solve(K, uv1)
        d /= np.linalg.norm(d)
        o = camera_center(w2c)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    if np.linalg.matrix_rank(A) < 3:
        raise ValueError("ray_center: needs masks in at least two views with non-parallel rays")
    return np.linalg.solve(A, b)


def leave_one_out_centers(masks: np.ndarray, Ks: np.ndarray, w2cs: np.ndarray) -> list[np.ndarray]:
    """`ray_center` of (V, H, W) masks with each view left out in turn (V >= 3; [] otherwise, and
    without the subsets whose rays are degenerate)."""
    out = []
    for v in range(len(masks) if len(masks) >= 3 else 0):
        keep = [j for j in range(len(masks)) if j != v]
        try:
            out.append(ray_center(masks[keep], Ks[keep], w2cs[keep]))
        except ValueError:
            pass
    return out


def yaw_candidates(points: np.ndarray, target_center: np.ndarray, score: SilhouetteScore, up: np.ndarray,
                   params: AlignParams = AlignParams()) -> list[tuple[np.ndarray, float]]:
    """One pose change per yaw about ``up`` (``params.yaw_steps`` of them), its translation
    descended on the silhouette score at every step size. Silhouettes from a few views fit many
    yaws about equally well (a box's faces look alike in outline), so the caller ranks these by
    appearance. Returns [(dT (4, 4), silhouette score)] in yaw order."""
    pts = np.asarray(points, np.float64)
    c = pts.mean(0)
    size = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    assert size > 0, "yaw_candidates: degenerate point set"
    out = []
    for k in range(params.yaw_steps):
        R = rotation(up, 2 * np.pi * k / params.yaw_steps)
        val, R, t = _descend(score, R, np.asarray(target_center, np.float64) - c, c, size, params.step_fractions,
                             params.max_iterations)
        out.append((_about(R, c, t), float(val)))
    return out


@dataclass
class PairParams:
    """When a removed and an inserted object are one object moved."""

    min_silhouette_iou: float = 0.5
    """The pose must give a median silhouette IoU with the move-in masks of at least this."""
    max_appearance_ratio: float = 0.65
    """... and explain the captures inside them this much better than the model without it
    (`AppearanceScore`; measured on mix seed 1: right object and pose 0.46-0.53, others 0.78-0.93)."""
    polish_steps: tuple[tuple[float, float], ...] = ((0.04, 4.0), (0.02, 2.0), (0.01, 1.0))
    """Appearance descent of each polished candidate: (translation step as a fraction of the
    object's size, turn step in degrees) per stage (the refine stage polishes further)."""
    polish_best: int = 3
    """Candidates polished: with masks that mix two objects the silhouette fit puts the right
    turn a little off, where it can rank below a wrong one before polishing."""
    final_polish_steps: tuple[tuple[float, float], ...] = ((0.04, 4.0), (0.02, 2.0), (0.01, 1.0), (0.005, 0.5))
    """The best polished candidate is polished again with these steps, the 20 diagonal
    translations (sums of two or three axis steps) tried after the axis ones. Why: a pose off
    along a detection camera's ray (lower and further, say) lies in a valley across the axes,
    where every axis step alone looks worse (multi_move seed 2's box_2 stopped 40 mm off at
    ratio 0.54 against 0.44 at its true pose, and reached 4.8 mm with them); and 1-degree turns
    leave a can up to a degree off about its axis, which refine does not take back (mix seed 3:
    1.7 deg)."""
    final_polish_below: float = 0.8
    """... only when its ratio is below this: a pose at 0.8 or above is another object or far
    off (0.81-0.87 on the demo), which a polish does not bring to acceptance, and each pass
    costs ~100 renders. 0: no final polish."""
    align: AlignParams = field(default_factory=AlignParams)
    """Parameters of the silhouette search."""
    max_flat_ratio: float | None = None
    """... and explain them better than a flat patch of their colour, err(with) / err(flat)
    at most this (`AppearanceScore.flat_ratio`; None: not asked)."""
    min_texture_correlation: float | None = None
    """... and its texture correlate with the captures' inside them at least this much
    (`AppearanceScore.texture_correlation`; None: not asked)."""


@dataclass
class PairResult:
    """The best pose of one removed / inserted pair."""

    removed: int
    inserted: int
    dT: np.ndarray
    silhouette: float
    appearance: float
    accepted: bool = False
    flat: float | None = None
    """`AppearanceScore.flat_ratio` at dT (None: not measured)."""
    correlation: float | None = None
    """`AppearanceScore.texture_correlation` at dT (None: not measured)."""


def best_pose(points, target_center, silhouette_score: SilhouetteScore, appearance_score, up,
              params: PairParams) -> tuple[np.ndarray, float, float]:
    """Yaw candidates (`yaw_candidates`) whose silhouette score is at least
    ``params.min_silhouette_iou`` (all of them if none is), ranked by appearance ratio; the
    ``params.polish_best`` best are polished on it (`polish`). Returns (dT, sil, app) of the
    lowest ratio."""
    cands = yaw_candidates(points, target_center, silhouette_score, up, params.align)
    ok = [c for c in cands if c[1] >= params.min_silhouette_iou] or cands
    scored = sorted(((appearance_score(dT), dT) for dT, _ in ok), key=lambda x: x[0])
    pts = np.asarray(points, np.float64)
    best = min((polish(appearance_score, dT, app, pts, up, params.polish_steps) for app, dT in scored[:params.polish_best]),
               key=lambda x: x[1])
    if best[1] < params.final_polish_below:
        best = polish(appearance_score, best[0], best[1], pts, up, params.final_polish_steps, diagonal=True)
    return best[0], float(silhouette_score(best[0])), float(best[1])


def best_pose_restarted(points, target_center, other_centers, silhouette_score: SilhouetteScore, appearance_score,
                        up, params: PairParams) -> tuple[np.ndarray, float, float]:
    """`best_pose` from ``target_center``; when its silhouettes fit (>= ``min_silhouette_iou``)
    and its appearance does not (> ``max_appearance_ratio``), again from each of
    ``other_centers()`` (a callable: computed only then), keeping the lowest ratio that still fits.
    Why: the silhouette score is piecewise constant in the translation and its descent stops
    where no step changes a pixel, so a start biased by one view's mask that merges two objects
    can end beside the right pose (see `leave_one_out_centers`)."""
    dT, s, a = best_pose(points, target_center, silhouette_score, appearance_score, up, params)
    if s >= params.min_silhouette_iou and a > params.max_appearance_ratio:
        for c in other_centers():
            dT2, s2, a2 = best_pose(points, c, silhouette_score, appearance_score, up, params)
            if s2 >= params.min_silhouette_iou and a2 < a:
                dT, s, a = dT2, s2, a2
    return dT, s, a


def best_pose_leaving_views_out(points, silhouette_score: SilhouetteScore, appearance_score, up,
                                params: PairParams):
    """`best_pose` with each view left out in turn, of the silhouette score and of the start (the
    other masks' ray centre; groups of three or more views). Returns (dT, silhouette IoU of the
    views kept, appearance ratio, view index left out) of the lowest ratio among the searches
    whose kept views' silhouettes fit (>= ``min_silhouette_iou``), or None.
    Why: a group can hold, in one view, the mask of another object in front of this one (look-alike
    objects that traded places); that view holds the median IoU under the threshold at the true
    pose, and pulls the search towards the other object (swap seed 2's box_1: per-view IoU 0.00 /
    0.40 / 0.85 at its true pose, ratio 0.34)."""
    sc = silhouette_score
    V = len(sc.masks)
    best = None
    for leave in range(V if V >= 3 else 0):
        keep = [j for j in range(V) if j != leave]
        try:
            start = ray_center(sc.masks[keep], sc.Ks[keep], sc.w2cs[keep])
        except ValueError:
            continue
        sub = SilhouetteScore(sc.points, sc.Ks[keep], sc.w2cs[keep], sc.masks[keep], [sc.radii[j] for j in keep])
        dT, s, a = best_pose(points, start, sub, appearance_score, up, params)
        if s >= params.min_silhouette_iou and (best is None or a < best[2]):
            best = (dT, s, a, leave)
    return best


# Unit directions that are sums of two or three signed axes (12 + 8).
_DIAGONALS = [np.array(v, np.float64) / np.linalg.norm(v) for v in itertools.product((-1, 0, 1), repeat=3)
              if sum(map(abs, v)) > 1]


def polish(appearance_score, dT: np.ndarray, value: float, points: np.ndarray, up: np.ndarray,
           steps: tuple[tuple[float, float], ...], diagonal: bool = False) -> tuple[np.ndarray, float]:
    """Coordinate descent of the appearance ratio from dT: translations along the world axes by
    a fraction of the object's size and turns about ``up`` through its moved centre, one
    (fraction, degrees) pair per step size; with ``diagonal`` also translations of that length
    along the 20 diagonals (tried last: each costs a render). The first move that lowers the
    ratio is taken. Returns (dT, ratio)."""
    size = float(np.linalg.norm(points.max(0) - points.min(0)))
    c_old = points.mean(0)
    for frac, deg in steps:
        improved = True
        while improved:
            improved = False
            c = dT[:3, :3] @ c_old + dT[:3, 3]
            moves = [_about(np.eye(3), c, a * s * frac * size) for a in np.eye(3) for s in (1, -1)]
            moves += [_about(rotation(up, np.radians(s * deg)), c, np.zeros(3)) for s in (1, -1)]
            if diagonal:
                moves += [_about(np.eye(3), c, d * frac * size) for d in _DIAGONALS]
            for m in moves:
                cand = m @ dT
                val = appearance_score(cand)
                if val < value - 1e-4:
                    dT, value, improved = cand, val, True
                    break
    return dT, value


def greedy_pairs(results: list[PairResult], params: PairParams) -> list[PairResult]:
    """Accept pairs that pass the tests (silhouette, appearance and, when
    ``params.max_flat_ratio`` / ``params.min_texture_correlation`` is set, the flat-patch /
    texture-correlation test, which a pair whose ``flat`` / ``correlation`` was not measured
    fails), best appearance first, each object at most once."""
    used_r, used_i = set(), set()
    for r in sorted(results, key=lambda r: r.appearance):
        flat_ok = params.max_flat_ratio is None or (r.flat is not None and r.flat <= params.max_flat_ratio)
        corr_ok = params.min_texture_correlation is None or (
            r.correlation is not None and r.correlation >= params.min_texture_correlation)
        if (r.silhouette >= params.min_silhouette_iou and r.appearance <= params.max_appearance_ratio and flat_ok
                and corr_ok and r.removed not in used_r and r.inserted not in used_i):
            r.accepted = True
            used_r.add(r.removed)
            used_i.add(r.inserted)
    return results
