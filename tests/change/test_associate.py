"""Known-answer tests of move-out / move-in association on hand-made clouds and embeddings."""

import numpy as np
import pytest

from gscd.cameras import make_K
from gscd.change.associate import (
    AssociationParams,
    MaskObservation,
    associate_move_in,
    associate_move_out,
    move_out_observation,
)

C = 16


def emb(i, noise=0.0, seed=0):
    e = np.zeros(C, np.float32)
    e[i] = 1.0
    return e + np.random.default_rng(seed).normal(0, noise, C).astype(np.float32)


def partial_box(center, half, face_axis, sign, seed, n=300):
    """Points on one face of an axis-aligned box: a view sees one side of an object."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3)) * half
    p[:, face_axis] = sign * half[face_axis]
    return p + center


def obs(view, j, cloud, e):
    return MaskObservation(view, j, e, np.zeros((0, 2), np.float32), np.zeros((0, C), np.float32), cloud=cloud,
                           points3d=np.zeros((0, 3)))


A, B = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
HALF = np.array([0.05, 0.05, 0.08])


def two_objects_views():
    """Two objects seen from 3 sides in views 0-2 (listed in varying order); view 3 sees only a
    spurious mask. Expected: 2 templates (A, B), each seen in views 0, 1, 2."""
    faces = [(0, 1), (1, -1), (0, -1)]
    views = []
    for v, (ax, sg) in enumerate(faces):
        oa = obs(v, 0, partial_box(A, HALF, ax, sg, 10 + v), emb(0, 0.05, v))
        ob = obs(v, 1, partial_box(B, HALF, ax, sg, 20 + v), emb(1, 0.05, 5 + v))
        views.append([oa, ob] if v != 1 else [ob, oa])
    views.append([obs(3, 0, partial_box([0.5, 1.0, 0.0], HALF, 2, 1, 30), emb(2))])
    return views


@pytest.mark.parametrize("mode", ["min_nn", "hausdorff"])
def test_two_objects_three_views_one_spurious(mode):
    kept, every = associate_move_out(two_objects_views(), AssociationParams(cloud_distance=mode))
    assert len(every) == 3  # A, B, spurious
    assert len(kept) == 2  # spurious seen in 1/4 views (= 25 %) is dropped
    for t, center, label in zip(kept, [A, B], [0, 1]):
        assert t.views == [0, 1, 2]
        assert np.linalg.norm(t.cloud.mean(0) - center) < 0.03
        assert np.argmax(t.embeddings.mean(0)) == label
        assert {o.mask_index for o in t.observations} <= {0, 1}


def test_embedding_check_rejects_close_but_dissimilar_mask():
    views = [
        [obs(0, 0, partial_box(A, HALF, 0, 1, 1), emb(0))],
        # Touches A (1 cm away) but looks like something else: must start its own template.
        [obs(1, 0, partial_box(A + [0.01, 0, 0], HALF, 1, 1, 2), emb(5))],
    ]
    _, every = associate_move_out(views, AssociationParams())
    assert [t.views for t in every] == [[0], [1]]
    # Control: the same geometry with a similar embedding merges.
    views[1][0].embedding = emb(0, 0.05, 3)
    _, every = associate_move_out(views, AssociationParams())
    assert [t.views for t in every] == [[0, 1]]


def test_far_mask_takes_the_new_object_column():
    # Similar embedding, but 1 m away with objects ~0.2 m across: the new-object cost wins.
    views = [[obs(0, 0, partial_box(A, HALF, 0, 1, 1), emb(0))], [obs(1, 0, partial_box(B, HALF, 0, 1, 2), emb(0))]]
    _, every = associate_move_out(views, AssociationParams())
    assert [t.views for t in every] == [[0], [1]]


def test_more_templates_than_masks_and_empty_views():
    views = two_objects_views()[:3]
    views.insert(1, [])  # a view with no move-out mask
    views[2] = views[2][:1]  # view 2 (was 1) sees only one object
    kept, every = associate_move_out(views, AssociationParams())
    assert len(every) == 2 and len(kept) == 2
    assert sorted(len(t.views) for t in kept) == [2, 3]


def test_single_view():
    kept, every = associate_move_out([two_objects_views()[0]], AssociationParams())
    assert len(kept) == 2 and all(t.views == [0] for t in kept)


def test_move_in_groups_by_embedding():
    views = [
        [obs(0, 0, None, emb(0, 0.05, 1)), obs(0, 1, None, emb(1, 0.05, 2))],
        [obs(1, 0, None, emb(1, 0.05, 3))],
        [obs(2, 0, None, emb(7)), obs(2, 1, None, emb(0, 0.05, 4))],
    ]
    groups = associate_move_in(views, AssociationParams())
    assert [[(o.view, o.mask_index) for o in g.observations] for g in groups] == [
        [(0, 0), (2, 1)], [(0, 1), (1, 0)], [(2, 0)]]


def test_move_out_observation_from_depth():
    H, W = 40, 50
    K = make_K(60.0, 60.0, 25.0, 20.0)
    w2c = np.eye(4)
    depth = np.full((H, W), 2.0, np.float32)
    mask = np.zeros((H, W), np.uint8)
    mask[10:30, 10:30] = 1
    kp = np.array([[15.5, 15.5], [40.5, 5.5], [20.2, 25.7]], np.float32)
    desc = np.eye(3, C, dtype=np.float32)
    fm = np.tile(emb(4)[:, None, None], (1, 10, 12))
    o = move_out_observation(2, 0, mask, depth, K, w2c, fm, kp, desc, AssociationParams())
    assert o.view == 2 and len(o.keypoints) == 2  # the keypoint outside the mask is gone
    np.testing.assert_allclose(o.points3d[:, 2], 2.0)
    np.testing.assert_allclose(o.points3d[0, :2], [(15.5 - 25) / 60 * 2, (15.5 - 20) / 60 * 2], atol=1e-6)
    np.testing.assert_allclose(o.embedding, emb(4), atol=1e-6)
    assert len(o.cloud) >= 0.98 * 400 - 1


def test_depth_consistent_drops_background_behind_a_spilling_mask():
    from gscd.change.associate import depth_consistent

    depth = np.full((60, 80), 5.0)  # background wall
    depth[20:40, 20:40] = 1.0 + np.linspace(0, 0.05, 20)[None, :]  # a slanted object in front
    mask = np.zeros((60, 80), bool)
    mask[18:42, 18:42] = True  # SAM mask spills two pixels onto the wall
    kept = depth_consistent(mask, depth, 3.0)
    assert kept[20:40, 20:40].all()
    assert not kept[mask & (depth > 2)].any()
    # A flat mask keeps every pixel (the MAD floor).
    flat = np.ones((60, 80))
    assert depth_consistent(mask, flat, 3.0).sum() == mask.sum()
