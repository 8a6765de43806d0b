"""Read a synthetic scene (3DGS-CD layout written by `gscd.scene.synth.synthesize`) for SfM tests.

Reads ``transforms.json`` directly (nerfstudio OpenGL c2w -> internal w2c via gscd.cameras), so
the SfM tests depend only on the documented folder layout.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from gscd.cameras import CameraSet, make_K, opengl_c2w_to_w2c


def load_synth(path: Path) -> dict:
    """-> {"pre": CameraSet, "post": CameraSet, "pre_images": (N,H,W,3) uint8,
    "post_images": (M,H,W,3) uint8, "pre_depth": (N,H,W) float32 GT z-depth}."""
    path = Path(path)
    tj = json.loads((path / "transforms.json").read_text())
    K = make_K(tj["fl_x"], tj["fl_y"], tj["cx"], tj["cy"])
    val = set(tj.get("val_filenames", []))
    out = {}
    for key, folder in (("pre", "rgb/"), ("post", "rgb_new/")):
        frames = [f for f in tj["frames"] if f["file_path"].startswith(folder)]
        names = [f["file_path"] for f in frames]
        n = len(frames)
        split = ["pre"] * n if key == "pre" else ["eval" if nm in val else "det" for nm in names]
        out[key] = CameraSet(
            names=names, width=[tj["w"]] * n, height=[tj["h"]] * n, K=[K] * n,
            w2c=np.stack([opengl_c2w_to_w2c(np.array(f["transform_matrix"])) for f in frames]),
            has_pose=[True] * n, split=split,
        )
        out[key + "_images"] = np.stack([cv2.imread(str(path / nm))[..., ::-1] for nm in names])
    out["pre_depth"] = np.stack([np.load(path / f"gt/pre/depth_{i:05d}.npy") for i in range(len(out["pre"]))])
    return out


def gt_surface_distance(xyz: np.ndarray, seed: int, scenario: str, state: str = "pre") -> np.ndarray:
    """(M, 3) world points -> (M,) metres to the nearest GT surface of a `synthesize` scene.

    Exact, from the scene's primitives (room box, table top and legs, objects at their ``state``
    pose) rebuilt from ``seed``/``scenario`` the way `gscd.scene.synth.generate` places them;
    GT depth maps are sampled at pixel centres only (on the floor ~9 mm per row at 320x240),
    too coarse for a millimetre check.
    """
    from gscd.scene.synth import layout
    from gscd.scene.synth.meshes import Box

    P = np.asarray(xyz, np.float64).reshape(-1, 3)
    parts = []  # (shape, object-to-world)

    def at(x, y, z):
        T = np.eye(4)
        T[:3, 3] = [x, y, z]
        return T

    rx, ry, rz = layout.ROOM_SIZE
    parts.append((Box((rx, ry, rz)), at(0, 0, rz / 2)))
    tx, ty, tt = layout.TABLE_SIZE
    parts.append((Box((tx, ty, tt)), at(0, 0, layout.TABLE_HEIGHT - tt / 2)))
    leg_h = layout.TABLE_HEIGHT - tt
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append((Box((0.05, 0.05, leg_h)), at(sx * (tx / 2 - 0.06), sy * (ty / 2 - 0.06), leg_h / 2)))
    for o in layout.layout_objects(np.random.default_rng([seed, 0]), scenario):
        T = o.T_pre if state == "pre" else o.T_post
        if T is not None:
            parts.append((o.shape, T))
    best = np.full(len(P), np.inf)
    for shape, T in parts:
        local = (P - T[:3, 3]) @ T[:3, :3]
        best = np.minimum(best, shape.surface_distance(local))
    return best
