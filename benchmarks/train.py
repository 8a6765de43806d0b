"""Demo-quality 3DGS training: held-out PSNR and time on the synthetic demo scene.

Goal (issue 5): on the demo scene (60 pre views, 320x240) a held-out PSNR >= 28 dB on pre views
that were not trained on, measured at 320x240 (where render_post renders), in <= 5 min on the 2-core CPU machine with one torch thread.

The scene is synthesised (PyBullet, ~1 min) when ``--scene`` does not exist. Initial points:
``depth`` back-projects the generator's ground-truth depth of the training views (a stand-in for
dense-enough SfM points; gt/pre/depth_*.npy), ``random`` samples the scene box (poses only).

    .venv/bin/python benchmarks/train.py [--scene /tmp/gscd_demo_scene] [--iterations 3000] ...
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def depth_points(root: Path, cameras, images, views, n_points: int, seed: int):
    """(M, 3) world points and (M, 3) uint8 colours from GT depth of ``views``, subsampled."""
    from gscd.cameras import backproject_depth

    pts, cols = [], []
    for i in views:
        depth = np.load(root / "gt" / "pre" / f"depth_{i:05d}.npy")
        X = backproject_depth(depth, cameras.K[i], cameras.w2c[i])
        pts.append(X.reshape(-1, 3))
        cols.append(np.asarray(images[i]).reshape(-1, 3))
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    keep = np.random.default_rng(seed).choice(len(pts), size=min(n_points, len(pts)), replace=False)
    return pts[keep], cols[keep]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="/tmp/gscd_demo_scene")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--resolution-scale", type=float, default=None)
    ap.add_argument("--coarse-fraction", type=float, default=None)
    ap.add_argument("--init", choices=["depth", "random"], default="depth")
    ap.add_argument("--n-init", type=int, default=20_000)
    ap.add_argument("--max-gaussians", type=int, default=None)
    ap.add_argument("--sh-degree", type=int, default=None)
    ap.add_argument("--refine-every", type=int, default=None)
    ap.add_argument("--reset-every", type=int, default=None)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="", help="also write the metrics to this file")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from gscd.scene import load_scene
    from gscd.scene.synth import synthesize
    from gscd.splat.train import TrainConfig, split_holdout, train_gaussians

    root = Path(args.scene)
    if not (root / "transforms.json").exists():
        t = time.perf_counter()
        synthesize(root, seed=0, scenario="mix", views_pre=60, views_post=8, size=(320, 240))
        print(f"synthesised {root} in {time.perf_counter() - t:.0f} s")
    scene = load_scene(root)
    images, cams = scene.pre_images, scene.pre_cameras
    overrides = {k: v for k, v in {"iterations": args.iterations, "resolution_scale": args.resolution_scale,
                                   "coarse_fraction": args.coarse_fraction,
                                   "max_gaussians": args.max_gaussians, "sh_degree": args.sh_degree,
                                   "refine_every": args.refine_every, "reset_every": args.reset_every}.items()
                 if v is not None}
    config = TrainConfig(backend=args.backend, seed=args.seed, **overrides)
    train_idx, _ = split_holdout(len(cams), config.holdout_every)
    if args.init == "depth":
        xyz, rgb = depth_points(root, cams, images, train_idx, args.n_init, args.seed)
    else:
        xyz, rgb = None, None
        config.n_random = args.n_init

    def on_log(row):
        if row["step"] % 200 == 0 or row["step"] == config.iterations - 1:
            print(f"  step {row['step']:5d} loss {row['loss']:.4f} psnr {row['psnr']:.2f} "
                  f"n {row['n_gaussians']} t {row['elapsed_s']:.0f}s", flush=True)

    cpu0, t0 = time.process_time(), time.perf_counter()
    model, log, m = train_gaussians(images, cams, xyz, rgb, config, on_log=on_log)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    print(f"scene {root} ({len(cams)} pre views {images.shape[2]}x{images.shape[1]}), init {args.init} "
          f"({m['n_initial']}), trained at {m['train_width']}x{m['train_height']} "
          f"({m['coarse_steps']} coarse steps) on {m['n_train_views']} views, "
          f"backend {m['backend']}, {torch.get_num_threads()} thread(s)")
    print(f"iterations {config.iterations}: {m['train_seconds']:.1f} s training "
          f"({1000 * m['seconds_per_iteration']:.1f} ms/it), total {wall:.1f} s wall / {cpu:.1f} s CPU")
    print(f"Gaussians {m['n_initial']} -> {m['n_gaussians']} (cloned {m['cloned']}, split {m['split']}, "
          f"pruned {m['pruned']})")
    print(f"held-out PSNR at {m['width']}x{m['height']} {m['holdout_psnr']:.2f} dB (init {m['holdout_psnr_init']:.2f}) on "
          f"{m['n_holdout_views']} views, SSIM {m['holdout_ssim']:.4f}; train PSNR {m['train_psnr']:.2f} dB")
    print(f"goal: held-out PSNR >= 28 dB: {'met' if m['holdout_psnr'] >= 28 else 'NOT met'}; "
          f"<= 300 s: {'met' if wall <= 300 else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(json.dumps({**m, "wall_seconds": wall, "cpu_seconds": cpu}, indent=1))


if __name__ == "__main__":
    main()
