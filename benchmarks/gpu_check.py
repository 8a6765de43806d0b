"""Compare the gsplat (CUDA) backend with the cpu backend on identical inputs, and time both.

Usage: python benchmarks/gpu_check.py [--n 20000] [--res 320x240] [--repeats 5]

Renders one synthetic scene (benchmarks/render.py's generator) with RGB+ED on both backends,
reports the largest colour / alpha / depth differences, the relative gradient difference of
every parameter group and of viewmats, and forward / forward+backward times. Exits 0 with a
message when CUDA or gsplat is unavailable, 1 when the backends disagree beyond tolerance.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

NAMES = ["means", "quats", "scales", "opacities", "colors", "viewmats"]


def run(backend, scene, device, repeats):
    from gscd.splat.render import rasterize

    leaves = {k: scene[k].to(device).clone().requires_grad_(True) for k in NAMES}
    rest = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items() if k not in NAMES}
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def once(grad):
        out, alpha, _ = rasterize(**leaves, **rest, render_mode="RGB+ED", backend=backend)
        if grad:
            (out[..., :3].square().sum() + 0.1 * out[..., 3].sum() + alpha.sum()).backward()
        return out, alpha

    once(True)  # warm-up (kernel / extension load)
    for v in leaves.values():
        v.grad = None
    out, alpha = once(True)
    grads = {k: leaves[k].grad.detach().cpu() for k in NAMES}
    times = {}
    for grad in (False, True):
        ts = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            with torch.set_grad_enabled(grad):
                once(grad)
            sync()
            ts.append(time.perf_counter() - t0)
        times["fwd_bwd" if grad else "fwd"] = sorted(ts)[len(ts) // 2]
    return out.detach().cpu(), alpha.detach().cpu(), grads, times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--res", default="320x240")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    if importlib.util.find_spec("gsplat") is None or not torch.cuda.is_available():
        print(f"gpu_check skipped: gsplat importable={importlib.util.find_spec('gsplat') is not None}, "
              f"cuda={torch.cuda.is_available()}")
        return 0
    torch.set_num_threads(1)
    from render import make_scene

    w, h = map(int, a.res.split("x"))
    scene = make_scene(a.n, w, h)
    o_c, a_c, g_c, t_c = run("cpu", scene, "cpu", a.repeats)
    o_g, a_g, g_g, t_g = run("gsplat", scene, "cuda", a.repeats)
    ok = True
    pairs = {"rgb": (o_g[..., :3], o_c[..., :3]), "alpha": (a_g, a_c), "depth": (o_g[..., 3], o_c[..., 3])}
    print(f"N={a.n} {a.res} on {torch.cuda.get_device_name()}")
    for k, (x, y) in pairs.items():
        d = (x - y).abs()
        # A pixel whose alpha sits at the 1/255 or T=1e-4 cut-off may flip between __expf and
        # the CPU exp, so the test is on the fraction of differing pixels, not the maximum.
        frac = (d > 1e-3).float().mean().item()
        ok &= frac < 1e-3 and d.mean().item() < 1e-4
        print(f"  |gsplat - cpu| {k:6s}: max {d.max().item():.2e}, mean {d.mean().item():.2e}, "
              f"pixels > 1e-3: {100 * frac:.3f} % (tol 0.1 %, mean 1e-4)")
    for k in NAMES:
        err = ((g_g[k] - g_c[k]).norm() / g_c[k].norm().clamp_min(1e-30)).item()
        ok &= err < 1e-2
        print(f"  grad {k:9s} relative L2 difference: {err:.2e} (tol 1e-2)")
    for name, t in (("cpu", t_c), ("gsplat", t_g)):
        print(f"  {name:6s} forward {1e3 * t['fwd']:8.2f} ms   forward+backward {1e3 * t['fwd_bwd']:8.2f} ms")
    print("PASS" if ok else "FAIL: backends disagree")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
