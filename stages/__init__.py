"""Pipeline stages: one module per stage, each declaring itself with `gscd.engine.stage`.

Environment facts shared by several stages are registered here, since the engine imports this
package before any stage module.
"""

import re

from gscd.engine import env_fact


def library_params(stage_params, lib_cls):
    """The library dataclass ``lib_cls`` filled from the same-named fields of a stage's params
    (a field the stage does not expose keeps the library default)."""
    from dataclasses import fields

    have = {f.name for f in fields(stage_params)}
    return lib_cls(**{f.name: getattr(stage_params, f.name) for f in fields(lib_cls) if f.name in have})


_INTERVAL = re.compile(r"in ([\[(])(-?[\d.e]+|-inf), (-?[\d.e]+|inf)([\])])")
_BOUND = re.compile(r"(>=|>|<=|<) (-?[\d.e]+)")


def check_ranges(stage_name: str, params, rules: dict[str, str]) -> None:
    """Raise InputError naming the first field of ``params`` outside its rule in ``rules``.

    A rule is the text the error quotes after "expected": an interval ("in [0, 1)", either end
    may be inf) or a bound (">= 0", "> 0", "<= 1"), then optional words (a unit), then
    optionally "or None" (None passes). E.g. {"resolution": ">= 2 nodes per axis",
    "vote_hidden_margin": ">= 0 or None"}.
    """
    from gscd.engine import InputError

    for name, rule in rules.items():
        value = getattr(params, name)
        if value is None and rule.endswith(" or None"):
            continue
        m = _INTERVAL.match(rule)
        if m:
            lo, hi = float(m[2]), float(m[3])
            ok = value is not None and (lo <= value if m[1] == "[" else lo < value) and (
                value <= hi if m[4] == "]" else value < hi)
        else:
            b = _BOUND.match(rule)
            if b is None:
                raise ValueError(f"check_ranges: rule {rule!r} of {name} is neither an interval nor a bound")
            x = float(b[2])
            ok = value is not None and {">=": value >= x, ">": value > x, "<=": value <= x, "<": value < x}[b[1]]
        if not ok:
            raise InputError(f"{stage_name}.{name}: {value}; expected {rule}")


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


def detection_change_maps(post_cameras, render_rgb, render_depth, post_images, change_stats, min_change: float):
    """(CameraSet of the detection views, `gscd.change.old_place.ViewMaps` of them) from the
    `localize.cameras`, `render_post.rgb` / `depth`, `ingest.post_images` and `change2d.stats`
    inputs. Raises InputError naming the input that does not match."""
    from gscd.cameras import CameraSet
    from gscd.change.old_place import view_maps
    from gscd.engine import InputError

    cams = CameraSet.from_table(post_cameras)
    det = [k for k, s in enumerate(cams.split) if s == "det"]
    views = change_stats.get("views") if isinstance(change_stats, dict) else None
    if not isinstance(views, list) or len(views) != len(det) or any("homography" not in v for v in views):
        raise InputError(f"change2d.stats: expected a 'views' list of {len(det)} entries with a 'homography' each")
    if len(render_rgb) != len(det) or len(render_depth) != len(det):
        raise InputError(f"render_post.rgb / depth: {len(render_rgb)} / {len(render_depth)} views; "
                         f"localize.cameras has {len(det)} detection views")
    try:
        maps = view_maps(render_rgb, [post_images[f] for f in det], render_depth, [v["homography"] for v in views],
                         min_change)
    except ValueError as e:
        raise InputError(f"render_post / ingest.post_images (detection views): {e}") from None
    return cams.subset(det), maps


@env_fact("renderer")
def renderer_backend() -> str:
    """The renderer backend an 'auto' request resolves to on this machine (cpu / torch / gsplat)."""
    from gscd.runtime import choose_device
    from gscd.splat.render import resolve_backend

    return resolve_backend("auto", choose_device("auto"))
