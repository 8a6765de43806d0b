"""Stand-ins of the real data formats, written by the tests: random Gaussians, a splatfacto-style
checkpoint (+ dataparser_transforms.json), an LLFF folder and a 3DGS-CD-layout folder."""

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from gscd.cameras import CameraSet, make_K, quat_wxyz_to_R
from gscd.scene.nerfstudio import transforms_from_cameras
from gscd.splat.model import Gaussians
from gscd.cameras import look_at_w2c


def random_gaussians(n=150, seed=0, sh_degree=3) -> Gaussians:
    rng = np.random.default_rng(seed)
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return Gaussians(f(rng.uniform(-1, 1, (n, 3))), f(rng.normal(size=(n, 4))), f(rng.uniform(-3.2, -2.4, (n, 3))),
                     f(rng.uniform(-1, 3, n)), f(rng.normal(size=(n, (sh_degree + 1) ** 2, 3)) * 0.3))


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    return look_at_w2c(eye, target, up)


def ring_cameras(n=6, W=48, H=36, radius=3.5, f=40.0, names=None, split=None) -> CameraSet:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    w2c = np.stack([look_at([radius * np.cos(t), radius * np.sin(t), 1.2]) for t in a])
    names = names or [f"rgb/frame_{i:05d}.png" for i in range(n)]
    return CameraSet(names, [W] * n, [H] * n, [make_K(f, f, W / 2, H / 2)] * n, w2c, [True] * n, split or [])


def dataparser_similarity(seed=1) -> tuple[np.ndarray, float]:
    """A nerfstudio-like dataparser (R | t, scale) with a real rotation."""
    rng = np.random.default_rng(seed)
    T = np.zeros((3, 4))
    T[:, :3], T[:, 3] = quat_wxyz_to_R(rng.normal(size=4)), rng.normal(size=3)
    return T, 0.37


def write_splatfacto(path: Path, g: Gaussians, extra=None) -> Path:
    """``torch.save`` a checkpoint shaped like nerfstudio's splatfacto one."""
    n = len(g)
    pipe = {"_model.gauss_params.means": g.means.clone(), "_model.gauss_params.scales": g.log_scales.clone(),
            "_model.gauss_params.quats": g.quats.clone(), "_model.gauss_params.opacities": g.logit_opacities[:, None].clone(),
            "_model.gauss_params.features_dc": g.sh[:, 0].clone(), "_model.gauss_params.features_rest": g.sh[:, 1:].clone(),
            "datamanager.train_camera_optimizer.pose_adjustment": torch.zeros(4, 6)}
    ckpt = {"step": 29999, "pipeline": pipe, "optimizers": {"means": {"state": {}, "param_groups": [{"lr": 1.6e-6}]}},
            "schedulers": {}, "scalers": {"scale": 65536.0}}
    if extra is not None:
        ckpt["extra"] = extra
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    assert n == pipe["_model.gauss_params.means"].shape[0]
    return path


def write_image(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def write_3dgscd_scene(root: Path, configs: dict, n_pre=4, n_post=4, W=32, H=24, seed=0) -> CameraSet:
    """transforms.json + rgb/ + rgb_new/ + masks_gt/ + configs.json (images are noise)."""
    rng = np.random.default_rng(seed)
    names = [f"rgb/frame_{i:05d}.png" for i in range(n_pre)] + [f"rgb_new/frame_{i:05d}.png" for i in range(n_post)]
    cams = ring_cameras(n_pre + n_post, W, H, names=names)
    for nm in names:
        write_image(root / nm, rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    for i in range(1, n_post, 2):
        m = np.zeros((H, W), np.uint8)
        m[4:10, 5:12] = 255
        write_image(root / "masks_gt" / f"mask_{i:05d}.png", np.repeat(m[..., None], 3, 2))
    (root / "transforms.json").write_text(json.dumps({k: v for k, v in transforms_from_cameras(cams).items()
                                                       if k not in ("train_filenames", "val_filenames")}))
    (root / "configs.json").write_text(json.dumps(configs))
    return cams
