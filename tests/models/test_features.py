"""Matcher tests: XFeat+LighterGlue and ALIKED+LightGlue recover a known homography's
correspondences (keypoints in the +0.5 convention)."""

import cv2
import numpy as np
import pytest
import torch

from gscd.models.features import get_matcher

torch.set_num_threads(1)


def textured(H=240, W=320, seed=0):
    rng = np.random.default_rng(seed)
    img = (rng.random((H // 4, W // 4, 3)) * 255).astype(np.uint8)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        p = tuple(int(v) for v in rng.integers(0, [W, H]))
        cv2.circle(img, p, int(rng.integers(4, 20)), c, -1)
    return img


@pytest.mark.parametrize("name", ["xfeat_lighterglue", "aliked_lightglue"])
def test_matches_follow_known_homography(name):
    H, W = 240, 320
    img0 = textured(H, W)
    Hcv = np.array([[1.02, 0.03, 6.0], [-0.02, 0.99, -4.0], [1e-5, 2e-5, 1.0]])
    img1 = cv2.warpPerspective(img0, Hcv, (W, H))
    m = get_matcher(name)
    f0, f1 = m.extract(img0, 1024), m.extract(img1, 1024)
    assert 100 < len(f0.keypoints) <= 1024 and f0.keypoints.dtype == np.float32
    assert f0.keypoints.min() >= 0 and (f0.keypoints.max(0) <= [W, H]).all()
    matches, scores = m.match(f0, f1, (H, W), (H, W))
    assert matches.dtype == np.int64 and matches.shape[1] == 2 and len(scores) == len(matches)
    assert len(matches) > 100
    p0, p1 = f0.keypoints[matches[:, 0]], f1.keypoints[matches[:, 1]]
    # +0.5 convention: shift into OpenCV's integer-centre frame and back.
    q = cv2.perspectiveTransform((p0 - 0.5)[None].astype(np.float64), Hcv)[0] + 0.5
    err = np.linalg.norm(q - p1, axis=1)
    assert np.median(err) < 1.5 and (err < 3).mean() > 0.9


def test_unknown_matcher():
    with pytest.raises(ValueError, match="unknown name"):
        get_matcher("superpoint")
