"""Change-mask metrics identical to the authors' script, pose errors and classification accuracy.

The paper's figures (method step 11) come from one 2-class confusion matrix summed over all
evaluation images of a scene ("pooled"; the authors' ``scripts/metrics.py``, itself taken from
BIT_CD / ChangeFormer), with masks read as ``pixel > 0`` and the change class's

    precision = TP / (TP + FP + eps),  recall = TP / (TP + FN + eps),
    F1 = 2 P R / (P + R + eps),        IoU = TP / (TP + FP + FN + eps),   eps = float32 eps.

Some later papers instead average per-image figures. The two differ whenever images differ in
how much change they hold: pooling weights each image by its pixel counts, averaging weights
every image equally (so a small, badly segmented object in one view costs far more). Both are
returned; ``per_image_mean`` skips images where a figure is undefined (0/0, e.g. precision in
an image with neither predicted nor true change) instead of counting them as 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

EPS = float(np.finfo(np.float32).eps)


@dataclass
class ChangeScores:
    """Change-class figures from one confusion matrix (fractions in [0, 1], not percent)."""

    precision: float
    recall: float
    f1: float
    iou: float
    tp: int
    """Pixels changed in both prediction and ground truth."""
    fp: int
    """Pixels predicted changed, unchanged in ground truth."""
    fn: int
    """Pixels changed in ground truth, predicted unchanged."""
    tn: int
    """Pixels unchanged in both."""

    def as_dict(self) -> dict:
        return dict(precision=self.precision, recall=self.recall, f1=self.f1, iou=self.iou,
                    tp=self.tp, fp=self.fp, fn=self.fn, tn=self.tn)


@dataclass
class MaskMetrics:
    """Metrics of one scene's evaluation views."""

    pooled: ChangeScores
    """One confusion matrix summed over every view: the paper's (and the authors' script's) figures."""
    per_view: list[ChangeScores]
    """The same figures per view, in input order."""
    per_image_mean: dict = field(default_factory=dict)
    """Mean of the per-view precision/recall/f1/iou over the views where each is defined."""


def confusion(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, int, int]:
    """(H, W) masks (read as > 0) -> (tp, fp, fn, tn) pixel counts."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"confusion: prediction {pred.shape} and ground truth {gt.shape} must be equal (H, W)")
    p, g = pred > 0, gt > 0
    tp = int(np.count_nonzero(p & g))
    fp = int(np.count_nonzero(p & ~g))
    fn = int(np.count_nonzero(~p & g))
    return tp, fp, fn, int(p.size - tp - fp - fn)


def scores_from_counts(tp: int, fp: int, fn: int, tn: int) -> ChangeScores:
    """Change-class figures with the authors' eps-guarded formulas."""
    precision = tp / (tp + fp + EPS)
    recall = tp / (tp + fn + EPS)
    f1 = 2 * recall * precision / (recall + precision + EPS)
    iou = tp / (tp + fp + fn + EPS)
    return ChangeScores(float(precision), float(recall), float(f1), float(iou), int(tp), int(fp), int(fn), int(tn))


def evaluate_masks(preds: Sequence[np.ndarray], gts: Sequence[np.ndarray]) -> MaskMetrics:
    """Pooled and per-view change metrics.

    Args:
        preds: N predicted change masks (H_i, W_i), any dtype, changed where > 0 (the union of
            move-out and move-in masks). gts: N ground-truth masks of the same shapes.
    """
    if len(preds) != len(gts):
        raise ValueError(f"evaluate_masks: {len(preds)} predicted masks but {len(gts)} ground-truth masks")
    if len(preds) == 0:
        raise ValueError("evaluate_masks: no evaluation views")
    counts = []
    for i, (p, g) in enumerate(zip(preds, gts)):
        try:
            counts.append(confusion(p, g))
        except ValueError as e:
            raise ValueError(f"evaluate_masks: view {i}: {e}") from None
    per_view = [scores_from_counts(*c) for c in counts]
    tp, fp, fn, tn = (int(x) for x in np.sum(counts, axis=0))
    c = np.asarray(counts, np.float64)
    tpv, fpv, fnv = c[:, 0], c[:, 1], c[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = np.where(tpv + fpv > 0, tpv / (tpv + fpv), np.nan)
        rec = np.where(tpv + fnv > 0, tpv / (tpv + fnv), np.nan)
        f1 = np.where(2 * tpv + fpv + fnv > 0, 2 * tpv / (2 * tpv + fpv + fnv), np.nan)
        iou = np.where(tpv + fpv + fnv > 0, tpv / (tpv + fpv + fnv), np.nan)
    mean = {k: (float(np.nanmean(v)) if np.isfinite(v).any() else float("nan"))
            for k, v in dict(precision=prec, recall=rec, f1=f1, iou=iou).items()}
    mean["views_defined"] = {k: int(np.isfinite(v).sum()) for k, v in dict(precision=prec, recall=rec, f1=f1, iou=iou).items()}
    return MaskMetrics(scores_from_counts(tp, fp, fn, tn), per_view, mean)


@dataclass
class PoseError:
    rotation_deg: float
    """Angle of R_est^T R_gt in degrees."""
    translation: float
    """|t_est - t_gt| of the pose changes (depends on where the world origin is)."""
    center_displacement: float
    """|dT_est c - dT_gt c| at the object centre c (origin-independent; NaN when no centre given)."""


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle between two 3x3 rotations, degrees."""
    R = np.asarray(R_est, np.float64).T @ np.asarray(R_gt, np.float64)
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_error(dT_est: np.ndarray, dT_gt: np.ndarray, center: np.ndarray | None = None, scale: float = 1.0) -> PoseError:
    """Error of an estimated pose change (X_new = dT X_old); lengths multiplied by ``scale``
    (e.g. metres per normalised unit)."""
    A, B = np.asarray(dT_est, np.float64), np.asarray(dT_gt, np.float64)
    if A.shape != (4, 4) or B.shape != (4, 4):
        raise ValueError(f"pose_error: expected two 4x4 pose changes, got {A.shape} and {B.shape}")
    disp = float("nan")
    if center is not None:
        c = np.append(np.asarray(center, np.float64).reshape(3), 1.0)
        disp = float(np.linalg.norm((A @ c - B @ c)[:3]) * scale)
    return PoseError(rotation_error_deg(A[:3, :3], B[:3, :3]), float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * scale), disp)


@dataclass
class ClassificationReport:
    accuracy: float
    """Ground-truth objects matched to a prediction of the right class, over all ground-truth objects."""
    matches: list[tuple[int, int]]
    """(prediction index, ground-truth index) pairs within ``max_distance``."""
    correct: list[bool]
    """Per match: classes agree."""
    unmatched_pred: list[int]
    """Predictions with no ground-truth object (false detections)."""
    unmatched_gt: list[int]
    """Ground-truth objects with no prediction (missed)."""


def classify_accuracy(pred_classes: Sequence[str], pred_centers: np.ndarray, gt_classes: Sequence[str],
                      gt_centers: np.ndarray, max_distance: float) -> ClassificationReport:
    """Match predicted to ground-truth objects by centre distance (Hungarian), then compare classes.

    Args:
        pred_centers: (P, 3), gt_centers: (G, 3) object centres (pre-change location for moved and
            removed objects, post-change for inserted ones). max_distance: largest matching distance.
    """
    P, G = len(pred_classes), len(gt_classes)
    pc = np.asarray(pred_centers, np.float64).reshape(P, 3)
    gc = np.asarray(gt_centers, np.float64).reshape(G, 3)
    matches: list[tuple[int, int]] = []
    if P and G:
        d = np.linalg.norm(pc[:, None] - gc[None], axis=-1)
        rows, cols = linear_sum_assignment(np.where(d <= max_distance, d, 1e9))
        matches = [(int(r), int(c)) for r, c in zip(rows, cols) if d[r, c] <= max_distance]
    correct = [pred_classes[p] == gt_classes[g] for p, g in matches]
    acc = float(sum(correct) / G) if G else float("nan")
    mp, mg = {p for p, _ in matches}, {g for _, g in matches}
    return ClassificationReport(acc, matches, correct, [i for i in range(P) if i not in mp], [i for i in range(G) if i not in mg])
