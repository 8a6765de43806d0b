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
# The hand-made observations here carry clouds but no masks or cameras: the cloud-distance cost
# (authors' code); the reprojection cost has its own tests below.
CLOUD = AssociationParams(cloud_distance="min_nn")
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
    _, every = associate_move_out(views, CLOUD)
    assert [t.views for t in every] == [[0], [1]]
    # Control: the same geometry with a similar embedding merges.
    views[1][0].embedding = emb(0, 0.05, 3)
    _, every = associate_move_out(views, CLOUD)
    assert [t.views for t in every] == [[0, 1]]


def test_far_mask_takes_the_new_object_column():
    # Similar embedding, but 1 m away with objects ~0.2 m across: the new-object cost wins.
    views = [[obs(0, 0, partial_box(A, HALF, 0, 1, 1), emb(0))], [obs(1, 0, partial_box(B, HALF, 0, 1, 2), emb(0))]]
    _, every = associate_move_out(views, CLOUD)
    assert [t.views for t in every] == [[0], [1]]


def test_more_templates_than_masks_and_empty_views():
    views = two_objects_views()[:3]
    views.insert(1, [])  # a view with no move-out mask
    views[2] = views[2][:1]  # view 2 (was 1) sees only one object
    kept, every = associate_move_out(views, CLOUD)
    assert len(every) == 2 and len(kept) == 2
    assert sorted(len(t.views) for t in kept) == [2, 3]


def test_single_view():
    kept, every = associate_move_out([two_objects_views()[0]], CLOUD)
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


# ----------------------------------------------------------------------------- reprojection cost

def box_corners(center, half):
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return np.asarray(center) + s * half


def visible_surface(center, half, eye, n=600, seed=0, bias=0.0, towards=None):
    """Points on the box faces turned towards ``eye``, each pulled ``bias`` of its distance
    towards the camera (the expected-depth bias of a model with faint floaters); with
    ``towards``, n / 2 more points strewn from the box into that point (a halo of blended depth
    bridging the gap to a neighbour)."""
    rng = np.random.default_rng(seed)
    pts = []
    for ax in range(3):
        for sg in (-1, 1):
            normal = np.zeros(3)
            normal[ax] = sg
            face_c = center + normal * half
            if np.dot(eye - face_c, normal) <= 0:
                continue
            p = rng.uniform(-1, 1, (n, 3)) * half + center
            p[:, ax] = face_c[ax]
            pts.append(p)
    p = np.concatenate(pts)
    if towards is not None:
        t = rng.uniform(0.3, 1.0, (n // 2, 1))
        p = np.concatenate([p, center + t * (np.asarray(towards) - center) + rng.normal(0, 0.005, (n // 2, 3))])
    return p + bias * (eye - p)


def box_mask(center, half, K, w2c, H, W):
    import cv2

    from gscd.cameras import project

    uv, _ = project(box_corners(center, half), K, w2c)
    m = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv - 0.5).astype(np.int32)), 1)
    return m.astype(bool)


def close_pair_views(bias=0.03, halo=False):
    """Two look-alike boxes 2 cm apart (5 cm wide) seen from three sides at 40 cm, each view's
    clouds biased 3 % towards its camera (and with a halo into the neighbour); views list the
    masks in varying order."""
    from gscd.cameras import look_at_w2c

    H, W = 96, 128
    K = make_K(120.0, 120.0, 64.0, 48.0)
    half = np.array([0.025, 0.025, 0.025])
    centers = [np.array([-0.035, 0.0, 0.025]), np.array([0.035, 0.0, 0.025])]
    eyes = [np.array([0.0, -0.4, 0.2]), np.array([0.3, -0.25, 0.25]), np.array([-0.3, -0.25, 0.2])]
    views = []
    for v, eye in enumerate(eyes):
        w2c = look_at_w2c(eye, [0.0, 0.0, 0.025])
        row = []
        for j, k in enumerate([0, 1] if v != 1 else [1, 0]):
            cloud = visible_surface(centers[k], half, eye, seed=10 * v + k, bias=bias,
                                    towards=centers[1 - k] if halo else None)
            row.append(MaskObservation(v, j, emb(0, 0.05, 10 * v + k), np.zeros((0, 2), np.float32),
                                       np.zeros((0, C), np.float32), cloud=cloud, points3d=np.zeros((0, 3)),
                                       mask=box_mask(centers[k], half, K, w2c, H, W), K=K, w2c=w2c))
        views.append(row)
    return views


def object_of(o):
    """Which box an observation is of (view 1 lists them the other way round)."""
    return o.mask_index if o.view != 1 else 1 - o.mask_index


@pytest.mark.parametrize("halo", [False, True])
def test_reprojection_cost_keeps_look_alike_neighbours_apart(halo):
    def boxes_per_template(mode):
        _, every = associate_move_out(close_pair_views(halo=halo), AssociationParams(cloud_distance=mode))
        return [(t.views, len({object_of(o) for o in t.observations})) for t in every]

    assert boxes_per_template("reprojection") == [([0, 1, 2], 1), ([0, 1, 2], 1)]
    if halo:  # the case is hard: both cloud distances (authors) mix the two boxes
        assert boxes_per_template("min_nn") != [([0, 1, 2], 1), ([0, 1, 2], 1)]
        assert boxes_per_template("hausdorff") != [([0, 1, 2], 1), ([0, 1, 2], 1)]


def test_reprojection_cost_new_object_and_no_evidence():
    from gscd.change.associate import Template, mask_overlap, reprojection_cost

    views = close_pair_views(bias=0.0)
    a0, b0 = views[0]
    a1 = views[1][1]
    t = Template([a0])
    assert reprojection_cost(t, a1, 20000) < 0.2  # the same box from another side
    assert reprojection_cost(t, views[1][0], 20000) > 0.7  # its neighbour
    far = MaskObservation(1, 2, emb(0), np.zeros((0, 2), np.float32), np.zeros((0, C), np.float32),
                          cloud=a1.cloud + [0.0, -5.0, 0.0], mask=np.roll(a1.mask, 50, axis=1), K=a1.K, w2c=a1.w2c)
    assert mask_overlap(far.cloud, a0) is None  # behind / outside view 0: no evidence
    assert reprojection_cost(t, far, 20000) > 0.9
    # A far-away look-alike takes the new-object column, the right box joins.
    _, every = associate_move_out([[a0], [a1, far]], AssociationParams())
    assert sorted((tuple(tt.views), len(tt.observations)) for tt in every) == [((0, 1), 2), ((1,), 1)]
    with pytest.raises(ValueError, match="no mask/camera"):
        mask_overlap(a0.cloud, MaskObservation(0, 0, emb(0), np.zeros((0, 2)), np.zeros((0, C))))


def _masks_over(points, K, w2c, H, W, cover=True):
    """(1, H, W) move-in mask: the pixels ``points`` land in, grown by 2 px (empty if not cover)."""
    from scipy.ndimage import binary_dilation

    from gscd.change.voxels import pixel_index

    m = np.zeros((H, W), bool)
    if cover:
        r, c, ok = pixel_index(points, K, w2c, W, H)
        m[r[ok], c[ok]] = True
        m = binary_dilation(m, iterations=2)
    return m[None]


def test_views_where_move_in_masks_cover_a_template_do_not_count():
    from gscd.cameras import look_at_w2c
    from gscd.change.associate import hidden_views

    H, W = 60, 80
    K = make_K(70.0, 70.0, 40.0, 30.0)
    spurious = [0.5, 1.0, 0.0]
    w2cs = [look_at_w2c([0.5 + 2 * np.cos(a), 1.0 + 2 * np.sin(a), 1.0], spurious) for a in (-2.0, -1.5, -1.0, -0.5)]
    views = two_objects_views()  # view 3's template (seen there alone) is 1 view of 4: dropped
    cloud = views[3][0].cloud
    params = AssociationParams(cloud_distance="min_nn", hidden_fraction=0.8)
    # Move-in masks over its place in views 0-2: a new object stands in front of it there.
    move_in = [(_masks_over(cloud, K, w, H, W, v < 3), K, w) for v, w in enumerate(w2cs)]
    kept, every = associate_move_out(views, params, move_in)
    assert hidden_views(every[2], move_in, 0.8) == [0, 1, 2]
    assert len(kept) == 3 and kept[2].views == [3]
    # Masks elsewhere (or none) leave every view able to show it: dropped as before.
    off = [(_masks_over(cloud + [0.3, 0, 0], K, w, H, W), K, w) for w in w2cs]
    assert hidden_views(every[2], off, 0.8) == []
    assert len(associate_move_out(views, params, off)[0]) == 2
    assert len(associate_move_out(views, CLOUD, move_in)[0]) == 2  # hidden_fraction None: authors' rule
    # Covered in its own view too: what a new object hides there (e.g. the table behind it).
    everywhere = [(_masks_over(cloud, K, w, H, W), K, w) for w in w2cs]
    assert hidden_views(every[2], everywhere, 0.8) == []
    assert len(associate_move_out(views, params, everywhere)[0]) == 2
