"""Known-answer tests of the helpers of stages segment3d / refine / project / evaluate (fast)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from gscd.cameras import CameraSet, make_K
from gscd.change.voxels import VoxelGrid


def cube_grid(center, half=0.1, res=12) -> VoxelGrid:
    c = np.asarray(center, float)
    return VoxelGrid(np.ones((res, res, res), bool), c - half, c + half)


def test_frame_number_and_mask_roundtrip(tmp_path):
    import cv2

    from stages.project import frame_number, read_masks

    assert frame_number("rgb_new/frame_00007.png") == 7
    (tmp_path / "masks_new").mkdir()
    a = np.zeros((4, 5), np.uint8)
    a[1, 2] = 255
    cv2.imwrite(str(tmp_path / "masks_new/mask_00007.png"), a)
    cv2.imwrite(str(tmp_path / "masks_new/mask_new_00007.png"), 255 - a)
    out, new = read_masks(tmp_path, [7])
    assert out.shape == (1, 4, 5) and out.sum() == 1 and out[0, 1, 2] and new.sum() == 19


def test_inserted_mask_drops_occluded_pixels():
    from stages.project import ProjectStageParams, inserted_mask

    K = make_K(100.0, 100.0, 32.0, 32.0)
    w2c = np.eye(4)
    g = cube_grid([0, 0, 2.0])  # an inserted cube 2 units in front of the camera
    far = np.full((64, 64), 5.0, np.float32)
    free = inserted_mask(g, K, w2c, 64, 64, far, ProjectStageParams())
    assert free.sum() > 50
    # An occluder at depth 1 over the left half hides exactly those pixels.
    depth = far.copy()
    depth[:, :32] = 1.0
    hidden = inserted_mask(g, K, w2c, 64, 64, depth, ProjectStageParams())
    assert not hidden[:, :32].any() and (hidden[:, 32:] == free[:, 32:]).all()


def test_ignore_masks_cover_old_location():
    from stages.refine import ignore_masks

    K = make_K(100.0, 100.0, 32.0, 32.0)
    cams = CameraSet(["a.png"], [64], [64], K[None], np.eye(4)[None], [True], ["det"])
    m = ignore_masks({0: cube_grid([0, 0, 2.0]), 1: cube_grid([5, 0, 2.0])}, {0: "moved", 1: "removed"}, cams, 0)
    assert m.shape == (1, 64, 64)
    # Cube 0 spans +-0.1 at z in [1.9, 2.1]: about +-5.3 px around the centre pixel (32, 32).
    assert m[0, 32, 32] and m[0, 28:37, 28:37].all() and not m[0, :20].any()


def test_ignore_masks_keep_the_pixels_a_moved_object_now_covers():
    """Object 0 moved onto the place of object 1 (removed): its footprint there, rendered from
    its Gaussians at the new pose and eroded, stays in the loss; the rest of the old places and
    an inserted object's region stay ignored."""
    import torch

    from gscd.splat.model import Gaussians, rgb_to_sh_dc
    from stages.refine import ignore_masks, moved_footprints

    K = make_K(100.0, 100.0, 32.0, 32.0)
    cams = CameraSet(["a.png"], [64], [64], K[None], np.eye(4)[None], [True], ["det"])
    grids = {0: cube_grid([-0.5, 0, 2.0]), 1: cube_grid([0.3, 0, 2.0], half=0.2), 2: cube_grid([0, 0.6, 2.0])}
    cls = {0: "moved", 1: "removed", 2: "inserted"}
    u = np.linspace(-0.08, 0.08, 9)
    pts = np.stack(np.meshgrid(u, u, [0.0], indexing="ij"), -1).reshape(-1, 3) + [-0.5, 0, 1.9]  # object 0's front face
    n = len(pts)
    g = Gaussians(torch.tensor(pts, dtype=torch.float32), torch.tensor(np.tile([1.0, 0, 0, 0], (n, 1)), dtype=torch.float32),
                  torch.full((n, 3), float(np.log(0.02))), torch.full((n,), 6.0),
                  rgb_to_sh_dc(torch.full((n, 3), 0.5))[:, None, :])
    dT = np.eye(4)
    dT[0, 3] = 0.8  # onto object 1's old place
    shown = moved_footprints(g, [np.ones(n, bool)], dT[None], cams, 1, backend="torch")
    assert shown[0, 32, 47] and not shown[0, 32, 5:20].any()  # the face now at x = 0.3: column 47.8
    plain = ignore_masks(grids, cls, cams, 1)
    kept = ignore_masks(grids, cls, cams, 1, shown)
    assert (kept <= plain).all() and not (kept & shown).any()
    assert (plain & ~kept).sum() == (plain & shown).sum() > 30
    inserted = ignore_masks({2: grids[2]}, cls, cams, 1)
    assert (kept >= inserted).all()  # the inserted region stays ignored
    assert kept[0, 32, 7]  # object 0's own old place (nothing moved there)


def test_associate_gt_by_overlap(tmp_path):
    from stages.evaluate import associate_gt

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (200, 3))
    np.save(tmp_path / "p1.npy", pts)
    np.save(tmp_path / "p2.npy", pts)
    T1, T2 = np.eye(4), np.eye(4)
    T1[:3, 3] = [1, 0, 0]
    T2[:3, 3] = [0, 1, 0]
    gt = [{"id": 1, "change": "removed", "T_pre": T1.tolist(), "points": "p1.npy"},
          {"id": 2, "change": "inserted", "T_pre": None, "T_post": T2.tolist(), "points": "p2.npy"}]
    # Normalisation X_norm = 2 (X - c), c = (0, 0, 1).
    N = np.diag([2.0, 2.0, 2.0, 1.0])
    N[:3, 3] = -2.0 * np.array([0, 0, 1.0])
    grids = {7: cube_grid(N[:3, :3] @ [0, 1, 0] + N[:3, 3], 0.15), 3: cube_grid(N[:3, :3] @ [1, 0, 0] + N[:3, 3], 0.15)}
    match, ov = associate_gt([(3, "removed"), (7, "inserted")], grids, gt, tmp_path, N, 0.2)
    assert match == {3: 0, 7: 1}
    assert ov[0, 0] == pytest.approx(1.0) and ov[1, 1] == pytest.approx(1.0) and ov[0, 1] == 0 and ov[1, 0] == 0


def test_overlay_colours():
    from stages.evaluate import overlay

    img = np.zeros((2, 2, 3), np.uint8)
    pred = np.array([[1, 1], [0, 0]], bool)
    gt = np.array([[1, 0], [1, 0]], bool)
    o = overlay(img, pred, gt, 1.0)
    assert o[0, 0].tolist() == [0, 255, 0] and o[0, 1].tolist() == [255, 0, 0]
    assert o[1, 0].tolist() == [0, 0, 255] and o[1, 1].tolist() == [0, 0, 0]


def test_detection_gt_masks_union_and_missing(tmp_path):
    import cv2

    from gscd.engine import InputError
    from stages.evaluate import detection_gt_masks

    (tmp_path / "gt").mkdir()
    out, new = np.zeros((3, 4), np.uint8), np.zeros((3, 4), np.uint8)
    out[0, 0], new[2, 3] = 255, 255
    for n in (0, 2):
        cv2.imwrite(str(tmp_path / f"gt/move_out_{n:05d}.png"), out)
        cv2.imwrite(str(tmp_path / f"gt/move_in_{n:05d}.png"), new)
    m = detection_gt_masks(tmp_path, [0, 2])
    assert m.shape == (2, 3, 4) and m.sum() == 4 and m[1, 0, 0] and m[1, 2, 3]
    assert detection_gt_masks(tmp_path, [0, 4]) is None  # a frame without ground truth
    assert detection_gt_masks(None, [0]) is None
    cv2.imwrite(str(tmp_path / "gt/move_in_00002.png"), np.zeros((5, 4), np.uint8))
    with pytest.raises(InputError, match="move_in_00002.png"):
        detection_gt_masks(tmp_path, [2])


def test_scene_box_is_robust():
    from stages.segment3d import scene_box

    xyz = np.random.default_rng(0).uniform(0, 1, (1000, 3))
    xyz[0] = 100.0  # an outlier does not blow up the box
    lo, hi = scene_box(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}), 1.0)
    assert np.all(lo < 0.05) and np.all(hi > 0.95) and np.all(hi < 1.2)


def _gaussian_arrays(means, scales, opacities, rgb=0.5):
    """Model arrays (render_views' input) of isotropic Gaussians with a flat colour."""
    n = len(means)
    op = np.asarray(opacities, np.float64)
    return {
        "means": np.asarray(means, np.float32),
        "quats": np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1)),
        "log_scales": np.log(np.repeat(np.asarray(scales, np.float32)[:, None], 3, 1)),
        "logit_opacities": np.log(op / (1 - op)).astype(np.float32),
        "sh": np.full((n, 1, 3), (rgb - 0.5) / 0.28209479, np.float32),
    }


def test_render_views_depth_leaves_out_large_faint_gaussians():
    from stages.render_post import RenderPostParams, render_views

    # A wall of small opaque Gaussians at z = 1 and one huge faint Gaussian at z = 0.3 in front
    # of the camera: it covers the whole view at alpha ~0.1 and pulls the expected depth in.
    xs = np.linspace(-0.6, 0.6, 25)
    wall = np.array([[x, y, 1.0] for x in xs for y in xs])
    means = np.concatenate([wall, [[0.0, 0.0, 0.3]]])
    scales = np.concatenate([np.full(len(wall), 0.03), [0.5]])
    opac = np.concatenate([np.full(len(wall), 0.95), [0.1]])
    arrays = _gaussian_arrays(means, scales, opac)
    K = make_K(40.0, 40.0, 16.0, 16.0)
    cams = CameraSet(["a.png"], [32], [32], K[None], np.eye(4)[None], [True], ["det"])
    _, all_depth, alpha = render_views(arrays, cams, RenderPostParams(depth_max_scale=None))
    # Scene scale 1: the 0.5-sized Gaussian is above 0.1 x 1, the wall's 0.03 below.
    _, depth, alpha2 = render_views(arrays, cams, RenderPostParams(depth_max_scale=0.1), scene_scale=1.0)
    c = all_depth[0, 12:20, 12:20]
    assert c.max() < 0.96  # biased towards the camera
    assert np.abs(depth[0, 12:20, 12:20] - 1.0).max() < 0.01
    np.testing.assert_array_equal(alpha, alpha2)  # alpha is still the whole model's
    with pytest.raises(ValueError, match="scene scale"):
        render_views(arrays, cams, RenderPostParams(depth_max_scale=0.1))


def test_depth_without_the_gone_objects_shows_what_is_behind_them():
    from stages.render_post import depth_without

    # A wall at z = 1 and, in front of its centre, a small object at z = 0.5 that has gone.
    xs = np.linspace(-0.6, 0.6, 25)
    wall = np.array([[x, y, 1.0] for x in xs for y in xs])
    obj = np.array([[x, y, 0.5] for x in np.linspace(-0.05, 0.05, 5) for y in np.linspace(-0.05, 0.05, 5)])
    arrays = _gaussian_arrays(np.concatenate([wall, obj]), np.full(len(wall) + len(obj), 0.03),
                              np.full(len(wall) + len(obj), 0.95))
    K = make_K(40.0, 40.0, 16.0, 16.0)
    cams = CameraSet(["a.png"], [32], [32], K[None], np.eye(4)[None], [True], ["det"])
    with_obj = depth_without(arrays, np.zeros(0, np.int64), cams, "auto", 0.1, 1.0)
    without = depth_without(arrays, np.arange(len(wall), len(wall) + len(obj)), cams, "auto", 0.1, 1.0)
    assert with_obj[0, 15:17, 15:17].max() < 0.6  # the object's front
    assert np.abs(without[0, 12:20, 12:20] - 1.0).max() < 0.01  # the wall behind it


def test_member_weights_are_the_share_the_members_explain():
    from gscd.splat.model import Gaussians
    from stages.project import member_weights

    # A wall at z = 1, an object (a patch of Gaussians) at z = 0.5 in front of its centre, and an
    # occluder patch at z = 0.3 over the object's left part (image columns 0-12 of its 4-28).
    xs = np.linspace(-0.6, 0.6, 25)
    wall = np.array([[x, y, 1.0] for x in xs for y in xs])
    patch = np.linspace(-0.06, 0.06, 13)
    obj = np.array([[x, y, 0.5] for x in patch for y in patch])
    occ = np.array([[x, y, 0.3] for x in np.linspace(-0.06, -0.012, 10) for y in np.linspace(-0.06, 0.06, 25)])
    means = np.concatenate([wall, obj, occ])
    n = len(means)
    scales = np.concatenate([np.full(len(wall), 0.03), np.full(len(obj), 0.006), np.full(len(occ), 0.004)])
    g = Gaussians.from_arrays(_gaussian_arrays(means, scales, np.full(n, 0.95)))
    members = np.zeros(n, bool)
    members[len(wall):len(wall) + len(obj)] = True
    K = make_K(100.0, 100.0, 16.0, 16.0)
    cams = CameraSet(["a.png"], [32], [32], K[None], np.eye(4)[None], [True], ["eval"])
    w = member_weights(g, members, cams)
    assert w.shape == (1, 32, 32)
    # Object pixels right of the occluder: explained by the object; left: by the occluder.
    assert w[0, 10:22, 18:26].min() > 0.8
    assert w[0, 10:22, 4:10].max() < 0.2
    assert w[0, :, :3].max() < 0.05  # the wall
    assert not member_weights(g, np.zeros(n, bool), cams).any()


def test_pre_view_depths_reads_the_posed_rows_of_render_pre():
    from gscd.engine import InputError
    from stages.render_pre import pre_view_depths

    stored = (np.arange(4)[:, None, None] + np.zeros((4, 3, 5))).astype(np.float64)  # row i holds i
    maps = pre_view_depths(stored, 4, (3, 5), np.array([1, 3]))
    assert len(maps) == 2 and maps[1].dtype == np.float32 and (maps[0] == 1).all() and (maps[1] == 3).all()
    with pytest.raises(InputError, match=r"render_pre.depth has shape \(4, 3, 5\); expected \(5, 3, 5\)"):
        pre_view_depths(stored, 5, (3, 5), np.array([1]))


def test_check_ranges_reads_intervals_bounds_and_or_none():
    from dataclasses import dataclass

    from gscd.engine import InputError
    from stages import check_ranges

    @dataclass
    class P:
        a: float = 0.5
        b: int = 2
        c: float | None = None

    rules = {"a": "in (0, 1]", "b": ">= 2 nodes", "c": "in [0, 1) or None"}
    check_ranges("s", P(), rules)
    check_ranges("s", P(a=1.0, c=0.0), rules)
    for bad, match in [({"a": 0.0}, r"s\.a: 0\.0; expected in \(0, 1\]"), ({"a": 1.5}, "s.a"),
                       ({"b": 1}, "s.b: 1; expected >= 2 nodes"), ({"c": 1.0}, r"s\.c: 1\.0; expected in \[0, 1\) or None")]:
        with pytest.raises(InputError, match=match):
            check_ranges("s", P(**bad), rules)
    with pytest.raises(InputError, match="s.a: None"):  # None passes only where the rule says so
        check_ranges("s", P(a=None), rules)
    with pytest.raises(ValueError, match="neither an interval nor a bound"):
        check_ranges("s", P(), {"a": "odd"})
