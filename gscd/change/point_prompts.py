"""Point prompts at one view: the changed pixels no box mask explains are segmented one object at
a time from a point inside them (`prompt_points`; see `Change2dParams.max_point_prompts`).

Pixel conventions: those of `gscd.change.change2d` (+0.5 centres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gscd.change.prompts import MaskParts, split_components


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
            point_seed_min_area_frac,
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
    seed_frac = p.point_min_area_frac if p.point_seed_min_area_frac is None else p.point_seed_min_area_frac
    for _ in range(p.max_point_prompts):
        parts = split_components(todo, seed_frac)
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
