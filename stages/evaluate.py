"""Stage `evaluate`: change masks against ground truth, pose and classification errors (method step 11).

Masks: the union of `project`'s move-out and move-in masks against `ingest.gt_masks`, one
confusion matrix pooled over all evaluation views (the paper's figures, gscd.change.metrics)
plus per-view figures. Objects (synthetic scenes, whose `ingest.gt` is ``gt/objects.json``):
each predicted object is associated to the ground-truth object whose surface points
(``gt/points_<id>.npy`` placed by ``T_pre``, or ``T_post`` for inserted objects, then
normalised by `sfm.normalization`) fall most inside its 3D mask; classes are compared and, for
moved objects, the refined pose change is mapped back to the input frame
(``dT_in = N^-1 dT_norm N``, N = norm_from_input) and compared with the true one (degrees; mm
at the object's centre, the ground truth being in metres), both for the pose that entered
`refine` (``dT_initial``: classify's PnP pose or the pose pair's search found) and the refined one.
Detection views (synthetic scenes, whose folder holds ``gt/move_out_%05d.png`` and
``gt/move_in_%05d.png`` at every post view): `change2d`'s move-out | move-in masks per view
against the true move-out | move-in, before association drops any (issue 6's 2D check).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, InputError, stage


@dataclass
class EvaluateParams:
    min_overlap: float = 0.2
    """Smallest fraction of a ground-truth object's surface points inside a predicted object's
    (once dilated) 3D mask for the two to be associated."""
    overlay_alpha: float = 0.5
    """Opacity of the TP (green) / FP (red) / FN (blue) colours on the overlay PNGs."""


def gt_points_overlap(grid, points_norm: np.ndarray) -> float:
    """Fraction of (M, 3) normalised-frame points inside the grid dilated once."""
    if len(points_norm) == 0:
        return 0.0
    return float(grid.dilated(1).query(points_norm).mean())


def associate_gt(pred: list[tuple[int, str]], grids: dict, gt_objects: list[dict], scene_root: Path | None,
                 N: np.ndarray, min_overlap: float) -> tuple[dict, np.ndarray]:
    """Hungarian association of predicted objects (id, class) to changed GT objects by 3D overlap.

    Returns ({pred id: GT index into gt_objects}, overlap (P, G) float64).
    """
    from scipy.optimize import linear_sum_assignment

    ov = np.zeros((len(pred), len(gt_objects)))
    for gi, o in enumerate(gt_objects):
        path = None if scene_root is None else Path(scene_root) / o.get("points", f"gt/points_{o['id']}.npy")
        if path is None or not path.exists():
            continue
        p = np.load(path).astype(np.float64)
        for pi, (i, c) in enumerate(pred):
            T = o.get("T_post") if c == "inserted" else o.get("T_pre")
            if T is None or i not in grids:
                continue
            T = N @ np.asarray(T, np.float64)
            ov[pi, gi] = gt_points_overlap(grids[i], p @ T[:3, :3].T + T[:3, 3])
    match = {}
    if ov.size:
        rows, cols = linear_sum_assignment(-ov)
        match = {pred[r][0]: int(c) for r, c in zip(rows, cols) if ov[r, c] >= min_overlap}
    return match, ov


def detection_gt_masks(root: Path | None, numbers) -> np.ndarray | None:
    """(V, H, W) bool true change masks (move-out | move-in) of the detection frames ``numbers``
    from a synthetic scene folder's ``gt/``; None when the scene has none (captured scenes)."""
    import cv2

    if root is None:
        return None
    out = []
    for n in numbers:
        paths = [Path(root) / "gt" / f"move_{k}_{n:05d}.png" for k in ("out", "in")]
        if not all(p.exists() for p in paths):
            return None
        ms = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
        for p, m in zip(paths, ms):
            if m is None:
                raise InputError(f"{p}: unreadable (expected a 0/255 PNG)")
        if ms[0].shape != ms[1].shape:
            raise InputError(f"{paths[1]}: shape {ms[1].shape} differs from {paths[0]}'s {ms[0].shape}")
        out.append((ms[0] > 0) | (ms[1] > 0))
    return np.stack(out) if out else None


def overlay(image: np.ndarray, pred: np.ndarray, gt: np.ndarray, alpha: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB with TP green, FP red, FN blue blended in."""
    out = image.astype(np.float32).copy()
    for m, col in ((pred & gt, (0, 255, 0)), (pred & ~gt, (255, 0, 0)), (~pred & gt, (0, 0, 255))):
        out[m] = (1 - alpha) * out[m] + alpha * np.asarray(col, np.float32)
    return np.clip(out, 0, 255).astype(np.uint8)


@stage(
    name="evaluate",
    version="3",
    params=EvaluateParams,
    inputs={
        "masks": "project.masks", "gt_masks": "ingest.gt_masks", "gt": "ingest.gt",
        "post_images": "ingest.post_images", "cameras": "refine.cameras", "objects": "refine.objects",
        "grids": "segment3d.grids", "normalization": "sfm.normalization", "synth_scene": "?synth.scene",
        "det_move_out": "change2d.move_out", "det_move_in": "change2d.move_in", "det_masks": "change2d.masks",
    },
    outputs={"metrics": "table", "objects": "table", "summary": "json", "overlays": "dir", "pred_masks": "arrays"},
)
def evaluate(ctx: Ctx, params: EvaluateParams, masks, gt_masks, gt, post_images, cameras, objects, grids,
             normalization, det_move_out, det_move_in, det_masks, synth_scene=None) -> dict:
    import cv2
    import pyarrow as pa

    from gscd.cameras import CameraSet
    from gscd.change.metrics import evaluate_masks, pose_error
    from stages.associate import masks_per_view
    from stages.project import frame_number, read_masks
    from stages.segment3d import read_grids

    cams = CameraSet.from_table(cameras)
    ev = [k for k, s in enumerate(cams.split) if s == "eval"]
    numbers = [frame_number(cams.names[k]) for k in ev]
    move_out, move_in = read_masks(masks, numbers)
    pred = move_out | move_in
    gts = np.asarray(gt_masks) > 0
    summary: dict = {"eval_views": len(ev)}
    rows = {k: [] for k in ("view", "frame", "name", "precision", "recall", "f1", "iou", "tp", "fp", "fn", "tn")}
    if len(gts) == 0:
        ctx.log("ingest.gt_masks is empty: no mask metrics")
    else:
        if gts.shape != pred.shape:
            raise InputError(f"ingest.gt_masks: shape {gts.shape} differs from the predicted masks {pred.shape} "
                             f"({len(ev)} evaluation views)")
        mm = evaluate_masks(list(pred), list(gts))
        for v, s in enumerate(mm.per_view + [mm.pooled]):
            pooled = v == len(ev)
            for key, val in zip(rows, (-1 if pooled else v, -1 if pooled else ev[v], "pooled" if pooled else cams.names[ev[v]],
                                       s.precision, s.recall, s.f1, s.iou, s.tp, s.fp, s.fn, s.tn)):
                rows[key].append(val)
        summary.update({k: round(getattr(mm.pooled, k), 4) for k in ("precision", "recall", "f1", "iou")})
        summary["per_image_mean_f1"] = round(mm.per_image_mean["f1"], 4)
        out_dir = ctx.out_dir("overlays")
        for v, k in enumerate(ev):
            img = overlay(np.asarray(post_images[k]), pred[v], gts[v], params.overlay_alpha)
            cv2.imwrite(str(out_dir / f"overlay_{numbers[v]:05d}.png"), img[..., ::-1])

    d = objects.to_pydict()
    ids = [int(i) for i in d["id"]]
    cls = dict(zip(ids, d["class"]))
    orow = {k: [] for k in ("id", "class", "gt_id", "gt_name", "gt_class", "overlap", "class_correct",
                            "rotation_error_deg", "translation_error_mm",
                            "initial_rotation_error_deg", "initial_translation_error_mm")}
    summary["objects"] = {c: sum(v == c for v in cls.values()) for c in ("moved", "removed", "inserted")}
    gt_objs = [o for o in (gt or {}).get("objects", []) if o.get("change") not in (None, "unchanged")]
    # `?synth.scene` arrives as the synthesised folder (a Path) or, like `scene`, a SceneRef.
    src = synth_scene if synth_scene is not None else ctx.scene
    root = src if isinstance(src, Path) else getattr(src, "path", None)
    det = [k for k, s in enumerate(cams.split) if s == "det"]
    det_gt = detection_gt_masks(root, [frame_number(cams.names[k]) for k in det])
    if det_gt is not None:
        outs = masks_per_view(det_move_out, det_masks, "move_out", len(det))
        ins = masks_per_view(det_move_in, det_masks, "move_in", len(det))
        preds = [np.concatenate([o, i]).any(0) if len(o) + len(i) else np.zeros(g.shape, bool)
                 for o, i, g in zip(outs, ins, det_gt)]
        if any(p.shape != g.shape for p, g in zip(preds, det_gt)):
            raise InputError(f"change2d masks {preds[0].shape} and the scene's gt/move_*.png {det_gt[0].shape} differ in size")
        dm = evaluate_masks(preds, list(det_gt))
        summary["detection_view_iou"] = [round(s.iou, 4) for s in dm.per_view]
        summary["min_detection_view_iou"] = round(min(s.iou for s in dm.per_view), 4)
    if gt_objs:
        N = np.asarray(normalization["norm_from_input"], np.float64)
        gr = read_grids(grids, ids)
        match, ov = associate_gt([(i, cls[i]) for i in ids], gr, gt_objs, root, N, params.min_overlap)
        errors = {"dT": ([], []), "dT_initial": ([], [])}
        for pi, i in enumerate(ids):
            g = match.get(i)
            o = gt_objs[g] if g is not None else None
            errs = []
            for col, (rot, trans) in errors.items():
                r = t = float("nan")
                if (o is not None and cls[i] == "moved" and o["change"] == "moved" and o.get("dT") is not None
                        and col in d):
                    # N is a similarity (scale s), not rigid: a general inverse.
                    dT_in = np.linalg.inv(N) @ np.asarray(d[col][pi], np.float64).reshape(4, 4) @ N
                    e = pose_error(dT_in, np.asarray(o["dT"]), center=np.asarray(o["T_pre"])[:3, 3])
                    r, t = e.rotation_deg, e.center_displacement * 1000.0
                    rot.append(r)
                    trans.append(t)
                errs += [r, t]
            for key, val in zip(orow, (i, cls[i], -1 if o is None else int(o["id"]), "" if o is None else o.get("name", ""),
                                       "" if o is None else o["change"], float(ov[pi, g]) if g is not None else 0.0,
                                       o is not None and o["change"] == cls[i], *errs)):
                orow[key].append(val)
        (rot, trans), (rot0, trans0) = errors["dT"], errors["dT_initial"]
        found = {g for g in match.values()}
        correct = sum(1 for i, g in match.items() if gt_objs[g]["change"] == cls[i])
        summary.update({
            "gt_changed_objects": len(gt_objs), "gt_objects_found": len(found),
            "classification_accuracy": round(correct / len(gt_objs), 4),
            "false_objects": len(ids) - len(match),
            "max_rotation_error_deg": round(max(rot), 3) if rot else None,
            "max_translation_error_mm": round(max(trans), 2) if trans else None,
            "max_initial_rotation_error_deg": round(max(rot0), 3) if rot0 else None,
            "max_initial_translation_error_mm": round(max(trans0), 2) if trans0 else None,
        })
        missed = [o.get("name", o["id"]) for k, o in enumerate(gt_objs) if k not in found]
        if missed:
            summary["missed"] = missed
    for k, v in summary.items():
        ctx.log(f"{k}: {v}")
    return {
        "metrics": pa.table(rows, metadata={"gscd.schema": "gscd.metrics", "gscd.schema_version": "1"}),
        "objects": pa.table(orow),
        "summary": summary,
        "overlays": None,
        "pred_masks": {"move_out": move_out.astype(np.uint8), "move_in": move_in.astype(np.uint8)},
    }
