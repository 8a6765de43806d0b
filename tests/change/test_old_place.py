"""`gscd.change.old_place`: a removed object's old place, changed or still showing it, on a
ray-cast cube in front of a wall with known colours."""

import cv2
import numpy as np
import pytest

from cd2_geometry import box_mask, look_at_w2c, raycast_boxes_depth
from gscd.cameras import make_K
from gscd.change.old_place import OldPlace, old_place, still_there, view_maps
from gscd.change.voxels import VoxelGrid, expand_box, grid_nodes

W, H = 160, 120
K = make_K(150.0, 150.0, W / 2, H / 2)
W2C = look_at_w2c((0.0, -3.0, 0.0), (0.0, 0.0, 0.0))  # camera x = world +x, looking along +y
CUBE = (np.array([-0.2, -0.2, -0.2]), np.array([0.2, 0.2, 0.2]))
WALL = (np.array([-5.0, 2.0, -5.0]), np.array([5.0, 2.2, 5.0]))
PLATE = (np.array([-1.0, -1.01, -1.0]), np.array([0.0, -1.0, 1.0]))  # hides the cube's left half
EYE3 = np.eye(3)


def _grid(lo, hi, res=40):
    blo, bhi = expand_box(lo, hi, 1.8)
    nodes = grid_nodes(blo, bhi, res)
    return VoxelGrid(np.all((nodes >= lo) & (nodes <= hi), axis=-1), blo, bhi)


def _wall_image():
    """A smooth blue-green wall pattern, uint8 (H, W, 3)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    img = np.stack([30 + 20 * np.sin(u / 9.0), 120 + 60 * np.sin(v / 7.0), 150 + 50 * np.cos((u + v) / 11.0)], -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _scene(boxes):
    """(render with the cube painted red over the wall, depth) of the scene ``boxes``."""
    depth = raycast_boxes_depth(boxes, K, W2C, W, H)
    img = _wall_image()
    d_cube = raycast_boxes_depth([CUBE], K, W2C, W, H, background=np.inf)
    img[np.abs(depth - d_cube) < 1e-9] = (210, 40, 40)
    if any(b is PLATE for b in boxes):
        d_plate = raycast_boxes_depth([PLATE], K, W2C, W, H, background=np.inf)
        img[np.abs(depth - d_plate) < 1e-9] = (230, 220, 60)
    return img, depth.astype(np.float32)


def _fraction(places):
    return sum(p.changed for p in places) / sum(p.visible for p in places)


def _place(render, capture, depth, homography=EYE3):
    return old_place(_grid(*CUBE), K[None], W2C[None], view_maps([render], [capture], [depth], [homography], 8.0))


def test_an_object_still_there_is_unchanged_and_a_removed_one_changed_everywhere():
    render, depth = _scene([CUBE, WALL])
    silhouette = box_mask(*CUBE, K, W2C, W, H)
    same = _place(render, render.copy(), depth)
    assert abs(same[0].visible - silhouette.sum()) < 0.1 * silhouette.sum()
    assert same[0].changed == 0 and still_there(same, 0.9, 50)
    gone = _place(render, _wall_image(), depth)  # the wall where the cube was
    assert _fraction(gone) > 0.97 and not still_there(gone, 0.9, 50)


def test_only_the_visible_old_place_counts():
    # The plate in front hides the cube's left half before and after the change: those pixels
    # are not the cube's old place (unchanged there, they would read as "still there").
    render, depth = _scene([CUBE, PLATE, WALL])
    d_cube = raycast_boxes_depth([CUBE], K, W2C, W, H, background=np.inf)
    visible = box_mask(*CUBE, K, W2C, W, H) & (np.abs(depth - d_cube) < 1e-4)  # depth is float32
    capture = render.copy()
    capture[visible] = _wall_image()[visible]  # the cube removed
    place = _place(render, capture, depth)
    assert abs(place[0].visible - visible.sum()) < 0.15 * visible.sum()
    assert _fraction(place) > 0.95 and not still_there(place, 0.9, 50)


def test_a_new_object_covering_most_of_it_leaves_the_rest_unchanged():
    # Something new covers the cube's left 70 %: those pixels changed, the rest still shows it.
    render, depth = _scene([CUBE, WALL])
    silhouette = box_mask(*CUBE, K, W2C, W, H)
    cols = np.flatnonzero(silhouette.any(0))
    cover = np.zeros_like(silhouette)
    cover[:, : cols[0] + int(0.7 * len(cols))] = True
    capture = render.copy()
    capture[cover & silhouette] = (90, 90, 90)
    place = _place(render, capture, depth)
    assert 0.6 < _fraction(place) < 0.8
    assert still_there(place, 0.9, 50) and not still_there(place, 0.5, 50)


def test_the_exposure_and_the_homography_are_undone_first():
    render, depth = _scene([CUBE, WALL])
    brighter = np.clip(render.astype(np.float32) * 1.25 + 5, 0, 255).astype(np.uint8)
    assert still_there(_place(render, brighter, depth), 0.9, 50)
    # The capture is the render moved 6 px right; its homography maps it back.
    shift = np.float32([[1, 0, 6], [0, 1, 0]])
    moved = cv2.warpAffine(render, shift, (W, H), borderMode=cv2.BORDER_REPLICATE)
    back = np.array([[1.0, 0, -6], [0, 1, 0], [0, 0, 1]])
    assert _fraction(_place(render, moved, depth, back)) < 0.02
    assert _fraction(_place(render, moved, depth)) > 0.05


def test_too_little_of_it_visible_decides_nothing():
    places = [OldPlace(30, 0), OldPlace(15, 1)]
    assert not still_there(places, 0.9, 50) and still_there(places, 0.9, 40)
    assert not still_there([OldPlace(0, 0)], 0.9, 1)


def test_views_whose_images_do_not_match_are_named():
    render, depth = _scene([CUBE, WALL])
    with pytest.raises(ValueError, match="view 1"):
        view_maps([render, render], [render, render[:-1]], [depth, depth], [EYE3, EYE3], 8.0)
    with pytest.raises(ValueError, match="1 renders, 2 captures"):
        view_maps([render], [render, render], [depth, depth], [EYE3, EYE3], 8.0)

