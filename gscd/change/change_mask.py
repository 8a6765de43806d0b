"""The change mask of one view, step by step (paper IV.C; method notes step 4): pre-align the
capture onto the render with a homography, blur both, compare segmenter embeddings by cosine
similarity, threshold by inverse Otsu, add the colour cue, and take the boxes of large contours
as prompts. `gscd.change.change2d.detect_changes` chains them.

Pixel convention: `gscd.cameras` (top-left pixel centre at (0.5, 0.5)). Boxes are xyxy pixel
edges in that frame: the box of array pixels [r0..r1] x [c0..c1] is (c0, r0, c1 + 1, r1 + 1).
Homographies map continuous +0.5 coordinates.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from gscd.change.prompts import changed_pixels

# +0.5 convention <-> OpenCV's integer pixel centres.
SHIFT = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
UNSHIFT = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]])


def check_rgb(img: np.ndarray, what: str) -> np.ndarray:
    """``img`` as a uint8 (H, W, 3) array; ValueError naming ``what`` otherwise."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"{what}: expected uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return img


def prealign_homography(capture: np.ndarray, render: np.ndarray, matcher, ransac_px: float = 5.0,
                        min_inliers: int = 15, max_keypoints: int = 2048):
    """Warp the capture onto the render by a RANSAC homography from feature matches.

    Args:
        capture, render: uint8 (H, W, 3) images of the same size.
        matcher: a `gscd.models.features.Matcher`.
    Returns:
        warped (H, W, 3) uint8 capture in the render's frame (0 outside), valid (H, W) bool,
        Hm (3, 3) float64 mapping capture pixels to render pixels (+0.5 convention), and the
        inlier count. With fewer than ``min_inliers`` inliers: (capture, all-True, identity, n).
    """
    capture, render = check_rgb(capture, "capture"), check_rgb(render, "render")
    if capture.shape != render.shape:
        raise ValueError(f"capture {capture.shape} and render {render.shape} must have the same size")
    H, W = render.shape[:2]
    f_cap = matcher.extract(capture, max_keypoints)
    f_ren = matcher.extract(render, max_keypoints)
    matches, _ = matcher.match(f_cap, f_ren, (H, W), (H, W))
    identity = (capture.copy(), np.ones((H, W), bool), np.eye(3), 0)
    if len(matches) < max(4, min_inliers):
        return identity
    src = f_cap.keypoints[matches[:, 0]].astype(np.float64) - 0.5
    dst = f_ren.keypoints[matches[:, 1]].astype(np.float64) - 0.5
    Hcv, inl = cv2.findHomography(src, dst, cv2.RANSAC, float(ransac_px))
    n_inl = int(inl.sum()) if inl is not None else 0
    if Hcv is None or n_inl < min_inliers or not np.all(np.isfinite(Hcv)):
        return identity[:3] + (n_inl,)
    warped = cv2.warpPerspective(capture, Hcv, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    valid = cv2.warpPerspective(np.ones((H, W), np.uint8), Hcv, (W, H), flags=cv2.INTER_NEAREST,
                                borderValue=0).astype(bool)
    return warped, valid, SHIFT @ Hcv @ UNSHIFT, n_inl


def warp_to_render(capture: np.ndarray, homography: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(warped (H, W, 3), valid (H, W) bool): ``capture`` (H, W, 3) brought onto the render by
    ``homography`` (3, 3, capture -> render pixels, +0.5 convention: `prealign_homography`'s, as
    `change2d.stats` stores it), 0 and False where the warped capture does not reach."""
    H, W = capture.shape[:2]
    Hcv = UNSHIFT @ np.asarray(homography, np.float64) @ SHIFT
    warped = cv2.warpPerspective(capture, Hcv, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
    valid = cv2.warpPerspective(np.ones((H, W), np.uint8), Hcv, (W, H), flags=cv2.INTER_NEAREST,
                                borderValue=0).astype(bool)
    return warped, valid


def blur_kernel_size(W: int, frac: float = 0.03) -> int:
    """Gaussian kernel side int(frac W), made odd by +1 when even (at least 1)."""
    k = int(frac * W)
    return max(1, k + 1 if k % 2 == 0 else k)


def blur(image: np.ndarray, frac: float = 0.03) -> np.ndarray:
    """Gaussian blur of a (H, W, C) image with kernel `blur_kernel_size(W, frac)` (sigma from size)."""
    k = blur_kernel_size(image.shape[1], frac)
    return image.copy() if k <= 1 else cv2.GaussianBlur(image, (k, k), 0)


def similarity_map(emb_a, emb_b) -> np.ndarray:
    """Per-pixel cosine similarity of two dense embeddings.

    Args: emb_a, emb_b (C, H, W) tensors or arrays. Returns: (H, W) float32 in [-1, 1].
    """
    a, b = torch.as_tensor(emb_a).float(), torch.as_tensor(emb_b).float()
    if a.ndim != 3 or a.shape != b.shape:
        raise ValueError(f"similarity_map: expected two (C, H, W) of equal shape, got {tuple(a.shape)}, {tuple(b.shape)}")
    return F.cosine_similarity(a, b, dim=0, eps=1e-8).numpy().astype(np.float32)


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1D sample (maximises between-class variance over a histogram).

    Returns t such that the classes are ``values < t`` and ``values >= t``.
    """
    v = np.asarray(values, np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12:
        return lo  # one value: nothing is below it
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist / hist.sum()
    centers = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centers)
    mt = m0[-1]
    w1 = 1 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    i = int(np.argmax(between[:-1]))
    return float(edges[i + 1])


def otsu_change_mask(sim: np.ndarray, valid: np.ndarray | None = None, ceiling: float | None = None) -> tuple[np.ndarray, float]:
    """Inverse Otsu: pixels of low similarity are changed.

    Args:
        sim: (H, W) float similarity; valid: (H, W) bool (None = all). The threshold is computed
            over valid pixels only, so the warp's empty border does not bias it.
        ceiling: optional extra upper bound on a changed pixel's similarity.
    Returns: mask (H, W) bool (``sim < t`` and valid), threshold t.
    """
    sim = np.asarray(sim, np.float32)
    assert sim.ndim == 2, sim.shape
    valid = np.ones(sim.shape, bool) if valid is None else np.asarray(valid, bool)
    assert valid.shape == sim.shape, (valid.shape, sim.shape)
    if not valid.any():
        return np.zeros(sim.shape, bool), float("nan")
    t = otsu_threshold(sim[valid])
    if ceiling is not None:
        t = min(t, float(ceiling))
    return (sim < t) & valid, t


def match_exposure(image: np.ndarray, reference: np.ndarray, valid: np.ndarray, keep: float = 0.8,
                   max_gain: float = 2.0) -> np.ndarray:
    """``image`` (uint8 (H, W, 3)) with a per-channel gain and offset fitted to ``reference`` over
    the ``valid`` pixels (H, W) bool: least squares, refitted on the ``keep`` fraction of pixels
    with the smallest residual so that the changed regions do not pull the fit. Why: a capture
    taken with another exposure or white balance differs from the render everywhere, which a
    colour-difference test would read as change. Gains outside [1 / max_gain, max_gain] and
    fewer than 100 valid pixels leave the image as it is."""
    if valid.sum() < 100:
        return image
    out = image.astype(np.float32)
    for c in range(3):
        x, y = out[..., c][valid], reference[..., c][valid].astype(np.float32)
        sel = np.ones(len(x), bool)
        for _ in range(2):
            A = np.stack([x[sel], np.ones(int(sel.sum()), np.float32)], 1)
            (g, b), *_ = np.linalg.lstsq(A, y[sel], rcond=None)
            r = np.abs(g * x + b - y)
            sel = r <= np.quantile(r, keep)
        if not 1.0 / max_gain <= g <= max_gain:
            return image
        out[..., c] = g * out[..., c] + b
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def color_cue_mask(render_b: np.ndarray, warped_b: np.ndarray, valid: np.ndarray, threshold: float,
                   close_px: int, normalize: bool = True) -> np.ndarray:
    """(H, W) bool: pixels of ``valid`` where the blurred images (uint8 (H, W, 3) each) differ by
    at least ``threshold`` (mean absolute RGB difference, `changed_pixels`), closed by a
    ``close_px`` square; with ``normalize`` the capture's exposure is matched to the render's
    first (`match_exposure`)."""
    if normalize:
        warped_b = match_exposure(warped_b, render_b, valid)
    cue = changed_pixels(render_b, warped_b, valid, threshold).astype(np.uint8)
    cue = cv2.morphologyEx(cue, cv2.MORPH_CLOSE, np.ones((close_px, close_px), np.uint8))
    return cue.astype(bool) & valid


def contour_boxes(mask: np.ndarray, min_area_frac: float = 0.01) -> np.ndarray:
    """Boxes of the external contours whose area (cv2.contourArea) is >= min_area_frac H W.

    Args: mask (H, W) bool. Returns: (K, 4) float32 xyxy pixel-edge boxes, sorted by area desc.
    """
    mask = np.asarray(mask)
    assert mask.ndim == 2, mask.shape
    H, W = mask.shape
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    keep = [(cv2.contourArea(c), cv2.boundingRect(c)) for c in contours]
    keep = sorted([k for k in keep if k[0] >= min_area_frac * H * W], key=lambda k: -k[0])
    if not keep:
        return np.zeros((0, 4), np.float32)
    return np.array([[x, y, x + w, y + h] for _, (x, y, w, h) in keep], np.float32)


def expand_boxes(boxes: np.ndarray, frac: float, H: int, W: int) -> np.ndarray:
    """Grow xyxy boxes by ``frac`` of their width/height on each side, clipped to the image.

    (The public code grows the bottom edge twice; here every edge moves once.)
    """
    b = np.asarray(boxes, np.float32).reshape(-1, 4).copy()
    dw, dh = (b[:, 2] - b[:, 0]) * frac, (b[:, 3] - b[:, 1]) * frac
    b[:, 0] -= dw
    b[:, 2] += dw
    b[:, 1] -= dh
    b[:, 3] += dh
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, W)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, H)
    return b
