from dataclasses import replace

import numpy as np
import pytest
import torch

from cd2_geometry import box_mask, look_at_w2c, orbit_cameras
from gscd.change.inserted import mask_coverage, segment_inserted
from gscd.change.segment3d import Segment3DParams, gaussians_inside, grow_box, segment_objects

torch.set_num_threads(1)
W, H = 96, 72
CUBE = (np.array([-0.2, -0.2, -0.2]), np.array([0.2, 0.2, 0.2]))


def _views():
    Ks, w2cs = orbit_cameras(8, 3.0, heights=(-1.5, 0.0, 1.5), W=W, H=H, f=160.0)
    eyes = 3.0 * np.concatenate([np.eye(3), -np.eye(3)])
    faces = [look_at_w2c(e, (0, 0, 0), up=(0, 0, 1) if abs(e[2]) < 1 else (0, 1, 0)) for e in eyes]
    w2cs = np.concatenate([w2cs, np.stack(faces)])
    return np.repeat(Ks[:1], len(w2cs), 0), w2cs


def _surface_cloud(lo, hi, n=2000, seed=0):
    rng = np.random.default_rng(seed)
    p = lo + rng.random((n, 3)) * (hi - lo)
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 0, lo[axis], hi[axis])
    return p


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_grow_box_grows_every_edge_once():
    box = np.array([10.0, 20.0, 30.0, 60.0])  # 20 wide, 40 tall
    np.testing.assert_allclose(grow_box(box, 0.05, 100, 100), [9.5, 19.0, 30.5, 61.0])
    np.testing.assert_allclose(grow_box(np.array([0.0, 0.0, 100.0, 50.0]), 0.1, 100, 50), [0, 0, 100, 50])  # clipped


def test_segment_objects_fuses_confident_unoccluded_views():
    Ks, w2cs = _views()
    V = len(Ks)
    truth_masks = np.stack([box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)])
    low_score_view, occluded_view = 2, 5
    calls = []

    def segment_fn(v, boxes):
        calls.append((v, boxes.copy()))
        m = truth_masks[v].copy()
        if v == occluded_view:
            m[:, : W // 2 + 4] = False  # an occluder hides the left half (and a bit)
        score = 0.9 if v == low_score_view else 0.99
        return m[None], np.array([score])

    # A cloud just under the surface: points exactly on it land on silhouette-boundary pixels
    # whose centres fall outside the exact masks in face-on views.
    cloud = _surface_cloud(0.97 * CUBE[0], 0.97 * CUBE[1])
    (res,) = segment_objects([cloud], Ks, w2cs, np.tile([W, H], (V, 1)), segment_fn, Segment3DParams(resolution=48, dilation=0))
    assert len(calls) == V
    expect = [v for v in range(V) if v not in (low_score_view, occluded_view)]
    assert res.views.tolist() == expect
    assert res.check.keep.sum() == V - 2
    assert res.check.in_mask[occluded_view] < 0.8 and res.check.in_mask[0] > 0.99
    assert np.all(res.check.in_image == 1.0)
    # The prompt box is the grown box of the projected cloud.
    b = calls[0][1][0]
    assert np.all(b[:2] >= 0) and np.all(b[2:] <= [W, H])
    ys, xs = np.nonzero(truth_masks[0])
    assert b[0] <= xs.min() + 1 and b[2] >= xs.max() and b[1] <= ys.min() + 1 and b[3] >= ys.max()
    # Grid over the cloud's box grown 1.8x, recovering the cube.
    g = res.grid
    np.testing.assert_allclose(g.bbox_max - g.bbox_min, 1.8 * (cloud.max(0) - cloud.min(0)))
    nodes = g.node_points()
    truth = np.all((nodes >= CUBE[0]) & (nodes <= CUBE[1]), axis=-1)
    assert _iou(g.occupancy, truth) > 0.9


def test_segment_objects_reports_objects_with_no_usable_view():
    Ks, w2cs = _views()
    V = len(Ks)

    def segment_fn(v, boxes):
        return np.ones((1, H, W), bool), np.array([0.5])  # never confident

    (res,) = segment_objects([_surface_cloud(*CUBE)], Ks, w2cs, np.tile([W, H], (V, 1)), segment_fn)
    assert res.grid is None and "no pre-change view" in res.reason and len(res.views) == 0


def test_segment_objects_checks_segmenter_output():
    Ks, w2cs = _views()
    with pytest.raises(ValueError, match="segment_fn"):
        segment_objects([_surface_cloud(*CUBE)], Ks[:1], w2cs[:1], [[W, H]], lambda v, b: (np.zeros((1, 5, 5), bool), [1.0]))


def test_segment_inserted_votes_move_in_masks():
    Ks, w2cs = _views()
    lo, hi = CUBE[0] + [0.5, 0.0, 0.0], CUBE[1] + [0.5, 0.0, 0.0]  # inserted cube off-centre
    masks = [box_mask(lo, hi, K, T, W, H) for K, T in zip(Ks, w2cs)]
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1)
    res = segment_inserted(masks, Ks, w2cs, np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]), params)
    g = res.grid
    nodes = g.node_points()
    truth = np.all((nodes >= lo) & (nodes <= hi), axis=-1)
    assert truth.sum() > 1000  # the grid's box covers the cube
    assert _iou(g.occupancy, truth) > 0.85
    centre = (lo + hi) / 2
    assert np.linalg.norm((g.bbox_min + g.bbox_max) / 2 - centre) < 0.05
    # An inserted grid takes its own dilation (moved / removed grids keep ``dilation``).
    grown = segment_inserted(masks, Ks, w2cs, np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]),
                             Segment3DParams(resolution=48, dilation=0, inserted_dilation=1, inserted_samples=100_000,
                                             seed=1)).grid
    assert (grown.occupancy == g.dilated(1).occupancy).all() and grown.occupancy.sum() > g.occupancy.sum()
    same = segment_inserted(masks, Ks, w2cs, np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]),
                            Segment3DParams(resolution=48, dilation=1, inserted_dilation=None, inserted_samples=100_000,
                                            seed=1)).grid
    assert (same.occupancy == grown.occupancy).all()


def test_gaussians_inside():
    Ks, w2cs = _views()
    masks = np.stack([box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)])
    (res,) = segment_objects(
        [_surface_cloud(*CUBE)], Ks, w2cs, np.tile([W, H], (len(Ks), 1)),
        lambda v, b: (masks[v][None], np.array([0.99])), Segment3DParams(resolution=40, dilation=1),
    )
    means = np.array([[0.0, 0, 0], [0.15, -0.15, 0.1], [0.5, 0, 0], [0, 0, 0.33]])
    assert gaussians_inside(res.grid, means).tolist() == [0, 1]


def _plane_depth(K, w2c, z0):
    """(H, W) z-depth of the plane z = z0 (1e3 where a ray misses it)."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R
    o = -R.T @ t
    s = (z0 - o[2]) / d[..., 2]
    return np.where(s > 0, s, 1e3)


def test_segment_inserted_drops_points_behind_the_pre_change_surface():
    """Three nearby views of a cube standing on a floor leave a hull that runs on through the
    floor along their rays; the floor's depth at those views cuts it there, the cube stays."""
    lo, hi = CUBE
    eyes = [(3.0, 0.0, 1.5), (3.0, 0.5, 1.6), (2.9, -0.4, 1.4)]
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=160.0)[0][0]
    w2cs = np.stack([look_at_w2c(e, (0, 0, 0)) for e in eyes])
    Ks = np.repeat(K[None], 3, 0)
    masks = [box_mask(lo, hi, K, T, W, H) for T in w2cs]
    depths = [_plane_depth(K, T, lo[2]) for T in w2cs]
    params = Segment3DParams(resolution=40, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3)
    box = (np.array([-1.5, -1.5, -1.5]), np.array([1.5, 1.5, 1.5]))
    plain = segment_inserted(masks, Ks, w2cs, *box, params).grid
    carved = segment_inserted(masks, Ks, w2cs, *box, params, depths=depths).grid

    def below_floor(g):
        return (g.occupied_points()[:, 2] < lo[2] - 0.1).sum()

    assert below_floor(plain) > 100  # the cones run on under the floor
    assert below_floor(carved) == 0
    inside = lambda g: np.all((g.occupied_points() >= lo - 0.02) & (g.occupied_points() <= hi + 0.02), 1).sum()
    assert inside(carved) > 0.9 * inside(plain)  # the cube itself is kept


def test_an_inserted_object_behind_where_a_removed_one_stood_needs_the_depth_without_it():
    """In two views a removed object stood in front of where the inserted cube is now: with it in
    the pre-change depth the test carves the cube away; the depth without it keeps the cube (the
    segment3d stage renders that depth, `stages.segment3d.depth_without`)."""
    Ks, w2cs = _views()
    lo, hi = CUBE[0] + [0.5, 0.0, 0.0], CUBE[1] + [0.5, 0.0, 0.0]
    masks = [box_mask(lo, hi, K, T, W, H) for K, T in zip(Ks, w2cs)]
    with_old, without_old = [], []
    for v, m in enumerate(masks):
        d = np.full((H, W), 1e3)  # the background, far behind
        without_old.append(d.copy())
        if v in (0, 1):
            ys, xs = np.nonzero(m)
            zc = ((lo + hi) / 2 @ w2cs[v][:3, :3].T + w2cs[v][:3, 3])[2]
            d[ys.min() - 2:ys.max() + 3, xs.min() - 2:xs.max() + 3] = zc - 0.5  # the removed object's front
        with_old.append(d)
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1)
    box = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    truth = lambda g: np.all((g.node_points() >= lo) & (g.node_points() <= hi), axis=-1)
    hollow = segment_inserted(masks, Ks, w2cs, *box, params, depths=with_old).grid
    assert hollow is None or _iou(hollow.occupancy, truth(hollow)) < 0.2
    kept = segment_inserted(masks, Ks, w2cs, *box, params, depths=without_old).grid
    assert _iou(kept.occupancy, truth(kept)) > 0.85


def test_inserted_erosion_trims_the_hull_surface():
    """Four views leave a hull larger than the cube; one erosion pass takes its outer layer."""
    from scipy.ndimage import binary_erosion

    Ks, w2cs = _views()
    Ks, w2cs = Ks[[0, 2, 4, 9]], w2cs[[0, 2, 4, 9]]
    masks = [box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)]
    box = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    base = dict(resolution=48, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3)
    plain = segment_inserted(masks, Ks, w2cs, *box, Segment3DParams(**base)).grid
    eroded = segment_inserted(masks, Ks, w2cs, *box, Segment3DParams(**base, inserted_erosion=1)).grid
    assert (eroded.occupancy == binary_erosion(plain.occupancy)).all()
    truth = np.all((plain.node_points() >= CUBE[0]) & (plain.node_points() <= CUBE[1]), axis=-1)
    outside = lambda g: (g.occupancy & ~truth).sum()
    assert outside(plain) > 0.1 * truth.sum()  # the hull overshoots the cube
    assert outside(eroded) < 0.8 * outside(plain)
    assert (eroded.occupancy & truth).sum() > 0.8 * truth.sum()


def test_inserted_masks_of_no_one_object_give_no_grid():
    """The hull of one object's masks covers each mask; masks that disagree (here alternate
    halves of the cube's silhouette, as masks of different objects grouped together) intersect
    in a phantom that covers only part of each, and with ``inserted_min_coverage`` it is dropped."""
    Ks, w2cs = _views()
    Ks, w2cs = Ks[[0, 3, 5, 8]], w2cs[[0, 3, 5, 8]]
    box = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3,
                             inserted_min_coverage=0.8)
    whole = [box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)]
    res = segment_inserted(whole, Ks, w2cs, *box, params)
    assert res.grid is not None and mask_coverage(res.grid, whole, Ks, w2cs).min() > 0.97
    halves = []
    for i, m in enumerate(whole):
        cx = int(np.median(np.nonzero(m)[1]))
        h = m.copy()
        if i % 2 == 0:
            h[:, cx:] = False
        else:
            h[:, :cx] = False
        halves.append(h)
    off = segment_inserted(halves, Ks, w2cs, *box, replace(params, inserted_min_coverage=None))
    assert off.grid is not None and mask_coverage(off.grid, halves, Ks, w2cs).max() < 0.7
    dropped = segment_inserted(halves, Ks, w2cs, *box, params)
    assert dropped.grid is None and "not of one object" in dropped.reason


def test_mask_ray_samples_lie_on_mask_rays_inside_the_box():
    from gscd.change.inserted import mask_ray_samples
    from gscd.change.voxels import mask_votes

    Ks, w2cs = _views()
    masks = [box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)]
    lo, hi = np.array([-1.0, -1, -1]), np.array([1.0, 1, 1])
    pts = mask_ray_samples(masks, Ks, w2cs, lo, hi, 4000, np.random.default_rng(0))
    assert len(pts) > 3500 and np.all((pts >= lo - 1e-9) & (pts <= hi + 1e-9))
    per_view = len(pts) // len(masks)
    for v in range(len(masks)):  # each view's share projects into that view's mask
        _, inside = mask_votes(pts[v * per_view:(v + 1) * per_view], masks[v:v + 1], Ks[v:v + 1], w2cs[v:v + 1])
        assert inside.mean() > 0.99


def test_segment_inserted_finds_a_small_object_in_a_large_scene_box():
    """A 0.4 m cube in a 10 m box: uniform samples almost never land in it, mask-ray samples do."""
    Ks, w2cs = _views()
    masks = [box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)]
    big = (np.array([-5.0, -5, -5]), np.array([5.0, 5, 5]))
    uniform = Segment3DParams(resolution=40, dilation=0, inserted_samples=20_000, seed=1, inserted_sampling="uniform")
    assert segment_inserted(masks, Ks, w2cs, *big, uniform).grid is None
    rays = Segment3DParams(resolution=40, dilation=0, inserted_samples=20_000, seed=1)
    g = segment_inserted(masks, Ks, w2cs, *big, rays).grid
    truth = np.all((g.node_points() >= CUBE[0]) & (g.node_points() <= CUBE[1]), axis=-1)
    assert _iou(g.occupancy, truth) > 0.85


def test_a_template_spilling_past_its_object_still_gets_a_grid():
    """A template whose points spill beside the object (blended depth at its outline) has under
    80 % of its points in the object's mask in every view: the views within 80 % of the best
    fraction (0.8) are fused, a half-hidden view still is not, and the grid is the cube's."""
    Ks, w2cs = _views()
    V = len(Ks)
    truth_masks = np.stack([box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)])
    occluded_view = 5

    def segment_fn(v, boxes):
        m = truth_masks[v].copy()
        if v == occluded_view:
            m[:, : W // 2 + 4] = False
        return m[None], np.array([0.99])

    rng = np.random.default_rng(1)
    core = _surface_cloud(0.97 * CUBE[0], 0.97 * CUBE[1], n=1400)
    halo = rng.normal(0, 1, (600, 3))
    halo = halo / np.linalg.norm(halo, axis=1, keepdims=True) * 0.45  # a shell around the cube
    cloud = np.concatenate([core, halo])
    p = Segment3DParams(resolution=48, dilation=0)
    (res,) = segment_objects([cloud], Ks, w2cs, np.tile([W, H], (V, 1)), segment_fn, p)
    assert res.check.in_mask.max() < 0.8  # the authors' rule keeps no view
    assert res.grid is not None and "best" in res.reason
    assert occluded_view not in res.views.tolist() and len(res.views) >= V - 4
    nodes = res.grid.node_points()
    truth = np.all((nodes >= CUBE[0]) & (nodes <= CUBE[1]), axis=-1)
    assert _iou(res.grid.occupancy, truth) > 0.8
    (off,) = segment_objects([cloud], Ks, w2cs, np.tile([W, H], (V, 1)), segment_fn,
                             Segment3DParams(resolution=48, dilation=0, relative_in_mask=None))
    assert off.grid is None


def test_inserted_phantom_covering_one_mask_only_gives_no_grid():
    """Two views' masks of one object and a third view's mask of a smaller object seen across
    it: the hull is where the third cone crosses the first two, covers that mask whole and
    little of the others; with ``inserted_median_coverage`` it is dropped."""
    Ks, w2cs = _views()
    Ks, w2cs = Ks[[0, 3, 5]], w2cs[[0, 3, 5]]
    box = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3,
                             inserted_min_coverage=0.8, inserted_median_coverage=0.6)
    whole = [box_mask(*CUBE, K, T, W, H) for K, T in zip(Ks, w2cs)]
    res = segment_inserted(whole, Ks, w2cs, *box, params)
    assert res.grid is not None and np.median(mask_coverage(res.grid, whole, Ks, w2cs)) > 0.95
    ys, xs = np.nonzero(whole[2])
    cy, cx, r = int(np.median(ys)), int(np.median(xs)), max(2, (xs.max() - xs.min()) // 6)
    patch = np.zeros_like(whole[2])
    patch[cy - r:cy + r, cx - r:cx + r] = True
    masks = whole[:2] + [patch]
    off = segment_inserted(masks, Ks, w2cs, *box, replace(params, inserted_median_coverage=None))
    cover = mask_coverage(off.grid, masks, Ks, w2cs)
    assert off.grid is not None and cover.max() > 0.8 and np.median(cover) < 0.6, cover
    dropped = segment_inserted(masks, Ks, w2cs, *box, params)
    assert dropped.grid is None and "median" in dropped.reason


@pytest.mark.parametrize("bad, match", [({"vote_hidden_margin": -0.1}, "vote_hidden_margin"),
                                        ({"vote_max_hidden": 1.5}, "vote_max_hidden"),
                                        ({"stereo_front_range": 1.0}, "stereo_front_range"),
                                        ({"stereo_front_planes": -1}, "stereo_front_planes"),
                                        ({"stereo_surface_max_seen_through": 0.0}, "stereo_surface_max_seen_through"),
                                        ({"inserted_footprint_max_uncover": 0.0}, "inserted_footprint_max_uncover"),
                                        ({"inserted_footprint_restore": -1}, "inserted_footprint_restore"),
                                        ({"stereo_hull_margin": -1}, "stereo_hull_margin"),
                                        ({"stereo_slanted_planes": 1}, "stereo_slanted_planes"),
                                        ({"template_base_height": 1.0}, "template_base_height")])
def test_segment3d_stage_names_a_bad_param(bad, match):
    # The params are checked before any input is read (the inputs here are placeholders).
    from gscd.engine import InputError
    from stages.segment3d import Segment3dStageParams, segment3d

    names = ("objects", "templates", "move_in_groups", "embeddings", "pre_images", "pre_cameras", "points",
             "model", "move_in", "masks", "post_cameras", "render_depth", "post_images")
    with pytest.raises(InputError, match=match):
        segment3d(None, Segment3dStageParams(**bad), **{n: None for n in names})


def test_an_inserted_object_partly_hidden_by_an_unchanged_one_keeps_its_hidden_part():
    """An unchanged box in front hides the lower half of a new box in one view of four; that
    view's mask is the visible half. Plain, its cone cuts the hidden half away; with
    ``inserted_max_hidden`` the view abstains where the pre-change surface is in front of the
    point, and the other views hold it. The floor still ends the cones."""
    from cd2_geometry import raycast_boxes_depth

    new = (np.array([-0.15, -0.15, 0.0]), np.array([0.15, 0.15, 0.3]))
    occluder = (np.array([-0.35, -0.95, 0.0]), np.array([0.35, -0.75, 0.3]))
    floor = (np.array([-3.0, -3.0, -0.2]), np.array([3.0, 3.0, 0.0]))
    K = orbit_cameras(1, 3.0, heights=(0.0,), W=W, H=H, f=160.0)[0][0]
    eyes = [(0.0, -2.6, 0.6), (2.6, 0.0, 1.5), (0.0, 2.6, 1.5), (-2.6, 0.3, 1.5)]
    w2cs = np.stack([look_at_w2c(e, (0.0, 0.0, 0.15)) for e in eyes])
    Ks = np.repeat(K[None], len(w2cs), 0)
    before = [raycast_boxes_depth([floor, occluder], K, T, W, H) for T in w2cs]
    masks = [box_mask(*new, K, T, W, H) & (raycast_boxes_depth([new], K, T, W, H) < d) for T, d in zip(w2cs, before)]
    visible0 = masks[0].sum() / box_mask(*new, K, w2cs[0], W, H).sum()
    assert 0.3 < visible0 < 0.8  # view 0 sees only the new box's top part
    params = Segment3DParams(resolution=48, dilation=0, inserted_samples=100_000, seed=1, inserted_min_views=3,
                             inserted_depth_margin=0.01)
    scene = (np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.5]))
    rng = np.random.default_rng(0)
    samples = new[0] + rng.random((4000, 3)) * (new[1] - new[0])

    plain = segment_inserted(masks, Ks, w2cs, *scene, params, depths=before).grid
    kept = segment_inserted(masks, Ks, w2cs, *scene, replace(params, inserted_max_hidden=0.5), depths=before).grid
    low = samples[:, 2] < 0.1
    assert plain.query(samples[low]).mean() < 0.5  # the hidden bottom goes
    assert kept.query(samples).mean() > 0.9 and kept.query(samples[low]).mean() > 0.85
    p = kept.occupied_points()
    assert (p[:, 2] < -0.03).sum() == 0  # nothing under the floor
    assert np.all((p >= occluder[0]) & (p <= occluder[1]), 1).sum() == 0  # nor inside the unchanged box


def test_largest_component_keeps_the_biggest_piece():
    from gscd.change.inserted import largest_component

    occ = np.zeros((10, 10, 10), bool)
    occ[1:5, 1:5, 1:5] = True  # 64 nodes
    occ[7:9, 7:9, 7:9] = True  # 8 nodes, apart
    occ[5, 5, 5] = True  # touches the big piece at a corner (26-connected)
    out = largest_component(occ)
    assert out.sum() == 65 and out[5, 5, 5] and not out[7:9, 7:9, 7:9].any()
    assert (largest_component(np.zeros((3, 3, 3), bool)) == 0).all()
    # Weighted (the nodes no view hides): the small piece every view sees beats a bigger one
    # that only views abstaining on it allowed; equal weights fall back to size.
    seen = np.zeros(occ.shape)
    seen[7:9, 7:9, 7:9] = 1.0
    seen[1, 1, 1] = 1.0
    w = largest_component(occ, seen)
    assert w.sum() == 8 and w[7:9, 7:9, 7:9].all()
    assert largest_component(occ, np.zeros(occ.shape)).sum() == 65


def test_pieces_under_returns_a_cut_off_lower_part_and_not_the_wedge():
    from gscd.change.inserted import pieces_under
    from gscd.change.voxels import VoxelGrid

    # An upright object (x, y in 4..9, z in 0..13) the erosion cut in two at z = 7: the top
    # (the kept piece) and the bottom, which carries a wedge out along +x (x 10..15, z 0..2);
    # before the erosion a one-node neck joined them.
    occ = np.zeros((20, 14, 16), bool)
    occ[4:10, 4:10, 8:14] = True  # top, 216 nodes
    occ[4:10, 4:10, 0:7] = True  # bottom, 252 nodes
    occ[10:16, 4:10, 0:3] = True  # the wedge, joined to the bottom
    occ[15, 12, 0:2] = True  # a fringe bit outside everything
    joined = occ.copy()
    joined[6, 6, 7] = True  # the neck
    grid = VoxelGrid(occ, np.zeros(3), np.array([19.0, 13.0, 15.0]))  # spacing 1
    main = np.zeros_like(occ)
    main[4:10, 4:10, 8:14] = True
    up = np.array([0.0, 0.0, 1.0])
    out = pieces_under(grid, main, joined, up)
    assert out[4:10, 4:10, 0:7].all()  # the bottom, under the top's outline
    assert not out[11:16].any()  # the wedge beyond the outline and its margin (one spacing)
    assert not out[main].any() and not out[15, 12].any()
    assert out.sum() == 252 + 6 * 3  # the wedge's first column, x = 10, is within the margin
    # Not joined before the erosion: nothing; a piece under it with few nodes (fringe): nothing.
    assert not pieces_under(grid, main, occ, up).any()
    small = np.zeros_like(occ)
    small[5:7, 5:7, 0:2] = True  # 8 nodes < 0.1 x 216
    small_grid = VoxelGrid(main | small, grid.bbox_min, grid.bbox_max)
    assert not pieces_under(small_grid, main, main | small | joined, up).any()
    # Seen from below (up reversed) the bottom is above the top: not under it.
    assert not pieces_under(grid, main, joined, -up)[4:10, 4:10, 0:7].any()
