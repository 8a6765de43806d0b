"""End to end in CI time: the whole DAG on the smallest synthetic scene, checking what holds
whatever the detection quality: every stage runs, reruns are cache hits, a threshold change
reruns only its stage and those below, the 3DGS-CD mask layout, and that `evaluate`'s pooled
confusion matrix is exactly the one recomputed here from the exported masks and the ground
truth. (The accuracy targets are asserted by the slow `test_pipeline.py`.)
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# Smallest settings that still exercise every stage (known poses: SfM triangulates).
SETS = [
    "synth.views_pre=8", "synth.views_post=4", "synth.width=160", "synth.height=120",
    "train.iterations=150", "train.max_gaussians=8000",
    "segment3d.resolution=32", "refine.epochs=3", "refine.eval_epochs=3", "refine.patience=2",
]
UPSTREAM_OF_CHANGE2D = {"synth", "ingest", "sfm", "train", "localize", "render_post", "embed_pre", "render_pre"}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from gscd.engine import run_dag

    cache = str(tmp_path_factory.mktemp("cache"))
    results = run_dag("tiny", cache=cache, sets=SETS)
    return cache, results


def _read(cache, results, stage, name, kind):
    from gscd.engine.artifacts import read_output
    from gscd.engine.store import Store

    key = next(r.key for r in results if r.stage == stage)
    return read_output(Store(cache), key, name, kind)


def test_every_stage_runs_and_rerun_hits(run):
    from gscd.engine import run_dag

    cache, results = run
    status = {r.stage: (r.status, r.reason) for r in results}
    assert all(s == "ran" for s, _ in status.values()), status
    assert {"synth", "ingest", "sfm", "train", "localize", "render_post", "embed_pre", "render_pre", "change2d",
            "associate", "classify", "segment3d", "refine", "project", "evaluate", "reset_plan"} <= set(status)
    again = run_dag("tiny", cache=cache, sets=SETS)
    assert {r.stage: r.status for r in again} == {r.stage: "hit" for r in results}
    assert [r.key for r in again] == [r.key for r in results]


def test_exported_masks_layout_and_pooled_metrics_recomputed(run, tmp_path):
    import cv2

    from gscd.cameras import CameraSet

    cache, results = run
    out = tmp_path / "proj"
    exe = Path(sys.executable).with_name("gscd")
    subprocess.run([str(exe), "artifact", "export", "tiny:project", str(out), "--cache", cache], check=True,
                   capture_output=True, text=True)
    cams = CameraSet.from_table(_read(cache, results, "ingest", "post_cameras", "table"))
    numbers = [int(re.findall(r"\d+", Path(n).stem)[-1]) for n, s in zip(cams.names, cams.split) if s == "eval"]
    assert numbers, "the scene has evaluation views"
    expect = {f"masks_new/mask_{n:05d}.png" for n in numbers} | {f"masks_new/mask_new_{n:05d}.png" for n in numbers}
    assert {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()} == expect

    gt = np.asarray(_read(cache, results, "ingest", "gt_masks", "array")) > 0
    assert gt.shape[0] == len(numbers) and gt.any()
    tp = fp = fn = 0
    for i, n in enumerate(numbers):
        move_out = cv2.imread(str(out / f"masks_new/mask_{n:05d}.png"), cv2.IMREAD_UNCHANGED)
        move_in = cv2.imread(str(out / f"masks_new/mask_new_{n:05d}.png"), cv2.IMREAD_UNCHANGED)
        assert move_out.dtype == np.uint8 and set(np.unique(move_out)) <= {0, 255}
        pred = (move_out > 0) | (move_in > 0)
        tp += int((pred & gt[i]).sum())
        fp += int((pred & ~gt[i]).sum())
        fn += int((~pred & gt[i]).sum())
    m = _read(cache, results, "evaluate", "metrics", "table").to_pydict()
    assert m["name"][-1] == "pooled"
    assert (m["tp"][-1], m["fp"][-1], m["fn"][-1]) == (tp, fp, fn)
    summary = _read(cache, results, "evaluate", "summary", "json")
    assert summary["gt_changed_objects"] == 3  # the mix scenario: one moved, one removed, one inserted

    # change2d's masks at the detection views against the synthetic scene's gt/move_*.png.
    from stages.associate import masks_per_view

    scene = Path(_read(cache, results, "synth", "scene", "dir"))
    det = [int(re.findall(r"\d+", Path(n).stem)[-1]) for n, s in zip(cams.names, cams.split) if s == "det"]
    table = _read(cache, results, "change2d", "masks", "table")
    ious = []
    for v, n in enumerate(det):
        pred = np.zeros(gt.shape[1:], bool)
        for kind in ("move_out", "move_in"):
            ms = masks_per_view(_read(cache, results, "change2d", kind, "array"), table, kind, len(det))[v]
            pred |= ms.any(0) if len(ms) else False
        true = (cv2.imread(str(scene / f"gt/move_out_{n:05d}.png"), 0) > 0) | (cv2.imread(str(scene / f"gt/move_in_{n:05d}.png"), 0) > 0)
        ious.append((pred & true).sum() / max((pred | true).sum(), 1))
    assert summary["detection_view_iou"] == pytest.approx(ious, abs=1e-3)
    assert summary["min_detection_view_iou"] == pytest.approx(min(ious), abs=1e-3)
    if tp + fp:
        assert summary["precision"] == pytest.approx(tp / (tp + fp), abs=1e-3)


def test_threshold_change_reruns_only_downstream(run):
    from gscd.engine import run_dag

    # Runs last: it moves the refs that `gscd artifact export tiny:...` follows.
    cache, _ = run
    res = run_dag("tiny", cache=cache, sets=SETS + ["change2d.score_threshold=0.97"])
    st = {r.stage: r.status for r in res}
    assert all(st[s] == "hit" for s in UPSTREAM_OF_CHANGE2D), st
    assert st["change2d"] == "ran"
    assert "param score_threshold" in next(r.reason for r in res if r.stage == "change2d")
