"""Pipeline stages: one module per stage, each declaring itself with `gscd.engine.stage`.

Environment facts shared by several stages are registered here, since the engine imports this
package before any stage module.
"""

from gscd.engine import env_fact


@env_fact("renderer")
def renderer_backend() -> str:
    """The renderer backend an 'auto' request resolves to on this machine (cpu / torch / gsplat)."""
    from gscd.runtime import choose_device
    from gscd.splat.render import resolve_backend

    return resolve_backend("auto", choose_device("auto"))
