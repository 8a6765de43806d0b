"""The ingest and synth stages through the engine: outputs, InputError on bad scenes, caching."""

import json

import numpy as np
import pytest

from gscd.engine import run_dag


@pytest.fixture
def workflow(tmp_path):
    p = tmp_path / "wf.toml"
    p.write_text('[workflow]\nstages = ["ingest"]\n')
    return p


class _Ctx:
    def log(self, msg):
        pass


def test_ingest_outputs(tiny_scene):
    from stages.ingest import IngestParams, ingest

    out = ingest(_Ctx(), IngestParams(), tiny_scene)
    assert out["pre_images"].shape == (6, 60, 80, 3) and out["post_images"].shape == (4, 60, 80, 3)
    assert out["gt_masks"].shape == (2, 60, 80) and out["gt_masks"].dtype == np.uint8
    assert out["pre_cameras"].schema.metadata[b"gscd.schema"] == b"gscd.cameras"
    assert out["post_cameras"].column("split").to_pylist() == ["det", "eval", "det", "eval"]
    assert json.dumps(out["gt"]) and out["config"] == {}


def test_ingest_through_engine(tiny_scene, workflow, tmp_path):
    cache = str(tmp_path / "cache")
    res = run_dag(str(tiny_scene), workflow=workflow, cache=cache)
    assert [(r.stage, r.status) for r in res] == [("ingest", "ran")]
    res = run_dag(str(tiny_scene), workflow=workflow, cache=cache)
    assert [(r.stage, r.status) for r in res] == [("ingest", "hit")]


def test_bad_scene_is_input_error_and_not_cached(scene_copy, workflow, tmp_path):
    (scene_copy / "rgb/frame_00002.png").unlink()
    cache = tmp_path / "cache"
    (res,) = run_dag(str(scene_copy), workflow=workflow, cache=str(cache))
    assert res.status == "failed" and res.input_error
    assert res.reason.endswith("rgb/frame_00002.png: image file is missing") and "\n" not in res.reason
    built = [p for p in cache.rglob("manifest.json")] if cache.exists() else []
    assert built == []


def test_synth_scene_toml(tmp_path, workflow, monkeypatch):
    """A scene TOML with [synth] runs synth then ingest; the rerun is all hits."""
    scenes = tmp_path / "wfdir" / "scenes"
    scenes.mkdir(parents=True)
    (scenes / "mini.toml").write_text('[synth]\nseed = 2\nviews_pre = 2\nviews_post = 2\nwidth = 48\nheight = 36\n')
    monkeypatch.setenv("GSCD_WORKFLOWS", str(tmp_path / "wfdir"))
    cache = str(tmp_path / "cache")
    res = run_dag("mini", workflow=workflow, cache=cache)
    assert [(r.stage, r.status) for r in res] == [("synth", "ran"), ("ingest", "ran")]
    res = run_dag("mini", workflow=workflow, cache=cache)
    assert {r.status for r in res} == {"hit"}
