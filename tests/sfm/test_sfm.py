"""SfM, known-pose triangulation and localization on a small synthetic scene with exact GT."""

from __future__ import annotations

import numpy as np
import pytest

from gscd.cameras import CameraSet, camera_center, invert_rigid
from gscd.sfm.align import align_cameras, pose_errors, scene_extent, umeyama
from gscd.sfm.localize import LocalizeConfig
from gscd.sfm.normalize import Normalization, compute_normalization, transform_cameras
from gscd.sfm.pipeline import localize_post, sfm_pre
from gscd.sfm.colmap_db import SiftConfig, upsample_factor
from gscd.sfm.reconstruct import SfmConfig, run_sfm
from tests.sfm.scene_io import gt_surface_distance, load_synth

SEED, SCENARIO = 0, "mix"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from gscd.scene.synth import synthesize

    # The issue's CI scene: 24 views at 160x120 (SIFT runs on 4x upsampled frames, ~1000 keypoints).
    path = synthesize(tmp_path_factory.mktemp("syn") / "s", seed=SEED, scenario=SCENARIO, views_pre=24,
                      views_post=4, size=(160, 120))
    return load_synth(path)


def _denormalize(cams: CameraSet, norm: Normalization) -> CameraSet:
    return transform_cameras(cams, np.eye(3), norm.center, 1.0 / norm.scale)


def test_estimate_and_localize_match_ground_truth(scene, tmp_path):
    pre, post = scene["pre"], scene["post"]
    model = sfm_pre(scene["pre_images"], pre, tmp_path / "w", tmp_path / "model", SfmConfig(), poses="estimate")
    assert model.stats["num_registered"] == len(pre)
    aligned, (R, t, s) = align_cameras(model.cameras, pre)
    rot, ctr = pose_errors(aligned, pre)
    ext = scene_extent(pre)
    # 24 views at 160x120 measured 0.35-0.64 deg / 0.26-0.31 % over runs (pycolmap's threaded BA is
    # not bit-reproducible); the issue's 60-view 320x240 targets are the slow test below
    assert np.mean(rot) < 1.0 and np.mean(ctr) / ext < 0.005, (np.mean(rot), np.mean(ctr) / ext)
    # the normalised frame: points centred, robust radius 1
    med = np.median(model.points.xyz, 0)
    assert np.abs(med).max() < 1e-6 and 0.5 < np.quantile(np.linalg.norm(model.points.xyz, axis=1), 0.9) < 1.5

    cams, rows = localize_post(tmp_path / "model", scene["post_images"], post, model.normalization,
                               tmp_path / "loc", LocalizeConfig(), poses="estimate")
    assert all(r["method"] == "pnp" and r["inliers"] >= 20 for r in rows)
    assert cams.split == post.split
    rot_p, ctr_p = pose_errors(transform_cameras(cams, R, t, s), post)
    assert np.mean(rot_p) < 1.0 and np.mean(ctr_p) / ext < 0.005, (rot_p, ctr_p / ext)


def test_known_poses_are_kept_and_points_lie_on_surfaces(scene, tmp_path):
    pre = scene["pre"]
    model = sfm_pre(scene["pre_images"], pre, tmp_path / "w", tmp_path / "model", SfmConfig(), poses="auto")
    assert model.stats["mode"] == "known"
    back = _denormalize(model.cameras, model.normalization)
    np.testing.assert_allclose(back.w2c, pre.w2c, atol=1e-9)
    np.testing.assert_allclose(model.cameras.K, pre.K)
    xyz = (model.points.xyz / model.normalization.scale) + model.normalization.center
    # exact distance to the scene's primitives (far wall points are dropped by
    # SfmConfig.max_point_std); 160x120 measures 2.03 mm, at the resolution's limit (objects ~1 m
    # away, 6 mm per pixel); the issue's 2 mm target is checked at 320x240 in the slow test below
    dist = gt_surface_distance(xyz, SEED, SCENARIO)
    assert len(xyz) >= 150 and np.median(dist) < 0.003, (len(xyz), np.median(dist))

    # known post poses are only normalised
    post = scene["post"]
    cams, rows = localize_post(tmp_path / "model", scene["post_images"], post, model.normalization,
                               tmp_path / "loc", LocalizeConfig(), poses="auto")
    assert [r["method"] for r in rows] == ["known"] * len(post)
    np.testing.assert_allclose(_denormalize(cams, model.normalization).w2c, post.w2c, atol=1e-9)


@pytest.mark.slow
def test_issue_targets_60_views_320x240(tmp_path):
    """Issue 4's acceptance run: < 0.1 deg and < 0.2 % of the extent, pre and post, all post registered."""
    from gscd.scene.synth import synthesize

    s = load_synth(synthesize(tmp_path / "s", seed=SEED, scenario=SCENARIO, views_pre=60, views_post=8,
                              size=(320, 240)))
    pre, post = s["pre"], s["post"]
    model = sfm_pre(s["pre_images"], pre, tmp_path / "w", tmp_path / "model", SfmConfig(), poses="estimate")
    aligned, (R, t, sc) = align_cameras(model.cameras, pre)
    rot, ctr = pose_errors(aligned, pre)
    ext = scene_extent(pre)
    # measured 0.047 deg / 0.037 %, post 0.048 deg / 0.027 %
    assert model.stats["num_registered"] == 60 and np.mean(rot) < 0.1 and np.mean(ctr) / ext < 0.002
    cams, rows = localize_post(tmp_path / "model", s["post_images"], post, model.normalization,
                               tmp_path / "loc", LocalizeConfig(), poses="estimate")
    rot_p, ctr_p = pose_errors(transform_cameras(cams, R, t, sc), post)
    assert np.mean(rot_p) < 0.1 and np.mean(ctr_p) / ext < 0.002, (rot_p, ctr_p / ext)


@pytest.mark.slow
def test_known_pose_points_within_2mm_of_gt_surfaces(tmp_path):
    from gscd.scene.synth import synthesize

    s = load_synth(synthesize(tmp_path / "s", seed=SEED, scenario=SCENARIO, views_pre=12, views_post=1,
                              size=(320, 240)))
    model = sfm_pre(s["pre_images"], s["pre"], tmp_path / "w", tmp_path / "model", SfmConfig(), poses="known")
    np.testing.assert_allclose(_denormalize(model.cameras, model.normalization).w2c, s["pre"].w2c, atol=1e-9)
    xyz = (model.points.xyz / model.normalization.scale) + model.normalization.center
    dist = gt_surface_distance(xyz, SEED, SCENARIO)
    # measured: 260 of 354 points kept, median 1.45 mm (all points: 2.23 mm)
    assert len(xyz) >= 150 and np.median(dist) < 0.002, (len(xyz), np.median(dist))


def _cams(n, W=64, H=48):
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    return CameraSet(names=[f"f{i}.png" for i in range(n)], width=[W] * n, height=[H] * n, K=[K] * n,
                     w2c=np.tile(np.eye(4), (n, 1, 1)), has_pose=[False] * n)


def test_default_sfm_is_bit_reproducible(scene, tmp_path):
    """With the default single thread, the same images give the same points (with 2 threads
    the matching order varies and the point set with it, and so does everything trained on it)."""
    pre = scene["pre"]
    runs = [sfm_pre(scene["pre_images"], pre, tmp_path / f"w{i}", tmp_path / f"m{i}", SfmConfig(), poses="auto")
            for i in range(2)]
    assert len(runs[0].points.xyz) > 100
    np.testing.assert_array_equal(runs[0].points.xyz, runs[1].points.xyz)


def test_degenerate_inputs_fail_clearly(tmp_path):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (1, 48, 64, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="at least 3"):
        run_sfm(np.repeat(noise, 2, 0), _cams(2), tmp_path / "a", SfmConfig())
    with pytest.raises(ValueError, match="identical"):
        run_sfm(np.repeat(noise, 5, 0), _cams(5), tmp_path / "b", SfmConfig())
    with pytest.raises(ValueError, match="upsample"):
        run_sfm(noise[0][None] + np.arange(5, dtype=np.uint8)[:, None, None, None] * 40, _cams(5), tmp_path / "u",
                SfmConfig(sift=SiftConfig(upsample=1.5)))
    flat = np.stack([np.full((48, 64, 3), 40 * i, np.uint8) for i in range(5)])
    with pytest.raises(ValueError, match="textureless"):
        run_sfm(flat, _cams(5), tmp_path / "c", SfmConfig())


def test_upsample_factor():
    assert upsample_factor(SiftConfig(), 320, 240) == 2 and upsample_factor(SiftConfig(), 160, 120) == 4
    assert upsample_factor(SiftConfig(), 64, 48) == 4 and upsample_factor(SiftConfig(), 1280, 960) == 1
    assert upsample_factor(SiftConfig(upsample=3), 320, 240) == 3


def test_umeyama_and_normalization_roundtrip():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(50, 3))
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from gscd.cameras import quat_wxyz_to_R

    R0, t0, s0 = quat_wxyz_to_R(q), rng.normal(size=3), 2.5
    R, t, s = umeyama(P, s0 * P @ R0.T + t0)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-10)
    assert abs(s - s0) < 1e-10
    norm = compute_normalization(P * 3 + 7, np.zeros((0, 3)))
    assert np.allclose(np.median(norm.points(P * 3 + 7), 0), 0)
    T = np.array(norm.to_json()["norm_from_input"])
    np.testing.assert_allclose((T[:3, :3] @ (P * 3 + 7).T).T + T[:3, 3], norm.points(P * 3 + 7))
    # a camera looking at a point keeps doing so after the similarity
    w2c = invert_rigid(np.eye(4) @ np.diag([1, 1, 1, 1.0]))
    w2c[:3, 3] = [0.1, -0.2, 3.0]
    cams = CameraSet(names=["a"], width=[10], height=[10], K=[np.eye(3)], w2c=w2c[None], has_pose=[True])
    moved = transform_cameras(cams, R0, t0, s0)
    X = rng.normal(size=(5, 3))
    Xc0 = X @ w2c[:3, :3].T + w2c[:3, 3]
    Xc1 = (s0 * X @ R0.T + t0) @ moved.w2c[0, :3, :3].T + moved.w2c[0, :3, 3]
    np.testing.assert_allclose(Xc1, s0 * Xc0, atol=1e-10)
    np.testing.assert_allclose(camera_center(moved.w2c[0]), s0 * R0 @ camera_center(w2c) + t0, atol=1e-10)
