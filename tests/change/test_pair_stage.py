"""The `pair` stage on a small Gaussian scene with a known move: a box of Gaussians, classified as
removed at its old place and inserted at its new one, is found to be one moved object."""

import numpy as np
import pyarrow as pa
import pytest
import torch

from cd2_geometry import box_corners, look_at_w2c, orbit_cameras
from gscd.cameras import CameraSet, make_K
from gscd.change.classify import ChangedObject, objects_table
from gscd.change.metrics import pose_error
from gscd.change.pairing import rotation
from gscd.change.voxels import expand_box, grid_nodes
from gscd.splat.model import Gaussians, render, rgb_to_sh_dc

torch.set_num_threads(1)
W, H = 96, 72
LO, HI = np.array([-0.15, -0.075, 0.0]), np.array([0.15, 0.075, 0.2])


class _Ctx:
    def progress(self, it, total=None, desc=""):
        return it

    def log(self, msg):
        pass


def _box_surface(n_side=7):
    u = np.linspace(0, 1, n_side)
    pts = []
    for a in range(3):
        for side in (0, 1):
            b, c = [i for i in range(3) if i != a]
            uu, vv = np.meshgrid(u, u)
            p = np.zeros((uu.size, 3))
            p[:, a] = LO[a] if side == 0 else HI[a]
            p[:, b] = LO[b] + uu.ravel() * (HI[b] - LO[b])
            p[:, c] = LO[c] + vv.ravel() * (HI[c] - LO[c])
            pts.append(p)
    return np.unique(np.round(np.concatenate(pts), 6), axis=0)


def _gaussians(means, scale, rgb):
    N = len(means)
    return Gaussians(torch.tensor(means, dtype=torch.float32), torch.tensor(np.tile([1.0, 0, 0, 0], (N, 1)), dtype=torch.float32),
                     torch.full((N, 3), float(np.log(scale))), torch.full((N,), 4.0),
                     rgb_to_sh_dc(torch.tensor(rgb, dtype=torch.float32))[:, None, :])


def _cat(a, b):
    return Gaussians(*(torch.cat([getattr(a, k), getattr(b, k)]) for k in ("means", "quats", "log_scales", "logit_opacities", "sh")))


def _render(g, w2cs, Ks):
    with torch.no_grad():
        out, alpha, _ = render(g, torch.tensor(w2cs, dtype=torch.float32), torch.tensor(Ks, dtype=torch.float32), W, H,
                               backgrounds=torch.zeros(len(w2cs), 3), backend="torch")
    return out[..., :3].clamp(0, 1).numpy(), alpha[..., 0].numpy()


def _pre_renders(g, w2cs, Ks):
    """render_post's rgb (uint8) and z-depth of the pre-change model ``g`` at the views."""
    with torch.no_grad():
        out, _, _ = render(g, torch.tensor(w2cs, dtype=torch.float32), torch.tensor(Ks, dtype=torch.float32), W, H,
                           backgrounds=torch.zeros(len(w2cs), 3), render_mode="RGB+ED", backend="torch")
    return np.round(out[..., :3].clamp(0, 1).numpy() * 255).astype(np.uint8), out[..., 3].numpy()


def _inputs(same_object=True):
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.linspace(-1, 1, 18), np.linspace(-1, 1, 18))
    floor = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    box = _box_surface()
    g_floor = _gaussians(floor, 0.07, rng.uniform(0.1, 0.9, (len(floor), 3)))
    box_rgb = rng.uniform(0.0, 1.0, (len(box), 3))
    g_box = _gaussians(box, 0.025, box_rgb)
    model = _cat(g_floor, g_box)
    dT = np.eye(4)
    dT[:3, :3] = rotation([0, 0, 1], np.radians(40.0))
    dT[:3, 3] = [0.45, -0.3, 0.0]
    new_rgb = box_rgb if same_object else rng.uniform(0.0, 1.0, (len(box), 3))
    moved_box = _gaussians(box @ dT[:3, :3].T + dT[:3, 3], 0.025, new_rgb)
    # Three detection views around the new place, one evaluation view.
    eyes = [(1.5, -0.5, 1.0), (0.2, -1.5, 1.1), (0.9, 0.8, 1.0), (-0.5, -1.0, 1.2)]
    w2cs = np.stack([look_at_w2c(e, dT[:3, 3] + [0, 0, 0.1]) for e in eyes])
    Ks = np.repeat(make_K(80.0, 80.0, W / 2, H / 2)[None], len(eyes), 0)
    post_rgb, _ = _render(_cat(g_floor, moved_box), w2cs, Ks)
    _, alpha = _render(moved_box, w2cs, Ks)
    post = np.round(post_rgb * 255).astype(np.uint8)
    cams = CameraSet([f"rgb_new/frame_{i:05d}.png" for i in range(4)], [W] * 4, [H] * 4, list(Ks), list(w2cs),
                     [True] * 4, split=["det", "det", "det", "eval"])
    move_in = (alpha[:3] > 0.5).astype(np.uint8)
    masks = pa.table({"index": [0, 1, 2], "view": [0, 1, 2], "kind": ["move_in"] * 3})
    objects = objects_table([ChangedObject("removed", np.eye(4), 0, [0, 1, 2], 0, -1, -1),
                             ChangedObject("inserted", np.eye(4), 0, [0, 1, 2], -1, 0, -1)])
    blo, bhi = expand_box(LO, HI, 1.8)
    nodes = grid_nodes(blo, bhi, 30)
    grids = {"o0.grid": np.all((nodes >= LO) & (nodes <= HI), -1).astype(np.uint8), "o0.box": np.stack([blo, bhi])}
    # The inserted object's hull: the box around the moved box (segment3d gives inserted objects
    # a grid in the post-change frame).
    moved_c = box_corners(LO, HI) @ dT[:3, :3].T + dT[:3, 3]
    nlo, nhi = expand_box(moved_c.min(0), moved_c.max(0), 1.8)
    nn = grid_nodes(nlo, nhi, 30)
    grids["o1.grid"] = np.all((nn >= moved_c.min(0)) & (nn <= moved_c.max(0)), -1).astype(np.uint8)
    grids["o1.box"] = np.stack([nlo, nhi])
    pre_K, pre_w2c = orbit_cameras(8, 1.8, [1.0], W=W, H=H)
    pre = CameraSet([f"rgb/{i}.png" for i in range(8)], [W] * 8, [H] * 8, list(pre_K), list(pre_w2c), [True] * 8)
    points = pa.table({"x": floor[:, 0], "y": floor[:, 1], "z": floor[:, 2]})
    render_rgb, render_depth = _pre_renders(model, w2cs[:3], Ks[:3])
    stats = {"views": [{"view": v, "homography": np.eye(3).tolist()} for v in range(3)]}
    return dict(objects=objects, render_rgb=render_rgb, render_depth=render_depth, change_stats=stats, grids=grids,
                gaussians={"o0": np.arange(len(floor), len(floor) + len(box))},
                move_in_groups={"g0.views": np.array([0, 1, 2]), "g0.mask_index": np.array([0, 0, 0])},
                move_in=move_in, masks=masks, post_cameras=cams.to_table(), post_images=post,
                model=model.to_arrays(), pre_cameras=pre.to_table(), points=points), dT


def _error(dT, dT_true):
    """Pose error of a found dT; the box's shape is symmetric under a half turn about z, so the
    smaller of the errors against dT_true and dT_true after that half turn."""
    dT = np.asarray(dT, np.float64).reshape(4, 4)
    flip = np.eye(4)
    flip[:3, :3] = rotation([0, 0, 1], np.pi)
    return min((pose_error(dT, dT_true @ f, (LO + HI) / 2) for f in (np.eye(4), flip)), key=lambda e: e.rotation_deg)


@pytest.mark.parametrize("same_object", [True, False])
def test_pair_stage_joins_a_removed_and_an_inserted_object_only_when_it_is_the_same(same_object):
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object)
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t, pairs = out["objects"].to_pydict(), out["pairs"].to_pydict()
    assert len(pairs["removed"]) == 1 and out["stats"]["tried"] == 1
    if not same_object:
        # Same shape, other colours: the silhouettes fit, the appearance does not.
        assert pairs["silhouette_iou"][0] > 0.5 and pairs["appearance_ratio"][0] > 0.65
        assert pairs["flat_ratio"][0] > 0.9  # and no better than a flat patch of the captures' colour
        assert pairs["texture_correlation"][0] < 0.5
        assert t["class"] == ["removed", "inserted"] and t["id"] == [0, 1]
        return
    assert pairs["accepted"] == [True] and pairs["appearance_ratio"][0] < 0.5 and pairs["flat_ratio"][0] < 0.5
    assert pairs["texture_correlation"][0] > 0.7
    assert t["id"] == [0] and t["class"] == ["moved"] and t["move_in_group"] == [0]
    e = _error(t["dT"][0], dT_true)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e


def test_a_given_up_group_is_a_moved_object_seen_again_where_its_grid_covers_it():
    from stages.associate import masks_per_view
    from gscd.change.pair_outcome import covered_by_moved
    from stages.segment3d import read_grids

    inputs, dT_true = _inputs()
    cams = CameraSet.from_table(inputs["post_cameras"])
    det = [k for k, s in enumerate(cams.split) if s == "det"]
    per_view = masks_per_view(inputs["move_in"], inputs["masks"], "move_in", len(det))
    grids = read_grids(inputs["grids"], [0, 1])
    group = ChangedObject("inserted", np.eye(4), 0, [0, 1, 2], -1, 0, -1)  # the moved box's masks

    def covered(dT, cls="moved", min_cover=0.5):
        moved = ChangedObject(cls, dT, 0, [0, 1, 2], 0, -1, -1)
        return covered_by_moved(group, [(0, moved)], grids, cams, det, per_view, inputs["move_in_groups"],
                                min_cover, _Ctx().log)

    assert covered(dT_true)
    assert not covered(np.eye(4))  # at its old place it covers none of them
    assert not covered(dT_true, cls="removed")
    off = dT_true.copy()
    off[:3, 3] += [0.2, 0.0, 0.0]  # two thirds of its length off
    assert covered(off, min_cover=0.1) and not covered(off, min_cover=0.9)


def test_pair_stage_leaves_out_a_removed_object_its_captures_still_show():
    # The removed box is still in its old place in the captures (another box was inserted
    # elsewhere, and the template matched nothing): its old place did not change, so it is
    # not an object. With the box gone from the captures it stays removed.
    from stages.pair import PairStageParams, pair

    inputs, dT = _inputs(same_object=False)
    g = Gaussians.from_arrays(inputs["model"])
    cams = CameraSet.from_table(inputs["post_cameras"])
    box = _box_surface()
    rng = np.random.default_rng(0)  # _inputs' draws, in order: floor, old box, inserted box
    rng.uniform(0.1, 0.9, (18 * 18, 3))
    rng.uniform(0.0, 1.0, (len(box), 3))
    new_box = _gaussians(box @ dT[:3, :3].T + dT[:3, 3], 0.025, rng.uniform(0.0, 1.0, (len(box), 3)))
    post_without = inputs["post_images"]
    post_rgb, _ = _render(_cat(g, new_box), cams.w2c, cams.K)  # the old box still there
    inputs["post_images"] = np.round(post_rgb * 255).astype(np.uint8)
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t, places = out["objects"].to_pydict(), out["old_places"].to_pydict()
    assert t["class"] == ["inserted"] and t["id"] == [1] and out["stats"]["removed_still_there"] == [0]
    assert places["id"] == [0, 0, 0] and sum(places["visible"]) > 50
    assert sum(places["changed"]) < 0.2 * sum(places["visible"])
    kept = pair(_Ctx(), PairStageParams(removed_min_changed=None), **inputs)
    assert kept["objects"].to_pydict()["class"] == ["removed", "inserted"] and kept["old_places"].num_rows == 0
    inputs["post_images"] = post_without  # the box gone: its old place changed
    out = pair(_Ctx(), PairStageParams(), **inputs)
    places = out["old_places"].to_pydict()
    assert out["objects"].to_pydict()["class"] == ["removed", "inserted"] and out["stats"]["removed_still_there"] == []
    assert sum(places["changed"]) > 0.9 * sum(places["visible"]) > 45


def test_pair_stage_names_change_stats_without_homographies():
    from gscd.engine import InputError
    from stages.pair import PairStageParams, pair

    inputs, _ = _inputs(same_object=False)  # the removed box pairs with nothing: its old place is tested
    inputs["change_stats"] = {"views": [{"view": 0}]}
    with pytest.raises(InputError, match="change2d.stats"):
        pair(_Ctx(), PairStageParams(), **inputs)


def test_pair_stage_names_a_move_in_group_missing_from_association():
    from gscd.engine import InputError
    from stages.pair import PairStageParams, pair

    inputs, _ = _inputs()
    inputs["move_in_groups"] = {"g1.views": np.array([0]), "g1.mask_index": np.array([0])}  # object 1 holds g0
    with pytest.raises(InputError, match=r"associate.move_in_groups: no g0.views \(object 1\)"):
        pair(_Ctx(), PairStageParams(), **inputs)


def test_pair_stage_passes_objects_through_when_disabled():
    from stages.pair import PairStageParams, pair

    inputs, _ = _inputs()
    out = pair(_Ctx(), PairStageParams(enabled=False), **inputs)
    assert out["objects"].to_pydict()["class"] == ["removed", "inserted"] and out["stats"]["tried"] == 0


@pytest.mark.parametrize("pnp_is_wrong", [True, False])
def test_pair_stage_replaces_a_wrong_pnp_pose_only(pnp_is_wrong):
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs()
    off = np.eye(4)
    if pnp_is_wrong:  # 70 deg and 5 cm off, as a chance PnP pose between look-alike faces
        off[:3, :3] = rotation([0, 0, 1], np.radians(70.0))
        off[:3, 3] = [0.05, 0.0, 0.0]
    dT_pnp = dT_true @ off
    inputs["objects"] = objects_table([ChangedObject("moved", dT_pnp, 12, [0, 1, 2], 0, 0, 1)])
    out = pair(_Ctx(), PairStageParams(turn_scan_deg=0.0), **inputs)  # the check alone
    checks = out["pose_checks"].to_pydict()
    assert checks["id"] == [0] and checks["replaced"] == [pnp_is_wrong]
    dT = np.asarray(out["objects"].to_pydict()["dT"][0]).reshape(4, 4)
    if not pnp_is_wrong:
        np.testing.assert_array_equal(dT, dT_pnp)
        return
    e = _error(dT, dT_true)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e


def test_pair_stage_scans_a_moved_objects_turn_about_the_support_normal():
    """A pose change 2 deg off about the support's normal (the floor's z), where the appearance
    ratio does not tell the turns apart: the texture scan brings it back; with the scan off it stays."""
    from gscd.change.turns import turn_about
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs()
    centre = dT_true[:3, :3] @ ((LO + HI) / 2) + dT_true[:3, 3]
    dT_start = turn_about(dT_true, np.array([0.0, 0.0, 1.0]), centre, 2.0)
    inputs["objects"] = objects_table([ChangedObject("moved", dT_start, 12, [0, 1, 2], 0, 0, 1)])
    errors = {}
    for deg in (3.0, 0.0):
        out = pair(_Ctx(), PairStageParams(turn_scan_deg=deg), **inputs)
        assert out["pose_checks"].to_pydict()["replaced"] == [False]
        errors[deg] = _error(out["objects"].to_pydict()["dT"][0], dT_true).rotation_deg
        turns = out["stats"]["turn_scan_deg"]
        assert list(turns) == ([] if deg == 0 else ["0"]), turns
    assert errors[3.0] < 0.5 and errors[0.0] == pytest.approx(2.0, abs=1e-6), errors


def test_pair_stage_with_a_single_detection_view():
    """One view: the new centre starts on the mask centroid's ray at the old depth; silhouette
    and appearance still pair and turn the box, but its depth along the ray is loose (6 cm of
    the 1.5 m to the camera here, against < 2 cm with three views)."""
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs()
    inputs["move_in_groups"] = {"g0.views": np.array([1]), "g0.mask_index": np.array([0])}
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t = out["objects"].to_pydict()
    assert t["class"] == ["moved"]
    e = _error(t["dT"][0], dT_true)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.1, e


@pytest.mark.parametrize("bad, match", [({"min_silhouette_iou": 0.0}, "min_silhouette_iou"),
                                        ({"max_appearance_ratio": -1.0}, "max_appearance_ratio"),
                                        ({"max_flat_ratio": 0.0}, "max_flat_ratio"),
                                        ({"min_texture_correlation": 1.5}, "min_texture_correlation"),
                                        ({"given_up_covered": 1.5}, "given_up_covered"),
                                        ({"yaw_steps": 0}, "yaw_steps"),
                                        ({"turn_scan_deg": -1.0}, "turn_scan_deg"),
                                        ({"removed_min_changed": 0.0}, "removed_min_changed"),
                                        ({"removed_min_visible": 2.0}, "removed_min_visible")])
def test_pair_stage_names_a_bad_param(bad, match):
    from gscd.engine import InputError
    from stages.pair import PairStageParams, pair

    inputs, _ = _inputs()
    with pytest.raises(InputError, match=match):
        pair(_Ctx(), PairStageParams(**bad), **inputs)


def test_windowed_appearance_equals_the_whole_image_score():
    """`_Scene.appearance` renders only a window over each mask; the score must be the one the
    whole images give (`AppearanceScore` on full renders)."""
    from gscd.change.pairing import AppearanceScore
    from gscd.change.refine import move_gaussians
    from gscd.change.pair_scene import PairScene

    inp, dT_true = _inputs()
    cams = CameraSet.from_table(inp["post_cameras"])
    scene = PairScene(inp["model"], cams, [0, 1, 2], inp["post_images"], "torch")
    idx = inp["gaussians"]["o0"]
    masks = inp["move_in"][[0, 1, 2]] > 0
    windowed = scene.appearance(0, idx, [0, 1, 2], masks)
    obj, base = scene._object(0, idx)
    caps = np.asarray(inp["post_images"][:3], np.float32)
    every = [torch.ones(len(obj), dtype=torch.bool)]
    full = AppearanceScore(lambda dT: scene._render(move_gaussians(obj, every, torch.as_tensor(dT[None], dtype=torch.float32)),
                                                    [0, 1, 2]), base, caps, masks)
    assert windowed.masks.shape[1:] != masks.shape[1:]  # a window, not the image
    off = dT_true.copy()
    off[:3, 3] += [0.03, -0.02, 0.0]
    for dT in (dT_true, off, np.eye(4)):
        assert windowed(dT) == pytest.approx(full(dT), rel=1e-5, abs=1e-6)
    assert windowed(dT_true) < windowed(off)
    assert windowed.renders == 3 and windowed(off) == windowed(off) and windowed.renders == 3  # poses scored once


def _add_box_b(inputs, g, off, b_rgb):
    """Add to the model (Gaussians ``g``) a second box B at ``off`` with colours ``b_rgb``, as
    object 1: its Gaussians and its solid grid."""
    box = _box_surface()
    model = _cat(g, _gaussians(box + off, 0.025, b_rgb))
    inputs["model"] = model.to_arrays()
    cams = CameraSet.from_table(inputs["post_cameras"])
    inputs["render_rgb"], inputs["render_depth"] = _pre_renders(model, cams.w2c[:3], cams.K[:3])
    inputs["gaussians"]["o1"] = np.arange(len(g), len(g) + len(box))
    blo, bhi = expand_box(LO + off, HI + off, 1.8)
    nodes = grid_nodes(blo, bhi, 30)
    inputs["grids"]["o1.grid"] = np.all((nodes >= LO + off) & (nodes <= HI + off), -1).astype(np.uint8)
    inputs["grids"]["o1.box"] = np.stack([blo, bhi])


def test_pair_stage_gives_an_unexplained_moved_objects_group_to_the_removed_object_that_fits():
    # Box A (template 0) was "moved" by a PnP pose onto the new place of box B (template 1,
    # "removed"): the box there has B's colours, so A explains it badly and B takes its group.
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object=False)
    g = Gaussians.from_arrays(inputs["model"])
    box = _box_surface()
    off = np.array([-0.5, 0.4, 0.0])
    rng = np.random.default_rng(0)  # _inputs' draws, in order: floor, box A, then B's colours
    rng.uniform(0.1, 0.9, (18 * 18, 3))
    rng.uniform(0.0, 1.0, (len(box), 3))
    b_rgb = rng.uniform(0.0, 1.0, (len(box), 3))
    _add_box_b(inputs, g, off, b_rgb)
    inputs["objects"] = objects_table([ChangedObject("moved", dT_true, 12, [0, 1, 2], 0, 0, 1),
                                       ChangedObject("removed", np.eye(4), 0, [0, 1, 2], 1, -1, -1)])
    out = pair(_Ctx(), PairStageParams(), **inputs)
    checks, pairs = out["pose_checks"].to_pydict(), out["pairs"].to_pydict()
    assert min(checks["appearance_pnp"][0], checks["appearance_search"][0]) > 0.65
    assert pairs["removed"] == [1] and pairs["inserted"] == [0] and pairs["accepted"] == [True]
    t = out["objects"].to_pydict()
    assert t["id"] == [0, 1] and t["class"] == ["removed", "moved"] and t["move_in_group"] == [-1, 0]
    assert out["stats"]["demoted"] == 1
    # B's pose change: from its old place (offset) to the new one.
    shift = np.eye(4)
    shift[:3, 3] = -off
    e = _error(np.asarray(t["dT"][1]).reshape(4, 4) @ np.linalg.inv(shift), dT_true)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    off_out = pair(_Ctx(), PairStageParams(offer_unexplained=False), **inputs)["objects"].to_pydict()
    assert off_out["class"] == ["moved", "removed"]


def _two_groups(inputs, cams, floor, a_new, other):
    """Post-change captures of the floor with box A at its new place (``a_new``) and another box
    (``other``); move-in group 0 is the other box's masks in the detection views that see it
    (returned, at least two), group 1 A's in all three."""
    post_rgb, _ = _render(_cat(_cat(floor, a_new), other), cams.w2c, cams.K)
    _, alpha_a = _render(a_new, cams.w2c[:3], cams.K[:3])
    _, alpha_o = _render(other, cams.w2c[:3], cams.K[:3])
    seen = [v for v in range(3) if (alpha_o[v] > 0.5).sum() > 20]
    assert len(seen) >= 2
    inputs["post_images"] = np.round(post_rgb * 255).astype(np.uint8)
    inputs["move_in"] = np.concatenate([(alpha_o[seen] > 0.5), (alpha_a > 0.5)]).astype(np.uint8)
    inputs["masks"] = pa.table({"index": list(range(len(seen) + 3)), "view": seen + [0, 1, 2],
                                "kind": ["move_in"] * (len(seen) + 3)})
    inputs["move_in_groups"] = {"g0.views": np.array(seen), "g0.mask_index": np.zeros(len(seen), int),
                                "g1.views": np.array([0, 1, 2]),
                                "g1.mask_index": np.array([1 if v in seen else 0 for v in range(3)])}
    return seen


def test_pair_stage_moves_an_unexplained_moved_object_to_the_inserted_group_that_fits():
    # Box A's PnP pose put it on a differently coloured box C (group 0); A's true new place is an
    # inserted object (group 1). A takes group 1 and its pose; group 0 stays an inserted object.
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object=True)
    cams = CameraSet.from_table(inputs["post_cameras"])
    g = Gaussians.from_arrays(inputs["model"])
    floor = g.subset(np.arange(18 * 18))
    box = _box_surface()
    a_new = _gaussians(box @ dT_true[:3, :3].T + dT_true[:3, 3], 0.025, g.subset(np.arange(18 * 18, len(g))).sh[:, 0].numpy() * 0.2821 + 0.5)
    p2 = np.array([0.15, -0.65, 0.0])
    c_box = _gaussians(box + p2, 0.025, np.random.default_rng(5).uniform(0.0, 1.0, (len(box), 3)))
    seen = _two_groups(inputs, cams, floor, a_new, c_box)  # C is in view of >= 2 detection cameras
    wrong = np.eye(4)
    wrong[:3, 3] = p2  # A placed on C
    inputs["objects"] = objects_table([ChangedObject("moved", wrong, 12, seen, 0, 0, seen[0]),
                                       ChangedObject("inserted", np.eye(4), 0, [0, 1, 2], -1, 1, -1)])
    out = pair(_Ctx(), PairStageParams(), **inputs)
    checks = out["pose_checks"].to_pydict()
    assert min(checks["appearance_pnp"][0], checks["appearance_search"][0]) > 0.65  # A explains C badly
    t = out["objects"].to_pydict()
    assert t["class"] == ["moved", "inserted"] and t["move_in_group"] == [1, 0] and t["id"] == [0, 2]
    assert t["views"][1] == seen and out["stats"]["groups_given_up"] == 1
    e = _error(np.asarray(t["dT"][0]).reshape(4, 4), dT_true)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    off = pair(_Ctx(), PairStageParams(unexplained_take_inserted=False), **inputs)["objects"].to_pydict()
    assert off["class"] == ["moved", "inserted"] and off["move_in_group"] == [0, 1]
    # Another object holding group 0 too: the group A gives up gets no second row.
    inputs["objects"] = objects_table([ChangedObject("moved", wrong, 12, seen, 0, 0, seen[0]),
                                       ChangedObject("inserted", np.eye(4), 0, [0, 1, 2], -1, 1, -1),
                                       ChangedObject("inserted", np.eye(4), 0, seen, -1, 0, -1)])
    inputs["grids"]["o2.grid"], inputs["grids"]["o2.box"] = inputs["grids"]["o1.grid"], inputs["grids"]["o1.box"]
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t = out["objects"].to_pydict()
    assert t["class"] == ["moved", "inserted"] and t["move_in_group"] == [1, 0] and t["id"] == [0, 2]
    assert out["stats"]["groups_given_up"] == 0


def test_pair_stage_leaves_out_inserted_objects_without_a_3d_mask():
    # The removed box (another colour) pairs with nothing; the inserted object's grid is empty
    # (segment3d found its masks not of one object): it is left out unless switched on.
    from stages.pair import PairStageParams, pair

    inputs, _ = _inputs(same_object=False)
    inputs["grids"]["o1.grid"] = np.zeros_like(inputs["grids"]["o1.grid"])
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t = out["objects"].to_pydict()
    assert t["class"] == ["removed"] and t["id"] == [0] and out["stats"]["inserted_without_mask"] == [1]
    kept = pair(_Ctx(), PairStageParams(drop_maskless_inserted=False), **inputs)["objects"].to_pydict()
    assert kept["class"] == ["removed", "inserted"]


@pytest.mark.parametrize("restart", [True, False])
def test_pair_stage_searches_again_when_silhouettes_fit_but_appearance_does_not(restart, monkeypatch):
    # The first search (from all masks' centre) ends with fitting silhouettes and a bad ratio,
    # as where a merged mask biased its start; the searches from the centres with one view left
    # out find the pose. Only with the restart is the pair accepted.
    from gscd.change import pairing as pg
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object=True)
    starts = []

    def fake_best_pose(points, center, sil, app, up, params):
        starts.append(np.asarray(center))
        return (dT_true, 0.6, 0.9) if len(starts) == 1 else (dT_true, 0.9, 0.3)

    monkeypatch.setattr(pg, "best_pose", fake_best_pose)
    out = pair(_Ctx(), PairStageParams(restart_fitting_silhouettes=restart), **inputs)
    t = out["objects"].to_pydict()
    if restart:
        assert len(starts) == 1 + 3  # all views, then each of the three left out
        assert all(np.linalg.norm(c - starts[0]) > 0 for c in starts[1:])
        assert t["class"] == ["moved"] and out["pairs"].to_pydict()["appearance_ratio"] == [0.3]
    else:
        assert len(starts) == 1 and t["class"] == ["removed", "inserted"]


@pytest.mark.parametrize("from_masks", [True, False])
def test_pair_stage_searches_a_badly_placed_moved_object_from_its_masks(from_masks):
    # PnP put the box 30 cm beside its masks: the search from there sees no mask, the search
    # from the masks' centre finds the pose.
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs()
    off = np.eye(4)
    off[:3, :3] = rotation([0, 0, 1], np.radians(70.0))
    off[:3, 3] = [0.3, 0.0, 0.0]
    inputs["objects"] = objects_table([ChangedObject("moved", off @ dT_true, 12, [0, 1, 2], 0, 0, 1)])
    # (leave_one_view_out, the last resort before demoting, would search from the masks too)
    out = pair(_Ctx(), PairStageParams(check_moved_from_masks=from_masks, leave_one_view_out=False), **inputs)
    checks = out["pose_checks"].to_pydict()
    assert checks["replaced"] == [from_masks]
    e = _error(np.asarray(out["objects"].to_pydict()["dT"][0]).reshape(4, 4), dT_true)
    if from_masks:
        assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    else:
        assert e.center_displacement > 0.1, e


def test_pair_stage_lets_two_unexplained_moved_objects_trade_groups():
    # PnP put box A on B's new place and B on A's (look-alike objects that traded places): each
    # explains the group it holds badly, and each fits the other's. They trade groups and poses.
    from stages.pair import PairStageParams, pair

    inputs, dT_a = _inputs(same_object=True)
    cams = CameraSet.from_table(inputs["post_cameras"])
    g = Gaussians.from_arrays(inputs["model"])
    n0 = len(g)
    floor, a_old = g.subset(np.arange(18 * 18)), g.subset(np.arange(18 * 18, n0))
    box = _box_surface()
    off, p2 = np.array([-0.5, 0.4, 0.0]), np.array([0.15, -0.65, 0.0])
    b_rgb = np.random.default_rng(5).uniform(0.0, 1.0, (len(box), 3))
    _add_box_b(inputs, g, off, b_rgb)
    dT_b = np.eye(4)
    dT_b[:3, 3] = p2 - off
    a_new = _gaussians(box @ dT_a[:3, :3].T + dT_a[:3, 3], 0.025, a_old.sh[:, 0].numpy() * 0.2821 + 0.5)
    b_new = _gaussians(box + p2, 0.025, b_rgb)
    seen = _two_groups(inputs, cams, floor, a_new, b_new)
    a_on_b = np.eye(4)
    a_on_b[:3, 3] = p2  # A placed on B's new place, holding its group
    b_on_a = dT_a.copy()
    b_on_a[:3, 3] = dT_a[:3, 3] - dT_a[:3, :3] @ off  # B's old box onto A's new place
    inputs["objects"] = objects_table([ChangedObject("moved", a_on_b, 12, seen, 0, 0, seen[0]),
                                       ChangedObject("moved", b_on_a, 9, [0, 1, 2], 1, 1, 0)])
    out = pair(_Ctx(), PairStageParams(), **inputs)
    checks, pairs = out["pose_checks"].to_pydict(), out["pairs"].to_pydict()
    assert all(min(a, s) > 0.65 for a, s in zip(checks["appearance_pnp"], checks["appearance_search"]))
    assert sorted(zip(pairs["removed"], pairs["inserted"])) == [(0, 1), (1, 0)] and all(pairs["accepted"])
    t = out["objects"].to_pydict()
    assert t["id"] == [0, 1] and t["class"] == ["moved", "moved"] and t["move_in_group"] == [1, 0]
    assert out["stats"]["demoted"] == 0 and out["stats"]["groups_given_up"] == 0
    e = _error(np.asarray(t["dT"][0]).reshape(4, 4), dT_a)
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    shift = np.eye(4)
    shift[:3, 3] = -off  # B's errors in its own frame, as the grid test above
    e = _error(np.asarray(t["dT"][1]).reshape(4, 4) @ np.linalg.inv(shift), dT_b @ np.linalg.inv(shift))
    assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    off_out = pair(_Ctx(), PairStageParams(unexplained_trade=False), **inputs)["objects"].to_pydict()
    assert off_out["class"] == ["moved", "moved"] and off_out["move_in_group"] == [0, 1]


@pytest.mark.parametrize("demote", [True, False])
def test_pair_stage_reports_a_moved_object_no_cue_supports_as_removed(demote):
    # PnP put the box 30 cm beside its group, whose masks show another box (other colours) and
    # cover only its middle: no pose of the template explains them, nor do its silhouettes fit.
    import cv2

    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object=False)
    inputs["move_in"] = np.stack([cv2.erode(m, np.ones((7, 7), np.uint8)) for m in inputs["move_in"]])
    off = np.eye(4)
    off[:3, 3] = [0.3, 0.0, 0.0]
    inputs["objects"] = objects_table([ChangedObject("moved", off @ dT_true, 6, [0, 1, 2], 0, 0, 1)])
    out = pair(_Ctx(), PairStageParams(demote_unsupported=demote), **inputs)
    c = out["pose_checks"].to_pydict()
    assert min(c["appearance_pnp"][0], c["appearance_search"][0]) > 0.65
    assert max(c["silhouette_iou_pnp"][0], c["silhouette_iou_search"][0]) < 0.5
    t = out["objects"].to_pydict()
    if demote:
        assert t["class"] == ["removed"] and t["move_in_group"] == [-1] and out["stats"]["unsupported_moved"] == [0]
    else:
        assert t["class"] == ["moved"] and t["move_in_group"] == [0] and out["stats"]["unsupported_moved"] == []


@pytest.mark.parametrize("same_object", [True, False])
def test_pair_stage_keeps_a_candidate_template_only_where_it_explains_a_group(same_object):
    # A candidate (a template seen in too few views) is tried as a removed object is: the box
    # that moved becomes a moved object; another-coloured one is left out, and the inserted
    # object stays. With pairing off no candidate is kept.
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs(same_object)
    inputs["objects"] = objects_table([ChangedObject("candidate", np.eye(4), 0, [1], 0, -1, -1),
                                       ChangedObject("inserted", np.eye(4), 0, [0, 1, 2], -1, 0, -1)])
    out = pair(_Ctx(), PairStageParams(), **inputs)
    t = out["objects"].to_pydict()
    if same_object:
        assert t["id"] == [0] and t["class"] == ["moved"] and t["move_in_group"] == [0]
        e = _error(t["dT"][0], dT_true)
        assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
        assert out["stats"]["candidates_left_out"] == []
    else:
        assert t["id"] == [1] and t["class"] == ["inserted"] and out["stats"]["candidates_left_out"] == [0]
    off = pair(_Ctx(), PairStageParams(enabled=False), **inputs)["objects"].to_pydict()
    assert off["class"] == ["inserted"] and off["id"] == [1]


@pytest.mark.parametrize("leave_out", [True, False])
def test_pair_stage_keeps_a_moved_object_whose_group_fits_with_a_view_left_out(leave_out):
    # PnP put the box 30 cm beside its group. View 0's mask there is another object's (elsewhere
    # in the image) and view 1's merges the box with it: no pose fits the median, so the object
    # would be demoted; with view 0 left out the search finds the box's pose.
    from stages.pair import PairStageParams, pair

    inputs, dT_true = _inputs()
    m = inputs["move_in"].astype(bool)
    inputs["move_in"] = np.stack([np.roll(m[0], 24, axis=1),
                                  m[1] | np.roll(np.roll(m[1], -20, axis=0), -30, axis=1), m[2]]).astype(np.uint8)
    off = np.eye(4)
    off[:3, 3] = [0.3, 0.0, 0.0]
    inputs["objects"] = objects_table([ChangedObject("moved", off @ dT_true, 6, [0, 1, 2], 0, 0, 1)])
    out = pair(_Ctx(), PairStageParams(leave_one_view_out=leave_out), **inputs)
    c, t = out["pose_checks"].to_pydict(), out["objects"].to_pydict()
    assert max(c["silhouette_iou_pnp"][0], c["silhouette_iou_search"][0]) < 0.5
    if leave_out:
        assert t["class"] == ["moved"] and out["stats"]["kept_by_views_left_out"] == [0]
        e = _error(t["dT"][0], dT_true)
        assert e.rotation_deg < 4.0 and e.center_displacement < 0.02, e
    else:
        assert t["class"] == ["removed"] and out["stats"]["unsupported_moved"] == [0]
