"""gsplat (CUDA) against the cpu/torch backends; skipped without gsplat or CUDA."""

from __future__ import annotations

import pytest
import torch

gsplat = pytest.importorskip("gsplat")
if not torch.cuda.is_available():
    pytest.skip("gsplat backend needs a CUDA device", allow_module_level=True)

from gscd.splat.render import rasterize  # noqa: E402

from test_render import _scene  # noqa: E402  (pytest puts this folder on sys.path)

pytestmark = pytest.mark.cuda


def test_gsplat_matches_torch_reference():
    s = _scene(n=60, seed=11, opaque=True)
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]
    res = {}
    for backend, dev in [("torch", "cpu"), ("gsplat", "cuda")]:
        leaves = {k: s[k].to(dev).clone().requires_grad_(True) for k in names}
        other = {k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in s.items() if k not in names}
        out, alpha, meta = rasterize(**leaves, **other, render_mode="RGB+ED", backend=backend)
        assert meta["backend"] == backend
        (out.square().sum() + alpha.sum()).backward()
        res[backend] = (out.cpu(), alpha.cpu(), {k: leaves[k].grad.cpu() for k in names})
    (o1, a1, g1), (o2, a2, g2) = res["torch"], res["gsplat"]
    # __expf and float32 transmittance on the GPU: looser than the CPU-vs-float64 tests.
    torch.testing.assert_close(a2, a1, atol=1e-4, rtol=0)
    torch.testing.assert_close(o2, o1, atol=1e-3, rtol=1e-3)
    for k in names:
        err = (g2[k] - g1[k]).abs().max() / g1[k].abs().max()
        assert err < 1e-2, f"grad {k}: {err:.2e}"
