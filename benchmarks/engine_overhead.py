"""Engine overhead: cost of a cache hit and a miss for a no-op stage, and a cached 13-stage rerun.

Targets (2-core machine): hit < 20 ms, miss < 100 ms beyond the stage's own work, cached rerun of
a 13-stage DAG < 2 s. Run: .venv/bin/python benchmarks/engine_overhead.py [--cache URL] [--reps N]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, run_dag, stage


@dataclass
class NoopParams:
    seed: int = 0
    """Only changes the key (forces a miss)."""


@stage(name="bench_head", version="1", params=NoopParams, inputs={"scene": "scene"}, outputs={"out": "json"})
def bench_head(ctx: Ctx, params: NoopParams, scene) -> dict:
    return {"out": {"seed": params.seed}}


def _chain_stage(i: int):
    @stage(name=f"bench_{i}", version="1", params=NoopParams, inputs={"x": f"bench_{i - 1 if i > 1 else 'head'}.out"},
           outputs={"out": "json", "arr": "array"})
    def fn(ctx: Ctx, params: NoopParams, x) -> dict:
        return {"out": x, "arr": np.zeros((2, 8, 8), np.uint8)}

    return fn


for _i in range(1, 13):
    _chain_stage(_i)


def _workflow(path: Path, n: int) -> Path:
    names = ["bench_head"] + [f"bench_{i}" for i in range(1, n)]
    text = "[workflow]\nstages = [" + ", ".join(f'"{s}"' for s in names) + "]\n"
    text += "".join(f'[stages.{s}]\nmodule = "__main__"\n' for s in names)
    path.write_text(text)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cache", default=None, help="store URL (default: a temp folder)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--cached-rerun", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.cached_rerun:  # child mode: one cached rerun of the 13-stage DAG, as a fresh process would
        d = Path(args.cached_rerun)
        res = run_dag(str(d / "scene"), workflow=d / "dag13.toml", cache=args.cache)
        assert {r.status for r in res} == {"hit"}, res
        return
    tmp = Path(tempfile.mkdtemp(prefix="gscd-bench-"))
    scene = tmp / "scene"
    scene.mkdir()
    (scene / "a.txt").write_text("x")
    cache = args.cache or str(tmp / "cache")
    one = _workflow(tmp / "one.toml", 1)
    dag13 = _workflow(tmp / "dag13.toml", 13)

    def timed(**kw):
        t0 = time.perf_counter()
        res = run_dag(str(scene), cache=cache, **kw)
        return time.perf_counter() - t0, res

    timed(workflow=one)  # warm imports (zarr, pyarrow) and the scene-file memo
    miss, miss_stage, hit, hit_stage = [], [], [], []
    for i in range(args.reps):
        dt, res = timed(workflow=one, sets=[f"bench_head.seed={i + 1}"])
        assert res[0].status == "ran"
        miss.append(dt)
        miss_stage.append(res[0].seconds)
        dt, res = timed(workflow=one, sets=[f"bench_head.seed={i + 1}"])
        assert res[0].status == "hit"
        hit.append(dt)
        hit_stage.append(res[0].seconds)
    ms = lambda xs: f"{1000 * statistics.median(xs):6.1f} ms"  # noqa: E731
    print(f"no-op stage, miss: {ms(miss_stage)} engine per stage (lookup+lock+build+hash+publish); {ms(miss)} whole run_dag")
    print(f"no-op stage, hit:  {ms(hit_stage)} engine per stage;  {ms(hit)} whole run_dag (load workflow, hash scene)")
    dt, res = timed(workflow=dag13)
    assert {r.status for r in res} <= {"ran", "hit"}
    reruns = []
    for _ in range(5):
        dt, res = timed(workflow=dag13)
        assert {r.status for r in res} == {"hit"}, res
        reruns.append(dt)
    print(f"13-stage DAG cached rerun (in-process run_dag): {ms(reruns)}")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, __file__, "--cached-rerun", str(tmp), "--cache", cache], check=True)
    print(f"13-stage DAG cached rerun in a fresh process (incl. Python start + imports): "
          f"{1000 * (time.perf_counter() - t0):6.0f} ms")

if __name__ == "__main__":
    main()
