"""Change-detection accuracy on synthetic scenes of every scenario with other seeds.

Usage: python benchmarks/accuracy.py [--base demo|tiny] [--seeds 1 2] [--scenarios mix swap ...]
       [--cache DIR] [--set STAGE.PARAM=VALUE ...]
Runs the whole DAG (`workflows/cd.toml`) on the base scene TOML with ``synth.scenario`` and
``synth.seed`` overridden, then prints per scene the pooled P/R/F1/IoU, classification
accuracy, objects found, the largest moved-object rotation / translation errors after refine
and before it (the pose classify or pair gave), and the lowest IoU of change2d's masks with the
true change masks over the detection views. Stages
already cached in ``--cache`` are reused, so a rerun only prints.
"""

from __future__ import annotations

import argparse
import json
import time


def summary_of(results, cache: str) -> dict:
    from gscd.engine.artifacts import read_output
    from gscd.engine.store import Store

    ev = next((r for r in results if r.stage == "evaluate" and r.status in ("hit", "ran")), None)
    if ev is None:
        bad = [f"{r.stage}: {r.reason}" for r in results if r.status == "failed" or r.input_error]
        return {"error": bad[0] if bad else "evaluate did not run"}
    return read_output(Store(cache), ev.key, "summary", "json")


def fmt(v, spec=".3f") -> str:
    return "-" if v is None else (format(v, spec) if isinstance(v, float) else str(v))


def main() -> None:
    from gscd.engine import run_dag
    from gscd.engine.store import default_cache_url
    from gscd.runtime import configure_threads

    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default="demo", help="scene TOML with a [synth] table (workflows/scenes/NAME.toml)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--scenarios", nargs="+", default=["mix", "swap", "multi_move", "insert_only"])
    ap.add_argument("--cache", default=None, help="store root (default: GSCD_CACHE or cache/)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra STAGE.PARAM=VALUE")
    ap.add_argument("--json", default=None, help="also write the summaries here")
    a = ap.parse_args()
    configure_threads(import_torch=True)
    cache = a.cache or default_cache_url()
    rows = []
    for scenario in a.scenarios:
        for seed in a.seeds:
            t0 = time.perf_counter()
            sets = [f"synth.scenario={scenario}", f"synth.seed={seed}", *a.sets]
            try:
                s = summary_of(run_dag(a.base, cache=cache, sets=sets), cache)
            except Exception as e:  # one broken scene must not hide the others' figures
                s = {"error": f"{type(e).__name__}: {e}"}
            s["seconds"] = round(time.perf_counter() - t0, 1)
            rows.append((scenario, seed, s))
            print(f"{scenario} seed {seed}: {json.dumps(s)}", flush=True)
    head = (f"{'scene':<16} {'P':>6} {'R':>6} {'F1':>6} {'IoU':>6} {'class':>6} {'found':>6} {'rot°':>6} {'mm':>6} "
            f"{'rot0°':>6} {'mm0':>6} {'detIoU':>6} {'s':>6}")
    print("\n" + head + "\n" + "-" * len(head))
    for scenario, seed, s in rows:
        if "error" in s:
            print(f"{scenario + ' ' + str(seed):<16} error: {s['error']}")
            continue
        found = f"{s.get('gt_objects_found', '-')}/{s.get('gt_changed_objects', '-')}"
        print(f"{scenario + ' ' + str(seed):<16} {fmt(s.get('precision'))} {fmt(s.get('recall'))} {fmt(s.get('f1'))} "
              f"{fmt(s.get('iou'))} {fmt(s.get('classification_accuracy'), '.2f'):>6} {found:>6} "
              f"{fmt(s.get('max_rotation_error_deg'), '.2f'):>6} {fmt(s.get('max_translation_error_mm'), '.1f'):>6} "
              f"{fmt(s.get('max_initial_rotation_error_deg'), '.2f'):>6} "
              f"{fmt(s.get('max_initial_translation_error_mm'), '.1f'):>6} "
              f"{fmt(s.get('min_detection_view_iou'), '.2f'):>6} {s['seconds']:6.0f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump([{"scenario": sc, "seed": sd, **s} for sc, sd, s in rows], f, indent=1)


if __name__ == "__main__":
    main()
