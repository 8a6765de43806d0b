import numpy as np

from gscd.change.pairing import rotation
from gscd.change.support import beside_the_base


def _box_cloud(rng, n=3000, size=(0.16, 0.10, 0.09)):
    """Points on the four walls and the top of a box standing on z = 0, centred on the origin."""
    sx, sy, sz = size
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)
    P = np.zeros((n, 3))
    for f, (x, y) in enumerate([(0.5, None), (-0.5, None), (None, 0.5), (None, -0.5)]):
        m = face == f
        P[m, 0] = x * sx if x is not None else u[m] * sx
        P[m, 1] = y * sy if y is not None else u[m] * sy
        P[m, 2] = v[m] * sz
    m = face == 4
    P[m] = np.stack([u[m] * sx, rng.uniform(-0.5, 0.5, m.sum()) * sy, np.full(m.sum(), sz)], 1)
    return P


def _decal(rng, centre, radius, n=400):
    r, a = radius * np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    return np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), rng.normal(0, 1e-3, n)], 1)


def test_points_of_a_pattern_on_the_support_beside_an_object_are_flagged_and_its_foot_is_not():
    rng = np.random.default_rng(0)
    box = _box_cloud(rng)
    decal = _decal(rng, (0.08 + 0.06, 0.0), 0.04)  # 2 cm from the wall at its nearest
    # Any frame: the scene turned 30 deg about an oblique axis, up turned with it.
    R = rotation(np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5]), np.radians(30.0))
    cloud = np.concatenate([box, decal]) @ R.T + [0.3, -0.2, 1.1]
    flagged = beside_the_base(cloud, R @ [0.0, 0.0, 1.0])
    assert flagged[len(box):].all()
    assert not flagged[:len(box)].any()
    # ... though the box's foot (its lowest 15 %) is in the same height band: it lies under its walls.
    assert (box[:, 2] < 0.15 * 0.09).sum() > 50


def test_a_few_points_beside_the_base_that_hardly_widen_the_cloud_are_left():
    rng = np.random.default_rng(2)
    box = _box_cloud(rng)
    stray = _decal(rng, (0.08 + 0.013, 0.0), 0.002, n=10)  # widens the 16 cm plan by 1.5 cm: under 10 %
    cloud, up = np.concatenate([box, stray]), np.array([0.0, 0.0, 1.0])
    assert beside_the_base(cloud, up, min_widening=0.0)[len(box):].all()
    assert not beside_the_base(cloud, up).any()


def test_a_cloud_that_is_mostly_support_or_too_small_is_left_whole():
    rng = np.random.default_rng(1)
    patch = _decal(rng, (0.0, 0.0), 0.2, n=3000)
    bump = _box_cloud(rng, n=300, size=(0.03, 0.03, 0.05))
    cloud = np.concatenate([patch, bump])
    assert not beside_the_base(cloud, np.array([0.0, 0.0, 1.0])).any()
    assert not beside_the_base(cloud[:10], np.array([0.0, 0.0, 1.0])).any()
