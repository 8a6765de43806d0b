"""gscd.change.seen_before on a textured plane seen by known cameras."""

import cv2
import numpy as np

from gscd.cameras import backproject_depth, make_K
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
    surface = backproject_depth(np.full((H, W), Z), K, _w2c(0.0))
    return seen_before(mask, blur(capture.astype(np.uint8)), blur(render.astype(np.uint8)), surface,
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


def test_the_stage_check_drops_the_mask_the_old_photos_show_and_names_bad_inputs():
    import pytest

    from gscd.cameras import CameraSet
    from gscd.change.change2d import ChangeResult
    from gscd.engine import InputError
    from stages.change2d import Change2dStageParams, PreCaptureCheck

    n = len(PRE)
    cams = CameraSet([f"p{i}.png" for i in range(n)], [W] * n, [H] * n, np.repeat(K[None], n, 0),
                     np.stack([_w2c(*c) for c in PRE]), [True] * n)
    pre_images = np.stack([_image(*c).astype(np.uint8) for c in PRE])
    check = PreCaptureCheck(Change2dStageParams(), pre_images, cams.to_table())
    capture = _image(0.0).astype(np.uint8)
    render = capture.copy()
    render[MASK] = 90  # the model smears the texture there: not a change
    new = np.zeros((H, W), bool)
    new[5:15, 5:20] = True
    capture[new] = (200, 30, 30)  # and something new stands here
    r = ChangeResult(np.ones((H, W), np.float32), np.ones((H, W), bool), MASK | new, np.eye(3), np.zeros((0, 4)),
                     np.zeros((0, H, W), bool), np.zeros(0, np.float32), np.zeros(0, np.int64),
                     np.stack([MASK, new]), np.array([0.99, 0.98], np.float32), np.array([0, 1]),
                     stats={"n_move_out": 0, "n_move_in": 2})
    out = check.filter(r, render, capture, np.full((H, W), Z), K, _w2c(0.0))
    assert len(out.move_in_masks) == 1 and np.array_equal(out.move_in_masks[0], new)
    assert out.move_in_box.tolist() == [1] and out.stats["dropped_seen_before_in"] == 1
    assert out.stats["n_move_in"] == 1
    with pytest.raises(InputError, match="ingest.pre_images has 3 frames, sfm.cameras 4 rows"):
        PreCaptureCheck(Change2dStageParams(), pre_images[:3], cams.to_table())
    with pytest.raises(InputError, match=r"render_pre.depth has shape \(3, 60, 80\); expected \(4, 60, 80\)"):
        PreCaptureCheck(Change2dStageParams(), pre_images, cams.to_table(), np.zeros((3, H, W), np.float32))
    # With the pre-change depths (nothing in front of the plane) the same mask goes as with the
    # frustum test alone.
    frustum_only = check.filter(r, render, capture, np.full((H, W), Z), K, _w2c(0.0))
    check = PreCaptureCheck(Change2dStageParams(), pre_images, cams.to_table(), np.full((n, H, W), Z, np.float32))
    out = check.filter(r, render, capture, np.full((H, W), Z), K, _w2c(0.0))
    assert out.move_in_box.tolist() == frustum_only.move_in_box.tolist() == [1]



def test_the_stage_check_drops_a_mask_the_old_photos_show_three_quarters_as_well():
    """A capture part way from the old photos to the model's wrong render (agreement ratio
    0.67): the old photos explain it better than the render does, as on a patch the model
    lacks; dropped at the default 0.75 (true changes measured 0.88-1.1), kept at 0.5."""
    from gscd.cameras import CameraSet
    from gscd.change.change2d import ChangeResult
    from stages.change2d import Change2dStageParams, PreCaptureCheck

    n = len(PRE)
    cams = CameraSet([f"p{i}.png" for i in range(n)], [W] * n, [H] * n, np.repeat(K[None], n, 0),
                     np.stack([_w2c(*c) for c in PRE]), [True] * n)
    pre_images = np.stack([_image(*c).astype(np.uint8) for c in PRE])
    base = _image(0.0)
    render = base.copy()
    render[MASK] = 90.0
    capture = base.copy()
    capture[MASK] = 0.6 * base[MASK] + 0.4 * 90.0
    assert 0.55 < _check(MASK, capture, render, PRE).agreement_ratio < 0.72
    r = ChangeResult(np.ones((H, W), np.float32), np.ones((H, W), bool), MASK, np.eye(3), np.zeros((0, 4)),
                     np.zeros((0, H, W), bool), np.zeros(0, np.float32), np.zeros(0, np.int64),
                     MASK[None], np.array([0.99], np.float32), np.array([0]), stats={"n_move_out": 0, "n_move_in": 1})
    args = (render.astype(np.uint8), capture.astype(np.uint8), np.full((H, W), Z), K, _w2c(0.0))
    assert len(PreCaptureCheck(Change2dStageParams(), pre_images, cams.to_table()).filter(r, *args).move_in_masks) == 0
    kept = PreCaptureCheck(Change2dStageParams(max_pre_agreement=0.5), pre_images, cams.to_table()).filter(r, *args)
    assert len(kept.move_in_masks) == 1

def _hidden_in(centre, surface_points):
    """Pre-change capture at ``centre`` whose model has a red occluder at Z / 2 in front of the
    given points: (image, depth)."""
    from gscd.cameras import project

    img = _image(*centre)
    depth = np.full((H, W), Z)
    uv, _ = project(surface_points, K, _w2c(*centre))
    c, r = uv[:, 0].astype(int), uv[:, 1].astype(int)
    ok = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    hide = np.zeros((H, W), bool)
    hide[r[ok], c[ok]] = True
    hide = cv2.dilate(hide.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    img[hide] = (220.0, 20.0, 20.0)
    depth[hide] = Z / 2
    return img, depth


def test_captures_whose_model_hides_the_mask_do_not_count():
    surface = backproject_depth(np.full((H, W), Z), K, _w2c(0.0))
    points = surface[MASK]
    capture = _image(0.0)
    render = capture.copy()
    render[MASK] = 90.0  # the model lacks this patch: not a change
    near = [(0.1, 0.0), (-0.1, 0.05), (0.0, -0.1)]
    far = (0.3, 0.2)
    hidden = [_hidden_in(c, points) for c in near]
    pre = [blur(im.astype(np.uint8)).astype(np.float32) for im, _ in hidden + [(_image(*far), None)]]
    depths = [d for _, d in hidden] + [np.full((H, W), Z)]
    pre_w2cs = np.stack([_w2c(*c) for c in near + [far]])
    Ks = np.repeat(K[None], 4, 0)
    args = (MASK, blur(capture.astype(np.uint8)), blur(render.astype(np.uint8)), surface, _w2c(0.0), Ks, pre_w2cs,
            (W, H), lambda j: pre[j])
    blind = seen_before(*args)  # the nearest three show the occluder: the patch looks new
    assert sorted(blind.views) == [0, 1, 2] and blind.agreement_ratio > 0.5, blind
    sb = seen_before(*args, pre_depth=lambda j: depths[j])
    assert sb.views == [3] and sb.seen_fraction == 1.0 and sb.agreement_ratio < 0.2, sb
    # With the unhidden capture gone, no capture sees the patch: unseen.
    none = seen_before(*args[:5], Ks[:3], pre_w2cs[:3], (W, H), lambda j: pre[j], pre_depth=lambda j: depths[j])
    assert none.seen_fraction == 0.0 and np.isnan(none.agreement_ratio) and none.views == []


def test_captures_that_each_see_part_of_the_mask_compare_with_partial_view_fraction():
    """Two pre-change captures 1.2 m either side each see 0.7 of the mask (x within +-0.13 of
    its centre and beyond on their own side), together all of it: no capture reaches the 0.9 a
    comparison needs, and the ratio is NaN, unless ``partial_view_fraction`` lets both compare on
    what each sees."""
    sides = [(1.2, 0.0), (-1.2, 0.0)]
    render = _image(0.0)
    capture = render.copy()
    smeared = render.copy()
    smeared[MASK] = 90.0  # the model renders the patch wrong; the capture is as before
    plain = _check(MASK, capture, smeared, sides)
    assert plain.seen_fraction == 1.0 and np.isnan(plain.agreement_ratio) and plain.views == []
    wrong = _check(MASK, capture, smeared, sides, partial_view_fraction=0.5)
    assert wrong.agreement_ratio < 0.2 and sorted(wrong.views) == [0, 1], wrong
    new = render.copy()
    new[MASK] = (200.0, 30.0, 30.0)  # something red stands there now
    assert 0.8 < _check(MASK, new, render, sides, partial_view_fraction=0.5).agreement_ratio < 1.25
    assert np.isnan(_check(MASK, capture, smeared, sides, partial_view_fraction=0.8).agreement_ratio)
    # A capture that sees the whole mask is compared alone, as without the fraction.
    both = _check(MASK, capture, smeared, [*sides, (0.1, 0.0)], partial_view_fraction=0.5)
    assert both.views == [2]
