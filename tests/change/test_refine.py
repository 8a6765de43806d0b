import numpy as np
import pytest
import torch

from cd2_geometry import look_at_w2c
from gscd.cameras import make_K
from gscd.change.metrics import pose_error
from gscd.change.refine import Adam, RefineParams, move_gaussians, refine_cameras, refine_poses, turn_about, turn_scan
from gscd.splat.model import Gaussians, render, rgb_to_sh_dc
from gscd.splat.transforms import se3_exp

torch.set_num_threads(1)
W, H = 64, 48
BACKEND = "torch"


def _scene(seed=0):
    """A textured wall of Gaussians behind a small multi-coloured object cluster at the origin."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-1.2, 1.2, 10), np.linspace(-0.9, 0.9, 8))
    wall = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 1.0)], 1)
    obj = rng.normal(0.0, 0.08, (16, 3))
    means = np.concatenate([wall, obj])
    n_wall = len(wall)
    N = len(means)
    scales = np.concatenate([np.full((n_wall, 3), 0.09), np.full((len(obj), 3), 0.045)])
    rgb = rng.uniform(0.05, 0.95, (N, 3))
    g = Gaussians(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(np.tile([1.0, 0, 0, 0], (N, 1)), dtype=torch.float32),
        log_scales=torch.tensor(np.log(scales), dtype=torch.float32),
        logit_opacities=torch.full((N,), 3.0),
        sh=rgb_to_sh_dc(torch.tensor(rgb, dtype=torch.float32))[:, None, :],
    )
    mask = np.zeros(N, bool)
    mask[n_wall:] = True
    eyes = [(-0.6, -0.4, -3.0), (0.6, -0.4, -3.0), (-0.5, 0.5, -3.0), (0.5, 0.5, -3.0)]
    w2cs = np.stack([look_at_w2c(e, (0, 0, 0), up=(0, -1, 0)) for e in eyes])
    Ks = np.repeat(make_K(70.0, 70.0, W / 2, H / 2)[None], len(eyes), 0)
    return g, mask, w2cs, Ks


def _render(g, w2cs, Ks):
    with torch.no_grad():
        out, _, _ = render(g, torch.tensor(w2cs, dtype=torch.float32), torch.tensor(Ks, dtype=torch.float32), W, H,
                           backend=BACKEND)
    return out[..., :3].clamp(0, 1).numpy()


def _dT_true():
    xi = torch.tensor([0.03, -0.02, 0.015, 0.02, -0.04, 0.03], dtype=torch.float64)  # ~3 deg, ~4 cm
    return se3_exp(xi).numpy()


def test_move_gaussians_moves_only_the_object():
    g, mask, _, _ = _scene()
    dT = torch.tensor(_dT_true())
    moved = move_gaussians(g, [torch.from_numpy(mask)], dT[None])
    assert torch.equal(moved.means[~torch.from_numpy(mask)], g.means[~torch.from_numpy(mask)])
    expect = g.means[mask].double() @ dT[:3, :3].T + dT[:3, 3]
    assert torch.allclose(moved.means[mask].double(), expect, atol=1e-5)


@pytest.mark.slow  # ~10 s CPU, 25 s wall on the shared machine
def test_refine_recovers_a_known_object_pose_change():
    g, mask, w2cs, Ks = _scene()
    dT = _dT_true()
    truth = move_gaussians(g, [torch.from_numpy(mask)], torch.tensor(dT)[None])
    images = _render(truth, w2cs, Ks)
    centre = (g.means[mask].double().mean(0)).numpy()
    start = pose_error(np.eye(4), dT, centre)
    params = RefineParams(lr=5e-3, lr_final=5e-4, epochs=50, patience=20, refine_cameras=False, backend=BACKEND)
    res = refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None, params)
    err = pose_error(res.dTs[0], dT, centre)
    assert start.rotation_deg > 2.5 and start.center_displacement > 0.03
    assert err.rotation_deg < 0.5 and err.center_displacement < 0.005, (err, res.loss_curve)
    assert res.loss_curve[-1] < 0.5 * res.loss_curve[0]
    assert res.final_loss <= res.loss_curve.min() + 1e-6
    np.testing.assert_allclose(res.w2cs, w2cs)  # cameras were frozen


def test_refine_cameras_recovers_a_perturbed_camera_and_respects_loss_masks():
    g, mask, w2cs, Ks = _scene(1)
    images = _render(g, w2cs, Ks)
    xi = torch.tensor([[0.012, -0.008, 0.006, 0.006, -0.004, 0.003]], dtype=torch.float64)  # ~0.45 deg
    start = se3_exp(xi).numpy()[0] @ w2cs[0]
    # Mask out a corner: the camera must still be recovered from the rest.
    lm = np.ones((1, H, W), bool)
    lm[0, :16, :16] = False
    params = RefineParams(lr=5e-3, lr_final=5e-4, epochs=80, backend=BACKEND)
    res = refine_cameras(g, start[None], Ks[:1], images[:1], lm, params)
    e0 = pose_error(start, w2cs[0])
    e1 = pose_error(res.w2cs[0], w2cs[0])
    # One pixel here is ~0.8 deg (f = 70 px): the residual must be well under a quarter pixel.
    assert e0.rotation_deg > 0.4 and e1.rotation_deg < 0.2 and e1.translation < 0.003, (e0, e1)
    assert res.dTs.shape == (0, 4, 4)
    # The final loss is taken from the best epoch, not rendered again: rendering it must agree.
    again = refine_cameras(g, res.w2cs, Ks[:1], images[:1], lm, RefineParams(epochs=0, backend=BACKEND))
    assert again.final_loss == pytest.approx(res.final_loss, rel=1e-6)


def test_adam_takes_torch_adams_steps():
    target = torch.tensor([[0.3, -1.2, 2.0], [0.5, 0.0, -0.7]], dtype=torch.float64)
    a = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    ours, ref = Adam([a], lr=0.05), torch.optim.Adam([b], lr=0.05)
    for step in range(40):
        lr = 0.05 * 0.9 ** step
        ours.lr = lr
        ref.param_groups[0]["lr"] = lr
        for x, opt in ((a, ours), (b, ref)):
            opt.zero_grad()
            (((x - target) ** 2).sum() + (x[0] * x[1]).sum()).backward()
            opt.step()
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
    assert not torch.allclose(a, torch.zeros_like(a))


def test_adam_scales_are_torch_parameter_groups():
    target = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    a1, a2 = (torch.zeros(3, dtype=torch.float64, requires_grad=True) for _ in range(2))
    b1, b2 = (torch.zeros(3, dtype=torch.float64, requires_grad=True) for _ in range(2))
    ours = Adam([a1, a2], lr=0.01, scales=[1.0, 4.0])
    ref = torch.optim.Adam([{"params": [b1], "lr": 0.01}, {"params": [b2], "lr": 0.04}])
    for step in range(30):
        for xs, opt in (((a1, a2), ours), ((b1, b2), ref)):
            opt.zero_grad()
            (((xs[0] - target) ** 2).sum() + ((xs[1] + target) ** 2).sum()).backward()
            opt.step()
        torch.testing.assert_close(a1, b1, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(a2, b2, rtol=1e-12, atol=1e-14)
        if step == 0:  # Adam's first step is lr * sign(grad) per coordinate: 4x as long
            torch.testing.assert_close(a2.abs(), 4.0 * a1.abs(), rtol=1e-6, atol=0.0)


def test_refine_checks_inputs():
    g, mask, w2cs, Ks = _scene()
    images = np.zeros((4, H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="object_masks"):
        refine_poses(g, [mask[:5]], np.eye(4)[None], w2cs, Ks, images)
    with pytest.raises(ValueError, match="loss_masks"):
        refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, np.ones((4, 3, 3), bool))
    with pytest.raises(ValueError, match="images"):
        refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images[:2])


def test_turn_about_fixes_the_pivot_and_turns_by_the_angle():
    axis, pivot = np.array([0.0, 0.0, 2.0]), np.array([0.3, -0.1, 0.8])
    T = turn_about(np.eye(4), axis, pivot, 90.0)
    np.testing.assert_allclose(T[:3, :3] @ pivot + T[:3, 3], pivot, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)  # right-handed about +z
    dT = se3_exp(torch.tensor([0.1, 0.0, 0.0, 0.0, 0.2, 0.0], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(turn_about(dT, axis, pivot, 30.0), turn_about(np.eye(4), axis, pivot, 30.0) @ dT)


def test_turn_scan_finds_the_vertex_and_keeps_zero_on_flat_losses():
    calls = []

    def parabola(d):
        calls.append(d)
        return (d - 0.8) ** 2 + 1.0

    deg, val = turn_scan(parabola, 2.0, 0.25)
    assert abs(deg - 0.8) < 1e-9 and abs(val - 1.0) < 1e-12  # the vertex of a parabola is exact
    assert len(calls) == 17 + 1
    assert turn_scan(lambda d: 1.0, 2.0, 0.25) == (0.0, 1.0)
    assert turn_scan(lambda d: -d, 2.0, 0.5)[0] == 2.0  # a minimum past the span stops at its edge


def test_refine_turn_scan_recovers_a_turn_about_up():
    g, mask, w2cs, Ks = _scene()
    up = np.array([0.0, -1.0, 0.0])
    centre = g.means[mask].double().mean(0).numpy()
    dT = turn_about(np.eye(4), up, centre, 1.5)
    truth = move_gaussians(g, [torch.from_numpy(mask)], torch.tensor(dT)[None])
    images = _render(truth, w2cs, Ks)
    # A descent too short to move the object, as on flat losses: the scan alone must find the turn.
    params = RefineParams(lr=1e-6, lr_final=None, epochs=1, refine_cameras=False, backend=BACKEND,
                          turn_scan_deg=2.0, turn_scan_step_deg=0.5)
    res = refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None, params, up=up)
    assert pose_error(np.eye(4), dT, centre).rotation_deg > 1.4
    assert pose_error(res.dTs[0], dT, centre).rotation_deg < 0.2, res.turns_deg
    assert abs(res.turns_deg[0] - 1.5) < 0.2
    off = refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None,
                       RefineParams(**{**params.__dict__, "turn_scan_deg": 0.0}), up=up)
    assert off.turns_deg is None and pose_error(off.dTs[0], dT, centre).rotation_deg > 1.4
