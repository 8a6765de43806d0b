"""3DGS training on a toy scene with known truth: views rendered from a ground-truth Gaussian
model, training from perturbed points; loss must fall and held-out PSNR must rise."""

import numpy as np
import pytest
import torch

from gscd.cameras import CameraSet, make_K
from gscd.splat.model import Gaussians, render
from gscd.splat.train import TrainConfig, prepare_views, split_holdout, train_gaussians


def _look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    eye = np.asarray(eye, float)
    f = np.asarray(target) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])  # OpenCV: x right, y down, z forward
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def toy_scene(n=300, views=12, W=48, H=36, seed=0, backend="auto"):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (n, 3)) * [1.0, 1.0, 0.3]
    colors = rng.random((n, 3))
    gt = Gaussians.from_points(xyz, colors, sh_degree=0, init_opacity=0.8, seed=1)
    angles = np.linspace(0, 2 * np.pi, views, endpoint=False)
    w2c = np.stack([_look_at([3 * np.cos(a), 3 * np.sin(a), 1.5]) for a in angles])
    K = make_K(45.0, 45.0, W / 2, H / 2)
    cams = CameraSet(names=[f"rgb/{i:05d}.png" for i in range(views)], width=[W] * views, height=[H] * views,
                     K=[K] * views, w2c=w2c, has_pose=[True] * views)
    with torch.no_grad():
        rgb, _, _ = render(gt, torch.tensor(w2c, dtype=torch.float32),
                           torch.tensor(K, dtype=torch.float32)[None].repeat(views, 1, 1), W, H, backend=backend)
    images = (rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
    return images, cams, xyz, colors, rng


def test_holdout_split_and_resize():
    train, held = split_holdout(10, 4)
    assert held.tolist() == [0, 4, 8] and train.tolist() == [1, 2, 3, 5, 6, 7, 9]
    assert split_holdout(3, 0)[1].size == 0
    images = np.zeros((2, 36, 48, 3), np.uint8)
    cams = CameraSet(names=["a", "b"], width=[48, 48], height=[36, 36], K=[make_K(40, 41, 24, 18)] * 2,
                     w2c=[np.eye(4)] * 2, has_pose=[True, True])
    imgs, viewmats, Ks, w, h = prepare_views(images, cams, 0.5)
    assert (w, h) == (24, 18) and imgs.shape == (2, 18, 24, 3)
    torch.testing.assert_close(Ks[0], torch.tensor([[20.0, 0, 12], [0, 20.5, 9], [0, 0, 1]]))
    with pytest.raises(ValueError, match="no pose"):
        cams.has_pose[1] = False
        prepare_views(images, cams, 1.0)
    with pytest.raises(ValueError, match="holdout_every"):
        TrainConfig(holdout_every=1)


def test_training_reduces_loss_and_raises_heldout_psnr():
    images, cams, xyz, gt_colors, rng = toy_scene()
    init = xyz + rng.normal(0, 0.05, xyz.shape)  # perturbed positions and colours, opacity 0.1 (truth 0.8)
    init_rgb = np.clip(gt_colors + rng.normal(0, 0.15, gt_colors.shape), 0, 1)
    cfg = TrainConfig(iterations=100, resolution_scale=1.0, sh_degree=1, holdout_every=4, log_every=10,
                      refine_stop=0, seed=0)
    model, log, metrics = train_gaussians(images, cams, init, init_rgb, cfg)
    assert metrics["n_holdout_views"] == 3 and metrics["n_train_views"] == 9
    assert metrics["holdout_views"] == ["rgb/00000.png", "rgb/00004.png", "rgb/00008.png"]
    first = np.mean([r["loss"] for r in log[:2]])
    last = np.mean([r["loss"] for r in log[-2:]])
    assert last < 0.4 * first, (first, last)
    assert metrics["holdout_psnr"] > metrics["holdout_psnr_init"] + 8.0, metrics
    assert metrics["holdout_psnr"] > 25.0, metrics
    assert len(model) == metrics["n_gaussians"] == len(xyz) and model.sh.shape[1:] == (4, 3)
    assert log[-1]["step"] == 99 and log[-1]["sh_degree"] == 1


def test_training_is_deterministic_and_random_init_works():
    images, cams, _, _, _ = toy_scene(views=8)
    cfg = TrainConfig(iterations=8, resolution_scale=0.5, sh_degree=0, holdout_every=4, n_random=200,
                      refine_start=2, refine_every=3, refine_stop=8, reset_every=1000, seed=3)
    a, log_a, m_a = train_gaussians(images, cams, None, None, cfg)
    b, log_b, _ = train_gaussians(images, cams, None, None, cfg)
    assert m_a["init"] == "random" and m_a["n_initial"] == 200
    assert (m_a["train_width"], m_a["train_height"]) == (24, 18) and (m_a["width"], m_a["height"]) == (48, 36)
    for k, v in a.to_arrays().items():
        assert v.tobytes() == b.to_arrays()[k].tobytes(), k
    assert [r["loss"] for r in log_a] == [r["loss"] for r in log_b]
    assert m_a["cloned"] + m_a["split"] > 0  # densification ran (steps 3 and 6)


def test_heldout_psnr_is_measured_at_the_native_resolution():
    """The ground-truth model reproduces its own renders exactly at the native size; a model
    trained at half size is scored at the native size too (where render_post renders)."""
    from gscd.splat.train import evaluate_views

    images, cams, xyz, colors, _ = toy_scene(views=8)
    gt = Gaussians.from_points(xyz, colors, sh_degree=0, init_opacity=0.8, seed=1)
    exact = evaluate_views(gt, images, cams, np.array([0, 4]))
    assert exact["psnr"] > 45.0 and len(exact["psnr_views"]) == 2, exact  # only uint8 rounding
    cfg = TrainConfig(iterations=30, resolution_scale=0.5, sh_degree=0, holdout_every=4, refine_stop=0, seed=0)
    model, _, m = train_gaussians(images, cams, xyz, colors, cfg)
    assert (m["width"], m["height"], m["train_width"], m["train_height"]) == (48, 36, 24, 18)
    assert m["holdout_psnr"] == pytest.approx(evaluate_views(model, images, cams, np.array([0, 4]))["psnr"])
    assert m["holdout_psnr_train_res"] != pytest.approx(m["holdout_psnr"])


def test_coarse_to_fine_schedule():
    """The first coarse_fraction of the steps render at coarse_scale x resolution_scale."""
    images, cams, xyz, colors, rng = toy_scene(views=8)
    init = xyz + rng.normal(0, 0.05, xyz.shape)
    cfg = TrainConfig(iterations=40, resolution_scale=1.0, coarse_fraction=0.5, coarse_scale=0.5, sh_degree=0,
                      holdout_every=4, log_every=5, refine_stop=0, seed=0)
    _, log, m = train_gaussians(images, cams, init, colors, cfg)
    assert m["coarse_steps"] == 20 and (m["coarse_width"], m["coarse_height"]) == (24, 18)
    assert [r["width"] for r in log] == [24] * 4 + [48] * 5  # steps 0..15 coarse, 20..39 fine
    assert m["holdout_psnr"] > m["holdout_psnr_init"] + 3.0, m
    with pytest.raises(ValueError, match="coarse_fraction"):
        TrainConfig(coarse_fraction=1.5)


def test_train_stage_trains_imports_and_exports(tmp_path):
    """The stage function on table inputs (as the engine passes them), the PLY `source` import,
    the exporter, and the `renderer` env fact."""
    import pyarrow as pa

    from gscd.engine import Ctx, InputError, SceneRef
    from gscd.engine.spec import ENV_FACTS, EXPORTERS
    from gscd.splat.ply import read_ply
    from stages.train import TrainParams, train

    images, cams, xyz, colors, _ = toy_scene(views=8)
    points = pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "r": (colors[:, 0] * 255).astype(np.uint8),
                       "g": (colors[:, 1] * 255).astype(np.uint8), "b": (colors[:, 2] * 255).astype(np.uint8),
                       "track_length": np.full(len(xyz), 3), "error": np.zeros(len(xyz))})
    ctx = Ctx("train", SceneRef("toy", tmp_path), {}, tmp_path / "build", set(), quiet=True)
    params = TrainParams(iterations=12, resolution_scale=0.5, sh_degree=1, holdout_every=4, log_every=4)
    out = train(ctx, params, cams.to_table(), points, images)
    assert out["log"].column("step").to_pylist() == [0, 4, 8, 11]
    assert out["metrics"]["n_holdout_views"] == 2 and out["metrics"]["holdout_psnr"] > 5
    assert out["model"]["sh"].shape == (len(xyz), 4, 3) and out["metrics"]["init"] == "points"
    assert ENV_FACTS["renderer"]() in ("cpu", "torch", "gsplat")

    ply = EXPORTERS[("train", "model")](out["model"], tmp_path / "model.ply")[0]
    back = read_ply(ply)
    for k, v in out["model"].items():
        assert back[k].tobytes() == v.tobytes(), k

    imported = train(ctx, TrainParams(source="model.ply", resolution_scale=0.5, holdout_every=4),
                     cams.to_table(), points, images)  # relative to the scene folder
    for k, v in out["model"].items():
        assert imported["model"][k].tobytes() == v.tobytes(), k
    assert imported["metrics"]["holdout_psnr"] == pytest.approx(out["metrics"]["holdout_psnr"], abs=1e-6)
    with pytest.raises(InputError, match="not found"):
        train(ctx, TrainParams(source="nope.ply"), cams.to_table(), points, images)
    with pytest.raises(InputError, match="unknown model format"):
        (tmp_path / "m.xyz").write_text("x")
        train(ctx, TrainParams(source="m.xyz"), cams.to_table(), points, images)


@pytest.mark.slow
def test_training_on_a_tiny_synthetic_scene(tmp_path):
    """PyBullet scene (gscd.scene.synth) with GT poses; points back-projected from GT depth."""
    from gscd.cameras import backproject_depth
    from gscd.scene import load_scene
    from gscd.scene.synth import synthesize

    root = synthesize(tmp_path / "scene", seed=0, scenario="mix", views_pre=24, views_post=1, size=(80, 60))
    scene = load_scene(root)
    cams = scene.pre_cameras
    train_idx, _ = split_holdout(len(cams), 4)
    pts = np.concatenate([backproject_depth(np.load(root / "gt" / "pre" / f"depth_{i:05d}.npy"), cams.K[i],
                                            cams.w2c[i]).reshape(-1, 3) for i in train_idx])
    cols = np.concatenate([scene.pre_images[i].reshape(-1, 3) for i in train_idx])
    keep = np.random.default_rng(0).choice(len(pts), 4000, replace=False)
    cfg = TrainConfig(iterations=150, resolution_scale=1.0, sh_degree=1, holdout_every=4, log_every=10,
                      refine_stop=0, seed=0)
    _, log, m = train_gaussians(scene.pre_images, cams, pts[keep], cols[keep], cfg)
    assert np.mean([r["loss"] for r in log[-2:]]) < 0.7 * np.mean([r["loss"] for r in log[:2]])
    # measured 15.3 -> 20.2 dB (18 training views of 80x60 pixels generalise only so far)
    assert m["holdout_psnr"] > m["holdout_psnr_init"] + 3.5 and m["holdout_psnr"] > 19.0, m
