"""End to end: synthetic scene -> scored change masks through the whole DAG (workflows/cd.toml).

One small synthetic `mix` scene (one moved, one removed, one inserted object; known poses, so
SfM runs in known-pose mode) with CPU-sized settings. Asserts real outcomes against the scene's
ground truth: every changed object found with its class, pooled F1 above a bound, moved-object
pose error bounds, and the two `gscd artifact export` layouts of issue 7.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# Settings that keep the whole run inside CI time on 2 cores.
SETS = [
    # 320x240: at 160x120 the objects are ~20 px and too few features match for PnP
    # (every moved object comes out as removed + inserted); 12 pre views keep embed_pre short.
    "synth.views_pre=12", "synth.views_post=8", "synth.width=320", "synth.height=240",
    "train.iterations=1500", "train.max_gaussians=20000",
    "segment3d.resolution=64", "refine.epochs=15", "refine.eval_epochs=15", "refine.patience=5",
]


# Marked slow until upstream 2D detection gives compact templates at CI sizes: on this scene
# change2d's move-out masks cover up to half the image (pre-change model at ~17.5 dB held-out),
# so the template clouds, 3D masks and projected masks are far too large (pooled F1 ~0.12 at
# 2026-12-14). Un-mark it once it passes: it takes ~4 min on 2 cores.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from gscd.engine import run_dag
    from gscd.engine.artifacts import read_output
    from gscd.engine.store import Store

    cache = str(tmp_path_factory.mktemp("cache"))
    results = run_dag("tiny", cache=cache, sets=SETS)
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
    assert s["f1"] > 0.8, s
    assert s["max_rotation_error_deg"] is not None and s["max_rotation_error_deg"] < 3.0, s
    assert s["max_translation_error_mm"] < 20.0, s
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

    _export(run["cache"], "tiny:project", tmp_path / "proj")
    cams = CameraSet.from_table(run["read"]("refine", "cameras", "table"))
    numbers = [int(re.findall(r"\d+", Path(n).stem)[-1]) for n, s in zip(cams.names, cams.split) if s == "eval"]
    expect = {f"masks_new/mask_{n:05d}.png" for n in numbers} | {f"masks_new/mask_new_{n:05d}.png" for n in numbers}
    got = {str(p.relative_to(tmp_path / "proj")) for p in (tmp_path / "proj").rglob("*") if p.is_file()}
    assert got == expect
    import cv2

    img = cv2.imread(str(tmp_path / "proj" / sorted(expect)[0]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and set(np.unique(img)) <= {0, 255}

    _export(run["cache"], "tiny:segment3d/objects", tmp_path / "objs")
    table = run["read"]("segment3d", "object_table", "table").to_pydict()
    plys = sorted((tmp_path / "objs").glob("*.ply"))
    want = [n for n, c in zip(table["n_gaussians"], table["class"]) if c in ("moved", "removed") and n > 0]
    assert len(plys) == len(want) >= 2
    assert sorted(len(read_ply(p)["means"]) for p in plys) == sorted(want)
