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
