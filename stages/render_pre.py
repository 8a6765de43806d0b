"""Stage render_pre: expected depth of the pre-change model at every posed pre-change view.

Computed once per pre-change scene, like `embed_pre`, and reused by every later post-change
session. change2d uses it to tell which pre-change captures actually see a change mask's
surface, rather than something in front of it (`gscd.change.seen_before`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gscd.engine import Ctx, InputError, stage
from stages.render_post import RenderPostParams, check_depth_max_scale, model_scene_scale, render_views

CHUNK = 8
"""Views rendered per call (their depth and alpha maps are held until written out)."""


def check_depth_shape(depth, n_cameras: int, hw) -> None:
    """Raise InputError unless ``depth`` (this stage's output) is (n_cameras, H, W) for the
    consumer's sfm.cameras rows and image size ``hw`` (H, W)."""
    if tuple(depth.shape) != (n_cameras, *hw):
        raise InputError(f"render_pre.depth has shape {tuple(depth.shape)}; expected "
                         f"{(n_cameras, *hw)} (one depth map per sfm.cameras row)")


class RowsAsFloat32:
    """Rows ``rows`` of an (N, H, W) array as float32 maps, each read when indexed (a Zarr
    array's: the vote reads only the views it keeps)."""

    def __init__(self, array, rows) -> None:
        self.array, self.rows = array, np.asarray(rows, np.int64)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> np.ndarray:
        return np.asarray(self.array[int(self.rows[i])], np.float32)


def pre_view_depths(pre_depth, n_cameras: int, hw, posed) -> RowsAsFloat32:
    """`render_pre.depth` ((n_cameras, H, W), one map per sfm.cameras row) -> the maps of the
    posed rows ``posed``, in that order. Raises InputError on another shape."""
    check_depth_shape(pre_depth, n_cameras, hw)
    return RowsAsFloat32(pre_depth, posed)


@dataclass
class RenderPreParams(RenderPostParams):
    """As render_post's (the depth is rendered the same way, so the two views' surfaces agree)."""


@stage(
    name="render_pre",
    version="3",
    params=RenderPreParams,
    inputs={"model": "train.model", "pre_cameras": "sfm.cameras"},
    outputs={"depth": "array"},
    env=("torch_threads", "renderer"),
)
def render_pre(ctx: Ctx, params: RenderPreParams, model, pre_cameras) -> dict:
    """depth: (N, H, W) float32 per row of sfm.cameras; 0 where a camera has no pose."""
    from gscd.cameras import CameraSet
    from gscd.runtime import parallel_map

    check_depth_max_scale(params.depth_max_scale, "render_pre")
    if not 0 < params.depth_cover_alpha < 1:
        raise InputError(f"render_pre.depth_cover_alpha: {params.depth_cover_alpha}; expected in (0, 1)")
    cams = CameraSet.from_table(pre_cameras)
    posed = np.flatnonzero(cams.has_pose)
    if not len(posed):
        raise InputError("sfm.cameras: no posed pre-change camera to render")
    sizes = {(int(cams.width[i]), int(cams.height[i])) for i in range(len(cams))}
    if len(sizes) != 1:
        raise InputError(f"sfm.cameras: the pre-change cameras have {len(sizes)} image sizes {sorted(sizes)}; "
                         "render_pre expects one")
    (W, H), = sizes
    scale = model_scene_scale(pre_cameras)
    # float32, bit for bit the depth segment3d's vote rendered itself before it read this: float16
    # (relative error 5e-4) was enough for change2d's 5 % check, but a node at the vote's hidden
    # margin flipped (mix seed 2: one grid changed, its refined pose 0.81 -> 2.05 deg). A few
    # views a step; 300 captures at 1920x1080 hold 2.5 GB.
    out = np.zeros((len(cams), H, W), np.float32)
    chunks = [posed[i:i + CHUNK] for i in range(0, len(posed), CHUNK)]

    def render(chunk):
        try:
            return render_views(model, cams.subset(chunk), params, scene_scale=scale, depth_only=True)[1]
        except ValueError as e:
            raise InputError(f"train.model: {e}") from None

    # The steps are independent: each renders in a worker process (gscd.runtime.parallel_map).
    for chunk, depth in zip(chunks, ctx.progress(parallel_map(render, chunks), total=len(chunks),
                                                 desc=f"render_pre ({CHUNK} views a step)")):
        out[chunk] = depth
    ctx.log(f"rendered the depth of {len(posed)} pre-change views at {W}x{H}")
    return {"depth": out}
