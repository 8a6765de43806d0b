"""Known-answer tests of the reset-plan pose bookkeeping (pick/place, frame un-normalisation)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gscd.apps.reset_plan import (ObjectChange, ResetPlanParams, build_reset_plan, norm_matrix, plan_from_json,
                                  plan_table, plan_to_json, pose_change_to_input)


def _rigid(rng, angle_max=np.pi):
    w = rng.normal(size=3)
    w *= rng.uniform(0.1, angle_max) / np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    th = np.linalg.norm(w)
    R = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-0.5, 0.5, 3)
    return T


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def _case(seed=0):
    """A scene in metres (input frame) with a normalisation and one moved, removed, inserted object."""
    rng = np.random.default_rng(seed)
    s, c = 3.7, np.array([0.4, -1.2, 0.8])
    norm = {"scale": s, "center": c.tolist()}
    N = norm_matrix(norm)
    local = rng.uniform(-0.04, 0.04, (500, 3)) * [1.0, 1.5, 2.5]  # an object ~8 x 12 x 20 cm
    T_pre, T_post = _rigid(rng), _rigid(rng)
    dT_in = T_post @ np.linalg.inv(T_pre)
    pre_in, post_in = _apply(T_pre, local), _apply(T_post, local)
    dT_norm = N @ dT_in @ np.linalg.inv(N)
    objs = [
        ObjectChange(0, "moved", _apply(N, pre_in), dT_norm),
        ObjectChange(1, "removed", _apply(N, pre_in + 0.3)),
        ObjectChange(2, "inserted", _apply(N, post_in - 0.3)),
    ]
    return norm, N, objs, dict(dT_in=dT_in, pre_in=pre_in, post_in=post_in)


def test_norm_matrix_matches_sfm_convention():
    norm, N, _, _ = _case()
    X = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(_apply(N, X), norm["scale"] * (X - np.asarray(norm["center"])))
    # The sfm json carries both forms; they must agree.
    both = dict(norm, norm_from_input=N.tolist())
    np.testing.assert_allclose(norm_matrix(both), N)
    with pytest.raises(ValueError, match="disagrees"):
        norm_matrix(dict(norm, scale=2.0, norm_from_input=N.tolist()))
    with pytest.raises(ValueError, match="scale"):
        norm_matrix({"scale": -1.0, "center": [0, 0, 0]})
    with pytest.raises(ValueError, match="needs"):
        norm_matrix({})


def test_pose_change_to_input_is_the_conjugate():
    norm, N, objs, gt = _case(1)
    dT_in = pose_change_to_input(objs[0].dT, N)
    np.testing.assert_allclose(dT_in, gt["dT_in"], atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        pose_change_to_input(np.diag([2.0, 1, 1, 1]), N)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_pick_to_place_carries_post_points_onto_pre_points(seed):
    norm, N, objs, gt = _case(seed)
    plan = build_reset_plan(objs, norm)
    moved = plan[0]
    assert moved.action == "move_back"
    carried = _apply(moved.pick_to_place, gt["post_in"])
    err = np.linalg.norm(carried - gt["pre_in"], axis=1)
    assert err.mean() <= 5e-3  # the bound (5 mm) ...
    assert err.max() < 1e-9  # ... and in fact exact up to float error
    # The pick grasps the centroid at the new location, top-down (gripper z = -up).
    np.testing.assert_allclose(moved.pick[:3, 3], gt["post_in"].mean(0), atol=1e-12)
    np.testing.assert_allclose(moved.pick[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(moved.pick[:3, :3] @ moved.pick[:3, :3].T, np.eye(3), atol=1e-12)
    # The place is the same grasp carried back: it holds the pre-change centroid.
    np.testing.assert_allclose(moved.place[:3, 3], gt["pre_in"].mean(0), atol=1e-12)
    # Boxes in metres: the target box (old location) contains the pre points, the current one the post points.
    for box, pts in ((moved.box_target, gt["pre_in"]), (moved.box, gt["post_in"])):
        local = (pts - box.center) @ box.rotation
        assert np.all(np.abs(local) <= box.size / 2 + 1e-9)


def test_removed_and_inserted_entries():
    norm, N, objs, gt = _case(4)
    plan = build_reset_plan(objs, norm)
    missing, extra = plan[1], plan[2]
    assert missing.action == "missing" and missing.pick is None and missing.place is None
    np.testing.assert_allclose(missing.box.center, ((gt["pre_in"] + 0.3).min(0) + (gt["pre_in"] + 0.3).max(0)) / 2, atol=1e-12)
    np.testing.assert_allclose(missing.box.size, np.ptp(gt["pre_in"], 0), atol=1e-12)  # metres, not normalised units
    assert extra.action == "extra" and extra.place is None
    np.testing.assert_allclose(extra.pick[:3, 3], (gt["post_in"] - 0.3).mean(0), atol=1e-12)


def test_grasp_orientation_param():
    norm, N, objs, gt = _case(5)
    plan = build_reset_plan(objs, norm, ResetPlanParams(grasp_rpy_deg=(0.0, 0.0, 90.0)))
    np.testing.assert_allclose(plan[0].pick[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # Whatever the grasp, pick-to-place is the inverse pose change.
    np.testing.assert_allclose(plan[0].pick_to_place, np.linalg.inv(gt["dT_in"]), atol=1e-10)
    yawed = build_reset_plan(objs, norm, ResetPlanParams(grasp_yaw_deg=30.0))
    np.testing.assert_allclose(yawed[0].pick[:3, 2], [0, 0, -1], atol=1e-12)


def test_json_and_table_round_trip():
    norm, N, objs, gt = _case(6)
    plan = build_reset_plan(objs, norm)
    doc = json.loads(json.dumps(plan_to_json(plan, norm, scene="case")))
    back = plan_from_json(doc)
    np.testing.assert_allclose(back[0].pick_to_place, plan[0].pick_to_place)
    np.testing.assert_allclose(doc["steps"][0]["pick_to_place"], plan[0].pick_to_place)
    assert [s["action"] for s in doc["steps"]] == ["move_back", "missing", "extra"]
    t = plan_table(plan)
    assert t.num_rows == 3 and t.schema.metadata[b"gscd.schema"] == b"gscd.reset_plan"
    np.testing.assert_allclose(np.reshape(t.column("pick")[0].as_py(), (4, 4)), plan[0].pick)
    assert t.column("place")[1].as_py() is None


def test_bad_inputs_name_the_field():
    norm, N, objs, _ = _case(7)
    with pytest.raises(ValueError, match="class"):
        build_reset_plan([ObjectChange(0, "teleported", objs[0].points)], norm)
    with pytest.raises(ValueError, match="needs its pose change"):
        build_reset_plan([ObjectChange(0, "moved", objs[0].points)], norm)
    with pytest.raises(ValueError, match="points"):
        build_reset_plan([ObjectChange(0, "removed", np.zeros((0, 3)))], norm)


@pytest.fixture(scope="module")
def synth_gt(tmp_path_factory):
    from gscd.scene.synth import synthesize

    out = synthesize(tmp_path_factory.mktemp("synth") / "scene", seed=0, scenario="multi_move", views_pre=2,
                     views_post=2, size=(32, 24))
    return out


def test_synthetic_scene_ground_truth(synth_gt):
    """GT objects of a synthesised scene: the plan built from normalised inputs carries each moved
    object's GT post-change points onto its GT pre-change points (mean error <= 5 mm)."""
    meta = json.loads((synth_gt / "gt/objects.json").read_text())
    norm = {"scale": 2.3, "center": [0.1, -0.2, 0.75]}
    N = norm_matrix(norm)
    objs, truth = [], {}
    for o in meta["objects"]:
        if o["change"] != "moved":
            continue
        local = np.load(synth_gt / o["points"])
        T_pre, T_post = np.asarray(o["T_pre"]), np.asarray(o["T_post"])
        pre, post = _apply(T_pre, local), _apply(T_post, local)
        dT_norm = N @ np.asarray(o["dT"]) @ np.linalg.inv(N)
        objs.append(ObjectChange(o["id"], "moved", _apply(N, pre), dT_norm))
        truth[o["id"]] = (pre, post)
    assert len(objs) >= 2
    for e in build_reset_plan(objs, norm):
        pre, post = truth[e.id]
        err = np.linalg.norm(_apply(e.pick_to_place, post) - pre, axis=1)
        assert err.mean() <= 5e-3, (e.id, err.mean())
