"""gscd.change.seen_before on a textured plane seen by known cameras."""

import numpy as np

from gscd.cameras import make_K
from gscd.change.change2d import blur
from gscd.change.seen_before import seen_before

W, H, F, Z = 80, 60, 60.0, 2.0
K = make_K(F, F, W / 2, H / 2)


def _w2c(cx: float, cy: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [-cx, -cy, 0.0]  # looking down +z, no turn
    return T


def _texture(x, y):
    return np.stack([127 + 100 * np.sin(9 * x), 127 + 100 * np.cos(7 * y), 127 + 80 * np.sin(5 * (x + y))], -1)


def _image(cx: float, cy: float = 0.0) -> np.ndarray:
    """The plane z = Z seen from (cx, cy, 0)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return _texture(cx + (u - W / 2) / F * Z, cy + (v - H / 2) / F * Z).astype(np.float32)


def _check(mask, capture, render, pre_centres, **kw):
    pre_w2cs = np.stack([_w2c(*c) for c in pre_centres])
    pre = [blur(_image(*c).astype(np.uint8)).astype(np.float32) for c in pre_centres]
    return seen_before(mask, blur(capture.astype(np.uint8)), blur(render.astype(np.uint8)), np.full((H, W), Z), K,
                       _w2c(0.0), np.repeat(K[None], len(pre), 0), pre_w2cs, (W, H), lambda j: pre[j], **kw)


MASK = np.zeros((H, W), bool)
MASK[20:40, 30:50] = True
PRE = [(0.1, 0.0), (-0.1, 0.05), (0.0, -0.1), (0.3, 0.2)]


def test_a_region_the_model_renders_wrong_agrees_with_the_old_photos():
    capture = _image(0.0)
    render = capture.copy()
    render[MASK] = 90.0  # the model smears the texture there
    sb = _check(MASK, capture, render, PRE)
    assert sb.seen_fraction == 1.0
    assert sb.agreement_ratio < 0.2, sb
    assert sorted(sb.views) == [0, 1, 2]  # the three nearest that see the mask


def test_a_new_object_disagrees_with_the_old_photos_as_with_the_render():
    render = _image(0.0)
    capture = render.copy()
    capture[MASK] = (200.0, 30.0, 30.0)  # something red stands there now
    sb = _check(MASK, capture, render, PRE)
    assert 0.8 < sb.agreement_ratio < 1.25, sb


def test_a_place_no_pre_change_capture_saw_is_unseen():
    render = _image(0.0)
    capture = render.copy()
    capture[MASK] = 30.0
    # Pre-change cameras 2 m to the left see x in [-3.3, -0.7] on the plane, the mask x in +-0.32.
    sb = _check(MASK, capture, render, [(-2.0, 0.0), (-2.0, 0.3)])
    assert sb.seen_fraction == 0.0 and np.isnan(sb.agreement_ratio) and sb.views == []
    half = _check(MASK, capture, render, [(4 / 3, 0.0)])  # it sees x >= 0, the mask x in +-0.32
    assert 0.3 < half.seen_fraction < 0.7 and np.isnan(half.agreement_ratio)
