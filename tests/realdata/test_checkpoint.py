"""Imported models (splatfacto .ckpt, 3DGS PLY) render identically to the originals: same
renderer (gscd.splat.render.rasterize through model.render), the same cameras expressed in each frame."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gscd.sfm.normalize import Normalization, transform_cameras
from gscd.splat.checkpoint import dataparser_to_input, import_splatfacto, load_splatfacto, sh_rotation
from gscd.splat.model import render
from gscd.splat.ply import write_ply

from .standins import dataparser_similarity, random_gaussians, ring_cameras, write_splatfacto

torch.set_num_threads(1)


def _render(g, cams):
    Ks = torch.tensor(cams.K, dtype=torch.float32)
    rgb, alpha, _ = render(g, torch.tensor(cams.w2c, dtype=torch.float32), Ks, int(cams.width[0]),
                           int(cams.height[0]), backend="cpu")
    return rgb.numpy(), alpha.numpy()


def test_splatfacto_checkpoint_renders_identically_in_gscd_frame(tmp_path):
    # Scene frame (transforms.json) cameras; nerfstudio's dataparser moves both into its frame.
    cams_in = ring_cameras(4)
    T, scale = dataparser_similarity()
    S_ns = np.eye(4)
    S_ns[:3] = scale * T  # X_ns = scale (R X + t)
    cams_ns = transform_cameras(cams_in, T[:, :3], scale * T[:, 3], scale)
    g_ns = random_gaussians()
    run = tmp_path / "scene"
    write_splatfacto(run / "nerfstudio_models" / "step-000029999.ckpt", g_ns)
    (run / "dataparser_transforms.json").write_text(json.dumps({"transform": T.tolist(), "scale": scale}))
    assert np.allclose(dataparser_to_input(run / "dataparser_transforms.json") @ S_ns, np.eye(4), atol=1e-12)

    norm = Normalization(2.5, np.array([0.2, -0.1, 0.4]))  # what sfm would record
    g, info = import_splatfacto(run / "nerfstudio_models" / "step-000029999.ckpt", norm_from_input=norm.norm_from_input)
    assert info["dataparser_transforms"].endswith("dataparser_transforms.json") and info["sh_degree"] == 3
    rgb0, a0 = _render(g_ns, cams_ns)
    rgb1, a1 = _render(g, norm.cameras(cams_in))
    assert rgb0.std() > 0.05 and a0.max() > 0.5  # the views see the Gaussians
    np.testing.assert_allclose(rgb1, rgb0, atol=2e-4)
    np.testing.assert_allclose(a1, a0, atol=2e-4)
    # A frame error would show: rendering without the normalisation differs.
    rgb_wrong, _ = _render(load_splatfacto(run / "nerfstudio_models" / "step-000029999.ckpt"), norm.cameras(cams_in))
    assert np.abs(rgb_wrong - rgb0).max() > 0.1


def test_sh_rotation_is_orthogonal_and_composes():
    rng = np.random.default_rng(3)
    from gscd.cameras import quat_wxyz_to_R

    R1, R2 = quat_wxyz_to_R(rng.normal(size=4)), quat_wxyz_to_R(rng.normal(size=4))
    M1, M2, M12 = sh_rotation(R1, 3), sh_rotation(R2, 3), sh_rotation(R2 @ R1, 3)
    np.testing.assert_allclose(M1 @ M1.T, np.eye(16), atol=1e-9)
    np.testing.assert_allclose(M2 @ M1, M12, atol=1e-9)


def test_checkpoint_needing_pickle_is_refused_unless_opted_in(tmp_path):
    p = write_splatfacto(tmp_path / "step-1.ckpt", random_gaussians(20, sh_degree=1), extra=Path("/some/where"))
    with pytest.raises(ValueError, match="allow_pickle=True"):
        load_splatfacto(p)
    g = load_splatfacto(p, allow_pickle=True)
    assert len(g) == 20 and g.sh_degree == 1


def test_bad_checkpoints_name_the_problem(tmp_path):
    torch.save({"step": 1, "pipeline": {"_model.gauss_params.means": torch.zeros(3, 3)}}, tmp_path / "a.ckpt")
    with pytest.raises(ValueError, match=r"a.ckpt.*lacks.*scales"):
        load_splatfacto(tmp_path / "a.ckpt")
    torch.save({"state_dict": {}}, tmp_path / "b.ckpt")
    with pytest.raises(ValueError, match="no 'pipeline'"):
        load_splatfacto(tmp_path / "b.ckpt")
    (tmp_path / "c.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="c.ckpt: cannot be read"):
        load_splatfacto(tmp_path / "c.ckpt")


def test_train_stage_importers_ply_and_ckpt(tmp_path):
    """stages/train.py's `import_model` (the `source` param) for both formats, same renders."""
    from stages.train import import_model
    from gscd.splat.model import Gaussians

    g = random_gaussians(80, seed=5)
    cams = ring_cameras(3)
    write_ply(tmp_path / "model.ply", g.to_arrays())
    write_splatfacto(tmp_path / "nerfstudio_models" / "step-5.ckpt", g)
    ref, _ = _render(g, cams)
    for src in ("model.ply", "nerfstudio_models/step-5.ckpt"):
        arrays = import_model(src, tmp_path)
        out, _ = _render(Gaussians.from_arrays(arrays), cams)
        np.testing.assert_allclose(out, ref, atol=1e-6, err_msg=src)
