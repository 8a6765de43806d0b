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


@env_fact("renderer")
def renderer_backend() -> str:
    """The renderer backend an 'auto' request resolves to on this machine (cpu / torch / gsplat)."""
    from gscd.runtime import choose_device
    from gscd.splat.render import resolve_backend

    return resolve_backend("auto", choose_device("auto"))
