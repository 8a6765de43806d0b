"""`load_scene`: read and validate a scene folder in any supported input format.

Formats, tried in this order:

1. 3DGS-CD / nerfstudio: ``transforms.json`` + ``rgb/`` + ``rgb_new/`` (+ ``masks_gt/``).
2. COLMAP sparse model (``sparse/0``, ``sparse``, ``colmap`` or the folder itself; binary or
   text) beside ``rgb/`` and ``rgb_new/``; images the model does not hold get ``has_pose`` False.
3. Bare ``rgb/`` and ``rgb_new/`` folders: no poses and no intrinsics (K is COLMAP's prior,
   f = 1.2 max(W, H), centred principal point; ``Scene.intrinsics_known`` is False).

Post-change frames: ``val_filenames`` marks evaluation views when present, else the frame
number's parity (even = detection, odd = evaluation). ``masks_gt/`` files are matched to the
evaluation views by frame number. Every problem raises ValueError naming the file and what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gscd.cameras import CameraSet, make_K
from gscd.scene import colmap as colmap_io
from gscd.scene.nerfstudio import _split_by_index, cameras_from_transforms, read_json

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
PRE_DIR, POST_DIR, MASK_DIR = "rgb", "rgb_new", "masks_gt"


@dataclass
class Scene:
    root: Path
    """The scene folder."""
    format: str
    """``transforms`` | ``colmap`` | ``folders``."""
    pre_images: np.ndarray
    """(Np, H, W, 3) uint8 RGB pre-change images, row i of `pre_cameras`."""
    pre_cameras: CameraSet
    """Split ``pre``."""
    post_images: np.ndarray
    """(Nq, H', W', 3) uint8 RGB post-change images, row i of `post_cameras`."""
    post_cameras: CameraSet
    """Split ``det`` or ``eval``."""
    gt_masks: np.ndarray
    """(Ne, H', W') uint8 0/1 change masks of the ``eval`` frames in order ((0, H', W') if absent)."""
    gt: dict = field(default_factory=dict)
    """``gt/objects.json`` of a synthetic scene, else {}."""
    config: dict = field(default_factory=dict)
    """``configs.json`` of the scene, else {}."""
    intrinsics_known: bool = True
    """False for bare folders (K is only a prior)."""
    points: dict | None = None
    """COLMAP 3D points (`colmap.points_from_reconstruction`) when the scene has a model."""


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; ValueError naming the file when missing or unreadable."""
    if not path.is_file():
        raise ValueError(f"{path}: image file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot be read as an image")
    return img[..., ::-1].copy()


def frame_number(name: str) -> int | None:
    """The frame number of an image / camera name: the last digit run of its stem
    (``"rgb/frame_00012.png"`` -> 12); None when it has none."""
    m = re.findall(r"\d+", Path(name).stem)
    return int(m[-1]) if m else None


def _list_images(folder: Path) -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(f"{folder.name}/{p.name}" for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)


def _load_stack(root: Path, cams: CameraSet) -> np.ndarray:
    """Images of ``cams`` (sizes checked against posed frames' intrinsics; unposed frames take
    the image size)."""
    imgs = []
    for i, name in enumerate(cams.names):
        img = read_image(root / name)
        h, w = img.shape[:2]
        if cams.has_pose[i] and (w, h) != (cams.width[i], cams.height[i]):
            raise ValueError(f"{root / name}: image is {w}x{h} but its intrinsics say {cams.width[i]}x{cams.height[i]}")
        if imgs and img.shape != imgs[0].shape:
            raise ValueError(f"{root / name}: image is {w}x{h}, unlike {root / cams.names[0]} ({imgs[0].shape[1]}x{imgs[0].shape[0]})")
        imgs.append(img)
        if not cams.has_pose[i]:
            cams.width[i], cams.height[i] = w, h
    return np.stack(imgs) if imgs else np.zeros((0, 1, 1, 3), np.uint8)


def _from_colmap(root: Path, model_dir: Path):
    rec = colmap_io.read_model(model_dir)
    posed = colmap_io.cameras_from_reconstruction(rec, str(model_dir))
    # COLMAP names may be relative to the scene folder or to the image folder.
    by_name = {}
    for name, v in posed.items():
        key = name if "/" in name else next((f"{d}/{name}" for d in (PRE_DIR, POST_DIR) if (root / d / name).is_file()), name)
        by_name[key] = v
    return by_name, colmap_io.points_from_reconstruction(rec)


def _bare_cameras(names: list[str], split: list[str], posed: dict | None = None) -> CameraSet:
    n = len(names)
    K, w2c, has, dist = np.tile(np.eye(3), (n, 1, 1)), np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), np.zeros((n, 4))
    width, height = np.ones(n, int), np.ones(n, int)
    for i, name in enumerate(names):
        if posed and name in posed:
            v = posed[name]
            K[i], w2c[i], has[i], dist[i], width[i], height[i] = v["K"], v["w2c"], True, v["distortion"], v["width"], v["height"]
    return CameraSet(names, width, height, K, w2c, has, split, dist)


def load_scene(path, require_undistorted: bool = True) -> Scene:
    """Read and validate the scene folder ``path`` (see module docstring). ValueError on any problem."""
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"{root}: scene folder does not exist")
    if (root / "poses_bounds.npy").exists() and not (root / "transforms.json").exists():
        from gscd.scene.llff import load_llff  # NeRF-CD / LLFF layout (issue 9)

        return load_llff(root, require_undistorted)
    config = read_json(root / "configs.json") if (root / "configs.json").exists() else {}
    gt = read_json(root / "gt" / "objects.json") if (root / "gt" / "objects.json").exists() else {}
    points, intrinsics_known = None, True
    if (root / "transforms.json").exists():
        fmt = "transforms"
        cams = cameras_from_transforms(read_json(root / "transforms.json"), str(root / "transforms.json"))
        where = root / "transforms.json"
    else:
        pre_names, post_names = _list_images(root / PRE_DIR), _list_images(root / POST_DIR)
        if not pre_names:
            raise ValueError(f"{root}: no transforms.json and no images in {root / PRE_DIR}/ ({'/'.join(IMAGE_EXTS)})")
        names = pre_names + post_names
        split = ["pre"] * len(pre_names) + [_split_by_index(n) for n in post_names]
        model_dir = colmap_io.find_model(root)
        posed = None
        if model_dir is not None:
            fmt, where = "colmap", model_dir
            posed, points = _from_colmap(root, model_dir)
        else:
            fmt, where, intrinsics_known = "folders", root, False
        cams = _bare_cameras(names, split, posed)
    if require_undistorted and np.any(cams.distortion != 0):
        i = int(np.argmax(np.any(cams.distortion != 0, axis=1)))
        raise ValueError(
            f"{where}: frame {cams.names[i]!r} has non-zero distortion (k1 k2 p1 p2 = {cams.distortion[i].tolist()}); "
            "gscd needs undistorted images"
        )
    is_pre = np.array([s == "pre" for s in cams.split])
    pre, post = cams.subset(is_pre), cams.subset(~is_pre)
    if len(pre) == 0:
        raise ValueError(f"{where}: no pre-change frames (expected images under {PRE_DIR}/)")
    pre_images, post_images = _load_stack(root, pre), _load_stack(root, post)
    for cs, imgs in ((pre, pre_images), (post, post_images)):
        for i in range(len(cs)):
            if not cs.has_pose[i]:
                # Unposed frames from a COLMAP scene or bare folders: COLMAP's focal prior.
                h, w = imgs.shape[1:3]
                cs.K[i] = make_K(1.2 * max(w, h), 1.2 * max(w, h), w / 2, h / 2)
                intrinsics_known = False
    if len(post) == 0:
        post_images = np.zeros((0, *pre_images.shape[1:]), np.uint8)
    gt_masks = _load_masks(root, post, post_images.shape[1:3])
    return Scene(root, fmt, pre_images, pre, post_images, post, gt_masks, gt, config, intrinsics_known, points)


def _load_masks(root: Path, post: CameraSet, hw: tuple[int, int]) -> np.ndarray:
    mask_dir = root / MASK_DIR
    eval_names = [n for n, s in zip(post.names, post.split) if s == "eval"]
    if not mask_dir.is_dir() or not eval_names:
        return np.zeros((0, *hw), np.uint8)
    by_number = {}
    for p in sorted(mask_dir.iterdir()):
        if p.suffix.lower() in IMAGE_EXTS and frame_number(p.name) is not None:
            by_number.setdefault(frame_number(p.name), p)
    masks = []
    for name in eval_names:
        p = by_number.get(frame_number(name))
        if p is None:
            raise ValueError(f"{mask_dir}: no ground-truth mask for evaluation view {name!r} (expected a file numbered {frame_number(name)})")
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise ValueError(f"{p}: cannot be read as an image")
        if m.shape != tuple(hw):
            raise ValueError(f"{p}: mask is {m.shape[1]}x{m.shape[0]}, but the post images are {hw[1]}x{hw[0]}")
        masks.append((m > (127 if m.max() > 1 else 0)).astype(np.uint8))
    return np.stack(masks)
