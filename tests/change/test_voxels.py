import numpy as np
import pytest
import torch

from gscd.cameras import project

from cd2_geometry import box_mask, look_at_w2c, orbit_cameras
from gscd.change.voxels import (
    VoxelGrid,
    dilate,
    expand_box,
    grid_nodes,
    mask_votes,
    pixel_index,
    pixel_index_views,
    query_occupancy,
    vote_grid,
)

torch.set_num_threads(1)

CUBE_MIN = np.array([-0.2, -0.2, -0.2])
CUBE_MAX = np.array([0.2, 0.2, 0.2])


def _cube_views(W=96, H=72):
    # Rings below, level with and above the cube plus the six face-on views: a visual hull is
    # only as tight as the silhouettes that carve it.
    Ks, w2cs = orbit_cameras(8, 3.0, heights=(-1.5, 0.0, 1.5), W=W, H=H, f=160.0)
    eyes = 3.0 * np.concatenate([np.eye(3), -np.eye(3)])
    faces = [look_at_w2c(e, (0, 0, 0), up=(0, 0, 1) if abs(e[2]) < 1 else (0, 1, 0)) for e in eyes]
    w2cs = np.concatenate([w2cs, np.stack(faces)])
    Ks = np.repeat(Ks[:1], len(w2cs), 0)
    masks = np.stack([box_mask(CUBE_MIN, CUBE_MAX, K, T, W, H) for K, T in zip(Ks, w2cs)])
    return masks, Ks, w2cs


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_vote_recovers_cube():
    masks, Ks, w2cs = _cube_views()
    lo, hi = expand_box(CUBE_MIN, CUBE_MAX, 1.8)
    for res in (32, 64):
        g = vote_grid(lo, hi, res, masks, Ks, w2cs, vote_threshold=0.95, dilation=0)
        nodes = g.node_points()
        truth = np.all((nodes >= CUBE_MIN) & (nodes <= CUBE_MAX), axis=-1)
        assert _iou(g.occupancy, truth) > 0.9, res
        # Only nodes within a node spacing of the faces may be lost to pixel quantisation.
        deep = np.all(np.abs(nodes) <= 0.2 - g.spacing, axis=-1)
        assert g.occupancy[deep].all(), res
    grid = vote_grid(lo, hi, 48, masks, Ks, w2cs, vote_threshold=0.95, dilation=0)
    # One dilation pass keeps the truth and adds at most one shell of nodes.
    dil = vote_grid(lo, hi, 48, masks, Ks, w2cs, vote_threshold=0.95, dilation=1)
    assert dil.occupancy[grid.occupancy].all() and dil.occupancy.sum() > grid.occupancy.sum()
    assert np.array_equal(dil.occupancy, dilate(grid.occupancy, 1))


def test_vote_threshold_rejects_a_minority_mask():
    # Two empty masks out of 30 (93 % agreement): a 0.95 vote rejects everything, a 0.9 vote does not.
    masks, Ks, w2cs = _cube_views()
    masks[[3, 10]] = False
    lo, hi = expand_box(CUBE_MIN, CUBE_MAX, 1.8)
    strict = vote_grid(lo, hi, 24, masks, Ks, w2cs, vote_threshold=0.95, dilation=0)
    loose = vote_grid(lo, hi, 24, masks, Ks, w2cs, vote_threshold=0.9, dilation=0)
    nodes = strict.node_points()
    centre_node = np.unravel_index(np.argmin(np.linalg.norm(nodes, axis=-1)), nodes.shape[:3])
    assert not strict.occupancy[centre_node]
    assert loose.occupancy[centre_node]


def test_vote_with_depths_ignores_views_where_another_object_hides_the_node():
    # An occluder 1 unit from three cameras hides the cube's lower half there: those masks lack
    # it. Without depths the three views out-vote the rest (27/30 = 90 % < 95 %); with the depth
    # maps they do not vote on what they cannot see.
    masks, Ks, w2cs = _cube_views()
    V, H, W = masks.shape
    depths = np.full((V, H, W), 100.0)
    occluded = [3, 10, 17]
    for v in occluded:
        lower = box_mask(CUBE_MIN, np.array([0.2, 0.2, 0.0]), Ks[v], w2cs[v], W, H)
        masks[v] &= ~lower
        depths[v][lower] = 1.0
    lo, hi = expand_box(CUBE_MIN, CUBE_MAX, 1.8)
    plain = vote_grid(lo, hi, 32, masks, Ks, w2cs, vote_threshold=0.95, dilation=0)
    aware = vote_grid(lo, hi, 32, masks, Ks, w2cs, vote_threshold=0.95, dilation=0, depths=depths)
    nodes = plain.node_points()
    deep_low = np.all(np.abs(nodes) <= 0.2 - plain.spacing, axis=-1) & (nodes[..., 2] < -0.05)
    assert deep_low.any() and not plain.occupancy[deep_low].any()
    assert aware.occupancy[deep_low].all()
    # Nothing outside the cube is gained: the views that see past it still carve.
    truth = np.all((nodes >= CUBE_MIN - plain.spacing) & (nodes <= CUBE_MAX + plain.spacing), axis=-1)
    assert not aware.occupancy[~truth].any()
    with pytest.raises(ValueError, match="depth maps"):
        vote_grid(lo, hi, 8, masks, Ks, w2cs, depths=depths[:2])


def test_vote_with_near_depths_lets_a_surface_behind_the_object_carve():
    # A neighbour's surface behind the cube (depth 4, the cube's near side at ~2.8) outside the
    # cube's masks: it hides the nodes beyond it, but it is no occluder of the cube. With the
    # cube's near depth per view those views vote there, and a slab of nodes past the cube that
    # only the masks of views looking through the cube cover is carved.
    masks, Ks, w2cs = _cube_views()
    V, H, W = masks.shape
    depths = np.full((V, H, W), 100.0)
    # Every view but the first sees a "wall" at depth 3.05 everywhere outside the cube's mask.
    depths[1:][~masks[1:]] = 3.05
    lo, hi = expand_box(CUBE_MIN, CUBE_MAX, 1.8)
    near = [np.min(np.stack(np.meshgrid(*[[-0.2, 0.2]] * 3), -1).reshape(-1, 3) @ T[2, :3] + T[2, 3]) for T in w2cs]
    plain = vote_grid(lo, hi, 24, masks, Ks, w2cs, dilation=0)
    any_surface = vote_grid(lo, hi, 24, masks, Ks, w2cs, dilation=0, depths=depths, hidden_margin=0.02, max_hidden=1.0)
    in_front = vote_grid(lo, hi, 24, masks, Ks, w2cs, dilation=0, depths=depths, hidden_margin=0.02, max_hidden=1.0,
                         near=near)
    assert any_surface.occupancy.sum() > plain.occupancy.sum()  # nodes behind the wall escape carving
    assert np.array_equal(in_front.occupancy, plain.occupancy)  # the wall is behind the cube: no occluder
    with pytest.raises(ValueError, match="near"):
        vote_grid(lo, hi, 8, masks, Ks, w2cs, near=near)


def test_vote_with_depths_drops_what_most_views_cannot_see():
    # A wall in front of the cube in every view; only two views' masks show the cube. Its nodes
    # are hidden in 28 of the 30 views that frame them: no view could have carved them, and the
    # two masks' cones are not kept on their own unless max_hidden allows it.
    masks, Ks, w2cs = _cube_views()
    masks[2:] = False
    depths = np.full(masks.shape, 1.0)
    lo, hi = expand_box(CUBE_MIN, CUBE_MAX, 1.8)
    strict = vote_grid(lo, hi, 16, masks, Ks, w2cs, dilation=0, depths=depths, max_hidden=0.5)
    loose = vote_grid(lo, hi, 16, masks, Ks, w2cs, dilation=0, depths=depths, max_hidden=1.0)
    assert not strict.occupancy.any()
    nodes = loose.node_points()
    assert loose.occupancy[np.unravel_index(np.argmin(np.linalg.norm(nodes, axis=-1)), nodes.shape[:3])]


def test_mask_votes_counts_views_that_see_the_point():
    masks, Ks, w2cs = _cube_views()
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -100.0], [0.35, 0.35, 0.0]])
    seen, inside = mask_votes(pts, masks, Ks, w2cs)
    assert seen[0] == len(masks) and inside[0] == len(masks)
    # Far below the cube: seen only where it projects in front of the camera and into the image.
    expect = 0
    for K, T in zip(Ks, w2cs):
        uv, z = project(pts[1:2], K, T)
        expect += bool(z[0] > 0 and 0 <= uv[0, 0] < 96 and 0 <= uv[0, 1] < 72)
    # (only the top camera, looking down through the cube, so inside its mask too)
    assert expect == 1 and seen[1] == 1 and inside[1] == 1
    assert seen[2] == len(masks) and 0 < inside[2] < len(masks)


def test_trilinear_query_inside_outside():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = True
    grid = VoxelGrid(occ, [0, 0, 0], [2, 2, 2])  # nodes at 0, 1, 2 per axis
    pts = np.array(
        [
            [1.0, 1.0, 1.0],  # on the occupied node: 1
            [1.4, 1.0, 1.0],  # 0.6 along x: inside
            [1.6, 1.0, 1.0],  # 0.4: outside
            [1.2, 1.2, 1.0],  # 0.8 * 0.8 = 0.64: inside
            [1.3, 1.3, 1.3],  # 0.7^3 = 0.343: outside
            [5.0, 1.0, 1.0],  # outside the box
        ]
    )
    val = query_occupancy(grid, pts)
    np.testing.assert_allclose(val, [1.0, 0.6, 0.4, 0.64, 0.343, 0.0], atol=1e-6)
    np.testing.assert_array_equal(grid.query(pts), [True, True, False, True, False, False])


def test_query_axis_order_is_xyz():
    # An asymmetric grid catches a transposed grid_sample volume.
    occ = np.zeros((4, 3, 2), bool)
    occ[3, 0, 1] = True
    grid = VoxelGrid(occ, [0, 0, 0], [3, 2, 1])
    assert grid.query(np.array([[3.0, 0.0, 1.0]]))[0]
    assert not grid.query(np.array([[1.0, 0.0, 0.0]]))[0]
    np.testing.assert_allclose(grid.occupied_points(), [[3.0, 0.0, 1.0]])
    assert grid_nodes(grid.bbox_min, grid.bbox_max, grid.resolution)[3, 0, 1].tolist() == [3.0, 0.0, 1.0]


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="bbox_max"):
        VoxelGrid(np.zeros((2, 2, 2), bool), [0, 0, 0], [1, 0, 1])
    with pytest.raises(ValueError, match="resolution"):
        grid_nodes(np.zeros(3), np.ones(3), 1)
    with pytest.raises(ValueError, match="vote_threshold"):
        vote_grid(np.zeros(3), np.ones(3), 4, np.zeros((1, 4, 4), bool), np.eye(3)[None], np.eye(4)[None], 1.5)


def test_pixel_index_views_equals_pixel_index_view_by_view():
    rng = np.random.default_rng(0)
    Ks, w2cs = orbit_cameras(5, 3.0, heights=(0.5,), W=96, H=72, f=160.0)
    # Points around the object, far outside the frame and behind some of the cameras.
    pts = np.concatenate([rng.normal(0, 0.4, (300, 3)), rng.normal(0, 6.0, (300, 3))])
    rows, cols, ok = pixel_index_views(pts, Ks, w2cs, 96, 72)
    assert rows.shape == cols.shape == ok.shape == (len(Ks), len(pts))
    for v in range(len(Ks)):
        r, c, o = pixel_index(pts, Ks[v], w2cs[v], 96, 72)
        np.testing.assert_array_equal(ok[v], o)
        np.testing.assert_array_equal(rows[v], r)
        np.testing.assert_array_equal(cols[v], c)
    assert 0 < ok.mean() < 1


def test_contains_nodes_reads_the_nearest_node():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = occ[2, 0, 0] = True
    g = VoxelGrid(occ, np.zeros(3), np.full(3, 2.0))  # spacing 1: node (i, j, k) at (i, j, k)
    pts = np.array([[1.0, 1.0, 1.0], [1.4, 0.6, 1.49], [1.6, 1.0, 1.0], [2.4, -0.4, 0.2], [2.6, 0.0, 0.0],
                    [-0.6, 1.0, 1.0]])
    np.testing.assert_array_equal(g.contains_nodes(pts), [True, True, False, True, False, False])
