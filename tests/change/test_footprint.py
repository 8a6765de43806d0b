from dataclasses import replace

import numpy as np
import pytest

from cd2_geometry import box_mask, look_at_w2c, orbit_cameras, raycast_boxes_depth
from gscd.change.footprint import (confirmed_nodes, confirmed_views, crossed_views, cut_to_footprint, max_elevation_deg,
                                  plan_basis, surface_patch_nodes, top_slab_nodes, visible_nodes, visible_nodes_per_view)
from gscd.change.inserted import footprint_cut, mask_coverage, restore_uncovered, segment_inserted
from gscd.change.segment3d import Segment3DParams
from gscd.change.voxels import VoxelGrid, depth_at_points

W, H = 160, 120
# A thin box standing on the floor z = 0, seen by four views from its front (-y) side only.
BOX = (np.array([-0.3, -0.08, 0.0]), np.array([0.3, 0.08, 0.4]))
UP = np.array([0.0, 0.0, 1.0])


def _front_views(elevation_deg=35.0, n=4, spread_deg=50.0, dist=3.0):
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=220.0)[0][0]
    e = np.radians(elevation_deg)
    w2cs = []
    for a in np.radians(np.linspace(-spread_deg / 2, spread_deg / 2, n)) - np.pi / 2:
        eye = np.array([dist * np.cos(e) * np.cos(a), dist * np.cos(e) * np.sin(a), 0.2 + dist * np.sin(e)])
        w2cs.append(look_at_w2c(eye, (0.0, 0.0, 0.2)))
    return np.repeat(K[None], n, 0), np.stack(w2cs)


def _floor_depth(K, w2c):
    R, t = w2c[:3, :3], w2c[:3, 3]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R
    s = -(-R.T @ t)[2] / d[..., 2]
    return np.where(s > 0, s, 1e3)


def _inside_box(p, grow=0.0):
    return np.all((p >= BOX[0] - grow) & (p <= BOX[1] + grow), 1)


def test_plan_basis_is_orthonormal_and_perpendicular_to_up():
    for up in (UP, np.array([0.3, -0.2, 0.9]), np.array([1.0, 0, 0])):
        B = plan_basis(up)
        np.testing.assert_allclose(B @ B.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(B @ (up / np.linalg.norm(up)), 0, atol=1e-12)


def test_visible_nodes_are_the_first_along_the_rays():
    """Two nodes on one camera ray: only the nearer is visible; a node alone in its pixel is."""
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=220.0)[0][0]
    w2c = look_at_w2c((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))
    # A 9 x 9 patch of nodes at y = 0, and nine nodes 0.2 further back on the rays of its first nine.
    xs = np.linspace(-0.1, 0.1, 9)
    front = np.array([[x, 0.0, z] for x in xs for z in xs])
    back = front[:9] * [3.2 / 3.0, 0, 3.2 / 3.0] + [0, 0.2, 0]  # on the rays of nine front nodes
    pts = np.concatenate([front, back])
    vis = visible_nodes(pts, K[None], w2c[None], [np.ones((H, W), bool)], depth_tolerance=0.01, erode_px=0)
    assert vis[: len(front)].all() and not vis[len(front):].any()


def test_a_hull_wedge_no_view_sees_into_is_cut_and_the_box_kept():
    """Four front views looking down at 35 deg: the visual hull runs on behind the box along the
    floor (where no view sees); the footprint of its visible surface (front and top) cuts that."""
    Ks, w2cs = _front_views()
    masks = [box_mask(*BOX, K, T, W, H) for K, T in zip(Ks, w2cs)]
    depths = [_floor_depth(K, T) for K, T in zip(Ks, w2cs)]
    params = Segment3DParams(resolution=64, dilation=0, inserted_samples=150_000, seed=1, inserted_min_views=3,
                             inserted_depth_margin=0.01)
    scene = (np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.5]))
    hull = segment_inserted(masks, Ks, w2cs, *scene, params, depths=depths).grid
    cut = segment_inserted(masks, Ks, w2cs, *scene, replace(params, inserted_footprint_margin=1.0),
                           depths=depths, up=UP).grid
    p0, p1 = hull.occupied_points(), cut.occupied_points()
    spacing = float(hull.spacing.max())
    behind = lambda p: (p[:, 1] > BOX[1][1] + 3 * spacing).sum()
    assert behind(p0) > 0.3 * _inside_box(p0).sum()  # the wedge: a third of the box's volume again
    assert behind(p1) < 0.1 * behind(p0)
    assert _inside_box(p1).sum() >= 0.97 * _inside_box(p0).sum()  # the box itself stays
    # Off (the authors' hull) without ``up`` or the param.
    same = segment_inserted(masks, Ks, w2cs, *scene, replace(params, inserted_footprint_margin=1.0), depths=depths)
    assert (same.grid.occupancy == hull.occupancy).all()


def test_the_footprint_prior_waits_for_a_view_from_above():
    """From views at 5 deg the visible surface is the front face: its plan is a strip, and the
    prior would cut the box to it; below ``inserted_footprint_min_elevation`` it is not applied."""
    Ks, w2cs = _front_views(elevation_deg=5.0)
    assert max_elevation_deg((BOX[0] + BOX[1]) / 2, w2cs, UP) < 15
    masks = [box_mask(*BOX, K, T, W, H) for K, T in zip(Ks, w2cs)]
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3)
    scene = (np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.5]))
    hull = segment_inserted(masks, Ks, w2cs, *scene, params).grid
    on = replace(params, inserted_footprint_margin=1.0)
    assert (segment_inserted(masks, Ks, w2cs, *scene, on, up=UP).grid.occupancy == hull.occupancy).all()
    forced = segment_inserted(masks, Ks, w2cs, *scene, replace(on, inserted_footprint_min_elevation=0.0), up=UP).grid
    assert forced.occupancy.sum() < hull.occupancy.sum()


def test_cut_to_footprint_keeps_a_grid_with_no_plan_extent():
    g = VoxelGrid(np.zeros((8, 8, 8), bool), np.zeros(3), np.ones(3))
    assert cut_to_footprint(g, np.eye(3)[None], np.eye(4)[None], [np.ones((H, W), bool)], UP, 1.0)[1] == 1.0
    with pytest.raises(AssertionError):
        cut_to_footprint(g, np.eye(3)[None], np.eye(4)[None], [np.ones((H, W), bool)], UP, -1.0)


def test_confirmed_views_ask_the_visible_nodes_to_lie_at_the_views_depth():
    """A 9 x 9 patch at z-depth 3 in one view: confirmed where the depth map says 3 (within the
    tolerance), not where it says 3.1 or nothing; half and half gives half of the nodes."""
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=220.0)[0][0]
    w2c = look_at_w2c((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))
    xs = np.linspace(-0.1, 0.1, 9)
    pts = np.array([[x, 0.0, z] for x in xs for z in xs])
    vis = visible_nodes_per_view(pts, K[None], w2c[None], [np.ones((H, W), bool)], 0.01, erode_px=0)
    assert vis.shape == (1, len(pts)) and vis.all()
    half = np.full((H, W), 3.1)
    half[:, : W // 2] = 3.0  # the patch's left half (x < 0 in this view) at its depth
    for depth, fraction in ((np.full((H, W), 3.0), 1.0), (np.full((H, W), 3.1), 0.0),
                            (np.full((H, W), np.nan), 0.0), (half, 4 / 9)):
        for need, expect in ((max(fraction - 0.01, 0.01), fraction > 0), (fraction + 0.01, False)):
            got = confirmed_views(pts, vis, [depth], K[None], w2c[None], 0.005, need)
            assert got.tolist() == [expect], (fraction, need)


def _tail_scene():
    """The thin box with a tail behind it, the four front views and a view from behind."""
    tail = (np.array([-0.1, 0.08, 0.0]), np.array([0.1, 0.3, 0.2]))
    Ks, w2cs = _front_views()
    back = look_at_w2c((0.0, 3.0, 0.2 + 3.0 * np.sin(np.radians(10.0))), (0.0, 0.0, 0.2))
    Ks, w2cs = np.concatenate([Ks, Ks[:1]]), np.concatenate([w2cs, back[None]])
    res, lo, hi = 64, np.array([-0.4, -0.2, -0.05]), np.array([0.4, 0.45, 0.45])
    p = VoxelGrid(np.zeros((res,) * 3, bool), lo, hi).node_points().reshape(-1, 3)
    in_tail = np.all((p >= tail[0]) & (p <= tail[1]), 1)
    g = VoxelGrid((_inside_box(p) | in_tail).reshape((res,) * 3), lo, hi)
    masks = [box_mask(*BOX, K, T, W, H) | box_mask(*tail, K, T, W, H) for K, T in zip(Ks, w2cs)]
    return g, tail, Ks, w2cs, masks


def _n_tail(grid, tail):
    """Occupied nodes of the tail clear of the box."""
    q = grid.occupied_points()
    return int((np.all((q >= tail[0]) & (q <= tail[1]), 1) & (q[:, 1] > BOX[1][1] + 0.05)).sum())


def test_the_footprint_leaves_out_a_view_whose_stereo_misses_its_first_nodes():
    """A hull with a tail behind the box (as two views from opposite sides leave): the front
    views' first nodes are the box, a view from behind sees the tail's end first. Its stereo
    depth, a mismatch in front of everything, confirms none of them, so with ``min_confirmed``
    the footprint is the front views' (the box's plan) and the tail goes; without, it stays."""
    g, tail, Ks, w2cs, masks = _tail_scene()
    depths = [raycast_boxes_depth([BOX], K, T, W, H) for K, T in zip(Ks[:4], w2cs[:4])]
    depths.append(0.8 * raycast_boxes_depth([BOX, tail], Ks[4], w2cs[4], W, H))
    pts = g.occupied_points()

    def n_tail(grid):
        return _n_tail(grid, tail)

    assert n_tail(g) > 100
    kept, _ = cut_to_footprint(g, Ks, w2cs, masks, UP, 1.0)
    assert n_tail(kept) > 0.9 * n_tail(g)  # the back view's first nodes span the tail in plan
    cut, _ = cut_to_footprint(g, Ks, w2cs, masks, UP, 1.0, depths=depths, rel_tol=0.01, min_confirmed=0.5)
    assert n_tail(cut) == 0
    assert _inside_box(cut.occupied_points()).sum() >= 0.97 * _inside_box(pts).sum()
    # When no view passes, every view counts (as without depths).
    none, _ = cut_to_footprint(g, Ks, w2cs, masks, UP, 1.0, depths=[0.5 * d for d in depths], rel_tol=0.01,
                               min_confirmed=0.5)
    assert (none.occupancy == kept.occupancy).all()


def test_crossed_views_are_those_another_view_looks_across():
    """Plan directions 0, 30 and 180 deg (elevation aside): at 60 deg none crosses another (180
    is the 0 deg line again); a fourth view at 100 deg crosses the 0, 30 and 180 deg views at 80, 70
    and 80 deg, and they it."""
    def view(az_deg, elev=0.4):
        a = np.radians(az_deg)
        return look_at_w2c((3 * np.cos(a), 3 * np.sin(a), elev), (0.0, 0.0, 0.0))

    w2cs = np.stack([view(0), view(30), view(180, 1.5)])
    assert crossed_views(np.zeros(3), w2cs, UP, 60.0).tolist() == [False, False, False]
    assert crossed_views(np.zeros(3), w2cs, UP, 25.0).tolist() == [True, True, True]
    w2cs = np.concatenate([w2cs, view(100)[None]])
    assert crossed_views(np.zeros(3), w2cs, UP, 60.0).tolist() == [True, True, True, True]
    assert crossed_views(np.zeros(3), w2cs, UP, 75.0).tolist() == [True, False, True, True]
    assert crossed_views(np.zeros(3), w2cs[:1], UP, 0.0).tolist() == [False]  # no other view to cross it


def test_surface_patch_nodes_drop_a_lone_visible_node():
    """A 5 x 5 patch of visible nodes on a plane of a 10^3 grid (a corner node has 3 visible
    neighbours), one lone visible node away from it, and a pair: at 3 neighbours the patch stays
    whole and the lone node and the pair go; at 0 all stay; an invisible node never counts."""
    res = (10, 10, 10)
    cells = [(i, j, 2) for i in range(5) for j in range(5)] + [(8, 8, 8), (8, 1, 7), (8, 2, 7), (0, 0, 3)]
    flat = np.ravel_multi_index(np.array(cells).T, res)
    visible = np.ones(len(cells), bool)
    visible[-1] = False  # an occupied node above the patch's corner that no view sees first
    kept = surface_patch_nodes(res, flat, visible, 3)
    assert kept[:25].all() and not kept[25:].any()
    assert (surface_patch_nodes(res, flat, visible, 0) == visible).all()


def test_confirmed_nodes_are_the_visible_ones_at_their_view_s_depth():
    """The 9 x 9 patch at z-depth 3: its left half confirmed where the depth map says 3 there
    and 3.1 on the right; nothing where the map has no depth; an invisible node never is."""
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=220.0)[0][0]
    w2c = look_at_w2c((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))
    xs = np.linspace(-0.1, 0.1, 9)
    pts = np.array([[x, 0.0, z] for x in xs for z in xs])
    vis = np.ones((2, len(pts)), bool)
    vis[0, 0] = False
    half = np.full((H, W), 3.1)
    half[:, : W // 2] = 3.0
    got = confirmed_nodes(pts, vis, [half, np.full((H, W), np.nan)], np.stack([K, K]), np.stack([w2c, w2c]), 0.005)
    left = pts[:, 0] < 0
    assert (got[0] == (left & vis[0])).all() and not got[1].any()


def test_the_per_node_footprint_keeps_what_the_stereo_puts_on_the_surface():
    """Every view's depth is the box alone: the back view's stereo confirms only the box's back
    face behind the tail's end (none of its first nodes, which are the tail's), the front views
    the box's front. Per node, the tail goes even though the back view passes the view rule at
    a low ``min_confirmed`` (and there the tail stays)."""
    g, tail, Ks, w2cs, masks = _tail_scene()
    depths = [raycast_boxes_depth([BOX], K, T, W, H) for K, T in zip(Ks, w2cs)]
    depths[4][masks[4] & ~box_mask(*BOX, Ks[4], w2cs[4], W, H)] = 2.0  # the tail's pixels: a mismatch
    depths[4][box_mask(*BOX, Ks[4], w2cs[4], W, H)] *= 0.999  # ... the box's own pixels: its back face
    def n_tail(grid):
        return _n_tail(grid, tail)

    assert n_tail(g) > 100
    view_rule, _ = cut_to_footprint(g, Ks, w2cs, masks, UP, 1.0, depths=depths, rel_tol=0.01, min_confirmed=0.0)
    assert n_tail(view_rule) > 0.9 * n_tail(g)
    per_node, _ = cut_to_footprint(g, Ks, w2cs, masks, UP, 1.0, depths=depths, rel_tol=0.01, min_confirmed=0.0,
                                   per_node=True)
    assert n_tail(per_node) == 0
    box = _inside_box(g.occupied_points()).sum()
    assert _inside_box(per_node.occupied_points()).sum() >= 0.97 * box


def test_footprint_cut_takes_back_a_per_node_cut_that_uncovers_the_masks():
    """Depths that confirm only the box's left end (x < -0.2) in every view: per node, the
    footprint is that end and the grid no longer covers its masks, so the view rule cuts instead
    (every view passes it at ``min_confirmed`` 0.01 and the whole box stays); without the check
    the per-node cut stands."""
    g, _, Ks, w2cs, masks = _tail_scene()
    Ks, w2cs, masks = Ks[:4], w2cs[:4], masks[:4]
    box_only = VoxelGrid(g.occupancy & _inside_box(g.node_points().reshape(-1, 3)).reshape(g.resolution),
                         g.bbox_min, g.bbox_max)
    left = (np.array([-0.3, -0.08, 0.0]), np.array([-0.2, 0.08, 0.4]))
    depths = []
    for K, T in zip(Ks, w2cs):
        d = raycast_boxes_depth([BOX], K, T, W, H)
        d[~box_mask(*left, K, T, W, H)] = np.nan
        depths.append(d)
    base = Segment3DParams(inserted_footprint_margin=1.0, inserted_footprint_min_confirmed=0.01, inserted_stereo_margin=0.01,
                           inserted_footprint_min_neighbours=0, inserted_footprint_per_node=True)
    n = box_only.occupancy.sum()
    unchecked = footprint_cut(box_only, Ks, w2cs, masks, UP, depths, replace(base, inserted_footprint_max_uncover=None))
    assert unchecked.occupancy.sum() < 0.4 * n
    checked = footprint_cut(box_only, Ks, w2cs, masks, UP, depths, replace(base, inserted_footprint_max_uncover=0.25))
    assert checked.occupancy.sum() > 0.97 * n
    # Per node off: the view rule, the same grid as the check's fallback.
    off = footprint_cut(box_only, Ks, w2cs, masks, UP, depths, replace(base, inserted_footprint_per_node=False))
    assert (off.occupancy == checked.occupancy).all()


def test_restore_uncovered_brings_back_a_cut_side_not_a_hidden_tail():
    """Front views only: the tail behind the box projects inside the box's silhouette in all of
    them, so cutting it uncovers no mask pixel and it stays cut; cutting the box's left end
    uncovers the masks' left ends, and every node of it comes back."""
    g, tail, Ks, w2cs, masks = _tail_scene()
    Ks, w2cs, masks = Ks[:4], w2cs[:4], masks[:4]  # the box's and the tail's silhouettes
    assert all((m == box_mask(*BOX, K, T, W, H)).all() for m, K, T in zip(masks, Ks, w2cs))  # the tail is hidden
    p = g.node_points().reshape(-1, 3)
    in_tail = (g.occupancy.reshape(-1) & ~_inside_box(p)).reshape(g.resolution)
    left_end = (g.occupancy.reshape(-1) & _inside_box(p) & (p[:, 0] < -0.2)).reshape(g.resolution)
    no_tail = VoxelGrid(g.occupancy & ~in_tail, g.bbox_min, g.bbox_max)
    assert in_tail.sum() > 100 and (restore_uncovered(g, no_tail, masks, Ks, w2cs).occupancy == no_tail.occupancy).all()
    no_end = VoxelGrid(g.occupancy & ~left_end, g.bbox_min, g.bbox_max)
    back = restore_uncovered(g, no_end, masks, Ks, w2cs, max_layers=10)
    assert not (back.occupancy & ~g.occupancy).any()
    assert back.occupancy[left_end].mean() > 0.5  # what the silhouettes need of it (the rest hides behind)
    cover = lambda grid: mask_coverage(grid, masks, Ks, w2cs)  # noqa: E731
    assert (cover(no_end) < cover(g) - 0.05).all() and np.allclose(cover(back), cover(g), atol=0.01)
    # A layer at a time: three layers next to the cut by default.
    three = restore_uncovered(g, no_end, masks, Ks, w2cs).occupancy
    x = g.node_points()[..., 0]
    assert three[left_end].any() and not three[left_end & (x < -0.2 - 3.5 * g.spacing[0])].any()


def _front_face_depth(K, w2c):
    """(H, W) z-depth of the box's front face (y = BOX[0][1]) where a ray meets it, NaN
    elsewhere: stereo that confirms the textured front and neither the top nor the sides."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R
    c = -R.T @ t
    s = (BOX[0][1] - c[1]) / d[..., 1]
    p = c + s[..., None] * d
    on = (s > 0) & (p[..., 0] >= BOX[0][0]) & (p[..., 0] <= BOX[1][0]) & (p[..., 2] >= BOX[0][2]) & (p[..., 2] <= BOX[1][2])
    return np.where(on, s, np.nan)


def test_top_slab_nodes_are_those_near_the_highest_one():
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.39], [0.2, 0.0, 0.4], [0.3, 0.0, 0.35]])
    assert top_slab_nodes(pts, UP, 0.02).tolist() == [False, True, True, False]
    assert top_slab_nodes(pts, -UP, 0.0).tolist() == [True, False, False, False]  # the lowest, along -up
    assert top_slab_nodes(np.zeros((0, 3)), UP, 1.0).shape == (0,)


def test_the_hull_s_top_slab_keeps_the_depth_the_stereo_does_not_confirm():
    """The hull carved to the box's surface where the views see it (what the stereo carving
    does), and stereo that confirms the box's front face alone: per node, the footprint is a
    strip along the front and the cut takes most of the box. The carved hull's top layers span
    the box's top from front to back (the views' cones reach past its back edge only below it),
    so with them the box stays and the wedge behind it still goes."""
    Ks, w2cs = _front_views()
    masks = [box_mask(*BOX, K, T, W, H) for K, T in zip(Ks, w2cs)]
    params = Segment3DParams(resolution=64, dilation=0, inserted_samples=150_000, seed=1, inserted_min_views=3,
                             inserted_depth_margin=0.01)
    scene = (np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.5]))
    hull = segment_inserted(masks, Ks, w2cs, *scene, params, depths=[_floor_depth(K, T) for K, T in zip(Ks, w2cs)]).grid
    occ = hull.occupancy.reshape(-1).copy()
    idx = np.flatnonzero(occ)
    for K, T in zip(Ks, w2cs):  # carve what a view sees through: in front of the box's surface
        z, d, ok = depth_at_points(hull.node_points().reshape(-1, 3)[idx], raycast_boxes_depth([BOX], K, T, W, H), K, T)
        with np.errstate(invalid="ignore"):
            occ[idx[ok & np.isfinite(d) & (z < d - 0.01)]] = False
    hull = VoxelGrid(occ.reshape(hull.resolution), hull.bbox_min, hull.bbox_max)
    depths = [_front_face_depth(K, T) for K, T in zip(Ks, w2cs)]
    p0 = hull.occupied_points()
    spacing = float(hull.spacing.max())
    behind = lambda p: (p[:, 1] > BOX[1][1] + 3 * spacing).sum()  # noqa: E731
    box = _inside_box(p0).sum()
    assert behind(p0) > 0.3 * box

    def cut(top_layers):
        return cut_to_footprint(hull, Ks, w2cs, masks, UP, 1.0, depths=depths, rel_tol=0.01, per_node=True,
                                top_layers=top_layers)[0].occupied_points()

    front_only = cut(0.0)
    assert _inside_box(front_only).sum() < 0.7 * box
    with_top = cut(1.0)
    assert _inside_box(with_top).sum() >= 0.95 * box
    assert behind(with_top) < 0.05 * behind(p0)  # (0 here; a thicker slab reaches down into the wedge)
