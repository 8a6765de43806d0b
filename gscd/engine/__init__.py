"""The gscd stage engine: stage declaration, content-addressed store, DAG executors.

Stage authors use ``stage``, ``Ctx``, ``InputError``, ``env_fact``, ``SceneRef`` and
``exporter`` (see docs/architecture.md and docs/engine.md). Importing this package is cheap:
zarr, pyarrow, dask and torch load only when a run needs them.
"""

from .ctx import Ctx
from .spec import REGISTRY, FilePath, InputError, SceneRef, StageSpec, env_fact, exporter, stage

__all__ = ["stage", "Ctx", "InputError", "FilePath", "env_fact", "SceneRef", "StageSpec", "exporter", "REGISTRY", "run_dag"]


def run_dag(scene: str, workflow=None, cache: str | None = None, sets=None, until=None, only=None, force=(),
            executor: str = "local", jobs: int = 1, scheduler: str | None = None, data_root: str | None = None,
            strict_code: bool = False, quiet: bool = True, on_result=None, enable=()):
    """Run a workflow on a scene from Python; returns the list of ``Result`` (one per stage).

    Raises InputError for bad input, exactly where the CLI exits 2.
    """
    from gscd.runtime import check_env

    from .runner import Engine, plan_selection, run_local
    from .store import Store, default_cache_url
    from .workflow import load_pipeline, resolve_scene

    try:
        check_env()
    except ValueError as e:  # a bad GSCD_* count: named before anything runs
        raise InputError(str(e)) from None
    sc = resolve_scene(scene, data_root)
    pl = load_pipeline(workflow, sc, list(sets or ()), list(enable or ()))
    for f in force:
        pl.check_stage(f, "--force")
    run, lookup = plan_selection(pl, until, only)
    store = Store(cache or default_cache_url())
    store.check_writable()
    engine = Engine(pl, store, strict_code=strict_code, force=set(force), quiet=quiet)
    if executor == "local":
        return run_local(engine, run, lookup, jobs=jobs, on_result=on_result)
    if executor == "dask":
        from .dask_exec import run_dask

        config = {"scene": scene, "workflow": str(pl.workflow_path), "cache": store.url, "sets": list(sets or ()), "enable": list(enable or ()),
                  "data_root": data_root, "strict_code": strict_code, "force": sorted(force), "quiet": quiet}
        return run_dask(engine, config, run, lookup, scheduler=scheduler, jobs=jobs, on_result=on_result)
    raise InputError(f"--executor {executor}: expected 'local' or 'dask'")
