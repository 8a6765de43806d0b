import numpy as np
import pytest
from scipy.spatial import ConvexHull

from cd2_geometry import box_corners, orbit_cameras
from gscd.change import pairing as pg
from gscd.change.voxels import expand_box, grid_nodes
from gscd.change.support import support_normal, up_axis

W, H = 96, 72
LO, HI = np.array([-0.2, -0.1, 0.0]), np.array([0.2, 0.1, 0.1])  # a 0.4 x 0.2 x 0.1 box on z = 0


def _hull_mask(points, K, w2c):
    Xc = points @ w2c[:3, :3].T + w2c[:3, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    eq = ConvexHull(uv).equations
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    p = np.stack([u.ravel(), v.ravel()], 1)
    return np.all(p @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1).reshape(H, W)


def _box_points(res=40):
    blo, bhi = expand_box(LO, HI, 1.8)
    nodes = grid_nodes(blo, bhi, res)
    occ = np.all((nodes >= LO) & (nodes <= HI), axis=-1)
    spacing = (bhi - blo) / (res - 1)
    return pg.surface_points(occ, blo, spacing, 3000)[0], spacing.max(), int(occ.sum())


def _dT(yaw_deg, t):
    dT = np.eye(4)
    dT[:3, :3] = pg.rotation([0, 0, 1], np.radians(yaw_deg))
    dT[:3, 3] = t
    return dT


def _setup(dT_true, target_lo=LO, target_hi=HI):
    Ks, w2cs = orbit_cameras(4, 1.6, [1.0], target=dT_true[:3, 3], W=W, H=H, f=70.0)
    corners = box_corners(target_lo, target_hi) @ dT_true[:3, :3].T + dT_true[:3, 3]
    masks = np.stack([_hull_mask(corners, K, w) for K, w in zip(Ks, w2cs)])
    pts, spacing, _ = _box_points()
    radii = [pg.footprint_radius(pts, spacing, K, w, len(pts), len(pts)) for K, w in zip(Ks, w2cs)]
    return Ks, w2cs, masks, pts, pg.SilhouetteScore(pts, Ks, w2cs, masks, radii)


def test_up_axis_of_upright_cameras_is_world_z():
    _, w2cs = orbit_cameras(6, 2.0, [0.5, 1.5])
    np.testing.assert_allclose(up_axis(w2cs), [0, 0, 1], atol=1e-9)


def test_ray_center_finds_the_object_from_its_masks():
    dT = _dT(0, [0.3, -0.2, 0.0])
    Ks, w2cs, masks, _, _ = _setup(dT)
    c = pg.ray_center(masks, Ks, w2cs)
    # The masks' centroids are the projections of (about) the box centre.
    assert np.linalg.norm(c - (dT[:3, 3] + (LO + HI) / 2)) < 0.03
    with pytest.raises(ValueError, match="two views"):
        pg.ray_center(masks[:1], Ks[:1], w2cs[:1])


def test_silhouette_alignment_recovers_a_moved_box():
    dT = _dT(50.0, [0.35, -0.25, 0.0])
    Ks, w2cs, masks, pts, score = _setup(dT)
    c = pg.ray_center(masks, Ks, w2cs) + [0.04, -0.03, 0.02]  # a rough guess of the new centre
    cands = pg.yaw_candidates(pts, c, score, up_axis(w2cs))
    assert len(cands) == pg.AlignParams().yaw_steps
    est, val = max(cands, key=lambda c: c[1])
    assert val > 0.8
    # The box is symmetric under a half turn: compare corner sets, not matrices.
    true_c = box_corners(LO, HI) @ dT[:3, :3].T + dT[:3, 3]
    est_c = box_corners(LO, HI) @ est[:3, :3].T + est[:3, 3]
    err = np.linalg.norm(true_c[:, None] - est_c[None], axis=-1).min(1)
    # 1 px is 2.7 cm here and the yaws are 15 deg apart: the fit is coarse (appearance and the
    # refine stage polish it).
    assert err.max() < 0.05, err


def test_silhouette_alignment_of_a_different_shape_scores_low():
    # The masks show a 0.2 x 0.2 x 0.3 tower, the grid is the flat box: no pose explains them.
    dT = _dT(0.0, [0.3, -0.2, 0.0])
    Ks, w2cs, masks, pts, score = _setup(dT, np.array([-0.1, -0.1, 0.0]), np.array([0.1, 0.1, 0.3]))
    cands = pg.yaw_candidates(pts, pg.ray_center(masks, Ks, w2cs), score, up_axis(w2cs))
    assert max(v for _, v in cands) < 0.6


def test_support_normal_finds_the_table_not_a_wall():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]           # z = 0 plane
    wall = np.c_[rng.uniform(-1, 1, 600), np.full(600, 1.5), rng.uniform(0, 2, 600)]  # bigger, vertical
    n = support_normal(np.r_[table, wall], up_hint=[0.2, 0.0, 1.0])
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-6)
    # No plane near the hint: the hint itself.
    np.testing.assert_allclose(support_normal(wall, [0, 0, 2.0]), [0, 0, 1])


def _toy_appearance(true_dT, colour=200.0, base_colour=40.0):
    """One view: the object is a 10 x 10 px square, its left half ``colour``, its right half
    100; its place follows dT's x translation."""
    Hh, Ww = 20, 40
    cap = np.full((1, Hh, Ww, 3), base_colour, np.float32)
    x0 = int(round(true_dT[0, 3]))
    cap[0, 5:15, x0:x0 + 5], cap[0, 5:15, x0 + 5:x0 + 10] = colour, 100.0
    masks = np.zeros((1, Hh, Ww), bool)
    masks[0, 5:15, x0:x0 + 10] = True
    base = np.full((1, Hh, Ww, 3), base_colour, np.float32)

    def render_fn(dT, c=colour):
        rgb, alpha = np.zeros((1, Hh, Ww, 3), np.float32), np.zeros((1, Hh, Ww), np.float32)
        x = int(round(dT[0, 3]))
        rgb[0, 5:15, x:x + 5], rgb[0, 5:15, x + 5:x + 10], alpha[0, 5:15, x:x + 10] = c, 100.0, 1.0
        return rgb, alpha

    return render_fn, base, cap, masks


def test_appearance_ratio_is_low_only_for_the_right_object_at_the_right_place():
    render_fn, base, cap, masks = _toy_appearance(_dT(0, [20, 0, 0]))
    score = pg.AppearanceScore(render_fn, base, cap, masks)
    assert score(_dT(0, [20, 0, 0])) == pytest.approx(0.0)
    # Shifted by half its width: its left half lies on the capture's right half (error 100,
    # against 60 without the object there).
    assert score(_dT(0, [25, 0, 0])) == pytest.approx(100 / 60)
    assert score(_dT(0, [0, 0, 0])) == float("inf")               # nowhere near the mask
    other = pg.AppearanceScore(lambda dT: render_fn(dT, c=120.0), base, cap, masks)
    # Another object (left half 120): error 80 on half the pixels, against 160 / 60 without it.
    assert other(_dT(0, [20, 0, 0])) == pytest.approx((80 * 50) / (160 * 50 + 60 * 50))


def test_flat_ratio_tells_the_object_s_texture_from_like_colours():
    render_fn, base, cap, masks = _toy_appearance(_dT(0, [20, 0, 0]))
    at = _dT(0, [20, 0, 0])
    # The captures' mean over the square is 150, 50 from every pixel: err(flat) = 50.
    assert pg.AppearanceScore(render_fn, base, cap, masks).flat_ratio(at) == pytest.approx(0.0)

    def darker(dT):  # the right object under a global exposure change
        rgb, alpha = render_fn(dT)
        return 0.8 * rgb, alpha

    assert pg.AppearanceScore(darker, base, cap, masks).flat_ratio(at) == pytest.approx(0.0, abs=1e-5)

    def flat(dT):  # an object of one colour, the captures' mean
        rgb, alpha = render_fn(dT)
        return np.where(alpha[..., None] > 0, 150.0, 0.0).astype(np.float32), alpha

    score = pg.AppearanceScore(flat, base, cap, masks)
    # It halves the error of the background behind (50 against 160 / 60) but is the flat patch.
    assert score(at) == pytest.approx(50 / 110)
    assert score.flat_ratio(at) == pytest.approx(1.0)
    # Another texture (left half 120): scaled by 150 / 110 to the captures' mean, 400 / 11 off.
    other = pg.AppearanceScore(lambda dT: render_fn(dT, c=120.0), base, cap, masks)
    assert other.flat_ratio(at) == pytest.approx(8 / 11, rel=1e-5)
    assert score.flat_ratio(_dT(0, [0, 0, 0])) == float("inf")


def test_texture_correlation_ignores_exposure_and_contrast_but_not_layout():
    rng = np.random.default_rng(0)
    Hh, Ww = 30, 40
    texture = rng.uniform(50, 200, (Hh, Ww, 3)).astype(np.float32)
    masks = np.zeros((2, Hh, Ww), bool)
    masks[:, 5:25, 10:30] = True
    base = np.full((2, Hh, Ww, 3), 80.0, np.float32)
    cap = np.stack([texture, texture[::-1]])  # two views, each its own texture

    def placed(rgb):  # an object covering each view's mask square, whatever dT is
        alpha = masks.astype(np.float32)
        return lambda dT: (rgb * alpha[..., None], alpha)

    def score(rgb):
        return pg.AppearanceScore(placed(rgb), base, cap, masks)

    at = np.eye(4)
    assert score(cap).texture_correlation(at) == pytest.approx(1.0)
    # Another exposure and a third of the contrast (a blurred render): still the same texture,
    # though its error nears a flat patch's.
    faded = 0.7 * (cap - cap.mean((1, 2), keepdims=True)) / 3 + 120
    assert score(faded).texture_correlation(at) == pytest.approx(1.0)
    assert score(faded).flat_ratio(at) > 0.6
    # Another texture of the same colours: uncorrelated.
    other = np.stack([rng.permutation(texture.reshape(-1, 3)).reshape(Hh, Ww, 3) for _ in range(2)])
    assert abs(score(other).texture_correlation(at)) < 0.1
    # A flat object, and one that covers no mask pixel.
    assert score(np.full_like(cap, 150.0)).texture_correlation(at) == 0.0
    nowhere = pg.AppearanceScore(lambda dT: (np.zeros_like(cap), np.zeros(masks.shape, np.float32)), base, cap, masks)
    assert nowhere.texture_correlation(at) == 0.0


def test_greedy_pairs_asks_the_correlation_test_only_when_set():
    eye = np.eye(4)
    res = [pg.PairResult(0, 5, eye, 0.8, 0.50, flat=0.95, correlation=0.3),
           pg.PairResult(1, 6, eye, 0.8, 0.55, flat=0.95, correlation=0.6), pg.PairResult(2, 7, eye, 0.8, 0.40)]
    P = pg.PairParams(min_silhouette_iou=0.5, max_appearance_ratio=0.65, max_flat_ratio=1.0,
                      min_texture_correlation=0.5)
    assert [(r.removed, r.inserted) for r in pg.greedy_pairs(res, P) if r.accepted] == [(1, 6)]
    for r in res:
        r.accepted = False
    P = pg.PairParams(min_silhouette_iou=0.5, max_appearance_ratio=0.65, max_flat_ratio=1.0)
    assert [(r.removed, r.inserted) for r in pg.greedy_pairs(res, P) if r.accepted] == [(0, 5), (1, 6)]


def test_greedy_pairs_asks_the_flat_test_only_when_set():
    eye = np.eye(4)
    res = [pg.PairResult(0, 5, eye, 0.8, 0.50, flat=1.2), pg.PairResult(1, 6, eye, 0.8, 0.55, flat=0.6),
           pg.PairResult(2, 7, eye, 0.8, 0.40)]
    P = pg.PairParams(min_silhouette_iou=0.5, max_appearance_ratio=0.65, max_flat_ratio=0.8)
    # Pair (2, 7) was not measured: it fails a test that is asked.
    assert [(r.removed, r.inserted) for r in pg.greedy_pairs(res, P) if r.accepted] == [(1, 6)]
    for r in res:
        r.accepted = False
    P = pg.PairParams(min_silhouette_iou=0.5, max_appearance_ratio=0.65)
    assert [(r.removed, r.inserted) for r in pg.greedy_pairs(res, P) if r.accepted] == [(0, 5), (1, 6), (2, 7)]


def test_greedy_pairs_uses_each_object_once_and_needs_both_tests():
    P = pg.PairParams(min_silhouette_iou=0.5, max_appearance_ratio=0.65)
    eye = np.eye(4)
    res = pg.greedy_pairs([pg.PairResult(0, 5, eye, 0.8, 0.50), pg.PairResult(0, 6, eye, 0.9, 0.40),
                           pg.PairResult(1, 6, eye, 0.8, 0.45), pg.PairResult(1, 5, eye, 0.3, 0.30),
                           pg.PairResult(2, 7, eye, 0.9, 0.70)], P)
    assert [(r.removed, r.inserted) for r in res if r.accepted] == [(0, 6)]


def test_windowed_silhouette_iou_equals_the_whole_image_one():
    """SilhouetteScore computes each IoU in a window around the mask and the footprint; it must
    equal the IoU of `silhouette` on the whole image, near, far and partly outside the image."""
    dT = _dT(20, [0.3, -0.2, 0.0])
    Ks, w2cs, masks, pts, score = _setup(dT)
    H_, W_ = masks.shape[1:]
    for cand in (dT, _dT(50, [0.35, -0.1, 0.02]), _dT(0, [1.5, 0.0, 0.0]), _dT(0, [9.0, 9.0, 0.0])):
        moved = pts @ cand[:3, :3].T + cand[:3, 3]
        whole = []
        for v in range(len(masks)):
            s = pg.silhouette(moved, Ks[v], w2cs[v], H_, W_, score.radii[v])
            whole.append((s & masks[v]).sum() / max((s | masks[v]).sum(), 1))
        np.testing.assert_allclose(score.per_view(cand), whole, atol=1e-12)
    assert score.per_view(dT).min() > 0.8
    # A pose scored again is answered from the cache, as a copy the caller may change.
    first = score.per_view(dT)
    first[:] = -1
    np.testing.assert_array_equal(score.per_view(dT), score.per_view(dT.copy()))
    assert score.per_view(dT).min() > 0.8


def test_diagonal_polish_descends_a_valley_across_the_axes():
    """An appearance ratio whose valley runs along (1, 1, 0) (a pose off along a camera ray):
    every axis step from the start raises it, so axis steps stall where they start; diagonal
    steps follow the valley to the true pose."""
    u, w = np.array([1.0, 1.0, 0.0]) / np.sqrt(2), np.array([1.0, -1.0, 0.0]) / np.sqrt(2)

    def ratio(dT):
        t = dT[:3, 3]
        return 0.4 + 0.5 * (u @ t) ** 2 + 500.0 * (w @ t) ** 2 + 50.0 * t[2] ** 2 + 0.1 * (1 - dT[0, 0])

    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])  # size 0.1414
    start = _dT(0, 0.3 * u)
    steps = ((0.04, 4.0), (0.02, 2.0), (0.01, 1.0))
    up = np.array([0.0, 0.0, 1.0])
    dT_ax, r_ax = pg.polish(ratio, start, ratio(start), pts, up, steps)
    dT_dg, r_dg = pg.polish(ratio, start, ratio(start), pts, up, steps, diagonal=True)
    assert np.linalg.norm(dT_ax[:3, 3] - start[:3, 3]) < 1e-12  # stalled where it started
    assert r_dg < r_ax - 0.02
    assert np.linalg.norm(dT_dg[:3, 3]) < 0.02   # within a step of the valley's floor at 0


def test_leaving_a_view_out_fits_a_group_whose_masks_hold_another_object():
    """Three views of a moved box; view 0's mask is another box in front of it (elsewhere on the
    image), view 1's merges it with that box. At the true pose the median IoU is under 0.5, so the
    plain search cannot accept it; with view 0 left out the search fits the truth."""
    dT = _dT(30.0, [0.35, -0.25, 0.0])
    Ks, w2cs = orbit_cameras(3, 1.6, [1.0], target=dT[:3, 3], W=W, H=H, f=70.0)
    true_c = box_corners(LO, HI) @ dT[:3, :3].T + dT[:3, 3]
    other = _dT(0.0, [0.35, 0.25, 0.0])  # a taller box beside it
    other_c = box_corners(LO, np.array([0.2, 0.1, 0.3])) @ other[:3, :3].T + other[:3, 3]
    own = [_hull_mask(true_c, K, w) for K, w in zip(Ks, w2cs)]
    masks = np.stack([_hull_mask(other_c, Ks[0], w2cs[0]), own[1] | _hull_mask(other_c, Ks[1], w2cs[1]), own[2]])
    pts, spacing, _ = _box_points()
    radii = [pg.footprint_radius(pts, spacing, K, w, len(pts), len(pts)) for K, w in zip(Ks, w2cs)]
    score = pg.SilhouetteScore(pts, Ks, w2cs, masks, radii)
    assert score(dT) < 0.5 and score.per_view(dT)[2] > 0.8

    def corner_error(T):
        est = box_corners(LO, HI) @ T[:3, :3].T + T[:3, 3]
        return np.linalg.norm(true_c[:, None] - est[None], axis=-1).min(1).mean()

    app = lambda T: 0.3 + 2.0 * corner_error(T)  # noqa: E731 (lowest at the truth, as a render's error)
    params = pg.PairParams(polish_steps=((0.04, 4.0),), final_polish_below=0.0)
    dT_loo, s, a, left = pg.best_pose_leaving_views_out(pts, score, app, up_axis(w2cs), params)
    assert left == 0 and s >= 0.5 and corner_error(dT_loo) < 0.03, (left, s, corner_error(dT_loo))
    assert pg.best_pose_leaving_views_out(pts, pg.SilhouetteScore(pts, Ks[:2], w2cs[:2], masks[:2], radii[:2]),
                                          app, up_axis(w2cs), params) is None  # two views: nothing to leave out


def test_footprint_radius_counts_only_points_in_front_of_the_camera():
    K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]])
    w2c = np.eye(4)  # looking down +z from the origin
    front = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    behind = front * [1, 1, -1]
    r = pg.footprint_radius(front, 0.1, K, w2c, 3, 3)
    assert r == int(np.ceil((70.0 * 0.1 / 1.0 - 1.0) / 2))  # one spacing at 1 m: 7 px
    assert pg.footprint_radius(np.concatenate([front, behind, behind]), 0.1, K, w2c, 9, 9) == r
    assert pg.footprint_radius(behind, 0.1, K, w2c, 3, 3) == 0  # the view sees none of them
    # A half-side wider than the image is the image: the score's window stays the image's size.
    masks = np.zeros((1, H, W), bool)
    masks[0, 30:40, 40:50] = True
    score = pg.SilhouetteScore(front, K[None], w2c[None], masks, [10 ** 9])
    assert score.radii == [W] and 0.0 < score(np.eye(4)) <= 1.0
