"""NeRF-CD / LLFF scenes (``poses_bounds.npy`` + pre- and post-change image folders) -> `Scene`.

Supported layout (NeRF-CD's "Cats" and any LLFF capture split into two sequences)::

    cats/
      poses_bounds.npy   (N, 17) float: one row per image, the pre images (sorted by name) first,
                         then the post images (sorted); N = Np (post images unposed) or Np + Nq
      pre/  | images_pre/  | rgb/       pre-change images  (.png/.jpg)
      post/ | images_post/ | rgb_new/   post-change images; even frame number = detection view,
                                        odd = evaluation view (the 3DGS-CD convention)
      masks_gt/          optional ground-truth change masks, matched to evaluation views by number
      configs.json       optional per-scene hyper-parameters (gscd.scene.configs_json)

A row of ``poses_bounds.npy`` is a 3x5 matrix flattened row-major, ``[R | t | hwf]``: the
camera-to-world rotation whose columns are the camera's *down, right, backwards* axes in world
coordinates, the camera centre t, and (H, W, focal) of the capture, then (near, far) depths.
Images smaller than the capture's H x W (LLFF's ``images_4``) get the focal length scaled by
W_image / W. The principal point is the image centre (LLFF's pinhole model).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet, check_rigid, invert_rigid, make_K

PRE_DIRS = ("pre", "images_pre", "rgb")
POST_DIRS = ("post", "images_post", "rgb_new")


def llff_to_w2c(row: np.ndarray, where: str = "poses_bounds.npy") -> tuple[np.ndarray, tuple[float, float, float]]:
    """One (17,) row -> (4x4 world-to-camera in OpenCV axes, (H, W, focal) of the capture)."""
    row = np.asarray(row, np.float64)
    if row.shape != (17,) or not np.all(np.isfinite(row)):
        raise ValueError(f"{where}: expected 17 finite numbers per row, got shape {row.shape}")
    P = row[:15].reshape(3, 5)
    down, right, back, t = P[:, 0], P[:, 1], P[:, 2], P[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, -back], 1)  # OpenCV x right, y down, z forward
    c2w[:3, 3] = t
    check_rigid(c2w, f"{where} rotation")
    h, w, f = P[:, 4]
    if not (h >= 1 and w >= 1 and f > 0):
        raise ValueError(f"{where}: hwf column must be positive (H, W, focal), got {P[:, 4].tolist()}")
    return invert_rigid(c2w), (float(h), float(w), float(f))


def _find_dir(root: Path, names: tuple[str, ...]) -> Path | None:
    return next((root / n for n in names if (root / n).is_dir()), None)


def load_llff(root, require_undistorted: bool = True):
    """Read an LLFF change scene (module docstring) into a `gscd.scene.Scene`. ValueError on any
    problem, naming the file. ``require_undistorted`` is accepted for symmetry: LLFF is pinhole."""
    from gscd.scene.loader import Scene, _list_images, _load_masks, _load_stack, _split_by_index
    from gscd.scene.nerfstudio import read_json

    root = Path(root)
    pb_path = root / "poses_bounds.npy"
    try:
        pb = np.load(pb_path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{pb_path}: cannot be read as a numpy array ({e})") from None
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise ValueError(f"{pb_path}: expected shape (N, 17) (3x5 pose + near/far per image), got {pb.shape}")
    pre_dir, post_dir = _find_dir(root, PRE_DIRS), _find_dir(root, POST_DIRS)
    if pre_dir is None:
        raise ValueError(f"{root}: LLFF scene needs a pre-change image folder, one of {list(PRE_DIRS)}")
    pre_names = _list_images(pre_dir)
    post_names = _list_images(post_dir) if post_dir is not None else []
    if not pre_names:
        raise ValueError(f"{pre_dir}: no images (.png/.jpg)")
    names = pre_names + post_names
    if len(pb) not in (len(pre_names), len(names)):
        raise ValueError(f"{pb_path}: {len(pb)} rows, but the scene has {len(pre_names)} pre and {len(post_names)} "
                         f"post images; expected {len(pre_names)} (post unposed) or {len(names)} rows")
    n = len(names)
    w2c, has, hwf = np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), np.zeros((n, 3))
    for i in range(len(pb)):
        w2c[i], hwf[i] = llff_to_w2c(pb[i], f"{pb_path} row {i} ({names[i]})")
        has[i] = True
    split = ["pre"] * len(pre_names) + [_split_by_index(p) for p in post_names]
    # Sizes come from the images; K from the posed rows (unposed post rows borrow row 0's focal).
    cams = CameraSet(names, np.ones(n, int), np.ones(n, int), np.tile(np.eye(3), (n, 1, 1)), w2c,
                     np.ones(n, bool), split)
    is_pre = np.array([s == "pre" for s in split])
    pre, post = cams.subset(is_pre), cams.subset(~is_pre)
    pre.has_pose[:] = False  # let _load_stack take sizes from the images, then restore
    post.has_pose[:] = False
    pre_images, post_images = _load_stack(root, pre), _load_stack(root, post)
    if len(post) == 0:
        post_images = np.zeros((0, *pre_images.shape[1:]), np.uint8)
    for cs, rows in ((pre, np.flatnonzero(is_pre)), (post, np.flatnonzero(~is_pre))):
        cs.has_pose[:] = has[rows]
        for j, r in enumerate(rows):
            h_cap, w_cap, f = hwf[r] if has[r] else hwf[0]
            s = cs.width[j] / w_cap
            if abs(cs.height[j] / h_cap - s) > 0.02:
                raise ValueError(f"{root / cs.names[j]}: image is {cs.width[j]}x{cs.height[j]}, not a scaled copy of the "
                                 f"{int(w_cap)}x{int(h_cap)} capture in {pb_path.name}")
            cs.K[j] = make_K(f * s, f * s, cs.width[j] / 2, cs.height[j] / 2)
    config = read_json(root / "configs.json") if (root / "configs.json").exists() else {}
    gt_masks = _load_masks(root, post, post_images.shape[1:3])
    return Scene(root, "llff", pre_images, pre, post_images, post, gt_masks, {}, config, True, None)
