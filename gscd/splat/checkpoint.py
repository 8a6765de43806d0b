"""Import a nerfstudio ``splatfacto`` checkpoint (``nerfstudio_models/step-*.ckpt``) as `Gaussians`,
and move Gaussians by a similarity transform (means, rotations, scales and SH colours).

A splatfacto checkpoint is ``torch.save({"step", "pipeline", "optimizers", "schedulers", ...})``
whose ``pipeline`` state dict holds (N Gaussians, K = (degree + 1)^2 SH bases):

| key | shape | meaning | `Gaussians` field |
|---|---|---|---|
| ``_model.gauss_params.means`` | (N, 3) | centres | ``means`` |
| ``_model.gauss_params.scales`` | (N, 3) | log std-devs | ``log_scales`` |
| ``_model.gauss_params.quats`` | (N, 4) | rotation, w x y z | ``quats`` |
| ``_model.gauss_params.opacities`` | (N, 1) | logit opacity | ``logit_opacities`` |
| ``_model.gauss_params.features_dc`` | (N, 3) | SH band 0 | ``sh[:, 0]`` |
| ``_model.gauss_params.features_rest`` | (N, K-1, 3) | SH bands >= 1 | ``sh[:, 1:]`` |

(nerfstudio < 1.0 used ``_model.means`` etc. without ``gauss_params``; both are read.)

Frames: splatfacto's Gaussians live in nerfstudio's *dataparser* frame, ``X_ns = scale (R X + t)``
with ``transform = [R | t]`` and ``scale`` from the run's ``dataparser_transforms.json``;
`dataparser_to_input` inverts it back to the frame of the scene's ``transforms.json``.

Security: checkpoints are pickles. `load_checkpoint` uses ``torch.load(weights_only=True)``, which
executes no code; a checkpoint that needs arbitrary objects is refused with a ValueError unless
the caller opts in with ``allow_pickle=True`` (only for files from a trusted source).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from gscd.splat.model import Gaussians, num_sh_bases, sh_degree_from_bases

_PREFIXES = ("_model.gauss_params.", "_model.")
_FIELDS = ("means", "scales", "quats", "opacities", "features_dc", "features_rest")


def load_checkpoint(path, allow_pickle: bool = False) -> dict:
    """``torch.load`` a checkpoint on CPU without executing pickled code unless ``allow_pickle``.

    Raises ValueError naming the file when it is missing, unreadable, or needs ``allow_pickle``.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as e:  # torch raises UnpicklingError / RuntimeError / EOFError by cause
        if not allow_pickle and "Unsupported global" in str(e):
            why = next((ln.strip() for ln in str(e).splitlines() if "Unsupported global" in ln), "")[:160]
            raise ValueError(
                f"{path}: the checkpoint holds objects beyond tensors and plain containers, which "
                f"torch.load(weights_only=True) refuses ({why}); if you trust the "
                "file, opt in with allow_pickle=True (stage param train.source_allow_pickle=true), "
                "which runs the pickled code") from None
        raise ValueError(f"{path}: cannot be read as a torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path}: expected a checkpoint dict, got {type(ckpt).__name__}")
    return ckpt


def gaussians_from_state_dict(state: dict, where: str = "checkpoint") -> Gaussians:
    """A splatfacto ``pipeline`` state dict -> `Gaussians` (float32, CPU). ValueError on a missing
    key or inconsistent shapes, naming the key."""
    prefix = next((p for p in _PREFIXES if f"{p}means" in state), None)
    if prefix is None:
        raise ValueError(f"{where}: 'pipeline' has no '_model.gauss_params.means' (not a splatfacto checkpoint?); "
                         f"keys start with {sorted(state)[:5]}")
    missing = [f"{prefix}{k}" for k in _FIELDS if f"{prefix}{k}" not in state]
    if missing:
        raise ValueError(f"{where}: 'pipeline' lacks {missing}")
    t = {k: torch.as_tensor(state[f"{prefix}{k}"]).detach().to("cpu", torch.float32) for k in _FIELDS}
    n = t["means"].shape[0]
    dc, rest = t["features_dc"], t["features_rest"]
    if dc.ndim == 3 and dc.shape[1] == 1:  # some exporters keep the band axis
        dc = dc[:, 0]
    if rest.ndim == 2 and rest.shape[1] == 0:
        rest = rest.reshape(n, 0, 3)
    expect = {"means": (n, 3), "scales": (n, 3), "quats": (n, 4), "features_dc": (n, 3)}
    for k, shape in expect.items():
        got = tuple(dc.shape) if k == "features_dc" else tuple(t[k].shape)
        if got != shape:
            raise ValueError(f"{where}: {prefix}{k} has shape {got}, expected {shape}")
    if t["opacities"].numel() != n:
        raise ValueError(f"{where}: {prefix}opacities has shape {tuple(t['opacities'].shape)}, expected ({n}, 1)")
    if rest.ndim != 3 or rest.shape[0] != n or rest.shape[2] != 3:
        raise ValueError(f"{where}: {prefix}features_rest has shape {tuple(rest.shape)}, expected ({n}, K-1, 3)")
    try:
        sh_degree_from_bases(rest.shape[1] + 1)
    except ValueError:
        raise ValueError(f"{where}: {prefix}features_rest holds {rest.shape[1]} SH bases; expected 0, 3, 8 or 15") from None
    sh = torch.cat([dc[:, None, :], rest], dim=1)
    return Gaussians(t["means"].contiguous(), t["quats"].contiguous(), t["scales"].contiguous(),
                     t["opacities"].reshape(n).contiguous(), sh.contiguous())


def load_splatfacto(path, allow_pickle: bool = False) -> Gaussians:
    """A splatfacto ``.ckpt`` file -> `Gaussians` in the checkpoint's (dataparser) frame."""
    ckpt = load_checkpoint(path, allow_pickle)
    if "pipeline" not in ckpt or not isinstance(ckpt["pipeline"], dict):
        raise ValueError(f"{path}: no 'pipeline' state dict (keys: {sorted(ckpt)[:8]}); expected a nerfstudio checkpoint")
    return gaussians_from_state_dict(ckpt["pipeline"], str(path))


def find_dataparser_transforms(ckpt_path) -> Path | None:
    """``dataparser_transforms.json`` of a nerfstudio run: beside the checkpoint or in the folders
    above it up to two levels (``<run>/nerfstudio_models/step-*.ckpt``), else None."""
    p = Path(ckpt_path).resolve().parent
    for folder in (p, p.parent, p.parent.parent):
        if (folder / "dataparser_transforms.json").is_file():
            return folder / "dataparser_transforms.json"
    return None


def dataparser_to_input(path) -> np.ndarray:
    """Read ``dataparser_transforms.json`` -> 4x4 similarity mapping dataparser-frame points to the
    ``transforms.json`` frame (the inverse of nerfstudio's ``X_ns = scale (R X + t)``)."""
    try:
        d = json.loads(Path(path).read_text())
        T = np.asarray(d["transform"], np.float64)
        scale = float(d["scale"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: expected {{'transform': 3x4 list, 'scale': number}} ({e})") from None
    if T.shape == (4, 4):
        T = T[:3]
    if T.shape != (3, 4) or not np.all(np.isfinite(T)) or not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"{path}: 'transform' must be a finite 3x4 matrix and 'scale' > 0, got {T.shape}, {scale}")
    R, t = T[:, :3], T[:, 3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: 'transform' rotation part is not a proper rotation")
    out = np.eye(4)
    out[:3, :3] = R.T / scale
    out[:3, 3] = -R.T @ t
    return out


# ---- similarity transforms of Gaussians ------------------------------------------------------
def _sh_basis(degree: int, d: np.ndarray) -> np.ndarray:
    """Real SH basis of `gscd.splat.projection.eval_sh` (gsplat signs), unit dirs (M, 3) -> (M, K)."""
    from gscd.splat import projection as P

    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    cols = [np.full_like(x, P._SH_C0)]
    if degree >= 1:
        cols += [-P._SH_C1 * y, P._SH_C1 * z, -P._SH_C1 * x]
    if degree >= 2:
        c2 = P._SH_C2
        cols += [c2[0] * x * y, c2[1] * y * z, c2[2] * (2 * z * z - x * x - y * y), c2[3] * x * z, c2[4] * (x * x - y * y)]
    if degree >= 3:
        c3 = P._SH_C3
        xx, yy, zz = x * x, y * y, z * z
        cols += [c3[0] * y * (3 * xx - yy), c3[1] * x * y * z, c3[2] * y * (4 * zz - xx - yy),
                 c3[3] * z * (2 * zz - 3 * xx - 3 * yy), c3[4] * x * (4 * zz - xx - yy), c3[5] * z * (xx - yy),
                 c3[6] * x * (xx - 3 * yy)]
    return np.stack(cols, 1)


def sh_rotation(R: np.ndarray, degree: int) -> np.ndarray:
    """(K, K) block-diagonal matrix M with ``sh' = M @ sh`` so that colour(d) under the rotated
    world equals the original colour(R^T d). Fitted exactly per band on fixed sample directions
    (each band is a rotation-invariant subspace, so the least-squares fit has zero residual)."""
    R = np.asarray(R, np.float64)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    A, B = _sh_basis(degree, d), _sh_basis(degree, d @ R)  # row m of B: basis at R^T d_m
    K = num_sh_bases(degree)
    M = np.zeros((K, K))
    M[0, 0] = 1.0
    for band in range(1, degree + 1):
        s = slice(band * band, (band + 1) ** 2)
        M[s, s] = np.linalg.lstsq(A[:, s], B[:, s], rcond=None)[0]
    return M


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def transform_gaussians(g: Gaussians, S: np.ndarray) -> Gaussians:
    """Move Gaussians by the 4x4 similarity ``S = [s R | t]`` (X' = s R X + t): means, rotations,
    log scales (+ log s) and SH colours (rotated per band); opacities unchanged. Rendering the
    result from cameras moved by the same S gives the original images."""
    from gscd.cameras import R_to_quat_wxyz

    S = np.asarray(S, np.float64)
    if S.shape != (4, 4) or not np.all(np.isfinite(S)) or np.abs(S[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError(f"transform_gaussians: expected a finite 4x4 similarity, got {S.shape}")
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    if not s > 0:
        raise ValueError("transform_gaussians: the similarity must have a positive scale (no reflection)")
    R = S[:3, :3] / s
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise ValueError("transform_gaussians: the 3x3 part is not a scaled rotation")
    means = g.means.detach().double().numpy() @ (s * R).T + S[:3, 3]
    q = g.quats.detach().double().numpy()
    quats = _quat_mul(np.broadcast_to(R_to_quat_wxyz(R), q.shape), q)
    sh = g.sh.detach().double().numpy()
    if g.sh_degree > 0:
        sh = np.einsum("ij,njc->nic", sh_rotation(R, g.sh_degree), sh)
    f = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    return Gaussians(f(means), f(quats), f(g.log_scales.detach().double().numpy() + math.log(s)),
                     g.logit_opacities.detach().clone().float(), f(sh))


def import_splatfacto(path, allow_pickle: bool = False, norm_from_input: np.ndarray | None = None,
                      dataparser_transforms: str | Path | None = "auto") -> tuple[Gaussians, dict]:
    """A splatfacto checkpoint -> (`Gaussians` in gscd's frame, info dict for the run log).

    The Gaussians go dataparser frame -> ``transforms.json`` frame (``dataparser_transforms``:
    "auto" finds the run's file with `find_dataparser_transforms`; None or no file found: the
    checkpoint is taken to be in the transforms.json frame already) -> normalised frame by
    ``norm_from_input`` (4x4, the ``sfm.normalization`` artifact's ``norm_from_input``; None: identity).
    """
    g = load_splatfacto(path, allow_pickle)
    dp = find_dataparser_transforms(path) if dataparser_transforms == "auto" else dataparser_transforms
    S = np.eye(4) if dp is None else dataparser_to_input(dp)
    if norm_from_input is not None:
        S = np.asarray(norm_from_input, np.float64).reshape(4, 4) @ S
    info = {"n_gaussians": len(g), "sh_degree": g.sh_degree, "dataparser_transforms": str(dp) if dp else None}
    if not np.allclose(S, np.eye(4)):
        g = transform_gaussians(g, S)
    return g, info
