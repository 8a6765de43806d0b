"""A 3DGS-CD-layout scene folder (with the authors' configs.json) through the whole DAG to
`evaluate`, then again with `train.source` pointing at a 3DGS PLY of the first run's model:
the import publishes the identical model, so every rendering stage below is a cache hit
(identical renders), and the configs.json values are the params the stages ran with."""

from __future__ import annotations

import json

import numpy as np

from gscd.engine import run_dag
from gscd.engine.artifacts import read_output
from gscd.engine.store import Store

SETS = ["train.iterations=120", "train.max_gaussians=6000", "refine.eval_epochs=2"]
CONFIGS = {"sam_threshold": 0.9, "voxel_dim": 24, "pose_refine_epochs": 2, "pose_refine_patience": 1,
           "area_threshold": 0.012}


def test_3dgscd_folder_to_evaluate_and_ply_reuse(tmp_path):
    from gscd.scene.synth import synthesize
    from gscd.splat.ply import write_ply

    scene = synthesize(tmp_path / "bench", seed=2, scenario="mix", views_pre=8, views_post=4, size=(160, 120))
    (scene / "configs.json").write_text(json.dumps(CONFIGS))
    cache = str(tmp_path / "cache")
    first = run_dag(str(scene), cache=cache, sets=SETS)
    st = {r.stage: r.status for r in first}
    assert st.get("evaluate") == "ran" and "failed" not in st.values(), [(r.stage, r.reason) for r in first]

    store = Store(cache)
    by = {r.stage: r for r in first}
    params = {s: store.manifest(by[s].key)["params"] for s in ("change2d", "segment3d", "refine")}
    assert params["change2d"]["score_threshold"] == 0.9 and params["change2d"]["min_area_frac"] == 0.012
    assert params["segment3d"]["resolution"] == 24 and params["segment3d"]["min_score"] == 0.9
    assert params["refine"]["epochs"] == 2 and params["refine"]["patience"] == 1

    model = {k: np.asarray(v) for k, v in read_output(store, by["train"].key, "model", "arrays").items()}
    ply = write_ply(scene / "pretrained.ply", model)
    second = run_dag(str(scene), cache=cache, sets=SETS + [f"train.source={ply.name}"])
    st2 = {r.stage: r.status for r in second}
    assert st2["train"] == "ran" and st2["evaluate"] in ("hit", "ran")
    by2 = {r.stage: r for r in second}
    imported = read_output(store, by2["train"].key, "model", "arrays")
    for k, a in model.items():
        np.testing.assert_array_equal(np.asarray(imported[k]), a)
    # Same model bytes -> same output digest -> the renders below are reused, i.e. identical.
    assert st2["render_post"] == "hit" and by2["render_post"].key == by["render_post"].key
