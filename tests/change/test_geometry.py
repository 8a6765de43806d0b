"""Known-answer tests of gscd.change.geometry (clouds from depth, embeddings, distances, PnP)."""

import numpy as np
import pytest

from gscd.cameras import make_K, project
from gscd.change.geometry import (
    cloud_diameter,
    cloud_distance,
    filter_median_distance,
    keypoints_in_mask,
    keypoints_to_world,
    l1_median,
    mask_embedding,
    mask_point_cloud,
    medoid,
    mutual_nn_match,
    robust_pnp,
)
from cd2_geometry import rigid, rot



def rot_err_deg(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_percentile_filter_drops_far_points_only():
    rng = np.random.default_rng(0)
    inner = rng.normal(0, 0.01, (980, 3)) + [1, 2, 3]
    far = rng.normal(0, 0.01, (20, 3)) + [1, 2, 5]  # 2 m away: background bleeding into a mask
    keep = filter_median_distance(np.concatenate([inner, far]), 98.0)
    assert keep[:980].sum() >= 979 and not keep[980:].any()
    assert keep.sum() == int(np.ceil(0.98 * 1000))


def test_mask_point_cloud_plane_with_background_bleed():
    H, W = 60, 80
    K = make_K(100.0, 100.0, 40.0, 30.0)
    w2c = rigid(rot([0, 1, 0], 10), [0.1, -0.2, 0.3])
    depth = np.full((H, W), 2.0)
    mask = np.zeros((H, W), np.uint8)
    mask[20:40, 30:50] = 1
    depth[20, 30:34] = 50.0  # 4 of 400 pixels see the far background (1 %)
    pts = mask_point_cloud(depth, mask, K, w2c, 98.0)
    # the background pixels are gone; the filter trims ~2 % of the cloud in any case
    assert 0.98 * 400 - 1 <= len(pts) <= 396
    uv, z = project(pts, K, w2c)
    np.testing.assert_allclose(z, 2.0, atol=1e-9)
    # every point re-projects onto a pixel centre inside the mask
    assert np.allclose(uv - np.floor(uv), 0.5, atol=1e-6)
    assert keypoints_in_mask(uv, mask).all()


def test_keypoints_to_world_roundtrip():
    rng = np.random.default_rng(1)
    H, W = 48, 64
    K = make_K(80.0, 82.0, 32.3, 23.9)
    w2c = rigid(rot([1, 2, 3], 20), [0.2, 0.1, 1.0])
    kp = rng.uniform([0, 0], [W, H], (50, 2))
    depth = np.full((H, W), 3.0)
    world, ok = keypoints_to_world(kp, depth, K, w2c)
    assert ok.all()
    uv, z = project(world, K, w2c)
    np.testing.assert_allclose(uv, kp, atol=1e-9)
    np.testing.assert_allclose(z, 3.0, atol=1e-9)
    world, ok = keypoints_to_world(np.array([[-1.0, 5.0], [10.0, 10.0]]), np.zeros((H, W)), K, w2c)
    assert not ok.any() and np.isnan(world).all()


def test_medoid_and_l1_median_known_sets():
    v = np.array([[0.0], [1.0], [2.0], [3.0], [100.0]])
    np.testing.assert_allclose(medoid(v), [2.0])
    # One angle >= 120 deg: the geometric median is that vertex (needs the Vardi-Zhang step).
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.1]])
    np.testing.assert_allclose(l1_median(tri), [0.0, 0.0], atol=1e-6)
    # Equilateral triangle: the Fermat point is the centroid.
    eq = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2]])
    np.testing.assert_allclose(l1_median(eq), eq.mean(0), atol=1e-6)
    # Random set: no perturbation lowers the summed distance.
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(40, 5))
    m = l1_median(pts)
    f = lambda x: np.linalg.norm(pts - x, axis=1).sum()  # noqa: E731
    assert all(f(m) <= f(m + d) + 1e-9 for d in rng.normal(0, 1e-3, (50, 5)))


def test_mask_embedding_reads_the_masked_region():
    C, h, w = 8, 16, 16
    fm = np.zeros((C, h, w), np.float32)
    fm[0] = 1.0
    fm[:, 8:, 8:] = 0.0
    fm[3, 8:, 8:] = 1.0  # bottom-right quadrant has a different vector
    mask = np.zeros((64, 64), np.uint8)
    mask[40:60, 40:60] = 1  # well inside the bottom-right quadrant (cells 10..15)
    for method in ("medoid", "l1_median"):
        e = mask_embedding(fm, mask, method, 50, seed=0)
        np.testing.assert_allclose(e, np.eye(C)[3], atol=1e-6)
    with pytest.raises(ValueError, match="mask_embedding method"):
        mask_embedding(fm, mask, "mean")


def test_cloud_distances_and_diameter():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[1.5, 0, 0], [4, 0, 0]])
    assert cloud_distance(a, b, "min_nn") == pytest.approx(0.5)
    assert cloud_distance(a, b, "hausdorff") == pytest.approx(3.0)
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 2) for z in (0, 2)], float)
    inner = np.random.default_rng(3).uniform([0, 0, 0], [1, 2, 2], (200, 3))
    assert cloud_diameter(np.concatenate([cube, inner])) == pytest.approx(3.0)
    assert cloud_diameter(np.array([[0.0, 0, 0], [0, 3, 4], [0, 1, 1]])) == pytest.approx(5.0)  # flat


def test_mutual_nn_match():
    rng = np.random.default_rng(4)
    d0 = rng.normal(size=(30, 16))
    perm = rng.permutation(30)
    d1 = d0[perm] + rng.normal(0, 0.01, (30, 16))
    m = mutual_nn_match(d0, d1)
    assert len(m) == 30 and np.all(perm[m[:, 1]] == m[:, 0])


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_pnp_recovers_pose_with_30pct_outliers(backend):
    rng = np.random.default_rng(5)
    H, W = 480, 640
    K = make_K(500.0, 500.0, 320.0, 240.0)
    T = rigid(rot([0.3, 1, 0.2], 25), [0.1, -0.05, 2.5])
    X = rng.uniform(-0.5, 0.5, (200, 3))
    uv, z = project(X, K, T)
    assert (z > 0).all()
    uv = uv + rng.normal(0, 0.5, uv.shape)
    out = rng.choice(200, 60, replace=False)
    uv[out] = rng.uniform([0, 0], [W, H], (60, 2))
    res = robust_pnp(uv, X, K, (H, W), 12.0, 4, backend, seed=0)
    assert res.cam_from_world is not None
    assert rot_err_deg(res.cam_from_world[:3, :3], T[:3, :3]) < 0.1
    assert np.linalg.norm(res.cam_from_world[:3, 3] - T[:3, 3]) < 5e-3
    inl_true = np.ones(200, bool)
    inl_true[out] = False
    assert (res.inliers & inl_true).sum() >= 138 and (res.inliers & ~inl_true).sum() <= 6


def test_pnp_fails_on_pure_noise_and_too_few_points():
    rng = np.random.default_rng(6)
    K = make_K(500.0, 500.0, 320.0, 240.0)
    res = robust_pnp(rng.uniform(0, 640, (3, 2)), rng.normal(size=(3, 3)), K, (480, 640))
    assert res.cam_from_world is None and res.num_inliers == 0
    with pytest.raises(ValueError, match="2D points"):
        robust_pnp(np.zeros((5, 2)), np.zeros((4, 3)), K, (480, 640))
