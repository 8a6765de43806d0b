"""End to end: synthetic scene -> scored change masks through the whole DAG (workflows/cd.toml).

The demo scene (`mix`: one moved, one removed, one inserted object; known poses, so SfM runs in
known-pose mode) with every default, in a fresh cache. Asserts real outcomes against the scene's
ground truth: every changed object found with its class, no false object, pooled F1 above a
bound, moved-object pose error bounds, and the two `gscd artifact export` layouts of issue 7.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# The README's main job: the demo scene with every default (~7 min on 2 cores, so slow; the
# fast suite's tests/e2e/test_pipeline_smoke.py runs a small scene). The bounds are below what
# two hosts measured (F1 0.951 / 0.956, the moved box 0.21 deg / 0.9 mm and 0.54 deg / 0.5 mm):
# SfM and training differ across CPU models.
SCENE = "demo"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from gscd.engine import run_dag
    from gscd.engine.artifacts import read_output
    from gscd.engine.store import Store

    cache = str(tmp_path_factory.mktemp("cache"))
    results = run_dag(SCENE, cache=cache)
    failed = [f"{r.stage}: {r.reason}" for r in results if r.status == "failed" or r.input_error]
    assert not failed, failed
    by = {r.stage: r for r in results}
    store = Store(cache)
    return {"cache": cache, "store": store, "by": by,
            "read": lambda stage, name, kind: read_output(store, by[stage].key, name, kind)}


def test_pipeline_scores_and_objects(run):
    s = run["read"]("evaluate", "summary", "json")
    assert s["gt_changed_objects"] == 3
    assert s["gt_objects_found"] == 3, s
    assert s["classification_accuracy"] == 1.0, s
    assert s["false_objects"] == 0, s
    assert s["f1"] > 0.93, s
    assert s["max_rotation_error_deg"] is not None and s["max_rotation_error_deg"] < 1.0, s
    assert s["max_translation_error_mm"] < 5.0, s
    m = run["read"]("evaluate", "metrics", "table").to_pydict()
    assert m["name"][-1] == "pooled" and abs(m["f1"][-1] - s["f1"]) < 1e-3
    # The pooled matrix is the sum of the per-view ones.
    assert m["tp"][-1] == sum(m["tp"][:-1]) and m["fp"][-1] == sum(m["fp"][:-1])


def _export(cache: str, target: str, out: Path) -> None:
    exe = Path(sys.executable).with_name("gscd")
    subprocess.run([str(exe), "artifact", "export", target, str(out), "--cache", cache], check=True,
                   capture_output=True, text=True)


def test_exports(run, tmp_path):
    from gscd.cameras import CameraSet
    from gscd.splat.ply import read_ply

    _export(run["cache"], f"{SCENE}:project", tmp_path / "proj")
    cams = CameraSet.from_table(run["read"]("refine", "cameras", "table"))
    numbers = [int(re.findall(r"\d+", Path(n).stem)[-1]) for n, s in zip(cams.names, cams.split) if s == "eval"]
    expect = {f"masks_new/mask_{n:05d}.png" for n in numbers} | {f"masks_new/mask_new_{n:05d}.png" for n in numbers}
    got = {str(p.relative_to(tmp_path / "proj")) for p in (tmp_path / "proj").rglob("*") if p.is_file()}
    assert got == expect
    import cv2

    img = cv2.imread(str(tmp_path / "proj" / sorted(expect)[0]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and set(np.unique(img)) <= {0, 255}

    _export(run["cache"], f"{SCENE}:segment3d/objects", tmp_path / "objs")
    table = run["read"]("segment3d", "object_table", "table").to_pydict()
    plys = sorted((tmp_path / "objs").glob("*.ply"))
    want = [n for n, c in zip(table["n_gaussians"], table["class"]) if c in ("moved", "removed") and n > 0]
    assert len(plys) == len(want) >= 2
    assert sorted(len(read_ply(p)["means"]) for p in plys) == sorted(want)
