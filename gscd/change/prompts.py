"""Box prompts to masks at one view: segment, keep confident parts, drop colour-unchanged
masks, and find the changed pixels no mask explains yet (re-prompting; see `Change2dParams`).
Point prompts (`gscd.change.point_prompts`) then segment, one object at a time, what is still
unexplained.

Pixel and box conventions: those of `gscd.change.change2d` (xyxy pixel edges, +0.5 centres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

def transform_boxes(boxes: np.ndarray, Hm: np.ndarray, H: int, W: int) -> np.ndarray:
    """Axis-aligned boxes of the corners of xyxy boxes mapped by homography Hm, clipped.

    Args: boxes (K, 4); Hm (3, 3) in the +0.5 convention. Returns (K, 4) float32.
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(b) == 0:
        return np.zeros((0, 4), np.float32)
    corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [0, 3]], b[:, [2, 3]]], 1)  # (K, 4, 2)
    ph = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], -1) @ Hm.T
    xy = ph[..., :2] / ph[..., 2:3]
    out = np.concatenate([xy.min(1), xy.max(1)], -1)
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, W)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, H)
    return out.astype(np.float32)


def split_components(mask: np.ndarray, min_area_frac: float = 0.01) -> list[np.ndarray]:
    """8-connected components of ``mask`` with >= min_area_frac H W pixels, largest first.

    Args: mask (H, W) bool. Returns: list of (H, W) bool masks.
    """
    mask = np.asarray(mask)
    assert mask.ndim == 2, mask.shape
    H, W = mask.shape
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    ids = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area_frac * H * W]
    ids.sort(key=lambda i: -stats[i, cv2.CC_STAT_AREA])
    return [labels == i for i in ids]


def color_change(image_a: np.ndarray, image_b: np.ndarray, mask: np.ndarray, valid: np.ndarray | None = None,
                 changed_fraction: float = 0.5) -> float:
    """The per-pixel mean absolute RGB difference that ``changed_fraction`` of the pixels of
    ``mask`` (and ``valid``) reach: its (1 - changed_fraction) quantile (0.5 = the median).

    Args: image_a, image_b (H, W, 3) aligned images (uint8 or float, 0-255); mask, valid (H, W)
    bool; changed_fraction in (0, 1]. Returns: float in [0, 255]; 0 when no pixel is left.
    """
    assert 0 < changed_fraction <= 1, changed_fraction
    assert image_a.shape == image_b.shape and image_a.ndim == 3, (image_a.shape, image_b.shape)
    assert mask.shape == image_a.shape[:2], (mask.shape, image_a.shape)
    sel = mask if valid is None else mask & valid
    if not sel.any():
        return 0.0
    d = np.abs(image_a[sel].astype(np.float32) - image_b[sel].astype(np.float32)).mean(-1)
    return float(np.quantile(d, 1.0 - changed_fraction))


def pixel_change_threshold(p) -> float:
    """The difference that counts a pixel as changed (``p``: `gscd.change.change2d.Change2dParams`):
    ``p.min_pixel_change``, else ``p.min_color_change``, else 0 (no colour test)."""
    if p.min_color_change is None:
        return 0.0
    return p.min_color_change if p.min_pixel_change is None else p.min_pixel_change


def color_changed(image_a: np.ndarray, image_b: np.ndarray, mask: np.ndarray, valid: np.ndarray, p) -> bool:
    """The colour test of a mask (``p``: `gscd.change.change2d.Change2dParams`): its median
    difference reaches ``p.min_color_change`` and ``p.min_changed_fraction`` of its pixels
    reach `pixel_change_threshold`."""
    if color_change(image_a, image_b, mask, valid, 0.5) < p.min_color_change:
        return False
    return color_change(image_a, image_b, mask, valid, p.min_changed_fraction) >= pixel_change_threshold(p)


def surround_change(image_a: np.ndarray, image_b: np.ndarray, mask: np.ndarray, exclude: np.ndarray,
                    valid: np.ndarray, inner: int, outer: int) -> float:
    """Median per-pixel mean absolute RGB difference of two aligned images over the ring from
    ``inner`` to ``outer`` pixels outside ``mask`` (elliptic dilations), less ``exclude`` and the
    pixels outside ``valid``.

    Args: image_a, image_b (H, W, 3) (0-255); mask, exclude, valid (H, W) bool; 0 <= inner < outer.
    Returns: float in [0, 255]; -1 when the ring is empty.
    """
    assert 0 <= inner < outer, (inner, outer)
    assert image_a.shape == image_b.shape and mask.shape == exclude.shape == valid.shape == image_a.shape[:2]

    def grown(r):
        if r == 0:
            return mask
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return cv2.dilate(mask.astype(np.uint8), k) > 0

    ring = grown(outer) & ~grown(inner) & ~exclude & valid
    if not ring.any():
        return -1.0
    d = np.abs(image_a[ring].astype(np.float32) - image_b[ring].astype(np.float32)).mean(-1)
    return float(np.median(d))


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """Tight xyxy pixel-edge box of a non-empty (H, W) bool mask."""
    ys, xs = np.nonzero(mask)
    assert len(xs), "mask_box: empty mask"
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, L) IoU of xyxy boxes a (K, 4) and b (L, 4)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), -1)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), -1)
    return inter / np.maximum(area(a)[:, None] + area(b)[None] - inter, 1e-12)


def residual_changes(change: np.ndarray, explained: np.ndarray, width: int) -> np.ndarray:
    """Changed pixels no mask explains, without thin leftovers.

    Args:
        change: (H, W) bool change mask; explained: (H, W) bool union of the masks found so far.
        width: the blur kernel side. The change mask spills about half of it beyond an object's
            outline (it is computed on blurred images), so ``explained`` is grown by that much
            and the residual is opened with a ``width`` square: the halo around an explained
            object and slivers between objects go, an unexplained object stays.
    Returns: (H, W) bool.
    """
    assert change.shape == explained.shape and change.ndim == 2, (change.shape, explained.shape)
    k = max(1, int(width))
    grown = cv2.dilate(explained.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    res = (change & ~grown).astype(np.uint8)
    return cv2.morphologyEx(res, cv2.MORPH_OPEN, np.ones((k, k), np.uint8)) > 0


@dataclass
class ColorRef:
    """Blurred, aligned image pairs for the colour-change test of masks (uint8 (H, W, 3) each).

    Move-out masks live on the render and compare with the warped capture there (``valid_r``:
    pixels the warp covers); move-in masks live on the capture and compare with the render
    warped into the capture's frame (``valid_c``)."""

    render_b: np.ndarray
    warped_b: np.ndarray
    valid_r: np.ndarray
    capture_b: np.ndarray
    render_in_cap_b: np.ndarray
    valid_c: np.ndarray


@dataclass
class MaskParts:
    """Accepted masks of one view: move-out on the render, move-in on the capture.

    ``*_m`` (L, H, W) bool, ``*_s`` (L,) float32 scores, ``*_b`` (L,) int64 prompt index.
    ``seen_*`` (H, W) bool: union of the kept masks. ``scores_r``/``scores_c`` (K,) the score of
    each prompt on the render / capture; ``dropped`` [move-out, move-in] colour-dropped counts."""

    out_m: np.ndarray
    out_s: np.ndarray
    out_b: np.ndarray
    in_m: np.ndarray
    in_s: np.ndarray
    in_b: np.ndarray
    seen_out: np.ndarray
    seen_in: np.ndarray
    scores_r: np.ndarray
    scores_c: np.ndarray
    dropped: list

    def explained_render(self, Hcv: np.ndarray, H: int, W: int) -> np.ndarray:
        """(H, W) bool: the seen move-out pixels and the seen move-in pixels mapped onto the
        render by ``Hcv`` (capture -> render homography, OpenCV integer-centre convention)."""
        seen_in = cv2.warpPerspective(self.seen_in.astype(np.uint8), Hcv, (W, H), flags=cv2.INTER_NEAREST,
                                      borderValue=0) > 0
        return self.seen_out | seen_in

    def drop_duplicates(self, other: "MaskParts", max_overlap: float) -> None:
        """Drop masks of which more than ``max_overlap`` lies inside a mask of ``other`` (the
        same object found again from a new prompt)."""
        for kind, seen in (("out", other.seen_out), ("in", other.seen_in)):
            m = getattr(self, f"{kind}_m")
            if not len(m):
                continue
            frac = (m & seen).sum((1, 2)) / np.maximum(m.sum((1, 2)), 1)
            keep = frac <= max_overlap
            for f in ("m", "s", "b"):
                setattr(self, f"{kind}_{f}", getattr(self, f"{kind}_{f}")[keep])

    def drop_unsteady_surrounds(self, ref: "ColorRef", Hcv: np.ndarray, inner: int, outer: int,
                                max_change: float, halo_others: bool = False) -> tuple[int, int]:
        """Drop masks whose surroundings (`surround_change` over the ring from ``inner`` to
        ``outer`` pixels, less every kept mask of the view, each grown by ``inner`` pixels with
        ``halo_others``) differ between the blurred render and capture by more than
        ``max_change``: move-out masks on the render against the warped capture, move-in masks
        on the capture against the render brought there. ``Hcv``: capture -> render homography
        (OpenCV convention). Returns the (move-out, move-in) counts dropped."""
        H, W = self.seen_out.shape

        def warp(m, Hx):
            return cv2.warpPerspective(m.astype(np.uint8), Hx, (W, H), flags=cv2.INTER_NEAREST, borderValue=0) > 0

        def halo(m):
            if not halo_others or inner == 0:
                return m
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * inner + 1, 2 * inner + 1))
            return cv2.dilate(m.astype(np.uint8), k) > 0

        excl_r = self.seen_out | warp(self.seen_in, Hcv)
        excl_c = self.seen_in | warp(self.seen_out, np.linalg.inv(Hcv))
        dropped = []
        for kind, a, b, excl, valid in (("out", ref.render_b, ref.warped_b, excl_r, ref.valid_r),
                                        ("in", ref.capture_b, ref.render_in_cap_b, excl_c, ref.valid_c)):
            keep = np.array([surround_change(a, b, x, excl | halo(excl & ~x), valid, inner, outer) <= max_change
                             for x in getattr(self, f"{kind}_m")], bool)
            for f in ("m", "s", "b"):
                setattr(self, f"{kind}_{f}", getattr(self, f"{kind}_{f}")[keep])
            dropped.append(int((~keep).sum()))
        self.seen_out = self.out_m.any(0)
        self.seen_in = self.in_m.any(0)
        return dropped[0], dropped[1]

    def extend(self, more: "MaskParts") -> None:
        """Append ``more``'s masks (its prompt indices are already offset)."""
        for f in ("out_m", "out_s", "out_b", "in_m", "in_s", "in_b"):
            setattr(self, f, np.concatenate([getattr(self, f), getattr(more, f)]))
        self.seen_out = self.seen_out | more.seen_out
        self.seen_in = self.seen_in | more.seen_in
        self.dropped = [a + b for a, b in zip(self.dropped, more.dropped)]


def _confident_parts(masks, scores, thr, min_area_frac, H, W, offset):
    out_m, out_s, out_b = [], [], []
    for k, (m, s) in enumerate(zip(masks, scores)):
        if s > thr:
            for part in split_components(m, min_area_frac):
                out_m.append(part)
                out_s.append(s)
                out_b.append(k + offset)
    stack = np.stack(out_m) if out_m else np.zeros((0, H, W), bool)
    return stack, np.asarray(out_s, np.float32), np.asarray(out_b, np.int64)


def prompt_boxes(segmenter, boxes: np.ndarray, seg_r, emb_r, seg_c, emb_c, Hm: np.ndarray, ref: ColorRef, p,
                 offset: int = 0) -> MaskParts:
    """Prompt the segmenter with render boxes on the render (move-out) and, mapped by
    ``inv(Hm)`` when ``p.map_boxes_to_capture``, on the capture (move-in).

    Args:
        segmenter: `gscd.models.segmenter.Segmenter`.
        boxes: (K, 4) xyxy on the render. seg_r/seg_c: uint8 (H, W, 3) images to segment;
            emb_r/emb_c their embeddings. Hm: (3, 3) capture -> render (+0.5 convention).
        ref: colour references; p: `Change2dParams`; offset: index of ``boxes[0]`` among all
            prompts of the view (recorded in ``*_b``).
    Returns: MaskParts with the confident (score > p.score_threshold) connected parts
        (>= p.min_area_frac H W) that pass the colour-change test.
    """
    H, W = seg_r.shape[:2]
    K = len(boxes)
    m_out, s_out = np.zeros((K, H, W), bool), np.zeros(K, np.float32)
    m_in, s_in = np.zeros((K, H, W), bool), np.zeros(K, np.float32)
    if K:
        boxes_c = transform_boxes(boxes, np.linalg.inv(Hm), H, W) if p.map_boxes_to_capture else boxes
        ok = (boxes_c[:, 2] > boxes_c[:, 0]) & (boxes_c[:, 3] > boxes_c[:, 1])
        m_out, s_out = segmenter.segment(seg_r, boxes, embedding=emb_r)
        if ok.any():
            m_in[ok], s_in[ok] = segmenter.segment(seg_c, boxes_c[ok], embedding=emb_c)
    mo, so, bo = _confident_parts(m_out, s_out, p.score_threshold, p.min_area_frac, H, W, offset)
    mi, si, bi = _confident_parts(m_in, s_in, p.score_threshold, p.min_area_frac, H, W, offset)
    dropped = [0, 0]
    if p.min_color_change is not None:
        keep_o = np.array([color_changed(ref.render_b, ref.warped_b, m, ref.valid_r, p) for m in mo], bool)
        keep_i = np.array([color_changed(ref.capture_b, ref.render_in_cap_b, m, ref.valid_c, p) for m in mi], bool)
        dropped = [int((~keep_o).sum()), int((~keep_i).sum())]
        if len(mo):
            mo, so, bo = mo[keep_o], so[keep_o], bo[keep_o]
        if len(mi):
            mi, si, bi = mi[keep_i], si[keep_i], bi[keep_i]
    seen_out = mo.any(0) if len(mo) else np.zeros((H, W), bool)
    seen_in = mi.any(0) if len(mi) else np.zeros((H, W), bool)
    return MaskParts(mo, so, bo, mi, si, bi, seen_out, seen_in, s_out, s_in, dropped)


def changed_pixels(image_a: np.ndarray, image_b: np.ndarray, valid: np.ndarray, min_change: float) -> np.ndarray:
    """(H, W) bool: valid pixels whose mean absolute RGB difference is >= min_change (the
    per-pixel form of `color_change`)."""
    d = np.abs(image_a.astype(np.float32) - image_b.astype(np.float32)).mean(-1)
    return (d >= min_change) & valid
