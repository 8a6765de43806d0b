"""LLFF (NeRF-CD) import, configs.json -> stage params (through the engine's ingest), and the
pooled change metric against hand-computed counts."""

import json

import numpy as np
import pytest

from gscd.cameras import invert_rigid
from gscd.change.metrics import EPS, evaluate_masks
from gscd.scene import load_scene
from gscd.scene.configs_json import params_from_configs

from .standins import ring_cameras, write_3dgscd_scene, write_image

AUTHORS_CONFIG = {"sam_threshold": 0.9, "area_threshold": 0.02, "pcd_filtering": 0.97, "pre_train_pred_bbox_expand": 0.1,
                  "voxel_dim": 200, "bbox3d_expand": 2.0, "mask3d_dilate_uniform": 2, "pose_refine_lr": 5e-4,
                  "pose_refine_epochs": 30, "pose_refine_patience": 10, "vis_check_threshold": 0.7,
                  "proj_check_cutoff": 0.9, "mask3d_dilate_top": 0, "pose_change_break": None,
                  "val_move_in_dilate_3d": 0.05, "my_new_key": 1}


def _write_llff(root, n_pre=3, n_post=4, W=40, H=30, downscale=2):
    cams = ring_cameras(n_pre + n_post, W, H, f=36.0)
    rows = []
    for i in range(len(cams)):
        c2w = invert_rigid(cams.w2c[i])
        R, t = c2w[:3, :3], c2w[:3, 3]
        P = np.stack([R[:, 1], R[:, 0], -R[:, 2], t, [H * downscale, W * downscale, 36.0 * downscale]], 1)
        rows.append(np.concatenate([P.reshape(-1), [0.5, 9.0]]))
    np.save(root / "poses_bounds.npy", np.asarray(rows))
    rng = np.random.default_rng(0)
    for i in range(n_pre):
        write_image(root / "pre" / f"IMG_{i:04d}.JPG".replace(".JPG", ".png"), rng.integers(0, 255, (H, W, 3), np.uint8))
    for i in range(n_post):
        write_image(root / "post" / f"IMG_{i:04d}.png", rng.integers(0, 255, (H, W, 3), np.uint8))
    return cams


def test_llff_scene_imports_poses_and_scaled_intrinsics(tmp_path):
    cams = _write_llff(tmp_path)
    sc = load_scene(tmp_path)
    assert sc.format == "llff" and len(sc.pre_cameras) == 3 and len(sc.post_cameras) == 4
    assert sc.post_cameras.split == ["det", "eval", "det", "eval"]
    got = np.concatenate([sc.pre_cameras.w2c, sc.post_cameras.w2c])
    np.testing.assert_allclose(got, cams.w2c, atol=1e-9)
    np.testing.assert_allclose(sc.pre_cameras.K[0], cams.K[0], atol=1e-9)  # focal 72 at 2x -> 36
    assert sc.pre_images.shape == (3, 30, 40, 3)


def test_llff_errors_name_the_file(tmp_path):
    _write_llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((5, 17)))
    with pytest.raises(ValueError, match=r"poses_bounds.npy: 5 rows.*3 pre and 4 post"):
        load_scene(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((7, 15)))
    with pytest.raises(ValueError, match=r"expected shape \(N, 17\)"):
        load_scene(tmp_path)


def test_configs_json_mapping_table():
    ov, unknown = params_from_configs(AUTHORS_CONFIG)
    assert ov["change2d"] == {"score_threshold": 0.9, "min_area_frac": 0.02}
    assert ov["associate"] == {"cloud_percentile": pytest.approx(97.0)}
    assert ov["segment3d"] == {"min_score": 0.9, "box_grow": 0.1, "resolution": 200, "bbox_expand": 2.0, "dilation": 2,
                               "min_in_image": 0.7, "min_in_mask": 0.7, "vote_threshold": 0.9}
    assert ov["refine"] == {"lr": 5e-4, "epochs": 30, "patience": 10} and ov["project"] == {"check_dilation": 2}
    assert unknown == ["my_new_key", "val_move_in_dilate_3d"]  # no-op values of known keys are not reported
    assert "mask3d_dilate_top" in params_from_configs({"mask3d_dilate_top": 1})[1]
    with pytest.raises(ValueError, match="voxel_dim"):
        params_from_configs({"voxel_dim": 12.5})


def test_configs_json_reaches_the_stages(tmp_path):
    """A 3DGS-CD-layout stand-in through the engine's ingest: the config artifact is the file, and its
    mapped values are valid params of every target stage that exists (gscd.change dataclasses for the rest)."""
    import dataclasses

    from gscd.change.project import ProjectParams
    from gscd.change.refine import RefineParams
    from gscd.change.segment3d import Segment3DParams
    from gscd.engine import REGISTRY, run_dag
    from gscd.engine.artifacts import read_output
    from gscd.engine.store import Store

    scene = tmp_path / "bench"
    write_3dgscd_scene(scene, AUTHORS_CONFIG)
    wf = tmp_path / "wf.toml"
    wf.write_text('[workflow]\nstages = ["ingest"]\n')
    res = run_dag(str(scene), workflow=wf, cache=str(tmp_path / "cache"), only="ingest")
    ing = next(r for r in res if r.stage == "ingest")
    assert ing.status == "ran"
    store = Store(str(tmp_path / "cache"))
    m = store.manifest(ing.key)
    assert m is not None
    cfg = read_output(store, ing.key, "config", "json")
    assert dict(cfg) == json.loads((scene / "configs.json").read_text())
    ov, _ = params_from_configs(dict(cfg))
    import stages.associate  # noqa: F401  (registers the stage specs)
    import stages.change2d  # noqa: F401
    for stage in ("change2d", "associate"):
        params, _ = REGISTRY[stage].make_params(ov[stage])
        for k, v in ov[stage].items():
            assert getattr(params, k) == pytest.approx(v)
    for cls, stage in ((Segment3DParams, "segment3d"), (RefineParams, "refine"), (ProjectParams, "project")):
        p = cls(**ov[stage])
        assert {k: getattr(p, k) for k in ov[stage]} == ov[stage]
        assert set(ov[stage]) <= {f.name for f in dataclasses.fields(cls)}


def test_pooled_metrics_match_hand_counts_and_differ_from_per_image_mean():
    # View 0: big object, 90 of 100 true pixels found, 10 false; view 1: small object, 1 of 4 found.
    gt0 = np.zeros((20, 20), np.uint8); gt0[0:10, 0:10] = 255
    pr0 = np.zeros((20, 20), np.uint8); pr0[0:9, 0:10] = 1; pr0[15, 0:10] = 7
    gt1 = np.zeros((20, 20), np.uint8); gt1[5:7, 5:7] = 1
    pr1 = np.zeros((20, 20), np.uint8); pr1[5, 5] = 200
    m = evaluate_masks([pr0, pr1], [gt0, gt1])
    tp, fp, fn = 90 + 1, 10 + 0, 10 + 3
    assert (m.pooled.tp, m.pooled.fp, m.pooled.fn, m.pooled.tn) == (tp, fp, fn, 800 - tp - fp - fn)
    P, R = tp / (tp + fp + EPS), tp / (tp + fn + EPS)
    assert m.pooled.precision == pytest.approx(P) and m.pooled.recall == pytest.approx(R)
    assert m.pooled.f1 == pytest.approx(2 * P * R / (P + R + EPS)) and m.pooled.iou == pytest.approx(tp / (tp + fp + fn))
    per_image_f1 = np.mean([2 * 90 / (180 + 10 + 10), 2 * 1 / (2 + 0 + 3)])
    assert m.per_image_mean["f1"] == pytest.approx(per_image_f1)
    print(f"pooled F1 {m.pooled.f1:.4f} vs per-image mean F1 {per_image_f1:.4f}")
    assert m.pooled.f1 - per_image_f1 > 0.2


def test_configs_json_params_enter_the_key_and_set_wins(tmp_path, capsys):
    """The engine applies configs.json to the stages' params (so they enter the cache key), reports
    keys it cannot apply, and `--set` still takes precedence."""
    from gscd.engine.workflow import load_pipeline, resolve_scene

    scene = tmp_path / "bench"
    write_3dgscd_scene(scene, AUTHORS_CONFIG)
    wf = tmp_path / "wf.toml"
    # Params are resolved by load_pipeline alone: no stage needs to run.
    wf.write_text('[workflow]\nstages = ["ingest", "sfm", "train", "localize", "render_post", "change2d"]\n')
    pipe = load_pipeline(wf, resolve_scene(str(scene)))
    assert pipe.nodes["change2d"].params.score_threshold == pytest.approx(0.9)
    assert pipe.nodes["change2d"].params.min_area_frac == pytest.approx(0.02)
    err = capsys.readouterr().err
    assert "my_new_key" in err and "not applied" in err  # segment3d etc. are not in this workflow
    pipe = load_pipeline(wf, resolve_scene(str(scene)), sets=["change2d.score_threshold=0.5"])
    assert pipe.nodes["change2d"].params.score_threshold == pytest.approx(0.5)
