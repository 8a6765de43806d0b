"""Time of the change-detection stages (`render_post` through `evaluate`) with the pre-change
stages (synth, ingest, sfm, train, embed_pre) cached.

Usage: python benchmarks/detect.py [--scene demo] [--cache DIR] [--repeat 1] [--set STAGE.PARAM=VALUE ...]
The first run builds whatever is missing; each timed run then forces every change-detection
stage to rebuild and reports per-stage and total wall seconds (goal on the 2-core machine:
<= 60 s for 4 + 4 post views at 320x240).
"""

from __future__ import annotations

import argparse
import time

DETECT = ("localize", "render_post", "change2d", "associate", "classify", "segment3d", "pair", "refine", "project",
          "evaluate")


def main() -> None:
    from gscd.engine import run_dag
    from gscd.engine.store import default_cache_url
    from gscd.runtime import configure_threads

    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--cache", default=None, help="store root (default: GSCD_CACHE or cache/)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--with-localize", action="store_true",
                    help="also time localize (known-pose scenes only normalise their poses there)")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    configure_threads(import_torch=True)
    cache = a.cache or default_cache_url()
    t0 = time.perf_counter()
    warm = run_dag(a.scene, cache=cache, sets=a.sets)
    bad = [r for r in warm if r.status == "failed" or r.input_error]
    if bad:
        raise SystemExit(f"{bad[0].stage} failed: {bad[0].reason}")
    print(f"warm-up (builds what is missing): {time.perf_counter() - t0:.1f} s")
    stages = DETECT if a.with_localize else DETECT[1:]
    for rep in range(a.repeat):
        t0 = time.perf_counter()
        res = run_dag(a.scene, cache=cache, sets=a.sets, force=stages)
        wall = time.perf_counter() - t0
        times = {r.stage: r.seconds for r in res if r.stage in stages}
        print(f"run {rep}: " + ", ".join(f"{s} {times.get(s, 0):.1f}" for s in stages))
        print(f"run {rep}: change-detection stages {sum(times.values()):.1f} s (DAG wall {wall:.1f} s)")


if __name__ == "__main__":
    main()
