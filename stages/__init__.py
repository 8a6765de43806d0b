"""Pipeline stages: one module per stage, each declaring itself with `gscd.engine.stage`.

Environment facts shared by several stages are registered here, since the engine imports this
package before any stage module.
"""

from gscd.engine import env_fact


def library_params(stage_params, lib_cls):
    """The library dataclass ``lib_cls`` filled from the same-named fields of a stage's params
    (a field the stage does not expose keeps the library default)."""
    from dataclasses import fields

    have = {f.name for f in fields(stage_params)}
    return lib_cls(**{f.name: getattr(stage_params, f.name) for f in fields(lib_cls) if f.name in have})


def support_up(pre_cameras, points):
    """(3,) the support surface's normal from `sfm.cameras` and `sfm.points` tables: the
    dominant plane of the points near the pre-change cameras' mean up direction
    (`gscd.change.support.support_normal`)."""
    import numpy as np

    from gscd.cameras import CameraSet
    from gscd.change.support import support_normal, up_axis

    pre = CameraSet.from_table(pre_cameras)
    xyz = np.stack([points.column(c).to_numpy() for c in "xyz"], 1).astype(np.float64)
    return support_normal(xyz, up_axis(pre.w2c[pre.has_pose]))


@env_fact("renderer")
def renderer_backend() -> str:
    """The renderer backend an 'auto' request resolves to on this machine (cpu / torch / gsplat)."""
    from gscd.runtime import choose_device
    from gscd.splat.render import resolve_backend

    return resolve_backend("auto", choose_device("auto"))
