"""The synthetic scene's ground truth is exact: depth, ids, poses, masks, determinism."""

import json

import cv2
import numpy as np
import pytest

from gscd.cameras import backproject_depth, invert_rigid, make_K, project
from gscd.scene import load_scene
from gscd.scene.synth import synthesize
from gscd.scene.synth.meshes import Box, Cylinder
from gscd.scene.synth.render import TinyRenderer



def _shape(js):
    if js["type"] == "box":
        return Box(tuple(js["size"]))
    return Cylinder(js["radius"], js["height"], js["segments"])


def _ids(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_layout_and_transforms(tiny_scene, tiny_args):
    tj = json.loads((tiny_scene / "transforms.json").read_text())
    assert (tj["w"], tj["h"]) == tiny_args["size"] and all(tj[k] == 0 for k in ("k1", "k2", "p1", "p2"))
    assert len(tj["frames"]) == 10
    assert tj["val_filenames"] == ["rgb_new/frame_00001.png", "rgb_new/frame_00003.png"]
    assert tj["train_filenames"][-2:] == ["rgb_new/frame_00000.png", "rgb_new/frame_00002.png"]
    assert sorted(p.name for p in (tiny_scene / "masks_gt").iterdir()) == ["frame_00001.png", "frame_00003.png"]
    gt = json.loads((tiny_scene / "gt/objects.json").read_text())
    changes = sorted(o["change"] for o in gt["objects"])
    assert changes.count("moved") == changes.count("removed") == changes.count("inserted") == 1
    for o in gt["objects"]:
        if o["T_pre"] is not None and o["T_post"] is not None:
            dT = np.array(o["T_post"]) @ invert_rigid(np.array(o["T_pre"]))
            np.testing.assert_allclose(np.array(o["dT"]), dT, atol=1e-12)
        if o["change"] == "unchanged":
            np.testing.assert_allclose(o["T_pre"], o["T_post"], atol=0)
        assert (o["T_pre"] is None) == (o["change"] == "inserted")
        assert (o["T_post"] is None) == (o["change"] == "removed")


def test_depth_backprojects_onto_object_surfaces(tiny_scene):
    """Every object pixel's back-projected GT depth lies within 1 mm of that object's surface."""
    sc = load_scene(tiny_scene)
    objs = {o["id"]: o for o in sc.gt["objects"]}
    checked = 0
    for state, cams in (("pre", sc.pre_cameras), ("post", sc.post_cameras)):
        for i in range(len(cams)):
            depth = np.load(tiny_scene / f"gt/{state}/depth_{i:05d}.npy")
            ids = _ids(tiny_scene / f"gt/{state}/ids_{i:05d}.png")
            assert depth.dtype == np.float32 and depth.shape == ids.shape == (60, 80)
            X = backproject_depth(depth.astype(np.float64), cams.K[i], cams.w2c[i])
            for oid in np.unique(ids[ids > 0]):
                T = np.array(objs[int(oid)][f"T_{state}"])
                p = X[ids == oid] @ invert_rigid(T)[:3, :3].T + invert_rigid(T)[:3, 3]
                d = _shape(objs[int(oid)]["shape"]).surface_distance(p)
                assert d.max() < 1e-3, (state, i, oid, d.max())
                checked += d.size
    assert checked > 500


def test_surface_points_are_on_the_surface(tiny_scene):
    gt = json.loads((tiny_scene / "gt/objects.json").read_text())
    for o in gt["objects"]:
        p = np.load(tiny_scene / o["points"])
        assert p.shape[1] == 3 and len(p) >= 1000
        assert _shape(o["shape"]).surface_distance(p).max() < 1e-9


def test_projection_matches_segmentation_centroids(tmp_path):
    """Fronto-parallel squares (affine image, so the mask centroid is the centre's projection):
    projecting the centre with the written intrinsics agrees with the mask centroid to 0.1 px."""
    from gscd.scene.synth.meshes import _assemble, _quad

    half = 0.15
    quad = _assemble([_quad(np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]),
                            (0, 0, 1, 1), np.array([0, 0, -1.0]))])
    quad.indices = np.concatenate([quad.indices, quad.indices[::-1]])  # both sides
    rng = np.random.default_rng(0)
    W, H = 160, 120
    K = make_K(150.0, 150.0, W / 2, H / 2)
    errs = []
    with TinyRenderer(tmp_path) as r:
        body = r.add_body(quad, np.full((8, 8, 3), 200, np.uint8), None)
        for _ in range(10):
            T = np.eye(4)
            a = rng.uniform(0, np.pi / 2)
            T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
            T[:3, 3] = [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(1.5, 2.5)]
            w2c = np.eye(4)
            r.set_pose(body, T)
            _, _, seg = r.render(K, w2c, W, H)
            ys, xs = np.nonzero(seg == body)
            uv, _ = project(T[None, :3, 3], K, w2c)
            errs.append([xs.mean() + 0.5 - uv[0, 0], ys.mean() + 0.5 - uv[0, 1]])
    errs = np.abs(np.array(errs))
    assert errs.max() < 0.1, errs


def test_gt_masks_follow_the_occlusion_aware_definition(tiny_scene):
    gt = json.loads((tiny_scene / "gt/objects.json").read_text())
    out_ids = [o["id"] for o in gt["objects"] if o["change"] in ("moved", "removed")]
    in_ids = [o["id"] for o in gt["objects"] if o["change"] in ("moved", "inserted")]
    removed = [o["id"] for o in gt["objects"] if o["change"] == "removed"]
    inserted = [o["id"] for o in gt["objects"] if o["change"] == "inserted"]
    sc = load_scene(tiny_scene)
    assert sc.gt_masks.shape == (2, 60, 80)
    for j in range(4):
        ids_pre = _ids(tiny_scene / f"gt/post_in_pre/ids_{j:05d}.png")
        ids_post = _ids(tiny_scene / f"gt/post/ids_{j:05d}.png")
        assert not np.isin(ids_post, removed).any() and not np.isin(ids_pre, inserted).any()
        mo = _ids(tiny_scene / f"gt/move_out_{j:05d}.png") > 0
        mi = _ids(tiny_scene / f"gt/move_in_{j:05d}.png") > 0
        np.testing.assert_array_equal(mo, np.isin(ids_pre, out_ids))
        np.testing.assert_array_equal(mi, np.isin(ids_post, in_ids))
        assert mo.any() or mi.any(), f"post view {j} sees no change"
        if j % 2:
            np.testing.assert_array_equal(sc.gt_masks[j // 2].astype(bool), mo | mi)
    # Pre frames never show the inserted object.
    for i in range(len(sc.pre_cameras)):
        assert not np.isin(_ids(tiny_scene / f"gt/pre/ids_{i:05d}.png"), inserted).any()


def _all_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic(tiny_scene, tiny_args, tmp_path):
    again = synthesize(tmp_path / "again", **tiny_args)
    a, b = _all_bytes(tiny_scene), _all_bytes(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    other = synthesize(tmp_path / "other", **{**tiny_args, "seed": 4})
    assert (other / "rgb/frame_00000.png").read_bytes() != a["rgb/frame_00000.png"]


@pytest.mark.parametrize("scenario, counts", [("swap", {"moved": 2}), ("insert_only", None), ("multi_move", None)])
def test_scenarios(tmp_path, scenario, counts):
    out = synthesize(tmp_path / scenario, seed=1, scenario=scenario, views_pre=1, views_post=2, size=(48, 36))
    objs = json.loads((out / "gt/objects.json").read_text())["objects"]
    ch = [o["change"] for o in objs]
    if scenario == "swap":
        a, b = [o for o in objs if o["change"] == "moved"]
        np.testing.assert_allclose(np.array(a["T_post"])[:2, 3], np.array(b["T_pre"])[:2, 3])
        np.testing.assert_allclose(np.array(b["T_post"])[:2, 3], np.array(a["T_pre"])[:2, 3])
    elif scenario == "insert_only":
        assert set(ch) == {"inserted", "unchanged"}
    else:
        assert ch.count("moved") >= 2 and set(ch) == {"moved", "unchanged"}


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="scenario"):
        synthesize(tmp_path / "a", scenario="nope")
    with pytest.raises(ValueError, match="size"):
        synthesize(tmp_path / "b", size=(8, 8))
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "x").write_text("")
    with pytest.raises(ValueError, match="not empty"):
        synthesize(tmp_path / "c")
