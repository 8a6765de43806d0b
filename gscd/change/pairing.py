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
object's Gaussians rendered there against the captures), and the best is polished on it.

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4, +0.5 pixel centres).
``X_new = dT @ X_old``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np

from gscd.cameras import camera_center
from gscd.change.voxels import pixel_index, pixel_index_views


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


def surface_points(occupancy: np.ndarray, bbox_min: np.ndarray, spacing: np.ndarray, max_points: int,
                   seed: int = 0) -> tuple[np.ndarray, int]:
    """(M, 3) world coordinates of occupied nodes with an empty 6-neighbour (the silhouette of a
    solid is that of its surface), at most ``max_points`` of them (a fixed random subset), and the
    number of all surface nodes (`footprint_radius` scales by it)."""
    from scipy.ndimage import binary_erosion

    occ = np.asarray(occupancy, bool)
    surf = occ & ~binary_erosion(occ, border_value=0)
    idx = np.argwhere(surf)
    n_surface = len(idx)
    if n_surface > max_points:
        idx = idx[np.random.default_rng(seed).choice(n_surface, max_points, replace=False)]
    return np.asarray(bbox_min, np.float64) + idx * np.asarray(spacing, np.float64), n_surface


def _pixels(points: np.ndarray, K: np.ndarray, w2c: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) int64 of the in-image pixels (N, 3) world points in front of the camera fall in."""
    rows, cols, ok = pixel_index(points, K, w2c, W, H)
    return rows[ok], cols[ok]


def silhouette(points: np.ndarray, K: np.ndarray, w2c: np.ndarray, H: int, W: int, radius: int) -> np.ndarray:
    """(H, W) bool footprint of (N, 3) world points, each a (2 radius + 1) square (on the whole
    image: the reference `SilhouetteScore`'s windowed IoU is tested against)."""
    out = np.zeros((H, W), np.uint8)
    r, c = _pixels(points, K, w2c, H, W)
    out[r, c] = 1
    if radius > 0:
        out = cv2.dilate(out, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return out.astype(bool)


def footprint_radius(points: np.ndarray, spacing: float, K: np.ndarray, w2c: np.ndarray, n_points: int,
                     n_surface: int) -> int:
    """Square half-side (pixels) that closes the gaps between projected surface nodes: one node
    spacing at the points' median depth, scaled up by sqrt(n_surface / n_points) for subsampling."""
    z = np.median(points @ w2c[2, :3] + w2c[2, 3])
    px = max(K[0, 0], K[1, 1]) * spacing / max(z, 1e-9) * np.sqrt(max(n_surface, 1) / max(n_points, 1))
    return int(np.ceil(max(px - 1.0, 0.0) / 2))


class SilhouetteScore:
    """Median over views of IoU(silhouette of ``points`` moved by dT, mask).

    Args: points (N, 3) in the frame the grid was built in; Ks (V, 3, 3), w2cs (V, 4, 4) the
    views; masks (V, H, W) bool target masks; radii (V,) footprint half-sides.

    The search calls this thousands of times; each IoU is computed in the window holding the
    mask and the projected footprint (the same value as on the whole image, a few times faster).
    """

    def __init__(self, points, Ks, w2cs, masks, radii):
        self.points = np.asarray(points, np.float64)
        self.Ks, self.w2cs = np.asarray(Ks, np.float64), np.asarray(w2cs, np.float64)
        self.masks = np.asarray(masks, bool)
        self.radii = [int(r) for r in radii]
        assert self.masks.ndim == 3 and len(self.masks) == len(self.Ks) == len(self.w2cs) == len(self.radii)
        self.mask_area = self.masks.reshape(len(self.masks), -1).sum(1)
        self.mask_box = []
        for m in self.masks:
            ys, xs = np.nonzero(m)
            self.mask_box.append((ys.min(), ys.max() + 1, xs.min(), xs.max() + 1) if len(xs) else None)
        self.calls = 0
        self._seen: dict[bytes, np.ndarray] = {}

    def _iou(self, v: int, r: np.ndarray, c: np.ndarray) -> float:
        """IoU in view v of the footprint of points landing in pixels (r, c) (in-image only)."""
        H, W = self.masks.shape[1:]
        if not len(c):
            return 0.0
        rad = self.radii[v]
        r0, r1, c0, c1 = max(r.min() - rad, 0), min(r.max() + rad + 1, H), max(c.min() - rad, 0), min(c.max() + rad + 1, W)
        box = self.mask_box[v]
        if box is not None:
            r0, r1, c0, c1 = min(r0, box[0]), max(r1, box[1]), min(c0, box[2]), max(c1, box[3])
        sil = np.zeros((r1 - r0, c1 - c0), np.uint8)
        sil[r - r0, c - c0] = 1
        if rad > 0:
            # Dilating inside the window equals dilating the whole image: the window holds every
            # footprint square, clipped where the image ends.
            sil = cv2.dilate(sil, np.ones((2 * rad + 1, 2 * rad + 1), np.uint8))
        sil = sil.astype(bool)
        inter = int((sil & self.masks[v, r0:r1, c0:c1]).sum())
        return inter / max(int(sil.sum()) + int(self.mask_area[v]) - inter, 1)

    def per_view(self, dT: np.ndarray) -> np.ndarray:
        """(V,) IoU per view (copy)."""
        self.calls += 1
        # Coordinate descent steps back onto poses it has scored (a quarter of the calls).
        key = _pose_key(dT)
        if key not in self._seen:
            H, W = self.masks.shape[1:]
            pts = self.points @ dT[:3, :3].T + dT[:3, 3]
            rows, cols, ok = pixel_index_views(pts, self.Ks, self.w2cs, W, H)
            self._seen[key] = np.array([self._iou(v, rows[v][ok[v]], cols[v][ok[v]]) for v in range(len(self.masks))])
        return self._seen[key].copy()

    def __call__(self, dT: np.ndarray) -> float:
        return float(np.median(self.per_view(dT)))


def _pose_key(dT: np.ndarray) -> bytes:
    """Cache key of a pose change: poses equal to 1e-9 are one (the searches step back onto
    poses they have scored, up to rounding)."""
    return np.round(np.asarray(dT, np.float64), 9).tobytes()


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


class AppearanceScore:
    """How much better an object placed by dT explains the captures inside its move-in masks
    than the pre-change model without it: err(with) / err(without), mean absolute RGB error over
    the mask pixels the placed object covers (alpha > 0.5), pooled over the views. About 0.4-0.5
    for the right object at the right pose, 0.8-1.0 for another object or a wrong pose.

    Args:
        render_fn: dT (4, 4) -> (rgb (V, H, W, 3) float 0-255 on black, alpha (V, H, W)) of the
            object's Gaussians moved by dT at the views.
        base: (V, H, W, 3) float renders of the model without the object; captures likewise;
            masks (V, H, W) bool move-in masks. H x W may be a window of each view holding its
            mask (render_fn rendering the same windows): only mask pixels are read.
    """

    def __init__(self, render_fn, base, captures, masks):
        self.render_fn = render_fn
        self.base = np.asarray(base, np.float32)
        self.captures = np.asarray(captures, np.float32)
        self.masks = np.asarray(masks, bool)
        assert self.base.shape == self.captures.shape and self.base.shape[:3] == self.masks.shape
        self.err_base = np.abs(self.base - self.captures).mean(-1)
        self._seen: dict[bytes, float] = {}  # polish steps back onto poses it has scored
        self.renders = 0

    def __call__(self, dT: np.ndarray) -> float:
        key = _pose_key(dT)
        if key not in self._seen:
            self._seen[key] = self._score(dT)
        return self._seen[key]

    def _covered(self, dT: np.ndarray):
        """(sel (V, H, W) bool: the mask pixels the object placed by dT covers (alpha > 0.5),
        composite (n, 3): the object over the model without it there, captures (n, 3) there),
        the pixels in ``sel``'s row-major order; None where it covers none."""
        rgb, alpha = self.render_fn(dT)
        sel = self.masks & (alpha > 0.5)
        if not sel.any():
            return None
        a = alpha[sel][:, None]
        return sel, rgb[sel] + (1 - a) * self.base[sel], self.captures[sel]

    def _score(self, dT: np.ndarray) -> float:
        self.renders += 1
        covered = self._covered(dT)
        if covered is None:
            return float("inf")
        sel, comp, cap = covered
        err = np.abs(comp - cap).mean(-1)
        return float(err.mean() / max(self.err_base[sel].mean(), 1e-6))

    def flat_ratio(self, dT: np.ndarray) -> float:
        """How much better the object placed by dT explains the captures inside its move-in
        masks than a flat patch of their colour does: err(with) / err(flat), mean absolute RGB
        error over the mask pixels it covers (alpha > 0.5), pooled over the views, where each
        view's flat patch is the captures' mean colour over those pixels and the object over the
        model is first scaled, per view and channel, to that mean (a global exposure change is
        not a texture mismatch). Below 1 where the object's texture explains the captures (the
        right object: 0.30-0.79 on the synthetic scenes); 1-1.5 for another object of like
        colours, whose ratio to the model without it (`__call__`) can still be low: the model
        without it is the background behind, far from any object's colours. inf where the
        object covers no mask pixel."""
        covered = self._covered(dT)
        if covered is None:
            return float("inf")
        sel, comp_all, cap_all = covered
        view_of = np.nonzero(sel)[0]
        err_with = err_flat = 0.0
        for v in np.unique(view_of):
            comp, cap = comp_all[view_of == v], cap_all[view_of == v]
            mean = cap.mean(0)
            gain = mean / np.maximum(comp.mean(0), 1e-6)
            err_with += float(np.abs(comp * gain - cap).mean(-1).sum())
            err_flat += float(np.abs(cap - mean).mean(-1).sum())
        return err_with / max(err_flat, 1e-6)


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
    ``params.max_flat_ratio`` is set, the flat-patch test, which a pair whose ``flat`` was not
    measured fails), best appearance first, each object at most once."""
    used_r, used_i = set(), set()
    for r in sorted(results, key=lambda r: r.appearance):
        flat_ok = params.max_flat_ratio is None or (r.flat is not None and r.flat <= params.max_flat_ratio)
        if (r.silhouette >= params.min_silhouette_iou and r.appearance <= params.max_appearance_ratio and flat_ok
                and r.removed not in used_r and r.inserted not in used_i):
            r.accepted = True
            used_r.add(r.removed)
            used_i.add(r.inserted)
    return results
