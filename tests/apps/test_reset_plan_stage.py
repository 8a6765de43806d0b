"""The reset_plan stage on hand-made upstream artifacts (known dT, grid and normalisation) and its
JSON exporter."""

from __future__ import annotations

import json
import types

import numpy as np
import pyarrow as pa
import pytest

from gscd.apps.reset_plan import norm_matrix, plan_from_json
from gscd.engine import InputError
from stages.reset_plan import ResetPlanStageParams, export_plan, reset_plan


def _ctx():
    logs = []
    return types.SimpleNamespace(log=logs.append, scene=types.SimpleNamespace(name="toy"), logs=logs)


def _inputs():
    norm = {"scale": 2.0, "center": [0.5, 0.0, 0.7]}
    N = norm_matrix(norm)
    dT_in = np.eye(4)
    c, s = np.cos(0.6), np.sin(0.6)
    dT_in[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    dT_in[:3, 3] = [0.2, -0.1, 0.0]
    dT_norm = N @ dT_in @ np.linalg.inv(N)
    occ = np.zeros((6, 6, 6), np.uint8)
    occ[1:5, 1:5, 1:4] = 1
    objects = pa.table({"id": [0, 1, 2], "class": ["moved", "removed", "inserted"],
                        "dT": pa.array([dT_norm.ravel().tolist(), np.eye(4).ravel().tolist(), np.eye(4).ravel().tolist()],
                                       pa.list_(pa.float64(), 16))})
    grids = {"o0.grid": occ, "o0.box": np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]]),
             "o2.grid": occ, "o2.box": np.array([[0.3, 0.3, 0.0], [0.4, 0.4, 0.1]])}
    return norm, N, dT_in, objects, grids


def test_stage_plan_and_json_export(tmp_path):
    norm, N, dT_in, objects, grids = _inputs()
    ctx = _ctx()
    out = reset_plan(ctx, ResetPlanStageParams(), objects, grids, None, norm)
    table = out["plan"]
    assert table.column("action").to_pylist() == ["move_back", "extra"]  # object 1 has no 3D mask
    assert any("object 1" in m and "no 3D mask" in m for m in ctx.logs)
    (path,) = export_plan(table, tmp_path / "plan.json")
    doc = json.loads(path.read_text())
    assert doc["frame"] == "input" and doc["scene"] == "toy"
    plan = plan_from_json(doc)
    np.testing.assert_allclose(plan[0].pick_to_place, np.linalg.inv(dT_in), atol=1e-10)
    # The object's nodes at the new location, in the input frame, go back to the old ones.
    Ni = np.linalg.inv(N)
    grid_pts = np.argwhere(grids["o0.grid"]) * 0.1 / 5
    old_in = grid_pts @ Ni[:3, :3].T + Ni[:3, 3]
    new_in = old_in @ dT_in[:3, :3].T + dT_in[:3, 3]
    back = new_in @ plan[0].pick_to_place[:3, :3].T + plan[0].pick_to_place[:3, 3]
    assert np.linalg.norm(back - old_in, axis=1).mean() < 1e-9
    np.testing.assert_allclose(plan[0].box.size, [0.06 / 2, 0.06 / 2, 0.04 / 2], atol=1e-12)  # metres = norm / s
    assert (tmp_path / "p.parquet").exists() is False
    export_plan(table, tmp_path / "p.parquet")
    assert (tmp_path / "p.parquet").exists()


def test_stage_uses_refined_poses_and_checks_inputs():
    norm, N, dT_in, objects, grids = _inputs()
    refined = np.eye(4)
    refined[:3, 3] = [0.1, 0.0, 0.0]
    poses = pa.table({"id": [0], "dT": pa.array([refined.ravel().tolist()], pa.list_(pa.float64(), 16))})
    out = reset_plan(_ctx(), ResetPlanStageParams(), objects, grids, poses, norm)
    dT = np.reshape(out["plan"].column("dT")[0].as_py(), (4, 4))
    np.testing.assert_allclose(dT[:3, 3], [0.05, 0, 0], atol=1e-12)  # 0.1 normalised units = 5 cm
    with pytest.raises(InputError, match="o0.box"):
        reset_plan(_ctx(), ResetPlanStageParams(), objects, {"o0.grid": grids["o0.grid"]}, None, norm)
    with pytest.raises(InputError, match="pair.objects"):
        reset_plan(_ctx(), ResetPlanStageParams(), objects.drop_columns(["dT"]), grids, None, norm)
    with pytest.raises(InputError, match="normalization"):
        reset_plan(_ctx(), ResetPlanStageParams(), objects, grids, None, {"scale": 0})
