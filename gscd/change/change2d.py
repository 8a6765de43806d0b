"""2D change detection at one post-change view (paper IV.C; method notes step 4).

Pipeline (`detect_changes`): pre-align the captured image onto the render with a homography,
blur both, compare segmenter embeddings by cosine similarity, threshold by inverse Otsu (low
similarity = change), take the boxes of large contours as prompts (those steps:
`gscd.change.change_mask`), keep confident box-prompted masks on the render (move-out) and on
the capture (move-in), split into connected parts (`gscd.change.prompts`).

Pixel convention: `gscd.cameras` (top-left pixel centre at (0.5, 0.5)). Boxes are xyxy pixel
edges in that frame: the box of array pixels [r0..r1] x [c0..c1] is (c0, r0, c1 + 1, r1 + 1).
Homographies map continuous +0.5 coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

# The box, mask and point-prompt helpers live in gscd.change.prompts and point_prompts; re-exported
# here, where callers know them.
from gscd.change.point_prompts import PointContext, prompt_points  # noqa: F401
from gscd.change.prompts import (ColorRef, box_iou, changed_pixels, color_change, mask_box,  # noqa: F401
                                 pixel_change_threshold, prompt_boxes, residual_changes, split_components,
                                 transform_boxes)
# So do the change mask's steps (gscd.change.change_mask).
from gscd.change.change_mask import (SHIFT, UNSHIFT, blur, blur_kernel_size, check_rgb, color_cue_mask,  # noqa: F401
                                     contour_boxes, expand_boxes, match_exposure, otsu_change_mask, otsu_threshold,
                                     prealign_homography, similarity_map, warp_to_render)


@dataclass
class Change2dParams:
    """Parameters of 2D change detection (defaults: the authors' code)."""

    prealign: bool = True
    """Warp the capture onto the render by a feature-matched homography before comparing."""
    ransac_px: float = 5.0
    """RANSAC reprojection threshold (pixels) of the pre-alignment homography."""
    min_homography_inliers: int = 15
    """Fewer RANSAC inliers than this: skip the warp (identity, all pixels valid)."""
    max_keypoints: int = 2048
    """Keypoints per image for the pre-alignment matching."""
    blur_frac: float = 0.03
    """Gaussian blur kernel size as a fraction of the image width (int(frac W), forced odd)."""
    similarity_ceiling: float | None = None
    """If set, a pixel is changed only if its similarity is also below this value (guards
    against Otsu splitting an unchanged view's noise); None = Otsu alone, as the authors."""
    color_cue: float | None = None
    """Also mark changed the pixels where the blurred render and the blurred, aligned capture
    differ by at least this mean absolute RGB difference (0-255), closed by a third of the
    blur kernel. Why: two look-alike objects that trade nearby places keep the embedding
    similarity high inside them (both are "a can there"), so the inverse-Otsu mask is only thin
    rings along the outlines that moved (swap seed 3); their colours did change. None = the
    embedding cue alone (authors; the stage's default is 20)."""
    color_cue_normalize: bool = True
    """Match the capture's exposure to the render's (per-channel gain and offset, a robust fit)
    before the colour cue's difference (`match_exposure`); False = raw colours."""
    min_area_frac: float = 0.01
    """Smallest contour (cv2.contourArea) and mask component area, as a fraction of H W."""
    box_expand: float = 0.0
    """Grow each prompt box by this fraction of its width/height on every side (0 = authors)."""
    score_threshold: float = 0.95
    """Keep segmenter masks whose predicted IoU is strictly above this."""
    segment_blurred: bool = False
    """Prompt the segmenter on the blurred images instead of the sharp render / capture."""
    map_boxes_to_capture: bool = True
    """Map prompt boxes into the unwarped capture by the inverse homography for move-in masks."""
    min_color_change: float | None = 12.0
    """Drop a move-out / move-in mask unless the render and the capture, both blurred as for the
    embeddings and aligned, differ inside it by at least this median per-pixel mean absolute
    RGB difference (0-255 scale). Why: the embedding similarity is also low where the render is
    merely blurrier than the photo (under-trained background), and SAM then segments an
    unchanged surface; a real change (an object gone or arrived) changes the colours under the
    mask, a blur artefact does not. Measured on the demo scene (seed 0): masks on unchanged
    surfaces 4-8, masks on changed objects 17-36. None = keep all (authors)."""
    min_changed_fraction: float = 0.8
    """... and unless at least this fraction of the mask's pixels are changed (differ by
    ``min_pixel_change``). Why: SAM returns whole objects, and an object that did not move but is
    now partly hidden by a moved-in object (or partly revealed by one that left) is segmented
    whole, with only the covered part changed. Such masks put unchanged neighbours into object
    templates and move-in groups."""
    min_pixel_change: float | None = 8.0
    """The per-pixel difference (as ``min_color_change``) that counts a pixel as changed for
    ``min_changed_fraction`` and the point prompts' tests. None: ``min_color_change`` (sessions
    before 16, with ``min_changed_fraction`` 0.7). Why lower than the median test: where two
    look-alike objects trade places, the blur leaves parts of the new texture close to the old
    one (held-out swap seed 5: 59-70 % of each object's mask reach 12, 84-91 % reach 8), while the
    unchanged part of a partly covered object differs by little more than the render's error.
    Over the 313 box masks of seeds 0-5: masks >= 80 % on a true change reach 8 in 84-100 % of
    their pixels; masks of partly covered objects (< 50 % on a change) in 60-80 %."""
    max_surround_change: float | None = 3.0
    """Drop a move-out / move-in mask whose surroundings differ between render and capture: the
    median per-pixel mean absolute RGB difference (0-255, the blurred aligned pair, the
    exposures matched as for the colour cue) over a ring from half the blur kernel to 1.5
    kernels outside the mask, less the view's other kept masks, above this. Why: where the
    pre-change model is poorly reconstructed (a wall far from the training views renders
    blurred, a floor patch is missing), the similarity map and the colour test see a 'change'
    that is the model's error, and the segmenter returns masks there; a real change stands on
    surroundings the model renders right. The ring starts outside the blur's halo of the
    object's own edge. Measured over the 235 detection-view masks of the demo and 16
    synthetic scenes: masks on a true change (>= 50 % inside it) 0.3-2.3, masks on no change
    1.3-9.3, 12 of those 20 above 3.0. None: keep all (authors)."""
    surround_halo_others: bool = True
    """The ring also leaves out the blur's halo (half the kernel) around the view's other kept
    masks, as it does around the mask's own edge. Why: the pair is compared blurred, so another
    mask's change spreads half a kernel past its outline; a mask standing in or beside another
    object's old place read that halo as changed surroundings (held-out swap seed 8: box_2's
    move-in masks, inside box_1's old place, 3.3-4.0 against 1.3-2.0 without the halo, dropped
    in three of four views, and box_2 was reported removed). False: the other masks' pixels only
    (before session 26)."""
    reprompt_rounds: int = 1
    """Rounds of re-prompting: the changed pixels no kept mask covers (the masks grown by the
    blur kernel, the rest opened by it) are split into parts >= min_area_frac H W whose boxes
    prompt the segmenter again. Why: one contour often spans a moved-in object
    and its neighbour, or an old and a new place; its box gives one mask, and the other object
    is lost. 0 = the authors' single pass."""
    max_duplicate_overlap: float = 0.5
    """A re-prompted mask with more than this fraction inside an earlier mask of the same image
    is the same object found again, and is dropped."""
    same_box_iou: float = 0.9
    """A re-prompt box with at least this IoU with a box already tried is not tried again (the
    segmenter would answer the same, e.g. with a mask dropped as colour-unchanged)."""
    max_point_prompts: int = 6
    """After the box rounds, up to this many single-point prompts per view, each at the most
    interior pixel of the largest changed part still unexplained (see
    `gscd.change.prompts.prompt_points`). Why: a contour around a changed object and an
    unchanged neighbour gives a box whose mask covers both and fails the colour test, and the
    changed object is lost; a point asks for one object. 0 = boxes only (authors)."""
    point_score_threshold: float = 0.8
    """A point-prompted candidate is kept only above this predicted IoU. Points score lower than
    boxes (SAM's automatic mask generator keeps single points above 0.88), and lower again with
    a background point added; the inside-change and colour tests do the filtering."""
    point_min_area_frac: float = 0.003
    """Smallest point-prompted mask (and part of one), as a fraction of H W. Why lower than
    ``min_area_frac``: that bound rejects the contours of noise, while a point mask is a whole
    object that passed the colour test, and the far objects of a 320x240 view cover 0.45-1 %
    (mix seed 2: a moved can 350 pixels in one view, 0.46 %; at 0.005 it lost the view's mask,
    and the can's new place its group). 0.004 until session 32: a far or half-hidden new object
    showing 270-306 pixels had a candidate wholly inside the change, of changed colour, scored
    0.95-0.98, and lost only to the area (insert_only seed 14, held-out seed 17, mix seed 11)."""
    point_seed_min_area_frac: float | None = 0.004
    """Smallest unexplained changed part (the residual, opened by the blur kernel) that gets a
    point prompt, as a fraction of H W; None = ``point_min_area_frac``. Why apart from the mask's
    bound: lowering it with the mask's (to 0.003) seeded slivers along the image border, whose
    masks passed every test (insert_only seed 10: a view's IoU 0.96 -> 0.81), and gave a view
    of a can showing its top alone behind a box, whose hull then grew a wedge (insert_only seed
    0 0.938 -> 0.920)."""
    point_inside_change: float = 0.8
    """... and only with at least this fraction of it inside the change mask grown by the blur
    kernel (a point on a changed object's neighbour returns the neighbour, or the table)."""
    point_refinements: int = 2
    """Times a point-prompted mask that merged pixels of unchanged colour is asked again with a
    background point added on them (SAM's interactive correction)."""
    point_refine_spilled: bool = False
    """Also correct a candidate that spilled outside the change mask (not only one that passed it
    and failed the colour test), and when a correction would repeat a point, take the next
    failing candidate's. Why: a point on a moved object whose neighbour stayed returns the object
    as a low-scoring part and the object with its neighbour as the confident whole (held-out
    multi_move seed 8, view 3: 0.59-0.72 for the object, 0.99 for both), the whole spills out of
    the change, and without a correction the object had no mask in that view."""


@dataclass
class ChangeResult:
    """Output of `detect_changes` for one view of size H x W."""

    similarity: np.ndarray
    """(H, W) float32 cosine similarity of the blurred embeddings (render vs warped capture)."""
    valid: np.ndarray
    """(H, W) bool pixels the warped capture covers."""
    change_mask: np.ndarray
    """(H, W) bool inverse-Otsu change mask (times `valid`)."""
    homography: np.ndarray
    """(3, 3) float64 capture -> render pixel map (+0.5 convention); identity if not aligned."""
    boxes: np.ndarray
    """(K, 4) float32 prompt boxes on the render. Prompt indices >= K are point prompts:
    index K + i is ``points[i]``."""
    move_out_masks: np.ndarray
    """(L, H, W) bool masks on the render (old locations)."""
    move_out_scores: np.ndarray
    """(L,) float32 predicted IoU of each move-out mask."""
    move_out_box: np.ndarray
    """(L,) int64 index into `boxes` of the prompt that gave each move-out mask."""
    move_in_masks: np.ndarray
    """(L', H, W) bool masks on the (unwarped) capture (new locations)."""
    move_in_scores: np.ndarray
    """(L',) float32."""
    move_in_box: np.ndarray
    """(L',) int64 index into `boxes`."""
    stats: dict = field(default_factory=dict)
    """Diagnostics: homography inliers, Otsu threshold, counts."""
    render_embedding: np.ndarray | None = None
    """(C, h, w) float32 segmenter embedding of the sharp render (association reuses it)."""
    capture_embedding: np.ndarray | None = None
    """(C, h, w) float32 segmenter embedding of the sharp capture."""
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    """(P, 2) float32 point prompts on the render (xy, +0.5 convention)."""


def detect_changes(render_rgb: np.ndarray, capture_rgb: np.ndarray, segmenter, matcher,
                   params: Change2dParams | None = None) -> ChangeResult:
    """Change masks at one view from the pre-change render and the post-change capture.

    Args:
        render_rgb: uint8 (H, W, 3) render of the pre-change model at the capture's pose.
        capture_rgb: uint8 (H, W, 3) post-change captured image.
        segmenter: `gscd.models.segmenter.Segmenter`; matcher: `gscd.models.features.Matcher`
            (unused when ``params.prealign`` is False).
    Returns: ChangeResult (move-out masks on the render, move-in masks on the capture).
    """
    p = params or Change2dParams()
    render_rgb, capture_rgb = check_rgb(render_rgb, "render"), check_rgb(capture_rgb, "capture")
    if render_rgb.shape != capture_rgb.shape:
        raise ValueError(f"render {render_rgb.shape} and capture {capture_rgb.shape} must have the same size")
    H, W = render_rgb.shape[:2]
    if p.prealign:
        warped, valid, Hm, n_inl = prealign_homography(capture_rgb, render_rgb, matcher, p.ransac_px,
                                                       p.min_homography_inliers, p.max_keypoints)
    else:
        warped, valid, Hm, n_inl = capture_rgb, np.ones((H, W), bool), np.eye(3), 0
    render_b, warped_b = blur(render_rgb, p.blur_frac), blur(warped, p.blur_frac)
    emb_rb = segmenter.embed(render_b)
    emb_cb = segmenter.embed(warped_b)
    sim = similarity_map(segmenter.dense_embedding(emb_rb, H, W), segmenter.dense_embedding(emb_cb, H, W))
    change, t = otsu_change_mask(sim, valid, p.similarity_ceiling)
    if p.color_cue is not None:
        change |= color_cue_mask(render_b, warped_b, valid, p.color_cue, max(1, blur_kernel_size(W, p.blur_frac) // 3),
                                 p.color_cue_normalize)
    boxes = contour_boxes(change, p.min_area_frac)
    if p.box_expand:
        boxes = expand_boxes(boxes, p.box_expand, H, W)

    # The sharp images are embedded even without prompts: association needs both of every view.
    emb_render, emb_capture = segmenter.embed(render_rgb), segmenter.embed(capture_rgb)
    if p.segment_blurred:
        seg_r, emb_r, seg_c = render_b, emb_rb, blur(capture_rgb, p.blur_frac)
        emb_c = segmenter.embed(seg_c)
    else:
        seg_r, emb_r, seg_c, emb_c = render_rgb, emb_render, capture_rgb, emb_capture
    # Colour-change references: move-out masks live on the render and compare with the warped
    # capture there; move-in masks live on the unwarped capture, so bring the render there.
    Hcv_inv = UNSHIFT @ np.linalg.inv(Hm) @ SHIFT
    render_in_cap = cv2.warpPerspective(render_rgb, Hcv_inv, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    valid_in_cap = cv2.warpPerspective(np.ones((H, W), np.uint8), Hcv_inv, (W, H), flags=cv2.INTER_NEAREST,
                                       borderValue=0).astype(bool)
    ref = ColorRef(render_b, warped_b, valid, blur(capture_rgb, p.blur_frac), blur(render_in_cap, p.blur_frac),
                    valid_in_cap)
    Hcv = UNSHIFT @ Hm @ SHIFT
    kb = blur_kernel_size(W, p.blur_frac)  # the change mask's halo (it is computed on blurred images)
    parts = prompt_boxes(segmenter, boxes, seg_r, emb_r, seg_c, emb_c, Hm, ref, p, 0)
    all_boxes, box_s_r, box_s_c = [boxes], [parts.scores_r], [parts.scores_c]
    n_reprompt = 0
    for _ in range(p.reprompt_rounds):
        # Changed pixels no prompt explained yet: a contour that spans several objects gives a
        # box on which the segmenter returns one of them; the rest get their own prompt.
        explained = parts.explained_render(Hcv, H, W)
        residual = residual_changes(change, explained, kb)
        new = np.array([mask_box(c) for c in split_components(residual, p.min_area_frac)], np.float32).reshape(-1, 4)
        # A prompt tried before gives the same answer again (e.g. a mask dropped as unchanged).
        tried = np.concatenate(all_boxes)
        if len(new) and len(tried):
            new = new[box_iou(new, tried).max(1) < p.same_box_iou]
        if not len(new):
            break
        offset = sum(len(b) for b in all_boxes)
        more = prompt_boxes(segmenter, new, seg_r, emb_r, seg_c, emb_c, Hm, ref, p, offset)
        more.drop_duplicates(parts, p.max_duplicate_overlap)
        parts.extend(more)
        all_boxes.append(new), box_s_r.append(more.scores_r), box_s_c.append(more.scores_c)
        n_reprompt += len(new)
    boxes = np.concatenate(all_boxes).astype(np.float32)
    points = np.zeros((0, 2), np.float32)
    if p.max_point_prompts:
        residual = residual_changes(change, parts.explained_render(Hcv, H, W), kb)
        grown = cv2.dilate(change.astype(np.uint8), np.ones((kb, kb), np.uint8))
        grown_c = cv2.warpPerspective(grown, Hcv_inv, (W, H), flags=cv2.INTER_NEAREST, borderValue=0) > 0
        thr = pixel_change_threshold(p)
        ctx = PointContext(grown > 0, grown_c, changed_pixels(ref.render_b, ref.warped_b, ref.valid_r, thr),
                           changed_pixels(ref.capture_b, ref.render_in_cap_b, ref.valid_c, thr), Hcv)
        more, points = prompt_points(segmenter, residual, seg_r, emb_r, seg_c, emb_c, ctx,
                                     parts.seen_out, parts.seen_in, p, kb, len(boxes))
        parts.extend(more)
        box_s_r.append(more.scores_r), box_s_c.append(more.scores_c)
    s_out, s_in = np.concatenate(box_s_r), np.concatenate(box_s_c)
    n_surround = (0, 0)
    if p.max_surround_change is not None:  # after every prompt: the ring leaves out all kept masks
        # Exposures matched first: a photo under other light differs from the render everywhere.
        sref = replace(ref, warped_b=match_exposure(ref.warped_b, ref.render_b, ref.valid_r),
                       render_in_cap_b=match_exposure(ref.render_in_cap_b, ref.capture_b, ref.valid_c))
        n_surround = parts.drop_unsteady_surrounds(sref, Hcv, kb // 2, kb // 2 + kb - 1, p.max_surround_change,
                                                   p.surround_halo_others)
    mo, so, bo, mi, si, bi = parts.out_m, parts.out_s, parts.out_b, parts.in_m, parts.in_s, parts.in_b
    n_dropped = parts.dropped
    stats = {"dropped_color_out": n_dropped[0], "dropped_color_in": n_dropped[1],
             "dropped_surround_out": n_surround[0], "dropped_surround_in": n_surround[1], "homography_inliers": n_inl,
             "otsu_threshold": t, "n_boxes": len(boxes), "n_reprompt_boxes": n_reprompt, "n_points": len(points),
             "n_move_out": len(mo), "n_move_in": len(mi),
             "box_scores_render": s_out.tolist(), "box_scores_capture": s_in.tolist()}
    return ChangeResult(sim, valid, change, Hm, boxes, mo, so, bo, mi, si, bi, stats,
                        np.asarray(emb_render, np.float32), np.asarray(emb_capture, np.float32), points)
