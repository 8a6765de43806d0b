"""The Dask distributed executor: one task per stage; tasks exchange artifact keys, never data.

Each worker rebuilds the pipeline from the (small, JSON) run config and reads its inputs from
the store, so the store must be reachable from every worker (a shared filesystem or an object
store; ``memory://`` works only with the in-process LocalCluster started here).
"""

from __future__ import annotations

import threading
from typing import Callable

from .runner import Engine, Result

_ENGINES: dict[str, Engine] = {}
_ENGINES_LOCK = threading.Lock()


def _engine_for(config: dict) -> Engine:
    from .hashing import canonical_json
    from .store import Store
    from .workflow import load_pipeline, resolve_scene

    ck = canonical_json(config)
    with _ENGINES_LOCK:
        if ck not in _ENGINES:
            scene = resolve_scene(config["scene"], config.get("data_root"))
            pl = load_pipeline(config["workflow"], scene, config.get("sets"), config.get("enable"))
            _ENGINES[ck] = Engine(pl, Store(config["cache"]), strict_code=config.get("strict_code", False),
                                  force=set(config.get("force", ())), quiet=config.get("quiet", False))
        return _ENGINES[ck]


def stage_task(config: dict, name: str, mode: str, *upstream: dict) -> dict:
    """Dask task body: ``upstream`` are the upstream tasks' result dicts (keys and statuses only)."""
    if mode == "unselected":
        return Result(name, "skipped", 0.0, None, "not selected").as_dict()
    bad = [u["stage"] for u in upstream if u["status"] not in ("hit", "ran")]
    if bad:
        return Result(name, "skipped", 0.0, None, f"upstream {', '.join(bad)} not available").as_dict()
    from gscd.runtime import no_fork

    engine = _engine_for(config)
    up = {u["stage"]: u["key"] for u in upstream}
    # A Dask worker's event loop and comm threads run beside the task: no fork under them.
    with no_fork():
        return engine.process(name, up, lookup_only=(mode == "lookup")).as_dict()


def run_dask(engine: Engine, config: dict, run: set[str], lookup: set[str], scheduler: str | None = None,
             jobs: int = 1, on_result: Callable[[Result], None] | None = None) -> list[Result]:
    """Submit the DAG to a Dask cluster (``scheduler`` address, or a LocalCluster on loopback)."""
    from distributed import Client, LocalCluster, as_completed

    pl = engine.pl
    # Tasks with resources only run on workers that advertise them; a LocalCluster we start
    # therefore advertises the largest amount any stage asks for.
    resources: dict[str, float] = {}
    for n in pl.order:
        for r, amount in pl.nodes[n].spec.resources.items():
            resources[r] = max(resources.get(r, 0), amount)
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        # processes=False: in-process workers on the inproc transport (no sockets at all).
        cluster = LocalCluster(n_workers=1, threads_per_worker=max(1, jobs), processes=False,
                               dashboard_address=None, resources=resources or None)
        client = Client(cluster)
    try:
        futures = {}
        for n in pl.order:
            mode = "run" if n in run else "lookup" if n in lookup else "unselected"
            ups = [futures[d] for d in pl.nodes[n].deps]
            futures[n] = client.submit(stage_task, config, n, mode, *ups, key=f"gscd-{n}-{id(futures)}",
                                       resources=pl.nodes[n].spec.resources or None, pure=False)
        results: dict[str, Result] = {}
        for fut in as_completed(list(futures.values())):
            r = Result(**fut.result())
            results[r.stage] = r
            if on_result:
                on_result(r)
        return [results[n] for n in pl.order]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        from .hashing import canonical_json

        with _ENGINES_LOCK:
            _ENGINES.pop(canonical_json(config), None)
