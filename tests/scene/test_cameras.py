"""Converter round trips nerfstudio <-> internal <-> COLMAP are exact to 1e-9."""

import numpy as np
import pytest

from gscd.cameras import (CameraSet, colmap_to_w2c, make_K, opengl_c2w_to_w2c, project, w2c_to_colmap,
                          w2c_to_opengl_c2w)
from gscd.scene.colmap import cameras_from_reconstruction, read_model, reconstruction_from_cameras
from gscd.scene.nerfstudio import cameras_from_transforms, transforms_from_cameras
from gscd.scene.synth.layout import look_at_w2c


def _random_w2c(rng, n):
    out = []
    for _ in range(n):
        eye = rng.uniform(-2, 2, 3) + [0, 0, 1.5]
        out.append(look_at_w2c(eye, rng.uniform(-0.3, 0.3, 3), up=rng.normal(size=3) + [0, 0, 3]))
    return np.stack(out)


@pytest.fixture
def cams():
    rng = np.random.default_rng(0)
    n = 7
    w2c = _random_w2c(rng, n)
    K = np.stack([make_K(300.123, 301.5, 160.25, 119.75)] * n)
    names = [f"rgb/frame_{i:05d}.png" for i in range(4)] + [f"rgb_new/frame_{i:05d}.png" for i in range(3)]
    return CameraSet(names, [320] * n, [240] * n, K, w2c, [True] * n, ["pre"] * 4 + ["det", "eval", "det"])


def test_opengl_roundtrip_and_axes(cams):
    for T in cams.w2c:
        c2w_gl = w2c_to_opengl_c2w(T)
        np.testing.assert_allclose(opengl_c2w_to_w2c(c2w_gl), T, atol=1e-9)
        # OpenGL camera looks down its -z: a point ahead of the camera has negative GL z.
        X = np.linalg.inv(T) @ [0.1, -0.2, 2.0, 1.0]
        x_gl = np.linalg.inv(c2w_gl) @ X
        np.testing.assert_allclose(x_gl[:3], [0.1, 0.2, -2.0], atol=1e-9)


def test_colmap_quaternion_roundtrip(cams):
    for T in cams.w2c:
        q, t = w2c_to_colmap(T)
        np.testing.assert_allclose(colmap_to_w2c(q, t), T, atol=1e-9)


def test_transforms_roundtrip(cams):
    back = cameras_from_transforms(transforms_from_cameras(cams))
    assert back.names == cams.names and back.split == ["pre"] * 4 + ["det", "eval", "det"]
    np.testing.assert_allclose(back.w2c, cams.w2c, atol=1e-9)
    np.testing.assert_allclose(back.K, cams.K, atol=1e-12)


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_colmap_file_roundtrip(cams, tmp_path, fmt):
    rec = reconstruction_from_cameras(cams)
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(tmp_path))
    got = cameras_from_reconstruction(read_model(tmp_path))
    for i, name in enumerate(cams.names):
        np.testing.assert_allclose(got[name]["w2c"], cams.w2c[i], atol=1e-9)
        np.testing.assert_allclose(got[name]["K"], cams.K[i], atol=1e-9)
    # The full chain nerfstudio -> internal -> COLMAP -> internal -> nerfstudio.
    tj = transforms_from_cameras(cams)
    rec2 = reconstruction_from_cameras(cameras_from_transforms(tj))
    got2 = cameras_from_reconstruction(rec2)
    for f in tj["frames"]:
        np.testing.assert_allclose(w2c_to_opengl_c2w(got2[f["file_path"]]["w2c"]), f["transform_matrix"], atol=1e-9)


def test_pycolmap_projection_agrees(cams):
    """COLMAP and gscd agree on the +0.5 pixel convention (same K gives the same pixel)."""
    rec = reconstruction_from_cameras(cams)
    img = next(iter(rec.images.values()))
    i = cams.names.index(img.name)
    X = np.linalg.inv(cams.w2c[i]) @ [0.05, -0.03, 1.7, 1.0]
    uv_ours, _ = project(X[None, :3], cams.K[i], cams.w2c[i])
    uv_colmap = rec.cameras[img.camera_id].img_from_cam(img.cam_from_world() * X[:3])
    np.testing.assert_allclose(np.asarray(uv_colmap).reshape(2), uv_ours[0], atol=1e-9)
