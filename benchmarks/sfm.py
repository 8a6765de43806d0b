"""Time and accuracy of `sfm` (estimate mode) + `localize` on synthetic scenes.

Usage: .venv/bin/python benchmarks/sfm.py [--views 60 150] [--size 320 240] [--post 8]
Prints per scene: wall / CPU time per step, mean rotation error (deg) and camera-centre error
(% of scene extent) after a similarity alignment to GT, for pre and post views.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import pycolmap
    import torch

    from gscd.scene.synth import synthesize
    from gscd.sfm.align import align_cameras, pose_errors, scene_extent
    from gscd.sfm.localize import LocalizeConfig
    from gscd.sfm.normalize import transform_cameras
    from gscd.sfm.pipeline import localize_post, sfm_pre
    from gscd.sfm.reconstruct import SfmConfig
    from tests.sfm.scene_io import load_synth

    torch.set_num_threads(1)
    pycolmap.logging.minloglevel = 1
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, nargs="+", default=[60, 150])
    ap.add_argument("--size", type=int, nargs=2, default=[320, 240])
    ap.add_argument("--post", type=int, default=8)
    a = ap.parse_args()
    for n in a.views:
        with tempfile.TemporaryDirectory() as d:
            d = Path(d)
            s = load_synth(synthesize(d / "scene", seed=0, views_pre=n, views_post=a.post, size=tuple(a.size)))
            t0, c0 = time.perf_counter(), time.process_time()
            m = sfm_pre(s["pre_images"], s["pre"], d / "w", d / "model", SfmConfig(), poses="estimate")
            t1, c1 = time.perf_counter(), time.process_time()
            cams, rows = localize_post(d / "model", s["post_images"], s["post"], m.normalization, d / "loc",
                                       LocalizeConfig(), poses="estimate")
            t2, c2 = time.perf_counter(), time.process_time()
            al, (R, t, sc) = align_cameras(m.cameras, s["pre"])
            ext = scene_extent(s["pre"])
            rot, ctr = pose_errors(al, s["pre"])
            rp, cp = pose_errors(transform_cameras(cams, R, t, sc), s["post"])
            print(f"{n} pre + {a.post} post @ {a.size[0]}x{a.size[1]} ({m.stats['matcher']}):"
                  f" sfm {t1 - t0:.1f} s wall / {c1 - c0:.1f} s CPU {m.stats['timings_s']},"
                  f" localize {t2 - t1:.1f} s / {c2 - c1:.1f} s CPU;"
                  f" registered {m.stats['num_registered']}/{n}, {m.stats['num_points']} points,"
                  f" {m.stats['mean_reprojection_error_px']:.2f} px;"
                  f" pre rot {np.mean(rot):.3f} deg ctr {100 * np.mean(ctr) / ext:.3f} %;"
                  f" post rot {np.mean(rp):.3f} deg ctr {100 * np.mean(cp) / ext:.3f} %,"
                  f" inliers {[r['inliers'] for r in rows]}", flush=True)


if __name__ == "__main__":
    main()
