"""Known-answer tests of `gscd.change.foreign_points`: a merged move-out mask's extra object."""

import numpy as np

from gscd.cameras import make_K
from gscd.change.associate import MaskObservation, Template
from gscd.change.foreign_points import drop_foreign_points, foreign_points

W, H = 80, 60
K = make_K(60.0, 60.0, W / 2, H / 2)


def look_from(x: float) -> np.ndarray:
    """w2c of a camera at (x, 0, 0) looking along +z (no rotation)."""
    w2c = np.eye(4)
    w2c[0, 3] = -x
    return w2c


def project_mask(points, w2c) -> np.ndarray:
    m = np.zeros((H, W), bool)
    uv = (K @ (points @ w2c[:3, :3].T + w2c[:3, 3]).T).T
    u, v = (uv[:, 0] / uv[:, 2]).astype(int), (uv[:, 1] / uv[:, 2]).astype(int)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    m[v[ok], u[ok]] = True
    return m


def square(cx, z=2.0, half=0.1, n=15):
    """(n*n, 3) points of a square patch facing the cameras at depth z."""
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel() + cx, y.ravel(), np.full(x.size, z)], 1)


def test_foreign_points_seen_in_another_mask_only():
    w2c = look_from(0.0)
    a, b = square(-0.3), square(0.3)
    own, other = project_mask(a, w2c), project_mask(b, w2c)
    depth = np.full((H, W), 2.0)
    pts = np.concatenate([a, b, square(0.3, z=2.5)])  # the last patch is behind b: hidden
    f = foreign_points(pts, own, other[None], depth, K, w2c, 0.03)
    assert not f[:len(a)].any()
    assert f[len(a):len(a) + len(b)].all()
    assert not f[len(a) + len(b):].any()
    # No other masks in the view: nothing is foreign.
    assert not foreign_points(pts, own, np.zeros((0, H, W), bool), depth, K, w2c, 0.03).any()


def obs(view, j, cloud, mask, w2c):
    return MaskObservation(view, j, np.ones(4, np.float32), np.zeros((0, 2), np.float32), np.zeros((0, 4), np.float32),
                           cloud=cloud, points3d=np.zeros((0, 3)), mask=mask, K=K, w2c=w2c)


def test_merged_mask_loses_the_object_another_view_sees_apart():
    """View 0's mask merges objects A and B; view 1 sees them as two masks. The template of A
    (view 0's merged mask + view 1's A mask) keeps A's points only; a member whose cloud would
    nearly all go keeps it (min_keep)."""
    a, b = square(-0.3), square(0.3)
    w0, w1 = look_from(0.0), look_from(0.05)
    depth = [np.full((H, W), 2.0), np.full((H, W), 2.0)]
    merged = obs(0, 0, np.concatenate([a, b]), project_mask(np.concatenate([a, b]), w0), w0)
    a1 = obs(1, 0, a.copy(), project_mask(a, w1), w1)
    b1 = obs(1, 1, b.copy(), project_mask(b, w1), w1)
    views = [[merged], [a1, b1]]
    t, n = drop_foreign_points(Template([merged, a1]), views, depth, 0.03)
    assert n == len(b)
    np.testing.assert_allclose(t.observations[0].cloud, a)
    np.testing.assert_allclose(t.observations[1].cloud, a)  # view 0 has no other mask: A's own member stays
    assert len(merged.cloud) == len(a) + len(b)  # the input template is not changed
    # B's template built on the merged mask: A would be dropped, B stays.
    tb, nb = drop_foreign_points(Template([merged, b1]), views, depth, 0.03)
    assert nb == len(a) and len(tb.observations[0].cloud) == len(b)
    # If the other mask covered (nearly) the whole member, the member is kept as it was.
    _, n_all = drop_foreign_points(Template([merged, a1]), views, depth, 0.03, min_keep=0.6)
    assert n_all == 0
    # One view only: nothing to compare.
    t1, n1 = drop_foreign_points(Template([merged]), views, depth, 0.03)
    assert n1 == 0 and t1.observations[0] is merged
