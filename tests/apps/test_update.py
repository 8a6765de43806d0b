"""3DGS update: Gaussian selection, duplication, freezing (bit for bit) and the fill-in on a toy scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gscd.apps.update import (UpdateParams, concat, duplicate, edit_model, evaluate_regions, inserted_gaussians,
                              optimise_new, region_scores, reveal_candidates, summarise)
from gscd.cameras import make_K
from gscd.splat.model import Gaussians, render, rgb_to_sh_dc
from gscd.splat.transforms import se3_exp
from gscd.cameras import look_at_w2c

torch.set_num_threads(1)
W, H = 48, 36
BACKEND = "torch"



def _gaussians(means, scales, rgb, opacity_logit=3.0):
    n = len(means)
    return Gaussians(torch.tensor(means, dtype=torch.float32), torch.tensor(np.tile([1.0, 0, 0, 0], (n, 1)), dtype=torch.float32),
                     torch.tensor(np.log(scales), dtype=torch.float32), torch.full((n,), opacity_logit),
                     rgb_to_sh_dc(torch.tensor(rgb, dtype=torch.float32))[:, None, :])


def _toy(seed=0):
    """A smoothly coloured wall (z = 1) with a cube of Gaussians resting against it at A; after the
    change the cube sits at B. The pre-change model never saw the wall behind the cube (a hole)."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(-1.0, 1.0001, 0.08), np.arange(-0.8, 0.8001, 0.08))
    wall = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1)
    wall_rgb = np.stack([0.5 + 0.4 * np.sin(2 * wall[:, 0]), 0.5 + 0.4 * np.cos(2 * wall[:, 1]), np.full(len(wall), 0.4)], 1)
    A = np.array([-0.35, 0.0, 0.9])
    cube = A + rng.uniform(-0.09, 0.09, (60, 3))
    cube_rgb = np.tile([0.9, 0.1, 0.1], (len(cube), 1)) + rng.uniform(-0.05, 0.05, (len(cube), 3))
    dT = se3_exp(torch.tensor([0.7, 0.05, 0.0, 0.0, 0.0, 0.5], dtype=torch.float64)).numpy()
    hole = np.linalg.norm(wall[:, :2] - A[:2], axis=1) < 0.13
    wall_s = np.full((len(wall), 3), 0.05)
    cube_s = np.full((len(cube), 3), 0.03)
    pre = _gaussians(np.concatenate([wall[~hole], cube]), np.concatenate([wall_s[~hole], cube_s]),
                     np.concatenate([wall_rgb[~hole], cube_rgb]))
    cube_post = cube @ dT[:3, :3].T + dT[:3, 3]
    post = _gaussians(np.concatenate([wall, cube_post]), np.concatenate([wall_s, cube_s]), np.concatenate([wall_rgb, cube_rgb]))
    obj = np.zeros(len(pre), bool)
    obj[int((~hole).sum()):] = True
    eyes = [(-0.5, -0.3, -2.0), (0.5, -0.3, -2.0), (-0.4, 0.4, -2.0), (0.4, 0.4, -2.0), (0.0, 0.0, -2.2), (0.1, -0.2, -1.9)]
    w2cs = torch.tensor(np.stack([look_at_w2c(e, (0, 0, 1), up=(0, -1, 0)) for e in eyes]), dtype=torch.float32)
    Ks = torch.tensor(np.repeat(make_K(40.0, 40.0, W / 2, H / 2)[None], len(eyes), 0), dtype=torch.float32)
    return dict(pre=pre, post=post, obj=obj, dT=dT, cube=cube, cube_post=cube_post, w2cs=w2cs, Ks=Ks)


@torch.no_grad()
def _render(g, w2cs, Ks):
    return render(g, w2cs, Ks, W, H, backend=BACKEND)


def test_edit_model_moves_and_deletes_exactly():
    t = _toy()
    pre, obj = t["pre"], t["obj"]
    removed = np.zeros(len(pre), bool)
    removed[:5] = True
    edited, keep = edit_model(pre, [obj], t["dT"][None], [removed])
    np.testing.assert_array_equal(keep, np.arange(5, len(pre)))
    kept_obj = obj[keep]
    moved = pre.means[obj].double().numpy() @ t["dT"][:3, :3].T + t["dT"][:3, 3]
    np.testing.assert_allclose(edited.means[torch.from_numpy(kept_obj)].numpy(), moved, atol=1e-5)
    # Everything else is copied bit for bit.
    assert torch.equal(edited.means[torch.from_numpy(~kept_obj)], pre.means[torch.from_numpy(keep[~kept_obj])])
    for k in ("log_scales", "logit_opacities", "sh"):
        assert torch.equal(getattr(edited, k), getattr(pre, k)[torch.from_numpy(keep)])
    with pytest.raises(ValueError, match="moved_masks"):
        edit_model(pre, [obj[:-1]], t["dT"][None])


def test_reveal_candidates_selects_by_distance_outside_objects():
    gx, gy = np.meshgrid(np.arange(10.0), np.arange(10.0))
    means = np.stack([gx.ravel(), gy.ravel(), np.zeros(100)], 1)
    region = np.array([[4.0, 4.0, 0.0]])
    exclude = np.zeros(100, bool)
    exclude[44] = True  # the object's own Gaussian at (4, 4)
    idx = reveal_candidates(means, [region], radius=1.5, exclude=exclude)
    expect = np.flatnonzero((np.linalg.norm(means - region, axis=1) <= 1.5) & ~exclude)
    np.testing.assert_array_equal(idx, expect)
    assert len(idx) == 8
    near4 = reveal_candidates(means, [region], radius=1.5, exclude=exclude, max_count=4)
    np.testing.assert_array_equal(near4, [34, 43, 45, 54])  # the 4 at distance 1 (not the diagonals)
    assert len(reveal_candidates(means, [], 1.0)) == 0


def test_duplicate_copies_values_not_storage():
    t = _toy()
    idx = np.array([3, 7, 11])
    d = duplicate(t["pre"], idx)
    for k in ("means", "quats", "log_scales", "logit_opacities", "sh"):
        assert torch.equal(getattr(d, k), getattr(t["pre"], k)[idx])
    d.means += 1.0
    assert not torch.equal(d.means, t["pre"].means[idx])


def test_inserted_gaussians_sit_on_the_mask_nodes():
    pts = np.random.default_rng(0).uniform(0, 1, (300, 3))
    g = inserted_gaussians(pts, 0.02, sh_degree=1, max_count=100, seed=3)
    assert len(g) == 100 and g.sh.shape == (100, 4, 3)
    assert np.isin(g.means.numpy(), pts.astype(np.float32)).all()
    np.testing.assert_allclose(g.scales().numpy(), 0.02, rtol=1e-6)


def test_region_scores_known_mse():
    a = np.zeros((8, 8, 3))
    b = a.copy()
    b[:4] = 0.1  # MSE 0.01 in the top half -> 20 dB there; identical bottom half
    m = np.zeros((8, 8), bool)
    m[:4] = True
    assert region_scores(a, b, m)[0] == pytest.approx(20.0)
    assert np.isinf(region_scores(a, b, ~m)[0])
    assert np.isnan(region_scores(a, b, np.zeros((8, 8), bool))[0])


def test_update_freezes_pretrained_and_fills_the_revealed_region():
    t = _toy()
    pre, obj = t["pre"], t["obj"]
    train_v, eval_v = [0, 1, 2, 3], [4, 5]
    targets, _, _ = _render(t["post"], t["w2cs"], t["Ks"])
    targets = targets.clamp(0, 1)
    edited, keep = edit_model(pre, [obj], t["dT"][None])
    frozen_before = {k: getattr(edited, k).clone() for k in ("means", "quats", "log_scales", "logit_opacities", "sh")}
    dup_idx = reveal_candidates(pre.means.numpy(), [t["cube"]], radius=0.3, exclude=obj)
    assert len(dup_idx) > 0 and not obj[dup_idx].any()
    new = duplicate(pre, dup_idx)
    params = UpdateParams(iterations=60, refine_every=20, backend="cpu", seed=0)
    res = optimise_new(edited, new, targets[train_v], t["w2cs"][train_v], t["Ks"][train_v], W, H, scene_scale=1.0, params=params)
    # Frozen: the pre-trained (edited) Gaussians are unchanged bit for bit; the new ones moved.
    for k, v in frozen_before.items():
        assert torch.equal(getattr(edited, k), v), k
    assert not torch.equal(res.new.sh[: len(new)], new.sh) or len(res.new) != len(new)
    updated = concat(edited, res.new)
    # Regions at the evaluation views: where the cube was (move-out) and where it is (move-in).
    def cube_alpha(points):
        g = _gaussians(points, np.full((len(points), 3), 0.03), np.full((len(points), 3), 0.5))
        return _render(g, t["w2cs"][eval_v], t["Ks"][eval_v])[1][..., 0].numpy() > 0.5
    regions = {"move_out": cube_alpha(t["cube"]) & ~cube_alpha(t["cube_post"]), "move_in": cube_alpha(t["cube_post"])}
    rows = evaluate_regions({"updated": updated, "pre": pre}, targets[eval_v], t["w2cs"][eval_v], t["Ks"][eval_v],
                            W, H, regions, backend=BACKEND)
    s = summarise(rows)
    gain_in = s["updated"]["move_in"]["psnr"] - s["pre"]["move_in"]["psnr"]
    gain_out = s["updated"]["move_out"]["psnr"] - s["pre"]["move_out"]["psnr"]
    assert gain_in >= 3.0 and gain_out >= 3.0
    # Without duplicates the hole stays: the fill-in is the duplicates' doing.
    bare = evaluate_regions({"moved_only": edited}, targets[eval_v], t["w2cs"][eval_v], t["Ks"][eval_v], W, H,
                            {"move_out": regions["move_out"]}, backend=BACKEND)
    assert s["updated"]["move_out"]["psnr"] > summarise(bare)["moved_only"]["move_out"]["psnr"] + 5.0
