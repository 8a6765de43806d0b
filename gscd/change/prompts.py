"""Box prompts to masks at one view: segment, keep confident parts, drop colour-unchanged
masks, and find the changed pixels no mask explains yet (re-prompting; see `Change2dParams`).
Point prompts (`prompt_points`) then segment, one object at a time, what is still unexplained.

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


@dataclass
class PointContext:
    """What `prompt_points` checks candidate masks against, per image (render / capture).

    ``change_*``: (H, W) bool the change mask grown by the blur kernel, in that image's frame (a
    candidate must lie mostly inside it). ``changed_*``: (H, W) bool pixels whose colour changed
    by the per-pixel threshold of the colour test (`color_changed`). ``Hcv``: (3, 3) capture ->
    render homography (OpenCV integer-centre convention), to bring capture masks onto the
    render's residual."""

    change_r: np.ndarray
    change_c: np.ndarray
    changed_r: np.ndarray
    changed_c: np.ndarray
    Hcv: np.ndarray


def changed_pixels(image_a: np.ndarray, image_b: np.ndarray, valid: np.ndarray, min_change: float) -> np.ndarray:
    """(H, W) bool: valid pixels whose mean absolute RGB difference is >= min_change (the
    per-pixel form of `color_change`)."""
    d = np.abs(image_a.astype(np.float32) - image_b.astype(np.float32)).mean(-1)
    return (d >= min_change) & valid


def interior_point(mask: np.ndarray) -> tuple[int, int] | None:
    """(row, col) of the pixel of ``mask`` farthest from its outline, or None when empty."""
    if not mask.any():
        return None
    dist = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(y), int(x)


def _pick_candidate(masks, scores, change, changed, seen, p):
    """(index of the best-scoring candidate that passes every test or None, indices of the
    candidates a background point may correct, best-scoring first).

    Tests: score > p.point_score_threshold, area >= p.point_min_area_frac H W, at least
    p.point_inside_change of it inside ``change``, at least p.min_changed_fraction of it
    ``changed`` (the colour test of `prompt_boxes`), and at most p.max_duplicate_overlap of it
    inside a mask found before (``seen``). Correctable: failing only because part of it kept its
    colour, or with ``p.point_refine_spilled`` also because it spilled outside ``change``."""
    H, W = change.shape
    partly = []
    for m in np.argsort(-scores, kind="stable"):
        mk, a = masks[m], int(masks[m].sum())
        if scores[m] <= p.point_score_threshold or a < p.point_min_area_frac * H * W:
            continue
        if (mk & seen).sum() > p.max_duplicate_overlap * a:
            continue
        if (mk & change).sum() < p.point_inside_change * a:
            if p.point_refine_spilled:
                partly.append(int(m))
            continue
        if p.min_color_change is None or (mk & changed).sum() >= p.min_changed_fraction * a:
            return int(m), partly
        partly.append(int(m))
    return None, partly


def _segment_one(segmenter, image, emb, seed, change, changed, seen, p, width):
    """Mask of the object at ``seed`` (x, y), or None: a foreground point, and while the best
    candidate covers pixels that kept their colour (an unchanged neighbour merged in), a
    background point at the most interior of those, up to p.point_refinements times. With
    ``p.point_refine_spilled`` a correction that would repeat a point falls to the next
    correctable candidate (else the search stops there)."""
    pts, labels = [seed], [1.0]
    for _ in range(1 + p.point_refinements):
        masks, scores = segmenter.segment_points(image, np.asarray(pts, np.float32)[None],
                                                 np.asarray(labels, np.float32)[None], embedding=emb)
        ok, partly = _pick_candidate(masks[0], scores[0], change, changed, seen, p)
        if ok is not None:
            return masks[0, ok], float(scores[0, ok])
        new = None
        for m in partly if p.point_refine_spilled else partly[:1]:
            kept = cv2.morphologyEx((masks[0, m] & ~changed).astype(np.uint8), cv2.MORPH_OPEN,
                                    np.ones((width, width), np.uint8)) > 0
            yx = interior_point(kept)
            if yx is not None and (yx[1] + 0.5, yx[0] + 0.5) not in pts:  # else: the same correction again
                new = (yx[1] + 0.5, yx[0] + 0.5)
                break
        if new is None:
            return None
        pts.append(new), labels.append(0.0)
    return None


def prompt_points(segmenter, residual: np.ndarray, seg_r, emb_r, seg_c, emb_c, ctx: PointContext,
                  seen_out: np.ndarray, seen_in: np.ndarray, p, width: int, offset: int = 0):
    """Point prompts, one object at a time, at the changed parts no mask explains yet.

    Why: a contour around a changed object and its neighbours gives one box, on which the
    segmenter returns one mask; when that mask merges an unchanged neighbour, the colour test
    drops it and the changed object is lost. A point on the object asks for it alone; of its
    candidate masks (part, object, group) the best-scoring one that lies inside the change,
    changed colour and is new is kept, and a candidate that merged an unchanged neighbour is
    asked again with a background point on that neighbour (`_segment_one`).

    Each seed is the most interior pixel of the largest unexplained part, on pixels whose
    colour changed where there are such. The render and the capture (the seed mapped by
    ``inv(ctx.Hcv)``) are prompted alike. After each seed the pixels it explained, grown by
    ``width``, or a disk of radius ``width`` around it, leave the residual.

    Args:
        residual: (H, W) bool changed pixels no mask explains yet (render frame).
        seg_r/emb_r, seg_c/emb_c: images to segment and their embeddings. ctx: change references
            and the capture -> render homography. seen_out / seen_in: (H, W) bool
            masks found before on the render / capture. p: `Change2dParams` (max_point_prompts,
            point_score_threshold, point_inside_change, point_refinements, point_min_area_frac,
            min_color_change, min_changed_fraction, max_duplicate_overlap).
        width: the blur kernel side (the change mask's halo; see `residual_changes`).
        offset: prompt index of the first seed among all prompts of the view.
    Returns: (MaskParts with the kept masks, seeds (N, 2) float32 on the render).
    """
    H, W = residual.shape
    k = max(1, int(width))
    todo = residual.copy()
    Hinv = np.linalg.inv(ctx.Hcv)  # OpenCV convention: integer pixel centres
    out_m, out_s, out_b, in_m, in_s, in_b, seeds, s_r, s_c = [], [], [], [], [], [], [], [], []
    seen_out, seen_in = seen_out.copy(), seen_in.copy()
    for _ in range(p.max_point_prompts):
        parts = split_components(todo, p.point_min_area_frac)
        if not parts:
            break
        y, x = interior_point(parts[0] & ctx.changed_r) or interior_point(parts[0])
        seed = (x + 0.5, y + 0.5)
        ph = Hinv @ np.array([x, y, 1.0])
        seed_c = (float(ph[0] / ph[2]) + 0.5, float(ph[1] / ph[2]) + 0.5)
        idx = offset + len(seeds)
        seeds.append(seed)
        explained = np.zeros((H, W), bool)
        sides = ((seed, seg_r, emb_r, ctx.change_r, ctx.changed_r, seen_out, (out_m, out_s, out_b), s_r, None),
                 (seed_c, seg_c, emb_c, ctx.change_c, ctx.changed_c, seen_in, (in_m, in_s, in_b), s_c, ctx.Hcv))
        for at, image, emb, change, changed, seen, kept, scores, to_render in sides:
            got = None
            if 0 <= at[0] < W and 0 <= at[1] < H:
                got = _segment_one(segmenter, image, emb, at, change, changed, seen, p, k)
            scores.append(0.0 if got is None else got[1])
            if got is None:
                continue
            for part in split_components(got[0], p.point_min_area_frac):
                kept[0].append(part), kept[1].append(got[1]), kept[2].append(idx)
            seen |= got[0]  # in place: the copies made above
            explained |= got[0] if to_render is None else cv2.warpPerspective(
                got[0].astype(np.uint8), to_render, (W, H), flags=cv2.INTER_NEAREST, borderValue=0) > 0
        gone = cv2.dilate(explained.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        gone |= cv2.circle(np.zeros((H, W), np.uint8), (x, y), k, 1, -1) > 0
        todo = cv2.morphologyEx((todo & ~gone).astype(np.uint8), cv2.MORPH_OPEN, np.ones((k, k), np.uint8)) > 0

    def stack(ms):
        return np.stack(ms) if ms else np.zeros((0, H, W), bool)

    parts = MaskParts(stack(out_m), np.asarray(out_s, np.float32), np.asarray(out_b, np.int64),
                      stack(in_m), np.asarray(in_s, np.float32), np.asarray(in_b, np.int64),
                      seen_out, seen_in, np.asarray(s_r, np.float32), np.asarray(s_c, np.float32), [0, 0])
    return parts, np.asarray(seeds, np.float32).reshape(-1, 2)
