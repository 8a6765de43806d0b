"""Stage ``ingest``: read and validate a scene folder (3DGS-CD layout, COLMAP model or bare
folders) into image stacks and camera tables (docs/architecture.md, docs/scenes.md)."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, InputError, stage
from gscd.scene import load_scene


@dataclass
class IngestParams:
    require_undistorted: bool = True
    """Reject scenes whose cameras have non-zero distortion (every later stage assumes pinhole)."""


@stage(
    name="ingest",
    version="1",
    params=IngestParams,
    inputs={"scene": "scene"},
    outputs={
        "pre_images": "array",
        "pre_cameras": "table",
        "post_images": "array",
        "post_cameras": "table",
        "gt_masks": "array",
        "gt": "json",
        "config": "json",
    },
)
def ingest(ctx: Ctx, params: IngestParams, scene) -> dict:
    # A SceneRef for a scene folder, or the Path of the `synth` stage's output folder.
    path = scene if isinstance(scene, Path) else scene.path
    if path is None:
        raise InputError("scene: no scene folder (a [synth] scene needs the synth stage)")
    try:
        sc = load_scene(path, require_undistorted=params.require_undistorted)
    except ValueError as e:
        raise InputError(str(e)) from None
    ctx.log(f"{sc.format} scene {path}: {len(sc.pre_cameras)} pre, {len(sc.post_cameras)} post "
            f"({sc.post_cameras.split.count('eval')} eval), {len(sc.gt_masks)} GT masks")
    assert sc.gt_masks.dtype == np.uint8
    return {
        "pre_images": sc.pre_images,
        "pre_cameras": sc.pre_cameras.to_table(),
        "post_images": sc.post_images,
        "post_cameras": sc.post_cameras.to_table(),
        "gt_masks": sc.gt_masks,
        "gt": sc.gt,
        "config": sc.config,
    }
