import numpy as np
import pytest
import torch

from cd2_geometry import box_mask, look_at_w2c, raycast_boxes_depth
from gscd.cameras import make_K
from gscd.change.project import ProjectParams, add_covered, initial_mask, project_masks
from gscd.change.voxels import VoxelGrid, expand_box, grid_nodes

torch.set_num_threads(1)
W, H = 160, 120
K = make_K(150.0, 150.0, W / 2, H / 2)
W2C = look_at_w2c((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))  # camera x = world +x, looking along +y
CUBE = (np.array([-0.2, -0.2, -0.2]), np.array([0.2, 0.2, 0.2]))
WALL = (np.array([-5.0, 2.0, -5.0]), np.array([5.0, 2.2, 5.0]))


def _grid(lo, hi, res=40):
    blo, bhi = expand_box(lo, hi, 1.8)
    nodes = grid_nodes(blo, bhi, res)
    return VoxelGrid(np.all((nodes >= lo) & (nodes <= hi), axis=-1), blo, bhi)


def _visible(obj, scene_boxes):
    """Pixels where the object is the first surface hit: its exact visible silhouette."""
    d_all = raycast_boxes_depth(scene_boxes, K, W2C, W, H)
    d_obj = raycast_boxes_depth([obj], K, W2C, W, H, background=np.inf)
    return box_mask(*obj, K, W2C, W, H) & (np.abs(d_all - d_obj) < 1e-9), d_all


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_initial_mask_covers_the_silhouette_without_holes():
    truth = box_mask(*CUBE, K, W2C, W, H)
    m = initial_mask(_grid(*CUBE), None, K, W2C, W, H)
    assert m[truth].mean() > 0.99
    assert _iou(m, truth) > 0.85


def test_a_closed_footprint_fills_the_gaps_without_a_fringe():
    """Nodes 1.06 px apart: grown by half a footprint rounded up, every node paints 3 x 3 pixels
    and the mask gains a pixel all round; closed, the gaps between node pixels are filled and
    the outline stays. Nodes 0.92 px apart are not grown either way."""
    truth = box_mask(*CUBE, K, W2C, W, H)
    g = _grid(*CUBE, res=35)
    z = g.occupied_points() @ W2C[2, :3] + W2C[2, 3]
    assert 1.0 < 150.0 * g.spacing.max() / np.median(z) < 1.1
    grown = initial_mask(g, None, K, W2C, W, H)
    closed = initial_mask(g, None, K, W2C, W, H, closed=True)
    assert grown[truth].all() and (grown & ~truth).sum() > 0.15 * truth.sum()
    assert closed[truth].all() and not (closed & ~truth).any()
    fine = _grid(*CUBE, res=40)
    assert np.array_equal(initial_mask(fine, None, K, W2C, W, H), initial_mask(fine, None, K, W2C, W, H, closed=True))


def test_occluder_hides_half_the_object_move_out():
    # A plate between camera and object hides the object's left half (world x < 0).
    plate = (np.array([-1.0, -1.01, -1.0]), np.array([0.0, -1.0, 1.0]))
    visible, depth = _visible(CUBE, [CUBE, plate, WALL])
    full = box_mask(*CUBE, K, W2C, W, H)
    assert 0.4 < visible.sum() / full.sum() < 0.6
    res = project_masks([_grid(*CUBE)], [None], K, W2C, W, H, depth)
    assert res.initial[0][full].all()  # the projection alone ignores the plate
    m = res.mask
    assert _iou(m, visible) > 0.9
    hidden = full & ~visible
    assert m[hidden].mean() < 0.02
    off = project_masks([_grid(*CUBE)], [None], K, W2C, W, H, None, ProjectParams(occlusion_check=False))
    assert np.array_equal(off.mask, res.initial[0])


def test_occluder_hides_half_the_moved_object_move_in():
    # dT: 90 degrees about z, then 0.5 along x; the cube lands on x in [0.3, 0.7].
    dT = np.eye(4)
    dT[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    dT[:3, 3] = [0.5, 0.0, 0.0]
    moved = (CUBE[0] + [0.5, 0, 0], CUBE[1] + [0.5, 0, 0])
    plate = (np.array([-1.0, -1.01, -1.0]), np.array([0.357, -1.0, 1.0]))  # edge on the cube front face centre line
    visible, depth = _visible(moved, [moved, plate, WALL])
    full = box_mask(*moved, K, W2C, W, H)
    assert 0.4 < visible.sum() / full.sum() < 0.6
    res = project_masks([_grid(*CUBE)], [dT], K, W2C, W, H, depth)
    assert _iou(res.mask, visible) > 0.9
    assert res.mask[full & ~visible].mean() < 0.02
    # Without dT the same depth map finds nothing of the object at its old place but the wall.
    old = project_masks([_grid(*CUBE)], [None], K, W2C, W, H, depth)
    assert old.mask.sum() < 0.05 * visible.sum()


def test_two_objects_one_in_front_of_the_other():
    front = (np.array([-0.3, -1.2, -0.1]), np.array([0.0, -1.0, 0.1]))
    visible_back, depth = _visible(CUBE, [CUBE, front, WALL])
    visible_front, _ = _visible(front, [CUBE, front, WALL])
    res = project_masks([_grid(*CUBE), _grid(*front)], [None, None], K, W2C, W, H, depth)
    assert _iou(res.per_object[0], visible_back) > 0.9
    assert _iou(res.per_object[1], visible_front) > 0.9
    assert not (res.per_object[0] & res.per_object[1]).any()
    assert np.array_equal(res.mask, res.per_object.any(0))


def test_bad_inputs():
    with pytest.raises(ValueError, match="depth"):
        project_masks([_grid(*CUBE)], [None], K, W2C, W, H, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="pose changes"):
        project_masks([_grid(*CUBE)], [], K, W2C, W, H, None)
    with pytest.raises(ValueError, match="dT"):
        initial_mask(_grid(*CUBE), 2 * np.eye(4), K, W2C, W, H)


def test_holes_inside_the_kept_mask_are_filled_but_not_an_occluder_at_the_outline():
    # The rendered depth strays off the object in a patch inside its silhouette (a 3DGS depth
    # error): without filling that patch is a hole; an occluder reaching the outline stays out.
    plate = (np.array([-1.0, -1.01, -1.0]), np.array([0.0, -1.0, 1.0]))
    visible, depth = _visible(CUBE, [CUBE, plate, WALL])
    rows, cols = np.nonzero(visible)
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    bad = depth.copy()
    bad[r0 - 3:r0 + 4, c0 - 3:c0 + 4] = 1.5  # behind the cube, in front of the wall
    patch = np.zeros_like(visible)
    patch[r0 - 3:r0 + 4, c0 - 3:c0 + 4] = True
    assert visible[patch].all()
    holed = project_masks([_grid(*CUBE)], [None], K, W2C, W, H, bad, ProjectParams(fill_holes=False))
    assert not holed.mask[patch].any()
    filled = project_masks([_grid(*CUBE)], [None], K, W2C, W, H, bad)
    assert filled.mask[patch].all()
    assert _iou(filled.mask, visible) > 0.9
    full = box_mask(*CUBE, K, W2C, W, H)
    assert filled.mask[full & ~visible].mean() < 0.02  # the plate's half stays hidden


def test_add_covered_restores_the_outline_only_near_the_mask():
    truth = np.zeros((40, 60), bool)
    truth[10:30, 15:45] = True
    checked = np.zeros_like(truth)
    checked[11:29, 16:44] = True  # the check dropped the outline ring
    weight = np.where(truth, 0.9, 0.05).astype(np.float32)
    weight[:, 15] = 0.45  # an outline column the object covers less than half of
    weight[2:6, 50:55] = 1.0  # a floater of the object's Gaussians, far from the mask
    out = add_covered(checked, weight, 0.5, 2)
    expect = truth.copy()
    expect[:, 15] = False
    assert np.array_equal(out, expect)
    assert np.array_equal(add_covered(checked, weight, 0.5, 0), checked)
    empty = np.zeros_like(truth)
    assert not add_covered(empty, weight).any()
