"""Gaussian model: shapes, initialisers, array round trip, losses, densification on hand-made cases."""

import math

import numpy as np
import pytest
import torch

from gscd.splat.losses import photometric_loss, psnr
from gscd.splat.model import SH_C0, Gaussians, quats_to_rotmats, sh_dc_to_rgb
from gscd.splat.strategy import DensifyConfig, DensifyStrategy


def test_from_points_scales_are_knn_distances():
    # A unit grid: every point's 3 nearest neighbours are at distance 1 (interior) -> scale 1.
    g1 = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rgb = np.full_like(g1, 255, dtype=np.uint8)
    g = Gaussians.from_points(g1, rgb, sh_degree=2, init_opacity=0.1)
    assert len(g) == 125 and g.sh.shape == (125, 9, 3) and g.sh_degree == 2
    np.testing.assert_allclose(g.scales().numpy(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(g.opacities().numpy(), 0.1, rtol=1e-5)
    np.testing.assert_allclose(sh_dc_to_rgb(g.sh[:, 0]).numpy(), 1.0, rtol=1e-6)
    assert torch.all(g.sh[:, 1:] == 0)
    np.testing.assert_allclose(g.unit_quats().norm(dim=-1).numpy(), 1.0, rtol=1e-6)
    # deterministic with a seed
    assert torch.equal(Gaussians.from_points(g1, rgb, sh_degree=2).quats, g.quats)


def test_random_in_box_and_arrays_round_trip():
    g = Gaussians.random_in_box(200, [-1, -2, 0], [1, 2, 3], sh_degree=1, seed=3)
    m = g.means.numpy()
    assert np.all(m >= [-1, -2, 0]) and np.all(m <= [1, 2, 3])
    arrays = g.to_arrays()
    assert {k: v.shape for k, v in arrays.items()} == {
        "means": (200, 3), "quats": (200, 4), "log_scales": (200, 3), "logit_opacities": (200,), "sh": (200, 4, 3)}
    back = Gaussians.from_arrays(arrays)
    for k, v in back.to_arrays().items():
        assert v.tobytes() == arrays[k].tobytes()
    with pytest.raises(ValueError, match="missing key"):
        Gaussians.from_arrays({k: v for k, v in arrays.items() if k != "sh"})
    with pytest.raises(ValueError, match="quats"):
        Gaussians(g.means, g.quats[:, :3], g.log_scales, g.logit_opacities, g.sh)
    with pytest.raises(ValueError, match="init colours"):
        Gaussians.from_points(np.zeros((4, 3)), np.zeros((3, 3)))


def test_quats_to_rotmats_matches_axis_angle():
    a = 0.7
    q = torch.tensor([[math.cos(a / 2), 0, 0, math.sin(a / 2)]]) * 3.0  # unnormalised
    R = quats_to_rotmats(q)[0]
    expect = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    torch.testing.assert_close(R, expect, atol=1e-6, rtol=0)


def test_losses_and_psnr():
    img = torch.rand(16, 20, 3, generator=torch.Generator().manual_seed(0))
    loss, parts = photometric_loss(img, img)
    assert float(loss) == pytest.approx(0.0, abs=1e-6) and parts["ssim"] == pytest.approx(1.0, abs=1e-6)
    noisy = (img + 0.1).clamp(0, 1)
    mse = float(((noisy - img) ** 2).mean())
    assert psnr(noisy, img) == pytest.approx(10 * math.log10(1 / mse))
    assert psnr(np.full((4, 4, 3), 0.5), np.zeros((4, 4, 3))) == pytest.approx(10 * math.log10(4))
    loss, parts = photometric_loss(noisy, img)
    assert float(loss) == pytest.approx(0.8 * parts["l1"] + 0.2 * (1 - parts["ssim"]), rel=1e-6)


# ---- densification ---------------------------------------------------------------------------
def _setup(log_scales, logit_opacities, grads_px, width=100, height=80, scene_scale=1.0, **cfg):
    """N Gaussians with the given scales/opacities; one render whose means2d gradient (pixels) is
    ``grads_px`` (N, 2). Adam states are filled with ones so moved rows can be told from new ones."""
    n = len(log_scales)
    params = {
        "means": torch.nn.Parameter(torch.arange(n * 3, dtype=torch.float32).reshape(n, 3)),
        "quats": torch.nn.Parameter(torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)),
        "log_scales": torch.nn.Parameter(torch.tensor(log_scales, dtype=torch.float32)),
        "logit_opacities": torch.nn.Parameter(torch.tensor(logit_opacities, dtype=torch.float32)),
        "sh0": torch.nn.Parameter(torch.arange(n, dtype=torch.float32).reshape(n, 1, 1).repeat(1, 1, 3)),
    }
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    for k, p in params.items():
        optimizers[k].state[p] = {"step": torch.tensor(5.0), "exp_avg": torch.ones_like(p), "exp_avg_sq": torch.ones_like(p)}
    means2d = torch.zeros(1, n, 2, requires_grad=True)
    means2d.grad = torch.tensor(grads_px, dtype=torch.float32)[None]
    meta = {"means2d": means2d, "radii": torch.full((1, n, 2), 3, dtype=torch.int32)}
    strat = DensifyStrategy(DensifyConfig(**cfg), scene_scale)
    return params, optimizers, meta, strat, width, height


def test_clone_split_prune_on_known_cases():
    small, large = math.log(0.005), math.log(0.05)  # threshold grow_scale3d * scene_scale = 0.01
    hi_grad = [2e-4 / (100 / 2) * 2, 0.0]  # NDC gradient 4e-4 >= 2e-4
    lo_grad = [2e-4 / (100 / 2) * 0.25, 0.0]
    params, opts, meta, strat, w, h = _setup(
        log_scales=[[small] * 3, [large] * 3, [small] * 3, [small] * 3],
        logit_opacities=[0.0, 0.0, 0.0, -6.0],  # sigmoid(-6) = 0.0025 < 0.005 -> pruned
        grads_px=[hi_grad, hi_grad, lo_grad, lo_grad],
        refine_start=0, refine_every=1, reset_every=1000,
    )
    old_means = params["means"].detach().clone()
    out = strat.step_post_backward(params, opts, meta, step=1, width=w, height=h)
    assert out == {"cloned": 1, "split": 1, "pruned": 1, "reset": 0}
    # order: kept [0, 2, 3(pruned)], clone of 0, then two children of 1
    sh0 = params["sh0"][:, 0, 0].tolist()
    assert sh0 == [0.0, 2.0, 0.0, 1.0, 1.0]
    torch.testing.assert_close(params["means"][1], old_means[2])
    torch.testing.assert_close(params["means"][2], old_means[0])  # the clone sits on its parent
    children = params["means"][3:].detach()
    assert not torch.equal(children[0], children[1])
    assert float((children - old_means[1]).abs().max()) < 0.05 * 6  # within 6 sigma of the parent
    torch.testing.assert_close(params["log_scales"][3:], torch.full((2, 3), large - math.log(1.6)))
    for k, p in params.items():
        st = opts[k].state[p]
        assert opts[k].param_groups[0]["params"][0] is p
        assert st["exp_avg"].shape == p.shape
        assert torch.all(st["exp_avg"][:2] == 1) and torch.all(st["exp_avg"][2:] == 0), k
    assert strat.grad2d.shape == (5,) and float(strat.grad2d.sum()) == 0


def test_gradient_is_averaged_over_visible_views_and_invisible_are_ignored():
    params, opts, meta, strat, w, h = _setup(
        log_scales=[[math.log(0.005)] * 3] * 2, logit_opacities=[0.0, 0.0],
        grads_px=[[4e-4 / 50, 0.0], [4e-4 / 50, 0.0]], refine_start=5, refine_every=1, reset_every=1000)
    meta["radii"][0, 1] = 0  # Gaussian 1 not visible: contributes nothing
    strat.step_post_backward(params, opts, meta, step=0, width=w, height=h)
    meta["means2d"].grad = torch.zeros(1, 2, 2)  # second view: zero gradient halves the mean
    strat.step_post_backward(params, opts, meta, step=1, width=w, height=h)
    torch.testing.assert_close(strat.grad2d, torch.tensor([4e-4, 0.0]))
    torch.testing.assert_close(strat.count, torch.tensor([2.0, 0.0]))


def test_large_gaussians_pruned_after_first_reset_and_opacity_reset():
    huge = math.log(0.5)  # > prune_scale3d * scene_scale = 0.1
    params, opts, meta, strat, w, h = _setup(
        log_scales=[[huge] * 3, [math.log(0.05)] * 3], logit_opacities=[3.0, 3.0],
        grads_px=[[0.0, 0.0], [0.0, 0.0]], refine_start=0, refine_every=10, reset_every=20)
    out = strat.step_post_backward(params, opts, meta, step=10, width=w, height=h)
    assert out["pruned"] == 0 and len(params["means"]) == 2  # before the first reset: kept
    out = strat.step_post_backward(params, opts, meta, step=20, width=w, height=h)
    assert out == {"cloned": 0, "split": 0, "pruned": 0, "reset": 1}
    torch.testing.assert_close(torch.sigmoid(params["logit_opacities"]), torch.full((2,), 0.01))
    assert torch.all(opts["logit_opacities"].state[params["logit_opacities"]]["exp_avg"] == 0)
    out = strat.step_post_backward(params, opts, meta, step=30, width=w, height=h)
    assert out["pruned"] == 1 and len(params["means"]) == 1
    assert float(params["log_scales"][0, 0].detach()) == pytest.approx(math.log(0.05))
    # nothing happens at or after refine_stop
    assert strat.step_post_backward(params, opts, meta, step=15_000, width=w, height=h)["reset"] == 0


def test_max_gaussians_keeps_highest_gradients():
    s = math.log(0.005)
    params, opts, meta, strat, w, h = _setup(
        log_scales=[[s] * 3] * 3, logit_opacities=[0.0] * 3,
        grads_px=[[1e-5, 0], [3e-5, 0], [2e-5, 0]], refine_start=0, refine_every=1, max_gaussians=4)
    out = strat.step_post_backward(params, opts, meta, step=1, width=w, height=h)
    assert out["cloned"] == 1 and len(params["means"]) == 4
    torch.testing.assert_close(params["means"][3], params["means"][1])


def test_scaled_schedule():
    cfg = DensifyConfig().scaled(3000)
    assert (cfg.refine_start, cfg.refine_stop, cfg.refine_every, cfg.reset_every) == (50, 1500, 100, 1000)
    cfg = DensifyConfig().scaled(600)
    assert (cfg.refine_start, cfg.refine_stop, cfg.refine_every, cfg.reset_every) == (10, 300, 58, 1000)
    assert DensifyConfig().scaled(30_000) == DensifyConfig()
    assert SH_C0 == pytest.approx(0.5 / math.sqrt(math.pi))
