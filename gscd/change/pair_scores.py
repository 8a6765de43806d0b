"""The scores `gscd.change.pairing`'s search ranks a placed object by: how its voxel grid's
silhouettes cover the move-in masks (`SilhouetteScore`) and how its Gaussians, rendered there,
explain the captures (`AppearanceScore`).

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4, +0.5 pixel centres).
``X_new = dT @ X_old``.
"""

from __future__ import annotations

import cv2
import numpy as np

from gscd.change.voxels import pixel_index, pixel_index_views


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
    spacing at the median depth of the points in front of the camera, scaled up by
    sqrt(n_surface / n_points) for subsampling; 0 when none is in front (the view sees none of
    them: a median over points behind it gave half-sides of 3e9 pixels, whose dilation kernel
    could not be allocated)."""
    z = points @ w2c[2, :3] + w2c[2, 3]
    z = z[z > 1e-6]
    if not len(z):
        return 0
    px = max(K[0, 0], K[1, 1]) * spacing / float(np.median(z)) * np.sqrt(max(n_surface, 1) / max(n_points, 1))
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
        # A footprint wider than the image covers it whole at any larger size.
        self.radii = [min(int(r), max(self.masks.shape[1:], default=0)) for r in radii]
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
        key = pose_key(dT)
        if key not in self._seen:
            H, W = self.masks.shape[1:]
            pts = self.points @ dT[:3, :3].T + dT[:3, 3]
            rows, cols, ok = pixel_index_views(pts, self.Ks, self.w2cs, W, H)
            self._seen[key] = np.array([self._iou(v, rows[v][ok[v]], cols[v][ok[v]]) for v in range(len(self.masks))])
        return self._seen[key].copy()

    def __call__(self, dT: np.ndarray) -> float:
        return float(np.median(self.per_view(dT)))


def pose_key(dT: np.ndarray) -> bytes:
    """Cache key of a pose change: poses equal to 1e-9 are one (the searches step back onto
    poses they have scored, up to rounding)."""
    return np.round(np.asarray(dT, np.float64), 9).tobytes()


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
        self._last_covered: tuple[bytes, object] | None = None  # the texture tests read one pose twice
        self.renders = 0

    def __call__(self, dT: np.ndarray) -> float:
        key = pose_key(dT)
        if key not in self._seen:
            self._seen[key] = self._score(dT)
        return self._seen[key]

    def _covered(self, dT: np.ndarray):
        """(sel (V, H, W) bool: the mask pixels the object placed by dT covers (alpha > 0.5),
        composite (n, 3): the object over the model without it there, captures (n, 3) there),
        the pixels in ``sel``'s row-major order; None where it covers none."""
        key = pose_key(dT)
        if self._last_covered is not None and self._last_covered[0] == key:
            return self._last_covered[1]
        rgb, alpha = self.render_fn(dT)
        sel = self.masks & (alpha > 0.5)
        out = None
        if sel.any():
            a = alpha[sel][:, None]
            out = sel, rgb[sel] + (1 - a) * self.base[sel], self.captures[sel]
        self._last_covered = (key, out)
        return out

    def _covered_views(self, dT: np.ndarray):
        """`_covered` split by view: [(composite (n_v, 3), captures (n_v, 3))] of the views the
        object placed by dT covers mask pixels of, in view order; None where it covers none."""
        covered = self._covered(dT)
        if covered is None:
            return None
        sel, comp, cap = covered
        view_of = np.nonzero(sel)[0]
        return [(comp[view_of == v], cap[view_of == v]) for v in np.unique(view_of)]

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
        views = self._covered_views(dT)
        if views is None:
            return float("inf")
        err_with = err_flat = 0.0
        for comp, cap in views:
            mean = cap.mean(0)
            gain = mean / np.maximum(comp.mean(0), 1e-6)
            err_with += float(np.abs(comp * gain - cap).mean(-1).sum())
            err_flat += float(np.abs(cap - mean).mean(-1).sum())
        return err_with / max(err_flat, 1e-6)

    def texture_correlation(self, dT: np.ndarray) -> float:
        """Correlation of the object placed by dT (over the model without it) with the captures
        inside its move-in masks, over the mask pixels it covers (alpha > 0.5): each view's and
        channel's values less their mean there, sum(a b) / sqrt(sum(a^2) sum(b^2)) pooled over
        the views and channels. In [-1, 1]; blind to a gain and an offset per view and channel
        (exposure) and, unlike `flat_ratio`, to how much contrast the model's texture keeps (the
        right object rendered at a third of its contrast correlates as well, while its error to
        the captures nears a flat patch's). Measured on 13 synthetic scenes: right pairs
        0.59-0.94, wrong ones 0.00-0.43 (look-alikes aside). 0 where it covers no mask pixel or
        either side is flat."""
        views = self._covered_views(dT)
        if views is None:
            return 0.0
        num = sq_a = sq_b = 0.0
        for comp, cap in views:
            a, b = comp.astype(np.float64), cap.astype(np.float64)
            a, b = a - a.mean(0), b - b.mean(0)
            num, sq_a, sq_b = num + float((a * b).sum()), sq_a + float((a * a).sum()), sq_b + float((b * b).sum())
        den = np.sqrt(sq_a * sq_b)
        return num / den if den > 1e-9 else 0.0
