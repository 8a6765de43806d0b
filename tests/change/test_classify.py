"""Classification rules and initial pose changes on constructed scenes with known answers."""

import numpy as np
import pytest

from gscd.cameras import make_K, project
from gscd.change.associate import (
    AssociationParams,
    MaskObservation,
    Template,
    associate_move_in,
    associate_move_out,
    move_in_observation,
    move_out_observation,
    templates_from_arrays,
    templates_to_arrays,
)
from gscd.change.classify import ClassifyParams, classify_changes, objects_table, read_objects
from cd2_geometry import rigid, rot
from gscd.cameras import look_at_w2c

H, W = 480, 640
K1 = make_K(500.0, 500.0, 320.0, 240.0)
D = 32



def look_at(eye, target=(0, 0, 0), up=(0, 0, 1)) -> np.ndarray:
    return look_at_w2c(eye, target, up)


def cameras(n):
    ang = np.linspace(0, np.pi / 2, n, endpoint=False) - np.pi / 4
    return np.stack([look_at([2 * np.cos(a), 2 * np.sin(a), 1.0]) for a in ang])


def unit(rng, n):
    d = rng.normal(size=(n, D)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def features_obs(view, X, desc, w2c, rng, n_outliers=0, pts3d=True, noise_px=0.3):
    """A mask observation whose keypoints are the projections of X (+ random distractors)."""
    uv, z = project(X, K1, w2c)
    assert (z > 0).all()
    uv = uv + rng.normal(0, noise_px, uv.shape)
    d = desc + rng.normal(0, 0.02, desc.shape).astype(np.float32)
    if n_outliers:
        uv = np.concatenate([uv, rng.uniform([0, 0], [W, H], (n_outliers, 2))])
        d = np.concatenate([d, unit(rng, n_outliers)])
    return MaskObservation(view, 0, np.ones(4, np.float32), uv.astype(np.float32), d.astype(np.float32),
                           cloud=X if pts3d else None, points3d=X if pts3d else None)


DT_TRUE = rigid(rot([0.2, 0.1, 1.0], 30.0), [-0.2, 0.15, 0.02])


def scene(n_views=4, seed=0):
    rng = np.random.default_rng(seed)
    w2c = cameras(n_views)
    X1 = rng.uniform(-0.06, 0.06, (80, 3)) + [0.3, 0.0, 0.1]  # moved object, pre-change points
    X2 = rng.uniform(-0.06, 0.06, (80, 3)) + [-0.3, 0.2, 0.1]  # removed object
    X3 = rng.uniform(-0.06, 0.06, (80, 3)) + [0.0, -0.3, 0.1]  # inserted object (only after)
    d1, d2, d3 = unit(rng, 80), unit(rng, 80), unit(rng, 80)
    X1_new = X1 @ DT_TRUE[:3, :3].T + DT_TRUE[:3, 3]
    views = range(n_views)
    t_moved = Template([features_obs(v, X1, d1, w2c[v], rng) for v in views])
    t_removed = Template([features_obs(v, X2, d2, w2c[v], rng) for v in views])
    # Move-in observations: 30 % distractor features each.
    # Exact keypoints for the moved object: dT must then come back to numerical precision.
    g_moved = Template([features_obs(v, X1_new, d1, w2c[v], rng, 34, pts3d=False, noise_px=0.0) for v in views])
    g_inserted = Template([features_obs(v, X3, d3, w2c[v], rng, 10, pts3d=False) for v in views])
    g_spurious = Template([features_obs(0, X3 + [0, 0.5, 0], unit(rng, 80), w2c[0], rng, pts3d=False)])
    return w2c, [t_moved, t_removed], [g_moved, g_inserted, g_spurious], X1


def check_moved(obj, w2c, X1):
    R_err = np.degrees(np.arccos(np.clip((np.trace(obj.dT[:3, :3].T @ DT_TRUE[:3, :3]) - 1) / 2, -1, 1)))
    assert R_err < 0.01
    assert np.linalg.norm(obj.dT[:3, 3] - DT_TRUE[:3, 3]) < 1e-4
    # Convention X_new = dT @ X_old: the moved template points land on the move-in keypoints.
    X_new = X1 @ obj.dT[:3, :3].T + obj.dT[:3, 3]
    uv_true, _ = project(X1 @ DT_TRUE[:3, :3].T + DT_TRUE[:3, 3], K1, w2c[obj.best_view])
    uv, _ = project(X_new, K1, w2c[obj.best_view])
    assert np.abs(uv - uv_true).max() < 0.05


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_moved_removed_inserted(backend):
    w2c, templates, groups, X1 = scene()
    objects, pairs = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W),
                                      ClassifyParams(pnp_backend=backend))
    assert [(o.cls, o.template, o.move_in_group) for o in objects] == [
        ("moved", 0, 0), ("removed", 1, -1), ("inserted", -1, 1)]  # spurious group 2: 1 of 4 views
    moved = objects[0]
    assert moved.views == [0, 1, 2, 3] and moved.inliers >= 75
    check_moved(moved, w2c, X1)
    assert len(pairs) == 2 * (4 + 4 + 1)
    # Removed: no PnP of template 1 succeeded anywhere.
    assert all(p.cam_from_old is None for p in pairs if p.template == 1)

    table = objects_table(objects)
    assert table.column_names[:3] == ["id", "class", "dT"] and table.num_rows == 3
    back = read_objects(table)
    np.testing.assert_allclose(back[0].dT, moved.dT)
    assert [o.cls for o in back] == ["moved", "removed", "inserted"]


def test_templates_survive_the_arrays_artifact():
    w2c, templates, groups, X1 = scene()
    ts = templates_from_arrays(templates_to_arrays(templates, "t"), "t")
    gs = templates_from_arrays(templates_to_arrays(groups, "g"), "g")
    assert [t.views for t in ts] == [t.views for t in templates] and len(gs) == 3
    np.testing.assert_array_equal(gs[0].observations[2].keypoints, groups[0].observations[2].keypoints)
    objects, _ = classify_changes(ts, gs, np.stack([K1] * 4), w2c, (H, W), ClassifyParams())
    assert [o.cls for o in objects] == ["moved", "removed", "inserted"]
    check_moved(objects[0], w2c, X1)


def test_inserted_min_view_fraction_zero_reports_spurious():
    w2c, templates, groups, _ = scene()
    objects, _ = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W),
                                  ClassifyParams(inserted_min_view_fraction=0.0))
    assert [o.move_in_group for o in objects if o.cls == "inserted"] == [1, 2]


def test_few_inliers_means_inserted_and_removed():
    # Only 3 true correspondences per view: below min_inliers=4 everywhere.
    w2c, templates, groups, _ = scene()
    rng = np.random.default_rng(9)
    for o in templates[0].observations:
        o.descriptors = o.descriptors.copy()
        o.descriptors[3:] = unit(rng, len(o.descriptors) - 3)
    objects, _ = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W), ClassifyParams())
    assert sorted((o.cls, o.template, o.move_in_group) for o in objects) == [
        ("inserted", -1, 0), ("inserted", -1, 1), ("removed", 0, -1), ("removed", 1, -1)]


def tilted_plane_depth(w2c, center, normal):
    """Z-depth (H, W) of an infinite world plane through center with the given normal."""
    n_c = w2c[:3, :3] @ normal
    c_c = w2c[:3, :3] @ center + w2c[:3, 3]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K1[0, 2]) / K1[0, 0], (v - K1[1, 2]) / K1[1, 1], np.ones_like(u)], -1)
    return (n_c @ c_c / (rays @ n_c)).astype(np.float32)


def test_single_detection_view_end_to_end():
    """Depth -> templates -> move-in groups -> classification with one post detection view."""
    rng = np.random.default_rng(3)
    w2c = cameras(1)
    center, normal = np.array([0.3, 0.0, 0.1]), np.array([1.0, 0.3, 0.5])
    depth = tilted_plane_depth(w2c[0], center, normal / np.linalg.norm(normal))
    uv_c, _ = project(center[None], K1, w2c[0])
    u0, v0 = np.floor(uv_c[0]).astype(int)
    mask = np.zeros((H, W), np.uint8)
    mask[v0 - 40:v0 + 40, u0 - 40:u0 + 40] = 1
    kp_render = np.stack([rng.uniform(u0 - 38, u0 + 38, 100), rng.uniform(v0 - 38, v0 + 38, 100)], -1)
    desc = unit(rng, 100)
    fm = np.tile(np.eye(8, dtype=np.float32)[2][:, None, None], (1, 30, 40))
    params = AssociationParams()
    o_out = move_out_observation(0, 0, mask, depth, K1, w2c[0], fm, kp_render, desc, params)
    kept, _ = associate_move_out([[o_out]], params)
    assert len(kept) == 1 and kept[0].views == [0]

    # The capture: the object moved by DT_TRUE; its features are where the moved 3D points project.
    X_new = o_out.points3d @ DT_TRUE[:3, :3].T + DT_TRUE[:3, 3]
    uv_new, _ = project(X_new, K1, w2c[0])
    kp_capture = np.concatenate([uv_new + rng.normal(0, 0.3, uv_new.shape), rng.uniform([0, 0], [W, H], (30, 2))])
    desc_capture = np.concatenate([o_out.descriptors, unit(rng, 30)])
    mask_in = np.zeros((H, W), np.uint8)
    lo, hi = np.floor(uv_new.min(0)).astype(int) - 2, np.ceil(uv_new.max(0)).astype(int) + 2
    mask_in[lo[1]:hi[1], lo[0]:hi[0]] = 1
    mask_ins = np.zeros((H, W), np.uint8)
    mask_ins[10:60, 10:60] = 1  # an inserted object elsewhere, with its own features
    kp_ins = rng.uniform(12, 58, (40, 2))
    kp_all = np.concatenate([kp_capture, kp_ins])
    desc_all = np.concatenate([desc_capture, unit(rng, 40)])
    fm_in = np.tile(np.eye(8, dtype=np.float32)[2][:, None, None], (1, 30, 40))
    fm_in[:, :4, :4] = np.eye(8, dtype=np.float32)[5][:, None, None]
    obs_in = [move_in_observation(0, j, m, fm_in, kp_all, desc_all, params) for j, m in enumerate([mask_in, mask_ins])]
    groups = associate_move_in([obs_in], params)
    assert len(groups) == 2
    objects, _ = classify_changes(kept, groups, K1[None], w2c, (H, W), ClassifyParams())
    assert [(o.cls, o.template, o.move_in_group) for o in objects] == [("moved", 0, 0), ("inserted", -1, 1)]
    R_err = np.degrees(np.arccos(np.clip((np.trace(objects[0].dT[:3, :3].T @ DT_TRUE[:3, :3]) - 1) / 2, -1, 1)))
    assert R_err < 0.5 and np.linalg.norm(objects[0].dT[:3, 3] - DT_TRUE[:3, 3]) < 5e-3


def test_cloud_silhouette_covers_projected_box():
    from gscd.change.classify import cloud_silhouette

    w2c = cameras(1)[0]
    X = np.random.default_rng(0).uniform(-0.05, 0.05, (4000, 3))
    sil = cloud_silhouette(X, K1, w2c, (H, W), 2.0)
    uv, _ = project(X, K1, w2c)
    lo, hi = np.floor(uv.min(0)).astype(int), np.floor(uv.max(0)).astype(int)
    box = np.zeros((H, W), bool)
    box[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1] = True
    assert (sil & box).sum() / box.sum() > 0.75  # a cube's projected hexagon fills most of its box
    assert not sil[:, : lo[0] - 3].any() and not sil[:, hi[0] + 4:].any()  # and nothing beyond the discs


@pytest.mark.parametrize("wrong_mask", [False, True])
def test_silhouette_verification(wrong_mask):
    """A PnP pose whose posed template misses the move-in mask is rejected: the template is then
    'removed' and the group 'inserted'; with the right mask the object stays 'moved'."""
    from gscd.change.classify import cloud_silhouette

    w2c, templates, groups, X1 = scene()
    X1_new = X1 @ DT_TRUE[:3, :3].T + DT_TRUE[:3, 3]
    X_elsewhere = X1_new + [0.0, 0.45, 0.0]
    truth = [X_elsewhere if wrong_mask else X1_new, None, None]  # groups 1-2: masks of their own points
    masks = {}
    for gi, g in enumerate(groups):
        for o in g.observations:
            o.mask_index = gi  # one move-in mask per group and view
            X = truth[gi] if truth[gi] is not None else X1_new + np.array([0.0, -0.6, 0.0]) * gi
            masks[(o.view, gi)] = cloud_silhouette(X, K1, w2c[o.view], (H, W), 8.0)
    objects, pairs = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W), ClassifyParams(),
                                      move_in_masks=masks)
    checked = [p for p in pairs if p.template == 0 and p.group == 0]
    assert all(p.silhouette_iou is not None for p in checked)
    if wrong_mask:
        assert all(p.silhouette_iou < 0.3 and p.cam_from_old is None for p in checked)
        assert ("removed", 0, -1) in [(o.cls, o.template, o.move_in_group) for o in objects]
        assert ("inserted", -1, 0) in [(o.cls, o.template, o.move_in_group) for o in objects]
    else:
        assert all(p.silhouette_iou > 0.5 for p in checked)
        assert (objects[0].cls, objects[0].move_in_group) == ("moved", 0)
        check_moved(objects[0], w2c, X1)


def test_chance_inliers_known_values():
    from gscd.change.classify import chance_inliers

    p = np.pi * 12.0**2 / 2400
    assert chance_inliers(8, 4, 12.0, 2400) == 1.0  # the 4 points that fix the pose prove nothing
    assert chance_inliers(8, 5, 12.0, 2400) == pytest.approx(1 - (1 - p) ** 4)
    assert chance_inliers(8, 5, 4.0, 2400) < chance_inliers(8, 5, 12.0, 2400)  # tighter threshold
    assert chance_inliers(100, 60, 4.0, 1600) < 1e-40
    assert chance_inliers(8, 6, 12.0, 10) == 1.0  # threshold disc larger than the mask: p = 1


@pytest.mark.parametrize("n_keep", [80, 5])
def test_few_inliers_in_a_small_mask_are_rejected_as_chance(n_keep):
    """The moved object's move-in features cut to 5 (exact) points inside a mask of ~40 x 40 px:
    a 12 px PnP fits 5 points of such a region by chance (p ~ 0.28 each), so the pose is not
    trusted and the template is removed; with all 80 points it is moved."""
    w2c, templates, groups, X1 = scene()
    for o in groups[0].observations:
        o.keypoints, o.descriptors = o.keypoints[:n_keep], o.descriptors[:n_keep]
    masks = {}
    for gi, g in enumerate(groups):
        for o in g.observations:
            o.mask_index = gi
            c = np.median(o.keypoints, 0).astype(int)
            m = np.zeros((H, W), bool)
            m[c[1] - 20:c[1] + 20, c[0] - 20:c[0] + 20] = True
            masks[(o.view, gi)] = m
    params = ClassifyParams(min_silhouette_iou=None)
    objects, pairs = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W), params, move_in_masks=masks)
    kinds = [(o.cls, o.template, o.move_in_group) for o in objects]
    if n_keep == 5:
        assert all(p.num_inliers == 5 and p.cam_from_old is None for p in pairs if p.template == 0 and p.group == 0)
        assert ("removed", 0, -1) in kinds and ("inserted", -1, 0) in kinds
    else:
        assert kinds[0] == ("moved", 0, 0)
        check_moved(objects[0], w2c, X1)
    off = classify_changes(templates, groups, np.stack([K1] * 4), w2c, (H, W),
                           ClassifyParams(min_silhouette_iou=None, max_false_alarms=None), move_in_masks=masks)[0]
    assert off[0].cls == "moved"  # the authors' rule: 4 inliers suffice


def _stage_inputs(flags):
    """classify stage inputs for `scene()` with a third template (a copy of the removed one at
    another place) flagged candidate as ``flags`` says (one bool per template)."""
    import pyarrow as pa

    from gscd.cameras import CameraSet

    w2c, templates, groups, _ = scene()
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.06, 0.06, (80, 3)) + [0.0, 0.3, 0.1]
    templates = templates + [Template([features_obs(1, X, unit(rng, 80), w2c[1], rng)])]
    arrays = templates_to_arrays(templates, "t")
    for k, flag in enumerate(flags):
        if flag:
            arrays[f"t{k}.candidate"] = np.ones(1, np.uint8)
    cams = CameraSet([f"rgb_new/frame_{i:05d}.png" for i in range(4)], [W] * 4, [H] * 4, [K1] * 4, list(w2c),
                     [True] * 4, split=["det"] * 4)
    masks = pa.table({"index": pa.array([], pa.int64()), "view": pa.array([], pa.int64()),
                      "kind": pa.array([], pa.string())})
    return dict(templates=arrays, move_in_groups=templates_to_arrays(groups, "g"), post_cameras=cams.to_table(),
                move_in=np.zeros((0, H, W), np.uint8), masks=masks)


class _Ctx:
    def log(self, msg):
        pass


def test_classify_stage_passes_candidate_templates_on_unclassified(monkeypatch):
    """A template associate flagged candidate (seen in too few views) gets no PnP: it becomes a
    'candidate' row after the classified objects, for segment3d and pair."""
    import stages.classify as sc
    from gscd.change.classify import descriptor_matcher
    from gscd.engine import InputError

    monkeypatch.setattr(sc, "learned_matcher", lambda name: descriptor_matcher())
    out = sc.classify(_Ctx(), sc.ClassifyStageParams(), **_stage_inputs([False, False, True]))
    t = out["objects"].to_pydict()
    # The moved object's group also gets a 'held' row, last, for pair to keep should it report the
    # moved object removed.
    assert t["class"] == ["moved", "removed", "inserted", "candidate", "held"] and t["id"] == [0, 1, 2, 3, 4]
    assert t["template"][3] == 2 and t["views"][3] == [1] and t["move_in_group"][3] == -1
    assert t["move_in_group"][4] == t["move_in_group"][0] >= 0 and t["template"][4] == -1 and t["views"][4]
    assert 2 not in out["pnp"].column("template").to_pylist() and out["stats"]["candidate"] == 1
    assert out["stats"]["held"] == 1
    no_held = sc.classify(_Ctx(), sc.ClassifyStageParams(held_groups=False), **_stage_inputs([False, False, True]))
    assert no_held["objects"].column("class").to_pylist() == ["moved", "removed", "inserted", "candidate"]
    plain = sc.classify(_Ctx(), sc.ClassifyStageParams(), **_stage_inputs([False, False, False]))
    assert plain["objects"].column("class").to_pylist() == ["moved", "removed", "removed", "inserted", "held"]
    with pytest.raises(InputError, match="candidate"):
        sc.classify(_Ctx(), sc.ClassifyStageParams(), **_stage_inputs([False, True, False]))
