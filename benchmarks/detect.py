"""Time of the change-detection stages (`render_post` through `evaluate`) with the pre-change
stages (synth, ingest, sfm, train, embed_pre, render_pre) cached.

The 2-core machines are shared hosts whose speed varies from day to day (session 16's code gave
58.7 s on one day and 75-81 s on another, run alternately with the newer code): the script
first times a fixed reference workload (one MobileSAM embedding of a fixed 320x240 image,
median of 3; the change2d stage makes 16 of them), so figures from different days can be set
side by side. Compare codes only by runs made alternately on one machine.

Usage: python benchmarks/detect.py [--scene demo] [--cache DIR] [--repeat 1] [--no-reference]
       [--set STAGE.PARAM=VALUE ...]
The first run builds whatever is missing; each timed run then forces every change-detection
stage to rebuild and reports per-stage and total wall seconds (goal on the 2-core machine:
<= 60 s for 4 + 4 post views at 320x240). The stages' per-view and per-object work runs in
GSCD_WORKERS worker processes at one torch thread each (default every core), and the CPU
rasterizer on GSCD_RENDER_THREADS threads of its own (default every core), so since session 30
the default one torch thread is as fast as GSCD_TORCH_THREADS=2 was (66.8 / 69.1 s against
75.8 / 74.6 s with session 29's code, run alternately; 68.3 s at two threads).
"""

from __future__ import annotations

import argparse
import time

DETECT = ("localize", "render_post", "change2d", "associate", "classify", "segment3d", "pair", "refine", "project",
          "evaluate")


def reference_seconds(repeats: int = 3) -> float:
    """Median wall seconds of one MobileSAM embedding of a fixed 320x240 image."""
    import numpy as np

    from gscd.models.segmenter import get_segmenter

    seg = get_segmenter("mobilesam")
    img = (np.random.default_rng(0).random((240, 320, 3)) * 255).astype(np.uint8)
    seg.embed(img)  # the first call pays for allocations
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        seg.embed(img)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    from gscd.engine import run_dag
    from gscd.engine.store import default_cache_url
    from gscd.runtime import configure_threads, render_threads, worker_count

    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--cache", default=None, help="store root (default: GSCD_CACHE or cache/)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--with-localize", action="store_true",
                    help="also time localize (known-pose scenes only normalise their poses there)")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--no-reference", action="store_true", help="skip the reference workload")
    a = ap.parse_args()
    threads = configure_threads(import_torch=True)
    print(f"{threads} torch threads, {worker_count()} worker processes (GSCD_WORKERS), "
          f"{render_threads()} render threads (GSCD_RENDER_THREADS)")
    if not a.no_reference:
        print(f"reference: one MobileSAM embedding {reference_seconds():.2f} s ({threads} torch threads)")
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
