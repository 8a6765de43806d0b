"""Time synthetic scene generation: wall and CPU seconds per rendered frame.

Usage: python benchmarks/synth.py [--views-pre 60] [--views-post 8] [--size 320x240]
A "frame" is one pre or post view with its RGB (rendered at 2x and box-filtered) and GT
depth/id renders; post views also render the pre-change scene for move-out masks.
"""

import argparse
import tempfile
import time
from pathlib import Path

from gscd.scene.synth import synthesize


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views-pre", type=int, default=60)
    ap.add_argument("--views-post", type=int, default=8)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--scenario", default="mix")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), time.process_time()
        synthesize(Path(d) / "s", scenario=a.scenario, views_pre=a.views_pre, views_post=a.views_post, size=(w, h))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        nbytes = sum(p.stat().st_size for p in (Path(d) / "s").rglob("*") if p.is_file())
    n = a.views_pre + a.views_post
    print(f"synth {a.scenario} {w}x{h}: {n} frames in {wall:.2f} s wall / {cpu:.2f} s CPU "
          f"= {1000 * wall / n:.0f} ms/frame wall, {1000 * cpu / n:.0f} ms/frame CPU; {nbytes / 1e6:.1f} MB written")


if __name__ == "__main__":
    main()
