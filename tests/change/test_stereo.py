"""Plane-sweep stereo and free-space carving (gscd.change.stereo) on ray-cast textured planes."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from gscd.cameras import look_at_w2c, make_K
from gscd.change.inserted import carve_seen_through, carve_seen_through_both, segment_inserted
from gscd.change.segment3d import Segment3DParams
from gscd.change.stereo import (
    StereoParams,
    consistent_depths,
    hull_depth_maps,
    hull_depth_maps_both,
    in_front_of_depth,
    plane_homography,
    plane_sweep_depth,
    slanted_families,
)
from gscd.change.voxels import VoxelGrid

W, H = 120, 90
K = make_K(110.0, 110.0, W / 2, H / 2)
PLATE = 0.25  # the object's front face: the square |x|, |y| <= PLATE on the plane z = 0
EYES = [(-0.3, 0.0, -2.0), (0.0, 0.0, -2.0), (0.3, 0.05, -2.0), (0.0, 0.3, -2.0)]


def _texture(seed):
    rng = np.random.default_rng(seed)
    return rng.random((3, 48, 48)) * 255  # 3 channels over world [-0.6, 0.6]^2, bilinear


def _sample(tex, x, y):
    r, c = (y + 0.6) / 1.2 * 47, (x + 0.6) / 1.2 * 47
    return np.stack([map_coordinates(t, [r, c], order=1, mode="reflect") for t in tex], -1)


def _render(w2c, plate_tex, wall_tex):
    """(H, W, 3) uint8: a textured plate at z = 0 in front of a textured wall at z = 0.5."""
    c2w = np.linalg.inv(w2c)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t0 = -o[2] / d[..., 2]
    x0, y0 = o[0] + t0 * d[..., 0], o[1] + t0 * d[..., 1]
    on_plate = (np.abs(x0) <= PLATE) & (np.abs(y0) <= PLATE)
    t1 = (0.5 - o[2]) / d[..., 2]
    img = _sample(wall_tex, o[0] + t1 * d[..., 0], o[1] + t1 * d[..., 1])
    img[on_plate] = _sample(plate_tex, x0, y0)[on_plate]
    return img.clip(0, 255).astype(np.uint8), on_plate


@pytest.fixture(scope="module")
def views():
    plate, wall = _texture(0), _texture(1)
    w2cs = np.stack([look_at_w2c(e, np.add(e, (0, 0, 1)), up=(0, -1, 0)) for e in EYES])
    out = [_render(w, plate, wall) for w in w2cs]
    return [o[0] for o in out], [o[1] for o in out], np.repeat(K[None], len(EYES), 0), w2cs


def test_plane_homography_maps_a_plane_point_to_its_projection():
    w_ref, w_src = look_at_w2c((0, 0, -2), (0, 0, 0)), look_at_w2c((0.4, 0.1, -1.8), (0, 0, 0))
    X = np.array([0.1, -0.05, 0.2])
    Xr = w_ref[:3, :3] @ X + w_ref[:3, 3]
    Xs = w_src[:3, :3] @ X + w_src[:3, 3]
    ur = K @ Xr / Xr[2] - [0.5, 0.5, 0]  # OpenCV pixel centres
    us = K @ Xs / Xs[2] - [0.5, 0.5, 0]
    h = plane_homography(K, w_ref, K, w_src, Xr[2]) @ ur
    np.testing.assert_allclose(h[:2] / h[2], us[:2], atol=1e-9)


def test_plane_sweep_finds_the_plate_depth(views):
    imgs, masks, Ks, w2cs = views
    mask = masks[1]
    depth, score = plane_sweep_depth(imgs[1], Ks[1], w2cs[1], [imgs[i] for i in (0, 2, 3)], Ks[[0, 2, 3]],
                                     w2cs[[0, 2, 3]], mask, (1.6, 2.6), StereoParams(planes=64))
    got = np.isfinite(depth)
    assert not got[~mask].any() and np.isnan(score[~mask]).all()
    assert got[mask].mean() > 0.8
    err = np.abs(depth[got] - 2.0) / 2.0
    assert np.median(err) < 0.01 and np.mean(err < 0.03) > 0.95


def test_plane_sweep_refuses_bad_arguments(views):
    imgs, masks, Ks, w2cs = views
    with pytest.raises(ValueError, match="depth_range"):
        plane_sweep_depth(imgs[0], Ks[0], w2cs[0], imgs[1:2], Ks[1:2], w2cs[1:2], masks[0], (2.0, 1.0))
    with pytest.raises(ValueError, match="window"):
        plane_sweep_depth(imgs[0], Ks[0], w2cs[0], imgs[1:2], Ks[1:2], w2cs[1:2], masks[0], (1.0, 2.0),
                          StereoParams(window=4))


def test_textureless_pixels_get_no_depth(views):
    imgs, masks, Ks, w2cs = views
    flat = [np.full_like(i, 128) for i in imgs]
    depth, _ = plane_sweep_depth(flat[1], Ks[1], w2cs[1], flat[:1], Ks[:1], w2cs[:1], masks[1], (1.6, 2.6))
    assert np.isnan(depth).all()


def test_in_front_of_depth_known_answer():
    w2c = np.eye(4)[None]
    depth = np.full((H, W), np.nan)
    depth[:, : W // 2] = 2.0  # left half: a surface at z = 2; right half unknown
    px = lambda col, z: [(col + 0.5 - K[0, 2]) / K[0, 0] * z, 0.0, z]  # noqa: E731
    pts = np.array([px(10, 1.5), px(10, 1.97), px(10, 2.5), px(100, 1.0), px(10, -1.0)])
    got = in_front_of_depth(pts, [depth], K[None], w2c, 0.02)
    np.testing.assert_array_equal(got, [True, False, False, False, False])


def _slab(res=(40, 40, 40)):
    # A hull the silhouettes cannot cut: the plate's prism from 0.3 in front of it to 0.2 behind.
    lo, hi = np.array([-PLATE, -PLATE, -0.3]), np.array([PLATE, PLATE, 0.2])
    return VoxelGrid(np.ones(res, bool), lo, hi)


def test_carving_removes_the_space_in_front_of_the_plate(views):
    imgs, masks, Ks, w2cs = views
    grid = _slab()
    carved = carve_seen_through(grid, imgs, masks, Ks, w2cs, 0.02, StereoParams())
    p = grid.node_points()
    z, occ = p[..., 2], carved.occupancy
    assert occ[z >= 0].mean() > 0.99  # the object (behind its front face) stays
    # The slab's rim in front of the plate is outside some views' silhouettes (a hull would not
    # have it) and is seen through by none; its middle is seen through by all.
    mid = (np.abs(p[..., 0]) < 0.15) & (np.abs(p[..., 1]) < 0.15)
    assert occ[mid & (z < -0.08)].mean() < 0.02
    assert not occ[mid & (z < -0.2)].any()


def test_segment_inserted_carves_with_images_and_margin(views):
    imgs, masks, Ks, w2cs = views
    lo, hi = np.array([-0.6, -0.6, -0.6]), np.array([0.6, 0.6, 0.6])
    off = Segment3DParams(resolution=32, inserted_min_views=3, inserted_erosion=0)
    on = Segment3DParams(resolution=32, inserted_min_views=3, inserted_erosion=0, inserted_stereo_margin=0.02)
    plain = segment_inserted(masks, Ks, w2cs, lo, hi, off, images=imgs).grid
    same = segment_inserted(masks, Ks, w2cs, lo, hi, on).grid  # no images: nothing to carve with
    carved = segment_inserted(masks, Ks, w2cs, lo, hi, on, images=imgs).grid
    np.testing.assert_array_equal(plain.occupancy, same.occupancy)
    def front(grid):  # nearest occupied z over the plate's middle
        p = grid.occupied_points()
        return p[(np.abs(p[:, 0]) < 0.15) & (np.abs(p[:, 1]) < 0.15), 2].min()

    # The hull of four views from one side runs far in front of the plate; carving ends it there.
    assert front(plain) < -0.3
    assert -0.1 < front(carved) < 0.05
    assert carved.occupancy.sum() < 0.8 * plain.occupancy.sum()
    with pytest.raises(ValueError, match="images"):
        segment_inserted(masks, Ks, w2cs, lo, hi, on, images=imgs[:2])


def test_consistency_drops_depths_no_other_view_confirms(views):
    _, masks, Ks, w2cs = views
    # True z-depth of the plate: every camera is 2 in front of it, looking along +z.
    depths = [np.where(m, 2.0, np.nan) for m in masks]
    wrong = depths[1].copy()
    wrong[40:50, 50:60] = 2.3
    out = consistent_depths([depths[0], wrong] + depths[2:], Ks, w2cs, 0.01)
    assert np.isnan(out[1][40:50, 50:60]).all()
    kept = np.isfinite(out[1]) & masks[1]
    assert kept.sum() >= 0.9 * (masks[1].sum() - 100)
    np.testing.assert_array_equal(np.isfinite(out[0]) <= masks[0], True)


def test_hull_depth_maps_fill_reaches_the_outline(views):
    imgs, masks, Ks, w2cs = views
    nodes = _slab((12, 12, 12)).node_points().reshape(-1, 3)
    plain = hull_depth_maps(nodes, imgs, masks, Ks, w2cs, StereoParams(fill=0))
    filled = hull_depth_maps(nodes, imgs, masks, Ks, w2cs, StereoParams(fill=3))
    for p, f, m in zip(plain, filled, masks):
        assert np.isfinite(f).sum() > np.isfinite(p).sum()
        assert not np.isfinite(f[~m]).any()
        both = np.isfinite(p)
        np.testing.assert_array_equal(f[both], p[both])


OCC_Z, OCC = -0.6, (0.1, 0.0, 0.1)  # an occluder square at z = -0.6: centre x, y and half-side


def _render_occluded(w2c, plate_tex, occ_tex, wall_tex):
    """`_render` with a textured square in front of the plate; returns the image, the merged
    mask (plate or occluder, as a move-in mask of two changed objects) and the occluder mask."""
    img, on_plate = _render(w2c, plate_tex, wall_tex)
    c2w = np.linalg.inv(w2c)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t = (OCC_Z - o[2]) / d[..., 2]
    x, y = o[0] + t * d[..., 0], o[1] + t * d[..., 1]
    on_occ = (np.abs(x - OCC[0]) <= OCC[2]) & (np.abs(y - OCC[1]) <= OCC[2])
    img = img.copy()
    img[on_occ] = _sample(occ_tex, x, y)[on_occ].clip(0, 255).astype(np.uint8)
    return img, on_plate | on_occ, on_occ


@pytest.fixture(scope="module")
def occluded_views():
    plate, occ, wall = _texture(0), _texture(2), _texture(1)
    w2cs = np.stack([look_at_w2c(e, np.add(e, (0, 0, 1)), up=(0, -1, 0)) for e in EYES])
    out = [_render_occluded(w, plate, occ, wall) for w in w2cs]
    return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out], np.repeat(K[None], len(EYES), 0), w2cs


def test_front_sweep_gives_an_occluder_its_own_depth(occluded_views):
    imgs, masks, occs, Ks, w2cs = occluded_views
    src = [0, 2, 3]
    # The plate's range (z-depth 1.9-2.3) and, with front_range 0.5, down to 0.95: the occluder is at 1.4.
    depth, _ = plane_sweep_depth(imgs[1], Ks[1], w2cs[1], [imgs[i] for i in src], Ks[src], w2cs[src], masks[1],
                                 (1.9, 2.3), StereoParams(front_range=0.5, fill=0))
    on = occs[1] & np.isfinite(depth)
    assert on.sum() > 0.5 * occs[1].sum()  # the rest: windows across its outline
    assert np.median(np.abs(depth[on] - 1.4)) < 0.02
    plain, _ = plane_sweep_depth(imgs[1], Ks[1], w2cs[1], [imgs[i] for i in src], Ks[src], w2cs[src], masks[1],
                                 (1.9, 2.3), StereoParams(fill=0, min_ncc=0.5))
    assert np.median(plain[occs[1] & np.isfinite(plain)]) > 1.9  # inside the plate's range, wrong
    plate = masks[1] & ~occs[1] & np.isfinite(depth)
    assert np.median(np.abs(depth[plate] - 2.0)) < 0.02


def test_front_sweep_keeps_the_object_behind_an_occluder_in_its_mask(occluded_views):
    imgs, masks, _, Ks, w2cs = occluded_views
    # The object: the plate's prism from its front face z = 0 to 0.2 behind; the hull is that prism.
    grid = VoxelGrid(np.ones((30, 30, 12), bool), np.array([-PLATE, -PLATE, 0.0]), np.array([PLATE, PLATE, 0.2]))
    inner = grid.node_points()[..., 2] >= 0.02
    kept = {}
    for front in (None, 0.5):
        # A low correlation floor lets weak matches through, as the real captures' look-alike
        # textures do at 0.8: within the hull's depths alone the occluder's pixels then match at
        # wrong depths behind the plate's face and carve the object there.
        carved = carve_seen_through(grid, imgs, masks, Ks, w2cs, 0.02, StereoParams(front_range=front, min_ncc=0.3))
        kept[front] = carved.occupancy[inner].mean()
    assert kept[0.5] > 0.99
    assert kept[None] < 0.97


def test_sweep_to_the_surface_carves_a_hull_in_front_of_what_was_there(views):
    imgs, masks, Ks, w2cs = views
    # A false move-in mask (the unchanged plate): its hull, here floating 0.8-1.2 in front of
    # the plate, has nothing there; the views see the plate (z-depth 2.0) through it.
    grid = VoxelGrid(np.ones((20, 20, 10), bool), np.array([-0.1, -0.1, -1.2]), np.array([0.1, 0.1, -0.8]))
    surface = [np.where(m, 2.0, np.nan) for m in masks]
    kept = carve_seen_through(grid, imgs, masks, Ks, w2cs, 0.02, StereoParams()).occupancy.mean()
    _, seen = carve_seen_through_both(grid, imgs, masks, Ks, w2cs, 0.02, StereoParams(), surface)
    gone = 1.0 - seen  # the occupancy left, were it carved with the sweep back to the surface
    assert kept > 0.9  # the hull's own depths match nothing there
    assert gone < 0.05


def test_segment_inserted_drops_a_grid_the_views_see_the_old_surface_through(views):
    imgs, masks, Ks, w2cs = views
    # The plate was there before (the surface's z-depth 2.0 is the plate): its "move-in" masks
    # are wrong. Points sampled in a box in front of it (z -0.6 to -0.3, as where two nearby
    # views' cones cross) give a hull whose own depth range holds no match: plain, it stays.
    lo, hi = np.array([-0.6, -0.6, -0.6]), np.array([0.6, 0.6, -0.3])
    surface = [np.where(m, 2.0, 2.5) for m in masks]
    base = dict(resolution=24, inserted_min_views=3, inserted_erosion=0, inserted_stereo_margin=0.02)
    plain = segment_inserted(masks, Ks, w2cs, lo, hi, Segment3DParams(**base), depths=surface, images=imgs)
    assert plain.grid is not None and plain.grid.occupancy.any()
    swept = Segment3DParams(**base, stereo_surface_max_seen_through=0.9)
    gone = segment_inserted(masks, Ks, w2cs, lo, hi, swept, depths=surface, images=imgs)
    assert gone.grid is None and "surface that was there before" in gone.reason
    # The same masks over a surface 0.5 further back (the plate is new) keep their grid.
    far = [np.full(m.shape, 2.5) for m in masks]
    kept = segment_inserted(masks, Ks, w2cs, lo, np.array([0.6, 0.6, 0.6]), swept, depths=far, images=imgs)
    assert kept.grid is not None and kept.grid.occupancy.any()


# A vertical plate turned 45 deg about the vertical axis, seen by views 45-60 deg apart: no
# fronto-parallel plane of the reference view fits it, one of the slanted families does.
_UP = np.array([0.0, -1.0, 0.0])  # world up (the cameras' y axis points down)
_TURN = np.radians(45.0)
_N = np.array([np.sin(_TURN), 0.0, -np.cos(_TURN)])  # the plate's normal, towards the views
_E1 = np.array([np.cos(_TURN), 0.0, np.sin(_TURN)])  # its horizontal axis


def _render_turned(w2c, plate_tex, wall_tex):
    """(image (H, W, 3) uint8, plate mask (H, W), true z-depth (H, W), NaN off the plate)."""
    c2w = np.linalg.inv(w2c)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t = -(o @ _N) / (d @ _N)  # rays have camera-z 1, so t is the z-depth
    X = o + t[..., None] * d
    x, y = X @ _E1, X[..., 1]
    on = (np.abs(x) <= 0.3) & (np.abs(y) <= 0.3) & (t > 0)
    t1 = (0.8 - o[2]) / d[..., 2]
    img = _sample(wall_tex, o[0] + t1 * d[..., 0], o[1] + t1 * d[..., 1])
    img[on] = _sample(plate_tex, x, y)[on]
    return img.clip(0, 255).astype(np.uint8), on, np.where(on, t, np.nan)


@pytest.fixture(scope="module")
def turned_views():
    plate, wall = _texture(0), _texture(1)
    eyes = [(0.0, 0.0, -2.0), (-1.6, 0.1, -1.2), (1.2, 0.2, -1.6)]
    w2cs = np.stack([look_at_w2c(e, (0, 0, 0), up=(0, -1, 0)) for e in eyes])
    out = [_render_turned(w, plate, wall) for w in w2cs]
    return [o[0] for o in out], [o[1] for o in out], [o[2] for o in out], np.repeat(K[None], 3, 0), w2cs


def test_plane_homography_with_a_normal_maps_a_slanted_plane_point():
    w_ref, w_src = look_at_w2c((0, 0, -2), (0, 0, 0)), look_at_w2c((-1.2, 0.1, -1.5), (0, 0, 0))
    R = w_ref[:3, :3]
    n_cam = R @ _N
    offset = float(n_cam @ w_ref[:3, 3])  # the plate's plane (through the world origin) in the reference frame
    X = 0.2 * _E1 + np.array([0.0, -0.1, 0.0])  # a point on it
    Xr, Xs = R @ X + w_ref[:3, 3], w_src[:3, :3] @ X + w_src[:3, 3]
    assert abs(n_cam @ Xr - offset) < 1e-12
    ur, us = K @ Xr / Xr[2] - [0.5, 0.5, 0], K @ Xs / Xs[2] - [0.5, 0.5, 0]
    h = plane_homography(K, w_ref, K, w_src, offset, n_cam) @ ur
    np.testing.assert_allclose(h[:2] / h[2], us[:2], atol=1e-9)
    h0 = plane_homography(K, w_ref, K, w_src, Xr[2]) @ ur  # fronto-parallel through Xr: the same point
    np.testing.assert_allclose(h0[:2] / h0[2], us[:2], atol=1e-9)


def test_slanted_families_face_the_view():
    nodes = np.random.default_rng(0).uniform(-0.3, 0.3, (500, 3))
    w2c = look_at_w2c((0.0, -1.0, -2.0), (0, 0, 0), up=(0, -1, 0))
    fam = slanted_families(nodes, w2c, _UP, 16)
    assert len(fam) == 4
    u = w2c[:3, :3] @ _UP
    normals = np.array([n for n, _ in fam])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    np.testing.assert_allclose(normals[0], u, atol=1e-12)  # the horizontal planes
    np.testing.assert_allclose(normals[1:] @ u, 0.0, atol=1e-12)  # vertical planes
    to_cam = -(nodes @ w2c[:3, :3].T + w2c[:3, 3]).mean(0)
    assert normals[1] @ to_cam > 0 and abs(normals[1] @ normals[2] - np.cos(np.radians(45))) < 1e-9
    X = nodes @ w2c[:3, :3].T + w2c[:3, 3]
    for n, offsets in fam:
        assert len(offsets) == 16 and offsets.min() < (X @ n).min() and offsets.max() > (X @ n).max()
    # A view looking straight down has no horizontal direction to face.
    assert slanted_families(np.zeros((2, 3)), look_at_w2c((0, -2.0, 0), (0, 0, 0), up=(0, 0, 1)), _UP, 16) == []


def test_slanted_planes_recover_a_turned_face_fronto_planes_miss(turned_views):
    imgs, masks, truth, Ks, w2cs = turned_views
    grid = VoxelGrid(np.ones((30, 30, 30), bool), np.full(3, -0.35), np.full(3, 0.35))
    nodes = grid.occupied_points()
    raw = StereoParams(fill=0, median=1)
    fronto = hull_depth_maps_both(nodes, imgs, masks, Ks, w2cs, raw, None, grid, _UP)[0][0]
    slanted = hull_depth_maps_both(nodes, imgs, masks, Ks, w2cs, replace(raw, slanted_planes=64), None, grid, _UP)[0][0]
    m = masks[0]
    assert np.isfinite(fronto[m]).mean() < 0.1
    got = m & np.isfinite(slanted)
    assert got.sum() > 0.4 * m.sum() and not np.isfinite(slanted[~m]).any()
    err = np.abs(slanted[got] - truth[0][got]) / truth[0][got]
    assert np.mean(err < 0.01) > 0.95
    # Without the support's up there are no slanted families: the fronto-parallel result.
    same = hull_depth_maps_both(nodes, imgs, masks, Ks, w2cs, replace(raw, slanted_planes=64), None, grid, None)[0][0]
    np.testing.assert_array_equal(np.isfinite(same), np.isfinite(fronto))


def test_hull_margin_keeps_each_pixel_s_depth_inside_the_hull(views):
    imgs, masks, Ks, w2cs = views
    # Over the plate's left half the hull holds only a slab 0.1-0.2 in front of it; over its right
    # half, the plate itself. Every plane of the range counts everywhere without the margin, so
    # the left half finds the plate too; with it, a left pixel's depth lies in the slab or is none.
    lo, hi = np.array([-PLATE, -PLATE, -0.3]), np.array([PLATE, PLATE, 0.2])
    nodes = VoxelGrid(np.ones((20, 20, 20), bool), lo, hi).node_points()
    x, z = nodes[..., 0], nodes[..., 2]
    occ = np.where(x < -0.05, (z >= -0.2) & (z <= -0.1), np.abs(z) <= 0.05)
    grid = VoxelGrid(occ, lo, hi)
    pts = grid.occupied_points()
    free = hull_depth_maps_both(pts, imgs, masks, Ks, w2cs, StereoParams(fill=0), None, grid)[0][1]
    kept = hull_depth_maps_both(pts, imgs, masks, Ks, w2cs, StereoParams(fill=0, hull_margin=0), None, grid)[0][1]
    # View 1 sits at z = -2 looking along +z: world x of a pixel at depth d, column c.
    cols = np.arange(W)[None, :] + 0.5
    left = masks[1] & ((cols - K[0, 2]) / K[0, 0] * 2.0 < -0.1)
    on_plate = left & np.isfinite(free) & (np.abs(free - 2.0) < 0.02)
    assert on_plate.sum() > 0.5 * left.sum()
    got = left & np.isfinite(kept)
    spacing = (hi - lo)[2] / 19
    assert np.all((kept[got] >= 1.8 - 2 * spacing) & (kept[got] <= 1.9 + 2 * spacing))
