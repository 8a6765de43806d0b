"""The update stage on the toy scene of test_update (hand-made upstream artifacts) and its PLY exporter."""

from __future__ import annotations

import types

import numpy as np
import pyarrow as pa
import torch

from gscd.cameras import CameraSet
from gscd.splat.ply import read_ply
from stages.update import UpdateStageParams, export_updated_ply, update
from test_update import H, W, _render, _toy


def test_update_stage_outputs_and_export(tmp_path):
    t = _toy()
    imgs, _, _ = _render(t["post"], t["w2cs"], t["Ks"])
    imgs = (imgs.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
    n = len(imgs)
    split = ["det", "det", "det", "det", "eval", "eval"]
    cams = CameraSet([f"rgb_new/frame_{i:05d}.png" for i in range(n)], np.full(n, W), np.full(n, H),
                     t["Ks"].double().numpy(), t["w2cs"].double().numpy(), np.ones(n, bool), split, np.zeros((n, 4)))
    obj_idx = np.flatnonzero(t["obj"])
    objects = pa.table({"id": [0], "class": ["moved"], "dT": pa.array([t["dT"].ravel().tolist()], pa.list_(pa.float64(), 16))})
    lo, hi = t["cube"].min(0), t["cube"].max(0)
    grids = {"o0.grid": np.ones((4, 4, 4), np.uint8), "o0.box": np.stack([lo, hi])}
    logs = []
    ctx = types.SimpleNamespace(log=logs.append, progress=lambda it, **kw: it, scene=types.SimpleNamespace(path=None))
    params = UpdateStageParams(iterations=10, refine_every=5, reveal_radius=0.3, resolution_scale=1.0, backend="cpu")
    out = update(ctx, params, t["pre"].to_arrays(), objects, None, grids, {"o0": obj_idx}, cams.to_table(), None, imgs,
                 cams.to_table(), types.SimpleNamespace(path=None))
    m = out["metrics"]
    assert m["n_pretrained"] == len(t["pre"]) and m["n_duplicated"] > 0
    assert len(out["model"]["means"]) == m["n_pretrained"] + m["n_new"]
    # The first n_pretrained rows are the edited pre-trained model: the cube moved by dT, the rest bit-identical.
    means = out["model"]["means"][: m["n_pretrained"]]
    np.testing.assert_array_equal(means[~t["obj"]], t["pre"].means.numpy()[~t["obj"]])
    expect = t["cube"] @ t["dT"][:3, :3].T + t["dT"][:3, 3]
    np.testing.assert_allclose(means[t["obj"]], t["pre"].means.numpy()[t["obj"]] @ t["dT"][:3, :3].T.astype(np.float32)
                               + t["dT"][:3, 3].astype(np.float32), atol=1e-5)
    assert np.abs(np.sort(means[t["obj"]], 0) - np.sort(expect, 0)).max() < 0.05
    assert m["regions"] is None and any("region metrics skipped" in s for s in logs)
    (ply,) = export_updated_ply(out["model"], tmp_path / "updated.ply")
    back = read_ply(ply)
    np.testing.assert_array_equal(back["means"], out["model"]["means"])
