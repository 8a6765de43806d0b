"""Renderer backends against an independent float64 brute-force render on tiny scenes.

The brute force evaluates every (pixel, Gaussian) pair without tiles, sequentially composited in
float64 with gsplat's classic rules; autograd in float64 gives the reference gradients.
The first test builds the C++ extension (~30-40 s once per machine, cached afterwards); it is
deliberately not marked slow so that CI exercises the build.
"""

from __future__ import annotations

import math

import pytest
import torch

from gscd.splat import projection as proj
from gscd.splat.render import available_backends, rasterize, resolve_backend

torch.set_num_threads(1)


def _scene(n=40, seed=0, opaque=False, C=2, width=37, height=29):
    """Random Gaussians in front of C cameras; sizes chosen so boxes cross tile borders."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.6, 0.45, 0.3]) + torch.tensor([0, 0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.15 + 0.03
    lo = 0.7 if opaque else 0.05
    opac = torch.rand(n, generator=g) * (0.98 - lo) + lo
    colors = torch.rand(n, 3, generator=g)
    viewmats = torch.eye(4).repeat(C, 1, 1)
    for c in range(1, C):  # a second camera rotated about y and shifted
        a = 0.15 * c
        viewmats[c, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                                            [-math.sin(a), 0, math.cos(a)]])
        viewmats[c, :3, 3] = torch.tensor([0.1, -0.05, 0.2])
    Ks = torch.tensor([[45.0, 0, width / 2 + 0.3], [0, 47.0, height / 2 - 0.2], [0, 0, 1]]).repeat(C, 1, 1)
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                viewmats=viewmats, Ks=Ks, width=width, height=height)


def _brute_force(s, backgrounds=None):
    """float64 reference: (rgb (C,H,W,3), depth (C,H,W,1), alpha (C,H,W,1))."""
    d = {k: (v.double() if torch.is_tensor(v) else v) for k, v in s.items()}
    p = proj.project_gaussians(d["means"], d["quats"], d["scales"], d["opacities"], d["viewmats"],
                               d["Ks"], d["width"], d["height"])
    W, H = d["width"], d["height"]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                            torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # (P,2)
    rgbs, depths, alphas = [], [], []
    for c in range(d["viewmats"].shape[0]):
        vis = (p.radii[c] > 0).all(-1)
        order = torch.argsort(p.depths[c].detach())
        order = order[vis[order]]
        delta = p.means2d[c][order][None] - pix[:, None]  # (P,M,2)
        con = p.conics[c][order][None]
        sigma = 0.5 * (con[..., 0] * delta[..., 0] ** 2 + con[..., 2] * delta[..., 1] ** 2) \
            + con[..., 1] * delta[..., 0] * delta[..., 1]
        alpha = torch.clamp(d["opacities"][order][None] * torch.exp(-sigma), max=proj.ALPHA_MAX)
        alpha = torch.where((sigma >= 0) & (alpha >= proj.ALPHA_THRESHOLD), alpha, torch.zeros_like(alpha))
        T = torch.ones(pix.shape[0], dtype=torch.float64)
        active = torch.ones(pix.shape[0], dtype=torch.bool)
        rgb = torch.zeros(pix.shape[0], 3, dtype=torch.float64)
        dep = torch.zeros(pix.shape[0], dtype=torch.float64)
        for m in range(len(order)):  # sequential, exactly the per-pixel loop of gsplat
            a = alpha[:, m]
            next_T = T * (1 - a)
            active = active & (next_T > proj.T_MIN)
            w = torch.where(active, a * T, torch.zeros_like(a))
            rgb = rgb + w[:, None] * d["colors"][order[m]]
            dep = dep + w * p.depths[c][order[m]]
            T = torch.where(active, next_T, T)
        a_out = 1 - T
        if backgrounds is not None:
            rgb = rgb + T[:, None] * backgrounds[c].double()
        dep = torch.where(a_out > 0, dep / a_out.clamp_min(1e-10), torch.zeros_like(dep))
        rgbs.append(rgb.reshape(H, W, 3))
        depths.append(dep.reshape(H, W, 1))
        alphas.append(a_out.reshape(H, W, 1))
    return torch.stack(rgbs), torch.stack(depths), torch.stack(alphas)


BACKENDS = ["torch", "cpu"]


@pytest.fixture(scope="module")
def cpu_ready():
    from gscd.splat import _cpu

    return _cpu.load_extension() is not None


def test_cpu_extension_builds(cpu_ready):
    # First use compiles (~30-40 s); a failure here means users silently get the slow fallback.
    from gscd.splat import _cpu

    assert cpu_ready, f"C++ extension failed to build: {_cpu.build_error()}"
    assert "cpu" in available_backends()
    assert resolve_backend("auto", "cpu") == "cpu"


def test_cpu_extension_falls_back_to_a_build_without_openmp(monkeypatch):
    # A compiler without OpenMP must still give the (single-threaded) compiled backend.
    from torch.utils import cpp_extension

    from gscd.splat._cpu import fused

    calls = []

    def fake_load(**kw):
        calls.append(kw["extra_cflags"])
        if "-fopenmp" in kw["extra_cflags"]:
            raise RuntimeError("error: unsupported option '-fopenmp'")
        return "module"

    monkeypatch.setattr(cpp_extension, "load", fake_load)
    fused.load_extension.cache_clear()
    try:
        assert fused.load_extension() == "module" and fused.build_error() is None
        assert ["-fopenmp" in f for f in calls] == [True, False]
    finally:
        fused.load_extension.cache_clear()


def test_a_killed_build_leaves_no_baton_that_blocks_the_next(monkeypatch, tmp_path):
    # torch marks a build in progress with a plain `lock` file; one left by a killed build made
    # every later process wait forever. The loader clears it under a lock the OS frees.
    from pathlib import Path

    from torch.utils import cpp_extension

    from gscd.splat._cpu import fused

    dirs, batons_seen = [], []

    def fake_load(**kw):
        dirs.append(Path(kw["build_directory"]))
        batons_seen.append((dirs[-1] / "lock").exists())
        return "module"

    monkeypatch.setenv("GSCD_EXT_DIR", str(tmp_path))
    monkeypatch.setattr(cpp_extension, "load", fake_load)
    fused.load_extension.cache_clear()
    try:
        assert fused.load_extension() == "module"
        assert dirs[0].parent == tmp_path
        (dirs[0] / "lock").touch()  # what a build killed midway leaves
        fused.load_extension.cache_clear()
        assert fused.load_extension() == "module"
        assert batons_seen == [False, False] and not (dirs[0] / "lock").exists()
    finally:
        fused.load_extension.cache_clear()


def _skip_if_no_cpu(backend, cpu_ready):
    if backend == "cpu" and not cpu_ready:
        pytest.skip("C++ extension unavailable")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("opaque", [False, True])
def test_forward_matches_brute_force(backend, opaque, cpu_ready):
    _skip_if_no_cpu(backend, cpu_ready)
    s = _scene(n=60 if opaque else 40, seed=1, opaque=opaque)
    bg = torch.tensor([[0.2, 0.4, 0.6], [1.0, 0.0, 0.5]])
    out, alpha, meta = rasterize(**s, backgrounds=bg, render_mode="RGB+ED", backend=backend)
    assert meta["backend"] == backend and out.shape == (2, 29, 37, 4) and out.dtype == torch.float32
    rgb_ref, depth_ref, alpha_ref = _brute_force(s, backgrounds=bg)
    assert alpha_ref.max() > 0.9  # the scene covers pixels well enough to test compositing
    if opaque:  # the transmittance stop must actually trigger in this scene
        assert (1 - alpha_ref).min() < 1e-3
    torch.testing.assert_close(alpha.double(), alpha_ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(out[..., :3].double(), rgb_ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(out[..., 3:].double(), depth_ref, atol=1e-5, rtol=1e-6)
    # Depth is 0 exactly where nothing was hit.
    assert torch.all(out[..., 3][alpha[..., 0] == 0] == 0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("opaque", [False, True])
def test_gradients_match_brute_force(backend, opaque, cpu_ready):
    _skip_if_no_cpu(backend, cpu_ready)
    s = _scene(n=50 if opaque else 30, seed=2, opaque=opaque)
    g = torch.Generator().manual_seed(5)
    w_rgb = torch.rand(2, 29, 37, 3, generator=g)
    w_d = torch.rand(2, 29, 37, 1, generator=g) * 0.1
    w_a = torch.rand(2, 29, 37, 1, generator=g)
    bg = torch.tensor([[0.3, 0.1, 0.9], [0.5, 0.5, 0.0]])
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]

    def grads(scene, fn):
        leaves = {k: scene[k].clone().requires_grad_(True) for k in names}
        rgb, depth, alpha = fn({**scene, **leaves})
        loss = (w_rgb.to(rgb.dtype) * rgb).sum() + (w_d.to(rgb.dtype) * depth).sum() \
            + (w_a.to(rgb.dtype) * alpha).sum()
        loss.backward()
        return {k: leaves[k].grad.double() for k in names}

    def run_backend(sc):
        out, alpha, _ = rasterize(**sc, backgrounds=bg, render_mode="RGB+ED", backend=backend)
        return out[..., :3], out[..., 3:], alpha

    got = grads(s, run_backend)
    ref = grads({k: (v.double() if torch.is_tensor(v) else v) for k, v in s.items()},
                lambda sc: _brute_force(sc, backgrounds=bg))
    for k in names:
        scale = ref[k].abs().max()
        assert scale > 0, k
        err = (got[k] - ref[k]).abs().max() / scale
        assert err < 1e-4, f"{backend} grad {k}: max error {err:.2e} relative to max |grad|"


def test_cpu_rasterizer_gives_the_same_bits_at_any_thread_count(cpu_ready, monkeypatch):
    """Renders and every gradient at GSCD_RENDER_THREADS 1, 2 and 3 are equal bit for bit (the
    backward sums each Gaussian's per-tile gradients in one thread's order; the projection's
    forward writes each Gaussian's outputs alone), so the rasterizer may use every core where
    torch runs at one thread without changing an artifact."""
    _skip_if_no_cpu("cpu", cpu_ready)
    # 7 x 4 tiles per camera, boxes across them; more Gaussians than one projection item (2048).
    s = _scene(n=5000, seed=3, C=3, width=97, height=61)
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]
    w = torch.rand(3, 61, 97, 4, generator=torch.Generator().manual_seed(1))

    def run(threads):
        monkeypatch.setenv("GSCD_RENDER_THREADS", str(threads))
        leaves = {k: s[k].clone().requires_grad_(True) for k in names}
        out, alpha, _ = rasterize(**{**s, **leaves}, render_mode="RGB+ED", backend="cpu")
        ((w * out).sum() + alpha.sum()).backward()
        return [out.detach(), alpha.detach()] + [leaves[k].grad for k in names]

    one = run(1)
    assert all(t.abs().sum() > 0 for t in one)
    for threads in (2, 3):
        assert all(torch.equal(a, b) for a, b in zip(one, run(threads))), threads


@pytest.mark.parametrize("sh_degree", [0, 1, 3])
def test_sh_colours_backends_agree(sh_degree, cpu_ready):
    if not cpu_ready:
        pytest.skip("C++ extension unavailable")
    s = _scene(n=30, seed=3)
    K = (sh_degree + 1) ** 2
    s["colors"] = torch.randn(30, K, 3, generator=torch.Generator().manual_seed(1)) * 0.5
    outs = {}
    for b in BACKENDS:
        sh = s["colors"].clone().requires_grad_(True)
        vm = s["viewmats"].clone().requires_grad_(True)
        out, alpha, _ = rasterize(**{**s, "colors": sh, "viewmats": vm}, sh_degree=sh_degree, backend=b)
        out.square().sum().backward()
        outs[b] = (out, sh.grad, vm.grad)
    torch.testing.assert_close(outs["torch"][0], outs["cpu"][0], atol=1e-5, rtol=0)
    for what, a, b in zip(["sh", "viewmats"], outs["torch"][1:], outs["cpu"][1:]):
        err = (a - b).abs().max() / a.abs().max()
        assert err < 1e-4, f"grad {what}: max error {err:.2e} relative to max |grad|"



def test_sh_degree0_is_dc_colour():
    s = _scene(n=10, seed=4, C=1)
    rgb = s["colors"]
    sh = ((rgb - 0.5) / 0.28209479177387814)[:, None]
    a, _, _ = rasterize(**s, backend="torch")
    b, _, _ = rasterize(**{**s, "colors": sh}, sh_degree=0, backend="torch")
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_projection_centres_are_pinhole_with_half_pixel_convention():
    s = _scene(n=10, seed=5, C=1)
    p = proj.project_gaussians(s["means"], s["quats"], s["scales"], s["opacities"], s["viewmats"],
                               s["Ks"], s["width"], s["height"])
    K = s["Ks"][0]
    uv = (K @ s["means"].T).T
    torch.testing.assert_close(p.means2d[0], uv[:, :2] / uv[:, 2:], atol=1e-4, rtol=0)
    torch.testing.assert_close(p.depths[0], s["means"][:, 2])


def test_single_isotropic_gaussian_has_known_profile():
    # One isotropic Gaussian, sigma_px = f * s / z, centred on a pixel centre: the alpha at the
    # centre is o, and at a distance d it is o * exp(-d^2 / (2 (sigma^2 + 0.3))).
    f, z, sc, o = 50.0, 2.0, 0.1, 0.8
    s = dict(means=torch.tensor([[0.0, 0.0, z]]), quats=torch.tensor([[1.0, 0, 0, 0]]),
             scales=torch.full((1, 3), sc), opacities=torch.tensor([o]), colors=torch.ones(1, 3),
             viewmats=torch.eye(4)[None], Ks=torch.tensor([[[f, 0, 16.5], [0, f, 16.5], [0, 0, 1]]]),
             width=33, height=33)
    for backend in ["torch"] + (["cpu"] if "cpu" in available_backends() else []):
        _, alpha, meta = rasterize(**s, backend=backend)
        var = (f * sc / z) ** 2 + 0.3
        assert abs(alpha[0, 16, 16, 0].item() - o) < 1e-6
        expect = o * math.exp(-9 / (2 * var))
        assert abs(alpha[0, 16, 19, 0].item() - expect) < 1e-6
        assert abs(alpha[0, 13, 16, 0].item() - expect) < 1e-6
        assert meta["radii"][0, 0].tolist() == [math.ceil(min(3.33, math.sqrt(2 * math.log(255 * o)))
                                                          * math.sqrt(var))] * 2


def test_meta_for_densification_and_culling():
    s = _scene(n=20, seed=6, C=1)
    s["means"][0] = torch.tensor([0.0, 0.0, -1.0])  # behind the camera: culled
    means = s["means"].clone().requires_grad_(True)
    out, alpha, meta = rasterize(**{**s, "means": means}, backend="torch")
    out.sum().backward()
    assert meta["radii"].shape == (1, 20, 2) and meta["radii"].dtype == torch.int32
    assert meta["radii"][0, 0].tolist() == [0, 0]
    assert meta["means2d"].shape == (1, 20, 2) and meta["means2d"].grad is not None
    assert meta["means2d"].grad[0, 0].abs().sum() == 0
    assert meta["means2d"].grad[0, 1:].abs().sum() > 0
    assert (meta["width"], meta["height"], meta["n_cameras"], meta["gaussian_ids"]) == (37, 29, 1, None)
    assert torch.isfinite(means.grad).all()


def test_depth_only_mode():
    s = _scene(n=20, seed=7, C=1)
    ed, alpha, _ = rasterize(**s, render_mode="ED", backend="torch")
    rgbed, alpha2, _ = rasterize(**s, render_mode="RGB+ED", backend="torch")
    assert ed.shape == (1, 29, 37, 1)
    torch.testing.assert_close(ed, rgbed[..., 3:])
    torch.testing.assert_close(alpha, alpha2)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(means=torch.zeros(5, 2)), "means"),
        (dict(quats=torch.zeros(4, 4)), "quats"),
        (dict(Ks=torch.eye(3)[None].repeat(2, 1, 1)), "Ks"),
        (dict(colors=torch.zeros(5, 4, 3)), "colors"),
        (dict(render_mode="D"), "render_mode"),
        (dict(backend="vulkan"), "backend"),
        (dict(backgrounds=torch.zeros(1, 4)), "backgrounds"),
    ],
)
def test_bad_inputs_name_the_parameter(change, message):
    s = _scene(n=5, seed=8, C=1)
    with pytest.raises(ValueError, match=message):
        rasterize(**{**s, **change})


def test_gsplat_backend_requires_cuda():
    if torch.cuda.is_available():
        pytest.skip("CUDA present: covered by benchmarks/gpu_check.py and test_render_gsplat.py")
    with pytest.raises(ValueError, match="gsplat"):
        resolve_backend("gsplat")


def test_compiled_projection_and_binning_match_pytorch(cpu_ready):
    """The cpu backend's C++ projection (hand-written backward) and binning equal the PyTorch
    ones, including Gaussians outside the 1.3x field-of-view clamp and behind the camera."""
    if not cpu_ready:
        pytest.skip("C++ extension not available")
    from gscd.splat import _cpu

    s = _scene(n=60, seed=3)
    s["means"][:6, 0] += torch.tensor([3.0, -3.0, 2.5, -2.5, 4.0, 1.5])  # beyond the x clamp
    s["means"][6:9, 1] += torch.tensor([3.0, -3.0, 2.0])  # beyond the y clamp
    s["means"][9, 2] = -1.0  # behind the camera: culled
    keys = ["means", "quats", "scales", "viewmats"]
    g = torch.Generator().manual_seed(1)
    C, N = s["viewmats"].shape[0], s["means"].shape[0]
    w2, w3, wd = torch.randn(C, N, 2, generator=g), torch.randn(C, N, 3, generator=g), torch.randn(C, N, generator=g)
    res = {}
    for name, fn in (("torch", proj.project_gaussians), ("cpu", _cpu.project_cpu)):
        leaves = {k: s[k].clone().requires_grad_(True) for k in keys}
        p = fn(leaves["means"], leaves["quats"], leaves["scales"], s["opacities"], leaves["viewmats"],
               s["Ks"], s["width"], s["height"])
        ((p.means2d * w2).sum() + (p.conics * w3).sum() + (p.depths * wd).sum()).backward()
        res[name] = (p, {k: leaves[k].grad for k in keys})
    (pt, gt), (pc, gc) = res["torch"], res["cpu"]
    assert torch.equal(pt.radii, pc.radii)
    assert (pt.radii[0, 9] == 0).all()
    for f, tol in (("means2d", 1e-4), ("conics", 1e-4), ("depths", 1e-6)):
        torch.testing.assert_close(getattr(pc, f), getattr(pt, f), atol=tol, rtol=1e-5)
    for k in keys:
        err = float((gc[k] - gt[k]).abs().max() / gt[k].abs().max())
        assert err < 1e-5, f"projection grad {k}: relative error {err:.2e}"
    bt = proj.bin_gaussians(pt.means2d, pt.radii, pt.depths, s["width"], s["height"])
    bc = _cpu.bin_cpu(pt.means2d, pt.radii, pt.depths, s["width"], s["height"])
    assert torch.equal(bt.tile_offsets, bc.tile_offsets) and torch.equal(bt.flat_ids, bc.flat_ids)
