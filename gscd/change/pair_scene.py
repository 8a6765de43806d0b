"""Renders for `pair`'s appearance test (`gscd.change.pairing.AppearanceScore`): an object's
Gaussians moved by a candidate pose, over the model without them, at the detection views.

Conventions: `gscd.cameras` (OpenCV axes, world-to-camera 4x4).
"""

from __future__ import annotations

import numpy as np

from gscd.cameras import crop_intrinsics


class PairScene:
    """Renders for the appearance test, cached per object: the object's Gaussians alone and the
    model without them at every detection view (computed once, whichever groups it is tried on).

    Args: model: the `train.model` arrays; cams: `gscd.cameras.CameraSet` of the post-change
    session; det: its rows of the detection views; post_images: (N, H, W, 3) uint8 captures, one
    per row of ``cams``; backend: renderer backend (`gscd.splat.render.rasterize`).
    """

    def __init__(self, model, cams, det, post_images, backend):
        from gscd.splat.model import Gaussians

        self.g = Gaussians.from_arrays(model)
        self.cams, self.det, self.backend = cams, det, backend
        self.images = post_images
        self.W, self.H = int(cams.width[det[0]]), int(cams.height[det[0]])
        self._objects: dict[int, tuple] = {}

    def _render(self, g, views, Ks=None, size=None):
        """(rgb (V, h, w, 3) 0-255 on black, alpha (V, h, w)) of Gaussians ``g`` at detection views
        ``views``; ``Ks`` (V, 3, 3) and ``size`` (w, h) render a window instead of the whole image."""
        import torch

        from gscd.splat.model import render

        f = [self.det[v] for v in views]
        Ks = self.cams.K[f] if Ks is None else Ks
        W, H = (self.W, self.H) if size is None else size
        with torch.no_grad():
            out, alpha, _ = render(g, torch.as_tensor(self.cams.w2c[f], dtype=torch.float32),
                                   torch.as_tensor(Ks, dtype=torch.float32), W, H,
                                   backgrounds=torch.zeros(len(f), 3), render_mode="RGB", backend=self.backend)
        return out[..., :3].clamp(0, 1).numpy() * 255.0, alpha[..., 0].numpy()

    def _object(self, oid: int, idx: np.ndarray):
        """(object Gaussians, renders of the model without them at every detection view)."""
        if oid not in self._objects:
            keep = np.ones(len(self.g), bool)
            keep[idx] = False
            base, _ = self._render(self.g.subset(np.flatnonzero(keep)), range(len(self.det)))
            self._objects[oid] = (self.g.subset(idx), base)
        return self._objects[oid]

    def appearance(self, oid: int, idx: np.ndarray, views, masks):
        """`AppearanceScore` of object ``oid`` (Gaussians ``idx``) against ``masks`` at ``views``.

        The score reads only the mask pixels, so every view renders just one window, the size of
        the largest mask box, placed over its mask (a few times faster than whole images, with
        the same pixel values: the window's camera is the view's with its principal point moved)."""
        import torch

        from gscd.change.pairing import AppearanceScore
        from gscd.change.refine import move_gaussians

        obj, base = self._object(oid, idx)
        views = [int(v) for v in views]
        masks = np.asarray(masks, bool)
        boxes = [mask_box_slices(m) for m in masks]
        h = max(b[1] - b[0] for b in boxes)
        w = max(b[3] - b[2] for b in boxes)
        corners = [(min(b[0], self.H - h), min(b[2], self.W - w)) for b in boxes]
        Ks = np.stack([crop_intrinsics(self.cams.K[self.det[v]].astype(np.float64), x0, y0)
                       for v, (y0, x0) in zip(views, corners)])

        def window(a):
            return np.stack([x[y0:y0 + h, x0:x0 + w] for x, (y0, x0) in zip(a, corners)])

        caps = window([np.asarray(self.images[self.det[v]]) for v in views]).astype(np.float32)
        everything = [torch.ones(len(obj), dtype=torch.bool)]

        def render_fn(dT):
            moved = move_gaussians(obj, everything, torch.as_tensor(dT[None], dtype=torch.float32))
            return self._render(moved, views, Ks, (w, h))

        return AppearanceScore(render_fn, window(base[views]), caps, window(masks))


def mask_box_slices(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) of a mask's pixels (a 1 x 1 box at the origin when it has none)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return 0, 1, 0, 1
    return int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
