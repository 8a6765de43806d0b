"""Renderer speed and memory: forward and forward+backward per backend.

Usage: python benchmarks/render.py [--sizes 10000 50000 100000] [--res 160x120 320x240]
       [--backends cpu torch] [--repeats 3] [--threads 1]

A synthetic scene of N Gaussians (3DGS-like sizes: a few pixels each at 320x240) fills a
single camera's view. Reports the median wall and CPU time of the repeats, and the peak extra
resident memory of a run (measured in a fresh child process per configuration, so one
configuration's allocations do not hide another's).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_scene(n: int, width: int, height: int, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, generator=g) * 4 + 2
    f = 0.9 * width
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) * z / f, (v - height / 2) * z / f, z], -1)
    # World sizes that give ~1-6 px standard deviations at 320x240 (a trained 3DGS scene's range).
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.3) * 0.012
    Ks = torch.tensor([[[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]])
    return dict(means=means, quats=torch.randn(n, 4, generator=g), scales=scales,
                opacities=torch.rand(n, generator=g) * 0.8 + 0.1, colors=torch.rand(n, 3, generator=g),
                viewmats=torch.eye(4)[None], Ks=Ks, width=width, height=height)


def run_one(backend: str, n: int, width: int, height: int, repeats: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from gscd.splat.render import rasterize

    s = make_scene(n, width, height)
    params = ["means", "quats", "scales", "opacities", "colors"]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rasterize(**s, backend=backend)  # warm-up (and extension load)
    fwd, fwd_cpu, both, both_cpu = [], [], [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            rasterize(**s, backend=backend)
        fwd.append(time.perf_counter() - t0)
        fwd_cpu.append(time.process_time() - c0)
        leaves = {k: s[k].clone().requires_grad_(True) for k in params}
        t0, c0 = time.perf_counter(), time.process_time()
        out, alpha, _ = rasterize(**{**s, **leaves}, backend=backend)
        (out.sum() + alpha.sum()).backward()
        both.append(time.perf_counter() - t0)
        both_cpu.append(time.process_time() - c0)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    return dict(backend=backend, n=n, res=f"{width}x{height}", fwd_ms=1e3 * med(fwd),
                fwd_cpu_ms=1e3 * med(fwd_cpu), fwd_bwd_ms=1e3 * med(both),
                fwd_bwd_cpu_ms=1e3 * med(both_cpu), peak_extra_mb=(rss1 - rss0) / 1024)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 50_000, 100_000])
    ap.add_argument("--res", nargs="+", default=["160x120", "320x240"])
    ap.add_argument("--backends", nargs="+", default=None, help="default: all available on CPU")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        b, n, w, h = a.child.split(",")
        print(json.dumps(run_one(b, int(n), int(w), int(h), a.repeats, a.threads)))
        return
    if a.backends is None:
        from gscd.splat.render import available_backends

        a.backends = [b for b in available_backends() if b != "gsplat"]
    print(f"{'backend':8s} {'N':>7s} {'res':>8s} {'fwd ms':>9s} {'(cpu)':>8s} {'fwd+bwd ms':>11s} "
          f"{'(cpu)':>8s} {'peak MB':>8s}", flush=True)
    for b in a.backends:
        for res in a.res:
            w, h = map(int, res.split("x"))
            for n in a.sizes:
                cmd = [sys.executable, __file__, "--child", f"{b},{n},{w},{h}",
                       "--repeats", str(a.repeats), "--threads", str(a.threads)]
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    print(f"{b:8s} {n:7d} {res:>8s} failed: {p.stderr.strip().splitlines()[-1:]}")
                    continue
                r = json.loads(p.stdout.strip().splitlines()[-1])
                print(f"{b:8s} {n:7d} {res:>8s} {r['fwd_ms']:9.1f} {r['fwd_cpu_ms']:8.1f} "
                      f"{r['fwd_bwd_ms']:11.1f} {r['fwd_bwd_cpu_ms']:8.1f} {r['peak_extra_mb']:8.0f}",
                      flush=True)


if __name__ == "__main__":
    main()
