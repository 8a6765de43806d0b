"""Known-answer tests of the 2D change-detection functions."""

import cv2
import numpy as np
import pytest
import torch

from gscd.change import change2d as c2

torch.set_num_threads(1)


def test_blur_kernel_size_odd():
    assert c2.blur_kernel_size(640) == 19  # int(19.2) = 19, odd already
    assert c2.blur_kernel_size(320) == 9
    assert c2.blur_kernel_size(400) == 13  # 12 -> 13
    assert c2.blur_kernel_size(10) == 1


def test_otsu_bimodal_recovers_changed_region():
    rng = np.random.default_rng(0)
    H, W = 120, 160
    sim = rng.normal(0.9, 0.02, (H, W)).astype(np.float32)
    truth = np.zeros((H, W), bool)
    truth[30:70, 50:110] = True
    sim[truth] = rng.normal(0.3, 0.05, truth.sum())
    valid = np.ones((H, W), bool)
    valid[:, :10] = False
    sim[:, :10] = -1.0  # the warp's empty border must not shift the threshold
    mask, t = c2.otsu_change_mask(sim, valid)
    assert 0.45 < t < 0.8
    assert (mask == (truth & valid)).all()
    # A ceiling below the changed values keeps nothing.
    mask2, t2 = c2.otsu_change_mask(sim, valid, ceiling=0.0)
    assert t2 == 0.0 and not mask2.any()


def test_similarity_map_cosine():
    a = torch.zeros(4, 3, 5)
    a[0] = 1
    b = a.clone()
    b[:, 1, 2] = torch.tensor([0.0, 2.0, 0, 0])  # orthogonal at one pixel
    b[:, 2, 4] = torch.tensor([-3.0, 0, 0, 0])  # opposite at another
    s = c2.similarity_map(a, b)
    assert s.shape == (3, 5) and s.dtype == np.float32
    assert s[0, 0] == pytest.approx(1) and s[1, 2] == pytest.approx(0) and s[2, 4] == pytest.approx(-1)


def test_color_cue_marks_a_recoloured_patch_not_blur():
    rng = np.random.default_rng(0)
    render = rng.integers(60, 200, (60, 80, 3)).astype(np.uint8)
    capture = render.copy()
    # A look-alike object in the same place with other colours: mean |dRGB| 60 inside.
    capture[20:40, 30:50] = np.clip(render[20:40, 30:50].astype(int) + [60, -60, 60], 0, 255)
    rb, cb = c2.blur(render), c2.blur(capture)
    valid = np.ones((60, 80), bool)
    cue = c2.color_cue_mask(rb, cb, valid, 20.0, 1)
    assert cue[24:36, 34:46].all() and not cue[:10].any() and not cue[:, :20].any()
    # Blur alone (a render softer than the photo) stays under the threshold.
    soft = c2.blur(cv2.GaussianBlur(render, (5, 5), 0))
    assert not c2.color_cue_mask(rb, soft, valid, 20.0, 1).any()
    valid[:, 40:] = False  # pixels the warp does not cover are never changed
    assert not c2.color_cue_mask(rb, cb, valid, 20.0, 3)[:, 40:].any()


def test_color_cue_ignores_another_exposure():
    rng = np.random.default_rng(1)
    render = rng.integers(40, 170, (60, 80, 3)).astype(np.uint8)
    capture = render.copy()
    capture[20:40, 30:50] = np.clip(render[20:40, 30:50].astype(int) + [60, -60, 60], 0, 255)
    # The whole capture brighter and warmer (auto exposure / white balance): gain 1.3, offset +10 in red.
    capture = np.clip(capture.astype(np.float32) * 1.3 + [10, 0, 0], 0, 255).astype(np.uint8)
    rb, cb = c2.blur(render), c2.blur(capture)
    valid = np.ones((60, 80), bool)
    raw = c2.color_cue_mask(rb, cb, valid, 20.0, 1, normalize=False)
    assert raw.mean() > 0.9  # without matching, everything looks changed
    cue = c2.color_cue_mask(rb, cb, valid, 20.0, 1)
    assert cue[24:36, 34:46].all() and cue.mean() < 0.15
    matched = c2.match_exposure(cb, rb, valid)
    assert np.abs(matched[:15].astype(int) - rb[:15]).mean() < 3.0  # 1.3x gain: within a few levels
    # An implausible gain (a black capture) leaves the image as it is.
    black = np.zeros_like(cb)
    assert np.array_equal(c2.match_exposure(black, rb, valid), black)


def test_contour_boxes_and_components():
    H, W = 100, 200
    m = np.zeros((H, W), bool)
    m[10:30, 20:60] = True  # 20 x 40 = 800 px
    m[50:90, 100:190] = True  # 40 x 90 = 3600 px
    m[0:3, 0:3] = True  # tiny: dropped
    boxes = c2.contour_boxes(m, 0.01)
    np.testing.assert_array_equal(boxes, [[100, 50, 190, 90], [20, 10, 60, 30]])
    parts = c2.split_components(m, 0.01)
    assert len(parts) == 2 and parts[0].sum() == 3600 and parts[1].sum() == 800
    assert (parts[1] == np.pad(np.ones((20, 40), bool), ((10, 70), (20, 140)))).all()
    assert c2.contour_boxes(np.zeros((H, W), bool)).shape == (0, 4)


def test_expand_and_transform_boxes():
    b = np.array([[10, 20, 30, 60]], np.float32)
    np.testing.assert_allclose(c2.expand_boxes(b, 0.1, 100, 100), [[8, 16, 32, 64]])
    np.testing.assert_allclose(c2.expand_boxes(b, 1.0, 70, 100), [[0, 0, 50, 70]])
    T = np.array([[1, 0, 5.0], [0, 1, -3.0], [0, 0, 1]])
    np.testing.assert_allclose(c2.transform_boxes(b, T, 100, 100), [[15, 17, 35, 57]])


class _StubMatcher:
    """Matches two images by SIFT (no learned weights) with the Matcher interface."""

    def __init__(self):
        self.sift = cv2.SIFT_create(2000)

    def extract(self, image, max_keypoints=2048):
        from gscd.models.features import Features

        kp, desc = self.sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
        pts = np.array([k.pt for k in kp], np.float32).reshape(-1, 2) + 0.5
        return Features(pts, desc.astype(np.float32), np.ones(len(pts), np.float32))

    def match(self, f0, f1, s0, s1):
        bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
        m = bf.match(f0.descriptors, f1.descriptors)
        return np.array([[x.queryIdx, x.trainIdx] for x in m], np.int64), np.ones(len(m), np.float32)


def _texture(H, W, seed=1):
    rng = np.random.default_rng(seed)
    img = cv2.resize((rng.random((H // 6, W // 6, 3)) * 255).astype(np.uint8), (W, H),
                     interpolation=cv2.INTER_CUBIC)
    for _ in range(60):
        cv2.circle(img, tuple(int(v) for v in rng.integers(0, [W, H])), int(rng.integers(3, 12)),
                   tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    return img


@pytest.mark.parametrize("matcher", ["sift", "xfeat_lighterglue"])
def test_prealign_recovers_known_warp(matcher):
    H, W = 240, 320
    render = _texture(H, W)
    # A known homography in the +0.5 convention: capture = render seen through H_cr^-1.
    H_rc = np.array([[0.98, 0.02, 7.0], [-0.015, 1.01, -5.0], [2e-5, -1e-5, 1.0]])  # render -> capture
    capture = cv2.warpPerspective(render, c2.UNSHIFT @ H_rc @ c2.SHIFT, (W, H))
    if matcher == "sift":
        m = _StubMatcher()
    else:
        from gscd.models.features import get_matcher

        m = get_matcher(matcher)
    warped, valid, Hm, n = c2.prealign_homography(capture, render, m, ransac_px=5)
    assert n > 50
    expect = np.linalg.inv(H_rc)
    pts = np.array([[0.5, 0.5, 1], [W - 0.5, H - 0.5, 1], [W / 2, H / 2, 1], [10, H - 20, 1]])
    got = pts @ Hm.T
    want = pts @ expect.T
    err = np.linalg.norm(got[:, :2] / got[:, 2:] - want[:, :2] / want[:, 2:], axis=1)
    assert err.max() < 1.0
    inner = valid.copy()
    inner = cv2.erode(inner.astype(np.uint8), np.ones((5, 5))).astype(bool)
    diff = np.abs(warped.astype(int) - render.astype(int)).mean(-1)[inner]
    assert np.median(diff) < 12
    assert 0.85 < valid.mean() < 1.0  # the shifted border is invalid


class _Ctx:
    def progress(self, it, total=None, desc=""):
        return it

    def log(self, msg):
        pass


@pytest.mark.slow  # 13 s on a quiet machine, 40 s under load (4 MobileSAM embeddings)
def test_change2d_stage_finds_moved_object():
    """Real models through the change2d stage: a red disc moves; a move-out mask at its old spot
    (on the render), a move-in mask at the new one (on the capture), a consistent mask table."""
    from gscd.cameras import CameraSet
    from stages.change2d import Change2dStageParams, change2d

    H, W = 240, 320
    bg = cv2.GaussianBlur(_texture(H, W, seed=3), (0, 0), 1.0)
    yy, xx = np.mgrid[:H, :W] + 0.5
    old = (xx - 90) ** 2 + (yy - 120) ** 2 < 35 ** 2
    new = (xx - 230) ** 2 + (yy - 110) ** 2 < 35 ** 2
    render, capture = bg.copy(), bg.copy()
    render[old] = (220, 30, 30)
    capture[new] = (220, 30, 30)
    K = np.array([[300, 0, W / 2], [0, 300, H / 2], [0, 0, 1.0]])
    cams = CameraSet(["rgb_new/a.png", "rgb_new/b.png"], [W, W], [H, H], [K, K], [np.eye(4)] * 2,
                     [True, True], split=["eval", "det"])
    post = np.stack([bg, capture])
    # No pre-change captures here: their checks (min_pre_seen, max_pre_agreement) are off.
    out = change2d(_Ctx(), Change2dStageParams(min_pre_seen=None, max_pre_agreement=None), rgb=render[None],
                   depth=np.full((1, H, W), 2.0, np.float32), post_images=post, cameras=cams.to_table(),
                   pre_images=None, pre_cameras=None, pre_depth=None)
    assert out["similarity"].shape == (1, H, W) and out["change_mask"].dtype == np.uint8
    iou = lambda a, b: (a & b).sum() / max((a | b).sum(), 1)
    assert iou(out["change_mask"][0].astype(bool), old | new) > 0.5
    t = out["masks"].to_pydict()
    mo, mi = out["move_out"].astype(bool), out["move_in"].astype(bool)
    assert len(t["index"]) == len(mo) + len(mi) and len(mo) >= 1 and len(mi) >= 1
    assert set(t["frame"]) == {1} and all(s > 0.95 for s in t["score"])
    assert max(iou(m, old) for m in mo) > 0.85
    assert max(iou(m, new) for m in mi) > 0.85
    assert iou(mo.any(0) | mi.any(0), old | new) > 0.8
    for i, kind, x1, y1, x2, y2 in zip(t["index"], t["kind"], t["x1"], t["y1"], t["x2"], t["y2"]):
        ys, xs = np.nonzero((mo if kind == "move_out" else mi)[i])
        assert (x1, y1, x2, y2) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert out["boxes"].num_rows == out["stats"]["views"][0]["n_boxes"] >= 1


def test_render_post_depth_and_empty_pixels():
    """One opaque Gaussian in front of a det camera: its colour and depth in the centre; pixels
    with alpha ~ 0 get the image's maximum depth; only 'det' rows are rendered."""
    from gscd.cameras import CameraSet
    from gscd.splat.model import rgb_to_sh_dc
    from stages.render_post import RenderPostParams, render_post

    H, W = 48, 64
    K = np.array([[60, 0, W / 2], [0, 60, H / 2], [0, 0, 1.0]])
    w2c = np.eye(4)
    model = {
        "means": np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 3.0]], np.float32),
        "quats": np.array([[1.0, 0, 0, 0]] * 2, np.float32),
        "log_scales": np.log(np.array([[0.2, 0.2, 0.01], [0.05, 0.05, 0.05]], np.float32)),
        "logit_opacities": np.array([8.0, 8.0], np.float32),
        "sh": rgb_to_sh_dc(torch.tensor([[0.8, 0.2, 0.1], [0.1, 0.9, 0.1]])).numpy()[:, None, :].astype(np.float32),
    }
    cams = CameraSet(["a", "b"], [W, W], [H, H], [K, K], [w2c, w2c], [True, True], split=["eval", "det"])
    out = render_post(_Ctx(), RenderPostParams(backend="torch"), model, cams.to_table(), cams.to_table())
    rgb, depth, alpha = out["rgb"], out["depth"], out["alpha"]
    assert rgb.shape == (1, H, W, 3) and depth.shape == alpha.shape == (1, H, W)
    np.testing.assert_allclose(rgb[0, H // 2, W // 2], [204, 51, 26], atol=3)
    assert abs(depth[0, H // 2, W // 2] - 2.0) < 0.02 and alpha[0, H // 2, W // 2] > 0.99
    empty = alpha[0] < 1e-4
    assert empty[0, 0] and np.all(depth[0][empty] == depth[0][~empty].max())
    from gscd.engine import InputError

    with pytest.raises(InputError, match="render_post.depth_max_scale"):
        render_post(_Ctx(), RenderPostParams(backend="torch", depth_max_scale=0.0), model, cams.to_table(),
                    cams.to_table())


def test_render_pre_depth_of_every_posed_pre_change_view(monkeypatch):
    """The same opaque Gaussian seen from two posed pre-change cameras 2 and 3 units away: their
    depth there; an unposed camera's row stays 0; bad params and no pose are named."""
    from gscd.cameras import CameraSet
    from gscd.engine import InputError
    from gscd.splat.model import rgb_to_sh_dc
    from stages.render_pre import RenderPreParams, render_pre

    H, W = 48, 64
    K = np.array([[60, 0, W / 2], [0, 60, H / 2], [0, 0, 1.0]])
    model = {
        "means": np.array([[0.0, 0.0, 2.0]], np.float32), "quats": np.array([[1.0, 0, 0, 0]], np.float32),
        "log_scales": np.log(np.array([[0.3, 0.3, 0.01]], np.float32)), "logit_opacities": np.array([8.0], np.float32),
        "sh": rgb_to_sh_dc(torch.tensor([[0.5, 0.5, 0.5]])).numpy()[:, None, :].astype(np.float32),
    }
    back = np.eye(4)
    back[2, 3] = 1.0  # the camera 1 unit further back
    cams = CameraSet(["a", "b", "c"], [W] * 3, [H] * 3, [K] * 3, [np.eye(4), back, np.eye(4)], [True, True, False])
    depth = render_pre(_Ctx(), RenderPreParams(backend="torch", depth_max_scale=None), model, cams.to_table())["depth"]
    assert depth.shape == (3, H, W) and depth.dtype == np.float32
    assert abs(depth[0, H // 2, W // 2] - 2.0) < 0.02 and abs(depth[1, H // 2, W // 2] - 3.0) < 0.02
    assert not depth[2].any()
    import stages.render_pre

    monkeypatch.setattr(stages.render_pre, "CHUNK", 1)  # one view a step: the same maps
    again = render_pre(_Ctx(), RenderPreParams(backend="torch", depth_max_scale=None), model, cams.to_table())["depth"]
    assert np.array_equal(again, depth)
    with pytest.raises(InputError, match="render_pre.depth_cover_alpha"):
        render_pre(_Ctx(), RenderPreParams(depth_cover_alpha=1.0), model, cams.to_table())
    none = CameraSet(["a"], [W], [H], [K], [np.eye(4)], [False])
    with pytest.raises(InputError, match="no posed pre-change camera"):
        render_pre(_Ctx(), RenderPreParams(backend="torch"), model, none.to_table())


def test_color_change_separates_blur_from_a_real_change():
    """A mask over a surface that is only blurrier in the render scores ~0 once both images get
    the comparison blur; a mask where an object left scores its colour difference."""
    from gscd.change.change2d import blur, color_change

    rng = np.random.default_rng(0)
    H, W = 120, 160
    photo = np.full((H, W, 3), 90, np.uint8)
    photo[:, :, 1] = (60 + 40 * (np.arange(W) % 8 < 4))[None, :]  # fine stripes on the wall
    render = photo.copy()
    render[:, :80] = cv2.GaussianBlur(photo, (9, 9), 0)[:, :80]  # render blurry on the left half
    render[70:100, 100:130] = (200, 30, 30)  # an object the photo no longer shows
    render += rng.integers(0, 3, render.shape).astype(np.uint8)
    blurry = np.zeros((H, W), bool)
    blurry[20:60, 10:70] = True
    gone = np.zeros((H, W), bool)
    gone[72:98, 102:128] = True
    rb, pb = blur(render, 0.03), blur(photo, 0.03)
    assert color_change(rb, pb, blurry) < 5.0
    assert color_change(rb, pb, gone) > 50.0
    assert color_change(rb, pb, gone, valid=np.zeros((H, W), bool)) == 0.0


def test_color_change_fraction_rejects_a_partly_covered_object():
    """An unchanged object that a moved-in object now covers by 40 % is segmented whole; its
    median colour change passes, but not 70 % of its pixels changed. A removed object's
    whole mask changed and passes both tests."""
    from gscd.change.change2d import color_change

    H, W = 100, 100
    render = np.full((H, W, 3), 50, np.uint8)
    render[20:60, 10:40] = (200, 180, 40)  # object A (stays)
    render[20:60, 60:90] = (40, 180, 200)  # object B (removed)
    capture = render.copy()
    capture[20:60, 60:90] = 50  # B gone: the background shows
    capture[44:60, 10:40] = (180, 30, 160)  # A's lower 40 % hidden by a moved-in object
    a = np.zeros((H, W), bool)
    a[20:60, 10:40] = True
    b = np.zeros((H, W), bool)
    b[20:60, 60:90] = True
    assert color_change(render, capture, a, changed_fraction=0.3) > 90  # 40 % changed
    assert color_change(render, capture, a, changed_fraction=0.7) == 0.0
    assert color_change(render, capture, b, changed_fraction=0.7) > 90
    assert color_change(render, capture, b) == color_change(render, capture, b, changed_fraction=0.5)


def test_colour_test_keeps_look_alike_objects_that_traded_places():
    """Where two look-alike objects traded places, 40 % of a mask differs by only 9-11 (the
    blurred textures are close); the unchanged part of a partly covered object by 0-3. With the
    per-pixel threshold 8 the first passes and the second does not; at 12 for both (the rule
    before) the first was dropped too."""
    from gscd.change.change2d import Change2dParams
    from gscd.change.prompts import color_changed

    H, W = 60, 60
    rng = np.random.default_rng(0)
    render = np.full((H, W, 3), 100.0)
    mask = np.zeros((H, W), bool)
    mask[10:50, 10:50] = True
    close = rng.random((H, W)) < 0.4
    swap = render + np.where(close, rng.uniform(9, 11, (H, W)), rng.uniform(14, 30, (H, W)))[..., None]
    covered = render + np.where(close, rng.uniform(0, 3, (H, W)), rng.uniform(14, 30, (H, W)))[..., None]
    valid = np.ones((H, W), bool)
    p = Change2dParams()
    assert (p.min_color_change, p.min_pixel_change, p.min_changed_fraction) == (12.0, 8.0, 0.8)
    assert color_changed(render, swap, mask, valid, p)
    assert not color_changed(render, covered, mask, valid, p)
    before = Change2dParams(min_pixel_change=None, min_changed_fraction=0.7)
    assert not color_changed(render, swap, mask, valid, before)
    quiet = render + 6.0  # every pixel changed a little: fails the median test
    assert not color_changed(render, quiet, mask, valid, p)


def _surround_scene():
    """Render and capture (H, W) = (120, 160): a box left at (72:98, 22:48) on a surface the
    model renders right, and a 'change' at (40:60, 100:130) inside a patch the model renders
    wrong (its colours off by 40 out to 15 px around it), plus a true mask next to the box."""
    H, W = 120, 160
    capture = np.full((H, W, 3), 90, np.uint8)
    render = capture.copy()
    render[70:100, 20:50] = (200, 30, 30)  # the box the capture no longer shows
    render[25:75, 85:145] = (130, 130, 130)  # a badly reconstructed patch ...
    render[40:60, 100:130] = (20, 20, 20)  # ... with a blob that is not in the capture
    gone = np.zeros((H, W), bool)
    gone[70:100, 20:50] = True
    blob = np.zeros((H, W), bool)
    blob[40:60, 100:130] = True
    return render, capture, gone, blob


def test_surround_change_separates_a_change_from_a_badly_rendered_patch():
    from gscd.change.prompts import surround_change

    render, capture, gone, blob = _surround_scene()
    none, every = np.zeros(gone.shape, bool), np.ones(gone.shape, bool)
    assert surround_change(render, capture, gone, none, every, 4, 12) == 0.0
    assert surround_change(render, capture, blob, none, every, 4, 12) == 40.0
    # The other masks leave the ring: a mask inside the box's has the box all around it.
    inside = np.zeros(gone.shape, bool)
    inside[80:90, 30:40] = True
    assert surround_change(render, capture, inside, none, every, 1, 6) > 50
    assert surround_change(render, capture, inside, gone, every, 1, 6) == -1.0
    assert surround_change(render, capture, blob, none, none, 4, 12) == -1.0  # nothing valid


def test_unsteady_surrounds_drop_only_the_mask_on_a_badly_rendered_patch():
    from gscd.change.prompts import ColorRef, MaskParts

    render, capture, gone, blob = _surround_scene()
    H, W = gone.shape
    every = np.ones((H, W), bool)
    ref = ColorRef(render, capture, every, capture, render, every)
    stack = np.stack([gone, blob])
    parts = MaskParts(stack, np.array([0.99, 0.98], np.float32), np.array([0, 1]), stack[1:], np.array([0.97], np.float32),
                      np.array([1]), stack.any(0), blob, np.zeros(2, np.float32), np.zeros(2, np.float32), [0, 0])
    assert parts.drop_unsteady_surrounds(ref, np.eye(3), 4, 12, 3.0) == (1, 1)
    assert len(parts.out_m) == 1 and (parts.out_m[0] == gone).all() and list(parts.out_b) == [0]
    assert len(parts.in_m) == 0 and not parts.seen_in.any() and (parts.seen_out == gone).all()


def test_unsteady_surrounds_leave_out_the_other_masks_blur_halo():
    """A move-in mask inside another object's old place, 3 px from its corner: compared blurred,
    the old place's change spreads past its outline into the new mask's ring."""
    from gscd.change.change2d import blur, blur_kernel_size
    from gscd.change.prompts import ColorRef, MaskParts

    H, W = 120, 160
    capture = np.full((H, W, 3), 90, np.uint8)
    render = capture.copy()
    render[60:100, 20:60] = (200, 30, 30)  # the box that moved away
    capture[63:73, 23:33] = (30, 200, 30)  # the box that moved in, inside its old place
    gone, new = np.zeros((H, W), bool), np.zeros((H, W), bool)
    gone[60:100, 20:60], new[63:73, 23:33] = True, True
    k = blur_kernel_size(W, 0.03)
    assert k == 5
    rb, cb = blur(render, 0.03), blur(capture, 0.03)
    every = np.ones((H, W), bool)
    ref = ColorRef(rb, cb, every, cb, rb, every)
    for halo, dropped in ((False, (0, 1)), (True, (0, 0))):
        parts = MaskParts(gone[None], np.array([0.99], np.float32), np.array([0]), new[None],
                          np.array([0.97], np.float32), np.array([1]), gone, new, np.zeros(2, np.float32),
                          np.zeros(2, np.float32), [0, 0])
        assert parts.drop_unsteady_surrounds(ref, np.eye(3), k // 2, k // 2 + k - 1, 3.0, halo) == dropped
