"""The texture loss of refine's turn scan (gscd.change.turns): high pass, windows, crops, shading."""

import numpy as np
import pytest
import torch

from gscd.change.refine import RefineParams, move_gaussians, refine_poses
from gscd.change.turns import high_pass, texture_loss, texture_windows, turn_about, window_gaussians
from gscd.splat.model import render

from test_refine import BACKEND, H, W, _render, _scene  # noqa: E402  (the same small scene)

torch.set_num_threads(1)


def test_high_pass_removes_constants_and_ramps_and_keeps_edges():
    flat = torch.full((2, 20, 30, 3), 0.4)
    assert high_pass(flat, 1.5).abs().max() < 1e-6
    x = torch.linspace(0, 1, 30)
    ramp = x[None, None, :, None].expand(1, 20, 30, 3).clone()
    # A Gaussian blur leaves a linear ramp as it is, away from the replicated border.
    assert high_pass(ramp, 1.5)[:, :, 6:-6].abs().max() < 1e-5
    step = torch.zeros(1, 20, 30, 3)
    step[:, :, 15:] = 1.0
    hp = high_pass(step, 1.5)
    assert hp[0, 10, 14, 0] < -0.2 and hp[0, 10, 15, 0] > 0.2 and hp[0, 10, 2, 0].abs() < 1e-6
    with pytest.raises(AssertionError):
        high_pass(step, 0.0)


def test_texture_windows_pad_the_grown_region_and_skip_empty_views():
    alpha = torch.zeros(3, 40, 50)
    alpha[0, 10:14, 20:25] = 1.0  # a 4 x 5 object in view 0
    alpha[1, 0:3, 0:2] = 1.0      # at the corner of view 1: the crop is clipped
    images = torch.rand(3, 40, 50, 3)
    keep = torch.ones(3, 40, 50, dtype=torch.bool)
    keep[0, 10, 20] = False       # a pixel the loss does not count
    ws = texture_windows(alpha, keep, images, 2, 1.0)
    assert [w.view for w in ws] == [0, 1]
    w = ws[0]
    # Region rows 8-15, columns 18-26 (grown by 2), padded by ceil(3 sigma) = 3.
    assert (w.x0, w.y0, w.x1, w.y1) == (15, 5, 30, 19)
    assert int(w.region.sum()) == 8 * 9 - 1 and not w.region[10 - 5, 20 - 15]
    torch.testing.assert_close(w.target, high_pass(images[0, 5:19, 15:30], 1.0))
    assert (ws[1].x0, ws[1].y0) == (0, 0)


def test_texture_loss_renders_crops_equal_to_the_full_image():
    g, mask, w2cs, Ks = _scene()
    images = torch.from_numpy(_render(g, w2cs, Ks)).float()
    w2c_t, K_t = torch.tensor(w2cs, dtype=torch.float32), torch.tensor(Ks, dtype=torch.float32)
    with torch.no_grad():
        _, alpha, _ = render(g.subset(torch.from_numpy(mask)), w2c_t, K_t, W, H, backend=BACKEND)
    ws = texture_windows(alpha[..., 0], None, images, 2, 1.5)
    assert len(ws) == 4 and all(w.x1 - w.x0 < W for w in ws)  # crops, not whole views
    assert texture_loss([g] * 4, ws, w2c_t, K_t, 1.5, backend=BACKEND) < 1e-5  # the model against itself
    # Against other images, the crops' loss is the full images' high-passed L1 over the regions.
    other = torch.from_numpy(_render(g, w2cs[::-1].copy(), Ks)).float()
    wo = texture_windows(alpha[..., 0], None, other, 2, 1.5)
    full = torch.from_numpy(_render(g, w2cs, Ks)).float()
    d, n = 0.0, 0
    for w in wo:
        hp_r = high_pass(full[w.view, w.y0:w.y1, w.x0:w.x1], 1.5)
        d += float((hp_r - w.target).abs()[w.region].sum())
        n += int(w.region.sum()) * 3
    full_loss = texture_loss([g] * 4, wo, w2c_t, K_t, 1.5, backend=BACKEND)
    assert full_loss == pytest.approx(d / n, rel=1e-3, abs=1e-6)
    # Each window rendering only the Gaussians that reach it gives the same loss.
    idx = [window_gaussians(g, w, w2c_t[w.view], K_t[w.view]) for w in wo]
    assert all(0 < len(i) < len(g) for i in idx)
    assert texture_loss([g.subset(i) for i in idx], wo, w2c_t, K_t, 1.5, backend=BACKEND) == pytest.approx(
        full_loss, rel=1e-5, abs=1e-7)


def test_texture_scan_finds_a_turn_under_shading_the_photometric_scan_misreads():
    """The captures show the object turned 1.5 deg about ``up`` and lit by a world-fixed light:
    a brightness gradient across the image that the model's baked colours lack."""
    g, mask, w2cs, Ks = _scene()
    up = np.array([0.0, -1.0, 0.0])
    centre = g.means[mask].double().mean(0).numpy()
    dT = turn_about(np.eye(4), up, centre, 1.5)
    truth = move_gaussians(g, [torch.from_numpy(mask)], torch.tensor(dT)[None])
    shade = np.linspace(0.55, 1.0, W)[None, None, :, None]  # smooth at the blur's scale
    images = (_render(truth, w2cs, Ks) * shade).astype(np.float32)
    base = dict(lr=1e-6, lr_final=None, epochs=1, refine_cameras=False, backend=BACKEND, turn_scan_deg=3.0,
                turn_scan_step_deg=0.5)
    tex = refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None,
                       RefineParams(**base, turn_scan_loss="texture"), up=up)
    photo = refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None, RefineParams(**base), up=up)
    # Measured: texture 0.96 deg, photometric -0.5 deg (both 1.5 without the gradient). The
    # gradient is multiplicative, so it also scales the texture's contrast a little.
    assert abs(tex.turns_deg[0] - 1.5) < 0.75, tex.turns_deg
    assert abs(photo.turns_deg[0] - 1.5) > 1.5, photo.turns_deg
    # The reported loss is refine's photometric loss at the returned pose.
    again = refine_poses(g, [mask], tex.dTs, w2cs, Ks, images, None,
                         RefineParams(**{**base, "epochs": 0, "turn_scan_deg": 0.0}))
    assert again.final_loss == pytest.approx(tex.final_loss, rel=1e-5)
    with pytest.raises(ValueError, match="turn_scan_loss"):
        refine_poses(g, [mask], np.eye(4)[None], w2cs, Ks, images, None,
                     RefineParams(**base, turn_scan_loss="ssim"), up=up)



@pytest.mark.parametrize("bad, match", [({"turn_scan_loss": "ssim"}, "turn_scan_loss"),
                                        ({"turn_scan_sigma_px": 0.0}, "turn_scan_sigma_px"),
                                        ({"turn_scan_grow_px": -1}, "turn_scan_grow_px")])
def test_refine_stage_names_a_bad_turn_scan_param(bad, match):
    from gscd.engine import InputError
    from stages.refine import RefineStageParams, refine

    # The params are checked before any input is read.
    with pytest.raises(InputError, match=match):
        refine(None, RefineStageParams(**bad), *([None] * 8))
