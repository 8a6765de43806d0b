"""Differentiable rigid transforms for pose updates and for moving a subset of Gaussians.

Twist convention: ``xi = (v, w)`` with ``v`` (translational part) first and ``w`` (axis-angle
rotation, radians) last, the order of ``kornia.geometry.liegroup.Se3.exp``; ``se3_exp(xi)`` is
the matrix exponential of ``[[hat(w), v], [0, 0]]``. A pose update is applied on the left:
``T_new = se3_exp(xi) @ T`` (for a world-to-camera ``viewmat`` that perturbs the camera in its
own frame; for an object that moves it in the world, ``X_new = dT @ X_old`` as in
docs/architecture.md).
"""

from __future__ import annotations

import torch

_SMALL = 1e-2
"""Below this rotation angle (radians) the series expansions are used (exact to ~1e-14)."""


def _hat(w: torch.Tensor) -> torch.Tensor:
    """(...,3) -> (...,3,3) skew-symmetric cross-product matrices."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (...,3) -> rotation matrices (...,3,3), differentiable (also at w = 0)."""
    R, _ = _exp_parts(w)
    return R


def _exp_parts(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    theta2 = (w * w).sum(-1)
    small = theta2 < _SMALL**2
    # Substitute a safe angle on the small branch so the unused branch has finite gradients.
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    A = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(theta) / theta)
    B = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(theta)) / theta2_safe)
    Cc = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040,
                     (theta - torch.sin(theta)) / (theta2_safe * theta))
    W = _hat(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    R = eye + A[..., None, None] * W + B[..., None, None] * W2
    V = eye + B[..., None, None] * W + Cc[..., None, None] * W2
    return R, V


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists (...,6) = (v, w) -> rigid transforms (...,4,4), differentiable (also at xi = 0)."""
    if xi.shape[-1] != 6:
        raise ValueError(f"xi: expected (..., 6) twists (v, w), got {tuple(xi.shape)}")
    R, V = _exp_parts(xi[..., 3:])
    t = (V @ xi[..., :3, None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (...,3,3) -> unit quaternions (...,4) wxyz, differentiable.

    Shepperd's method: of the four algebraically equal formulas the one with the largest
    square root is taken, so no branch divides by a small number.
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = []
    for i, diag in enumerate([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]]):
        s = 2 * torch.sqrt(torch.clamp(1 + (2 * diag - tr if i else tr), min=1e-12))
        if i == 0:
            q = [0.25 * s, (m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
                 (m[..., 1, 0] - m[..., 0, 1]) / s]
        elif i == 1:
            q = [(m[..., 2, 1] - m[..., 1, 2]) / s, 0.25 * s, (m[..., 0, 1] + m[..., 1, 0]) / s,
                 (m[..., 0, 2] + m[..., 2, 0]) / s]
        elif i == 2:
            q = [(m[..., 0, 2] - m[..., 2, 0]) / s, (m[..., 0, 1] + m[..., 1, 0]) / s, 0.25 * s,
                 (m[..., 1, 2] + m[..., 2, 1]) / s]
        else:
            q = [(m[..., 1, 0] - m[..., 0, 1]) / s, (m[..., 0, 2] + m[..., 2, 0]) / s,
                 (m[..., 1, 2] + m[..., 2, 1]) / s, 0.25 * s]
        cands.append(torch.stack(q, -1))
    cands = torch.stack(cands, -2)  # (...,4 formulas,4)
    pick = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1).argmax(-1)
    q = torch.gather(cands, -2, pick[..., None, None].expand(*pick.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions (...,4) x (...,4): rotation a after rotation b."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def apply_rigid(
    means: torch.Tensor, quats: torch.Tensor, T: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move the Gaussians selected by ``mask`` by the rigid transform ``T``.

    means (N,3), quats (N,4) wxyz (any norm; the norm is kept), T (4,4) with X_new = T @ X_old,
    mask (N,) bool (None = all). Returns new (means, quats); differentiable in T, means and
    quats. Scales, opacities and colours are unchanged by a rigid motion (SH colours would
    need rotating for degree > 0; gscd keeps them as is, like the paper).
    """
    N = means.shape[0]
    if means.shape != (N, 3) or quats.shape != (N, 4):
        raise ValueError(f"means/quats: expected (N,3)/(N,4), got {tuple(means.shape)}/{tuple(quats.shape)}")
    if T.shape != (4, 4):
        raise ValueError(f"T: expected a 4x4 rigid transform, got {tuple(T.shape)}")
    if mask is None:
        mask = torch.ones(N, dtype=torch.bool, device=means.device)
    if mask.shape != (N,) or mask.dtype != torch.bool:
        raise ValueError(f"mask: expected (N,) bool with N={N}, got {tuple(mask.shape)} {mask.dtype}")
    R, t = T[:3, :3].to(means.dtype), T[:3, 3].to(means.dtype)
    moved_means = means @ R.T + t
    moved_quats = quat_multiply(rotmat_to_quat(R)[None].expand_as(quats), quats)
    return (torch.where(mask[:, None], moved_means, means),
            torch.where(mask[:, None], moved_quats, quats))
