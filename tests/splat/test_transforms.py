"""SE(3) exp, quaternion conversion, rigid moves of Gaussian subsets, and a pose recovered by
gradient descent through the renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gscd.cameras import quat_wxyz_to_R
from gscd.splat.projection import quat_scale_to_covar
from gscd.splat.render import available_backends, rasterize
from gscd.splat.transforms import apply_rigid, rotmat_to_quat, se3_exp, so3_exp

torch.set_num_threads(1)


def _twist_matrix(xi):
    v, w = xi[:3], xi[3:]
    M = torch.zeros(4, 4, dtype=xi.dtype)
    M[:3, :3] = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=xi.dtype)
    M[:3, 3] = v
    return M


@pytest.mark.parametrize("angle", [0.0, 1e-5, 3e-3, 0.5, 2.5, 3.1])
def test_se3_exp_is_the_matrix_exponential(angle):
    g = torch.Generator().manual_seed(int(angle * 1000))
    axis = torch.randn(3, generator=g, dtype=torch.float64)
    xi = torch.cat([torch.randn(3, generator=g, dtype=torch.float64), axis / axis.norm() * angle])
    torch.testing.assert_close(se3_exp(xi), torch.linalg.matrix_exp(_twist_matrix(xi)), atol=1e-12, rtol=0)


def test_se3_exp_gradients_including_identity():
    for xi in [torch.zeros(2, 6, dtype=torch.float64),
               torch.tensor([[0.1, -0.2, 0.3, 0.4, -0.5, 0.2], [0, 0, 0, 1e-4, 0, -2e-4]], dtype=torch.float64)]:
        assert torch.autograd.gradcheck(se3_exp, (xi.requires_grad_(True),))
    # At the identity the derivative of the rotation block w.r.t. w is hat(e_i).
    J = torch.autograd.functional.jacobian(lambda w: so3_exp(w), torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(J[:, :, 2], torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.float64))


def test_rotmat_to_quat_inverts_the_camera_module():
    rng = np.random.default_rng(0)
    qs = rng.normal(size=(50, 4))
    qs[:5] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0]]  # every branch
    for q in qs:
        R = torch.tensor(quat_wxyz_to_R(q))
        q2 = rotmat_to_quat(R).numpy()
        np.testing.assert_allclose(quat_wxyz_to_R(q2), R.numpy(), atol=1e-10)


def test_apply_rigid_moves_only_the_mask_and_rotates_covariances():
    g = torch.Generator().manual_seed(0)
    N = 10
    means, quats = torch.randn(N, 3, generator=g, dtype=torch.float64), torch.randn(N, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(N, 3, generator=g, dtype=torch.float64) + 0.1
    T = se3_exp(torch.tensor([0.3, -0.1, 0.2, 0.5, 1.0, -0.7], dtype=torch.float64))
    mask = torch.arange(N) % 3 == 0
    m2, q2 = apply_rigid(means, quats, T, mask)
    torch.testing.assert_close(m2[~mask], means[~mask])
    torch.testing.assert_close(q2[~mask], quats[~mask])
    torch.testing.assert_close(m2[mask], means[mask] @ T[:3, :3].T + T[:3, 3])
    R = T[:3, :3]
    torch.testing.assert_close(quat_scale_to_covar(q2[mask], scales[mask]),
                               R @ quat_scale_to_covar(quats[mask], scales[mask]) @ R.T)
    torch.testing.assert_close(q2.norm(dim=-1), quats.norm(dim=-1))
    with pytest.raises(ValueError, match="mask"):
        apply_rigid(means, quats, T, torch.ones(N - 1, dtype=torch.bool))


def _rot_deg(R):
    return math.degrees(math.acos(max(-1.0, min(1.0, (torch.trace(R).item() - 1) / 2))))


def test_object_pose_recovered_through_the_renderer():
    """A moved object (a subset of Gaussians) is re-posed by Adam on the photometric loss."""
    backend = "cpu" if "cpu" in available_backends() else "torch"
    g = torch.Generator().manual_seed(3)
    n_bg, n_obj = 150, 60
    bg_means = torch.rand(n_bg, 3, generator=g) * torch.tensor([3.0, 2.4, 0.2]) + torch.tensor([-1.5, -1.2, 3.0])
    obj_means = torch.randn(n_obj, 3, generator=g) * 0.18 + torch.tensor([0.0, 0.0, 2.2])
    means = torch.cat([bg_means, obj_means])
    N = len(means)
    quats = torch.randn(N, 4, generator=g)
    scales = torch.rand(N, 3, generator=g) * 0.06 + 0.05
    opac = torch.full((N,), 0.9)
    colors = torch.rand(N, 3, generator=g)
    mask = torch.arange(N) >= n_bg
    Ks = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]).repeat(2, 1, 1)
    viewmats = torch.eye(4).repeat(2, 1, 1)
    viewmats[1, :3, :3] = so3_exp(torch.tensor([0.0, 0.25, 0.0]))
    viewmats[1, :3, 3] = torch.tensor([-0.5, 0.0, 0.2])

    def render(T):
        m, q = apply_rigid(means, quats, T, mask)
        out, _, _ = rasterize(m, q, scales, opac, colors, viewmats, Ks, 64, 48, backend=backend)
        return out

    # Rotate the object about its own centre by ~8 degrees and shift it by 6 cm.
    c = obj_means.mean(0)
    pivot = torch.eye(4)
    pivot[:3, 3] = c
    T_true = pivot @ se3_exp(torch.tensor([0.04, -0.03, 0.02, 0.08, -0.1, 0.06])) @ torch.linalg.inv(pivot)
    target = render(T_true).detach()
    xi = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=0.01)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.98)  # settle instead of jitter
    for _ in range(150):
        opt.zero_grad()
        loss = (render(pivot @ se3_exp(xi) @ torch.linalg.inv(pivot)) - target).abs().mean()
        loss.backward()
        opt.step()
        sched.step()
    T_est = pivot @ se3_exp(xi.detach()) @ torch.linalg.inv(pivot)
    rot_err = _rot_deg(T_est[:3, :3].T @ T_true[:3, :3])
    trans_err = (T_est[:3, 3] - T_true[:3, 3]).norm().item()
    assert rot_err < 0.1 and trans_err < 0.001, (rot_err, trans_err, loss.item())
