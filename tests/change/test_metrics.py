import numpy as np
import pytest

from gscd.change.metrics import (
    classify_accuracy,
    confusion,
    evaluate_masks,
    pose_error,
    rotation_error_deg,
    scores_from_counts,
)


def _views():
    # View A: truth = top-left 2x2, prediction = top row  -> tp 2, fp 2, fn 2, tn 10.
    gt_a = np.zeros((4, 4), np.uint8)
    gt_a[:2, :2] = 1
    pr_a = np.zeros((4, 4), np.uint8)
    pr_a[0] = 255
    # View B: truth = everything (stored as 255), prediction = first three rows -> tp 12, fn 4.
    gt_b = np.full((4, 4), 255, np.uint8)
    pr_b = np.zeros((4, 4), np.uint8)
    pr_b[:3] = 7  # any value > 0 is "changed"
    # View C: nothing changed, nothing predicted -> tn 16 only.
    gt_c = np.zeros((4, 4), np.uint8)
    pr_c = np.zeros((4, 4), np.uint8)
    return [pr_a, pr_b, pr_c], [gt_a, gt_b, gt_c]


def test_confusion_counts():
    preds, gts = _views()
    assert confusion(preds[0], gts[0]) == (2, 2, 2, 10)
    assert confusion(preds[1], gts[1]) == (12, 0, 4, 0)
    assert confusion(preds[2], gts[2]) == (0, 0, 0, 16)


def test_pooled_vs_per_image_on_hand_made_masks():
    preds, gts = _views()
    m = evaluate_masks(preds, gts)
    # Pooled: tp 14, fp 2, fn 6, tn 26.
    p = m.pooled
    assert (p.tp, p.fp, p.fn, p.tn) == (14, 2, 6, 26)
    assert p.precision == pytest.approx(14 / 16, abs=1e-6)
    assert p.recall == pytest.approx(14 / 20, abs=1e-6)
    assert p.f1 == pytest.approx(7 / 9, abs=1e-6)
    assert p.iou == pytest.approx(14 / 22, abs=1e-6)
    # Per view.
    a, b, c = m.per_view
    assert (a.precision, a.recall, a.f1) == pytest.approx((0.5, 0.5, 0.5), abs=1e-6)
    assert a.iou == pytest.approx(1 / 3, abs=1e-6)
    assert (b.precision, b.recall, b.f1, b.iou) == pytest.approx((1.0, 0.75, 6 / 7, 0.75), abs=1e-6)
    assert (c.precision, c.recall, c.f1, c.iou) == (0.0, 0.0, 0.0, 0.0)  # the authors' eps formulas
    # Per-image mean over the views where each figure is defined (C is skipped).
    mean = m.per_image_mean
    assert mean["precision"] == pytest.approx(0.75)
    assert mean["recall"] == pytest.approx(0.625)
    assert mean["f1"] == pytest.approx((0.5 + 6 / 7) / 2)
    assert mean["iou"] == pytest.approx((1 / 3 + 0.75) / 2)
    assert mean["views_defined"]["f1"] == 2
    # The two aggregations genuinely differ here.
    assert abs(mean["f1"] - p.f1) > 0.09


def test_eps_formula_matches_the_authors_script():
    # Their cm2score on a 2x2 histogram [[tn, fp], [fn, tp]] with float32 eps.
    eps = np.finfo(np.float32).eps
    tp, fp, fn, tn = 1234, 56, 78, 9000
    hist = np.array([[tn, fp], [fn, tp]], np.float64)
    tpd = np.diag(hist)
    recall = tpd / (hist.sum(1) + eps)
    precision = tpd / (hist.sum(0) + eps)
    f1 = 2 * recall * precision / (recall + precision + eps)
    iou = tpd / (hist.sum(1) + hist.sum(0) - tpd + eps)
    s = scores_from_counts(tp, fp, fn, tn)
    assert (s.precision, s.recall, s.f1, s.iou) == pytest.approx((precision[1], recall[1], f1[1], iou[1]), rel=1e-12)


def test_mask_shape_errors_name_the_view():
    with pytest.raises(ValueError, match="view 1"):
        evaluate_masks([np.zeros((4, 4)), np.zeros((4, 5))], [np.zeros((4, 4)), np.zeros((4, 4))])
    with pytest.raises(ValueError, match="2 predicted masks but 1"):
        evaluate_masks([np.zeros((4, 4))] * 2, [np.zeros((4, 4))])


def _rz(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_pose_errors():
    assert rotation_error_deg(_rz(10)[:3, :3], np.eye(3)) == pytest.approx(10.0)
    assert rotation_error_deg(_rz(170)[:3, :3], _rz(-170)[:3, :3]) == pytest.approx(20.0)
    est = _rz(90)
    est[:3, 3] = [0.0, 0.0, 0.003]
    e = pose_error(est, np.eye(4), center=[1.0, 0.0, 0.0], scale=2.0)
    assert e.rotation_deg == pytest.approx(90.0)
    assert e.translation == pytest.approx(0.006)
    # The centre (1,0,0) lands on (0,1,0.003) instead of staying put.
    assert e.center_displacement == pytest.approx(2.0 * np.sqrt(2 + 0.003**2))
    assert np.isnan(pose_error(np.eye(4), np.eye(4)).center_displacement)


def test_classification_accuracy():
    gt_cls = ["moved", "removed"]
    gt_c = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    pred_cls = ["removed", "moved", "inserted"]
    pred_c = np.array([[1.02, 0, 0], [0.01, 0, 0], [5.0, 5, 5]])
    r = classify_accuracy(pred_cls, pred_c, gt_cls, gt_c, max_distance=0.1)
    assert sorted(r.matches) == [(0, 1), (1, 0)]
    assert r.accuracy == 1.0 and r.unmatched_pred == [2] and r.unmatched_gt == []
    r2 = classify_accuracy(["moved"], pred_c[:1], gt_cls, gt_c, max_distance=0.1)
    assert r2.accuracy == 0.0 and r2.unmatched_gt == [0]
