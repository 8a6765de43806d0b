"""Move-in grouping by 3D consistency: cubes on a table seen by known cameras."""

import numpy as np
from scipy import ndimage

from gscd.cameras import camera_center, look_at_w2c, make_K
from gscd.change.grouping import MISSED, UNSEEN, GroupingParams, ViewData, group_move_in, group_signatures
from gscd.change.voxels import pixel_index

H, W = 120, 160
K = make_K(150.0, 150.0, W / 2, H / 2)


def cube_points(centre, size=0.2, n=24):
    g = (np.arange(n) + 0.5) / n - 0.5
    return np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3) * np.asarray(size, float) + np.asarray(centre, float)


def table_depth(w2c):
    """z-depth of the plane z = 0 at every pixel (inf where the ray misses it)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).T @ w2c[:3, :3]
    o = camera_center(w2c)
    with np.errstate(divide="ignore"):
        t = -o[2] / rays[:, 2]
    return np.where(t > 0, t, np.inf).reshape(H, W)


def visible_masks(objects, w2c):
    """Per object the (H, W) pixels where it is the nearest new object."""
    zbuf, owner = np.full(H * W, np.inf), np.full(H * W, -1)
    for k, pts in enumerate(objects):
        rows, cols, ok = pixel_index(pts, K, w2c, W, H)
        z = pts @ w2c[2, :3] + w2c[2, 3]
        pix = rows[ok] * W + cols[ok]
        order = np.argsort(-z[ok])  # far to near: the nearest write wins
        near = z[ok][order] < zbuf[pix[order]]
        zbuf[pix[order][near]] = z[ok][order][near]
        owner[pix[order][near]] = k
    return [ndimage.binary_closing(owner.reshape(H, W) == k, np.ones((3, 3)), iterations=2) for k in range(len(objects))]


def cameras(azimuths, radius=2.0, height=1.4):
    return [look_at_w2c([radius * np.cos(a), radius * np.sin(a), height], [0, 0, 0.1]) for a in azimuths]


def views_of(objects, w2cs, merge=()):
    """ViewData per camera, one mask per visible object (``merge``: views where all objects'
    masks are one mask)."""
    out = []
    for v, w2c in enumerate(w2cs):
        ms = [m for m in visible_masks(objects, w2c) if m.sum() > 20]
        if v in merge:
            ms = [np.any(ms, 0)]
        out.append(ViewData(np.array(ms, bool).reshape(-1, H, W), table_depth(w2c), K, w2c))
    return out


A, B = cube_points([-0.35, 0.0, 0.1]), cube_points([0.35, 0.15, 0.1])


def test_two_alike_objects_get_one_group_each():
    w2cs = cameras(np.deg2rad([0, 70, 150, 230]))
    views = views_of([A, B], w2cs)
    assert all(len(v.masks) == 2 for v in views)
    groups = group_move_in(views, GroupingParams())
    assert len(groups) == 2
    # Mask j of every view is object j (visible_masks keeps the object order).
    assert sorted(sorted(g) for g in groups) == [[(v, 0) for v in range(4)], [(v, 1) for v in range(4)]]


def test_mask_spanning_both_objects_joins_both_groups():
    w2cs = cameras(np.deg2rad([0, 70, 150, 230]))
    views = views_of([A, B], w2cs, merge=(1,))
    groups = sorted(sorted(g) for g in group_move_in(views, GroupingParams()))
    assert groups == [[(0, 0), (1, 0), (2, 0), (3, 0)], [(0, 1), (1, 0), (2, 1), (3, 1)]]


def test_object_seen_by_one_view_is_left_out():
    w2cs = cameras(np.deg2rad([0, 70, 150, 230]))
    views = views_of([A], w2cs)
    lone = ViewData(views[0].masks, views[0].depth, K, w2cs[0])
    empty = [ViewData(np.zeros((0, H, W), bool), v.depth, K, v.w2c) for v in views[1:]]
    assert group_move_in([lone, *empty], GroupingParams()) == []
    assert sorted(group_move_in(views, GroupingParams())[0]) == [(v, 0) for v in range(4)]


def test_object_hidden_behind_another_keeps_out_of_its_mask():
    # Camera 0 looks along the line through both cubes: the far one is hidden there, so the
    # near one's mask must not join the far one's group.
    far, near = cube_points([-0.5, 0.0, 0.1]), cube_points([0.3, 0.0, 0.4], size=[0.3, 0.3, 0.8])
    w2cs = cameras(np.deg2rad([0, 80, 160, 250]))
    views = views_of([near, far], w2cs)
    assert len(views[0].masks) == 1  # only the near cube is visible in view 0
    groups = sorted(sorted(g) for g in group_move_in(views, GroupingParams()))
    near_group = [g for g in groups if (0, 0) in g]
    assert len(near_group) == 1 and len(groups) == 2
    far_group = [g for g in groups if (0, 0) not in g][0]
    assert {v for v, _ in far_group} == {1, 2, 3}


def test_signature_rules():
    # Two objects (masks 0 and 1 in each of 3 views) and a phantom mixing them with a miss.
    a, b = [0, 0, 0], [1, 1, 1]
    phantom = [0, 1, MISSED]
    partial = [0, 0, UNSEEN]
    speck = [1, 0, 1]
    sigs = np.array([a] * 100 + [b] * 40 + [phantom] * 300 + [partial] * 50 + [speck] * 2)
    groups, kept = group_signatures(sigs, min_fraction=0.05)
    # The phantom has the most points but a missed view: full signatures come first, and then
    # it brings no new mask. The partial signature adds nothing; the speck is under 5 %.
    assert groups == [[(0, 0), (1, 0), (2, 0)], [(0, 1), (1, 1), (2, 1)]]
    assert [k.tolist() for k in kept] == [a, b]
    assert group_signatures(np.zeros((0, 3), np.int64), 0.05) == ([], [])


def test_signatures_seen_by_more_views_come_first():
    # 4 views. Views 0 and 1 have one mask over two touching objects A and B (mask 0); view 2
    # has one mask each (A: 0, B: 1); view 3 sees A (mask 0) and misses B. Where B's cone in
    # view 2 crosses A's in view 3, behind what views 0 and 1 see, lies a full-looking phantom
    # with the most points. Two masks agree there, four on A and three on B.
    a, b, phantom = [0, 0, 0, 0], [0, 0, 1, MISSED], [UNSEEN, UNSEEN, 1, 0]
    sigs = np.array([a] * 100 + [b] * 150 + [phantom] * 120)
    groups, kept = group_signatures(sigs, min_fraction=0.05)
    # Had the phantom come first (it hits a mask in every view that sees it), it would take
    # view 2's mask 1, and B's signature would bring nothing new: B lost.
    assert groups == [[(0, 0), (1, 0), (2, 0), (3, 0)], [(0, 0), (1, 0), (2, 1)]]
    assert [k.tolist() for k in kept] == [a, b]


def test_stage_helper_builds_templates_and_checks_params():
    import pytest

    from gscd.change.associate import MaskObservation
    from gscd.engine import InputError
    from stages.associate import AssociateParams, check_grouping, geometric_groups

    w2cs = cameras(np.deg2rad([0, 70, 150, 230]))
    views = views_of([A, B], w2cs)
    ins = [v.masks for v in views]
    depth = np.stack([np.where(np.isfinite(v.depth), v.depth, 50.0) for v in views]).astype(np.float32)
    alpha = np.stack([np.isfinite(v.depth) for v in views]).astype(np.float32)
    obs = [[MaskObservation(v, j, np.ones(4, np.float32), np.zeros((0, 2)), np.zeros((0, 8))) for j in range(len(m))]
           for v, m in enumerate(ins)]
    cams = type("Cams", (), {"K": np.stack([K] * 4), "w2c": np.stack(w2cs)})()  # only K and w2c are read
    groups = geometric_groups(obs, ins, depth, alpha, cams, AssociateParams())
    assert sorted(sorted((o.view, o.mask_index) for o in g.observations) for g in groups) == [
        [(v, 0) for v in range(4)], [(v, 1) for v in range(4)]]
    with pytest.raises(InputError, match="group_min_hit_fraction"):
        geometric_groups(obs, ins, depth, alpha, cams, AssociateParams(group_min_hit_fraction=1.5))
    with pytest.raises(InputError, match="move_in_grouping"):
        check_grouping(AssociateParams(move_in_grouping="nearest"))
