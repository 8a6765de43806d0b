"""Re-prompting of changed pixels that the first box prompts left unexplained (change2d)."""

import numpy as np
import torch

from gscd.change import change2d as c2
from gscd.models.segmenter import Segmenter

torch.set_num_threads(1)
H, W = 120, 160
GRAY = (90, 90, 90)


class _ColourSegmenter(Segmenter):
    """A toy segmenter for flat-coloured scenes: the embedding is the image colour, as coarse as
    SAM's (64 cells over the long side padded to 1024 px: 10 cells across 160 px); a box prompt returns the uniform-colour region (not the background) with the most
    pixels inside the box, with score 0.99, or nothing (score 0)."""

    name = "colour"

    def embed(self, image):
        h, w = self._valid_cells(*image.shape[:2])
        small = torch.nn.functional.interpolate(torch.from_numpy(image).permute(2, 0, 1)[None].float(),
                                                (round(h), round(w)), mode="area")[0]
        emb = torch.zeros(256, 64, 64)
        emb[:3, :small.shape[1], :small.shape[2]] = small / 255.0
        emb[3] = 0.2
        return emb

    def _valid_cells(self, H, W):
        return 64.0 * H / max(H, W), 64.0 * W / max(H, W)

    def _decode(self, embedding, boxes, H, W):  # unused: segment is overridden
        raise NotImplementedError

    def _decode_points(self, embedding, points, labels, H, W):  # no point answers: no candidates
        return torch.full((len(points), 3, H, W), -1.0), torch.zeros(len(points), 3)

    def segment(self, image, boxes, embedding=None):
        masks, scores = np.zeros((len(boxes), H, W), bool), np.zeros(len(boxes), np.float32)
        cols = np.unique(image.reshape(-1, 3), axis=0)
        for k, (x1, y1, x2, y2) in enumerate(np.asarray(boxes, int)):
            best, n_best = None, 0
            for c in cols:
                if tuple(c) == GRAY:
                    continue
                m = np.all(image == c, -1)
                n = m[y1:y2, x1:x2].sum()
                if n > n_best:
                    best, n_best = m, n
            if best is not None:
                masks[k], scores[k] = best, 0.99
        return masks, scores


def _scene():
    render = np.full((H, W, 3), GRAY, np.uint8)
    capture = render.copy()
    capture[40:70, 40:70] = (220, 40, 40)    # a red object arrived, and a smaller green one
    capture[42:68, 73:105] = (40, 200, 40)   # 3 px away: the coarse change is one blob
    return render, capture


def _one_blob(monkeypatch):
    """The change mask the coarse embeddings of real segmenters give two close objects: one blob
    around both (a toy colour embedding keeps them apart, so the blob is given)."""
    blob = np.zeros((H, W), bool)
    blob[38:72, 38:107] = True
    monkeypatch.setattr(c2, "otsu_change_mask", lambda sim, valid, ceiling: (blob & valid, 0.5))


def test_one_prompt_per_blob_misses_the_second_object(monkeypatch):
    _one_blob(monkeypatch)
    r = c2.detect_changes(*_scene(), _ColourSegmenter(), None, c2.Change2dParams(prealign=False, reprompt_rounds=0))
    assert len(r.boxes) == 1 and len(r.move_in_masks) == 1
    assert r.move_in_masks[0][50, 50] and not r.move_in_masks[0][50, 90]


def test_reprompting_finds_the_object_the_first_box_missed(monkeypatch):
    _one_blob(monkeypatch)
    p = c2.Change2dParams(prealign=False, reprompt_rounds=2)
    r = c2.detect_changes(*_scene(), _ColourSegmenter(), None, p)
    assert r.stats["n_reprompt_boxes"] == 1  # the second round finds nothing new: no repeats
    assert len(r.boxes) == 2 and len(r.move_in_masks) == 2 and len(r.move_out_masks) == 0
    red, green = sorted(r.move_in_masks, key=lambda m: -m.sum())
    assert red.sum() == 30 * 30 and green.sum() == 26 * 32
    assert green[50, 90] and not green[50, 50]
    assert list(r.move_in_box) == [0, 1]


def test_residual_drops_the_blur_halo_of_an_explained_object():
    change = np.zeros((H, W), bool)
    change[36:74, 46:84] = True                     # the blurred change around a 30 x 30 object
    explained = np.zeros((H, W), bool)
    explained[40:70, 50:80] = True
    assert not c2.residual_changes(change, explained, 5).any()
    change[36:74, 84:110] = True                    # plus an unexplained neighbour
    res = c2.residual_changes(change, explained, 5)
    assert res[50, 95] and not res[50, 60]


class _TouchingSegmenter(_ColourSegmenter):
    """Toy segmenter that merges touching objects, as SAM does with look-alike neighbours: a box
    returns the connected non-background region with the most pixels in it (score 0.99). A
    point returns three candidates: a 3x3 patch (part, 0.85), the connected region of the same
    kind at the point, without the colour regions that hold a background point (object or
    group, 0.97), and the whole image (0.5)."""

    @staticmethod
    def _regions(image):
        import cv2
        fg = ~np.all(image == GRAY, -1)
        _, lab = cv2.connectedComponents(fg.astype(np.uint8), connectivity=4)
        return fg, lab

    def segment(self, image, boxes, embedding=None):
        fg, lab = self._regions(image)
        masks, scores = np.zeros((len(boxes), H, W), bool), np.zeros(len(boxes), np.float32)
        for k, (x1, y1, x2, y2) in enumerate(np.asarray(boxes, int)):
            ids, n = np.unique(lab[y1:y2, x1:x2][fg[y1:y2, x1:x2]], return_counts=True)
            if len(ids):
                masks[k], scores[k] = lab == ids[np.argmax(n)], 0.99
        return masks, scores

    def segment_points(self, image, points, labels=None, embedding=None):
        fg, lab = self._regions(image)
        pts = np.asarray(points, np.float32).reshape(len(points), -1, 2)
        labels = np.ones(pts.shape[:2]) if labels is None else np.asarray(labels)
        masks = np.zeros((len(pts), 3, H, W), bool)
        for k in range(len(pts)):
            x, y = pts[k, 0].astype(int)
            masks[k, 0, max(0, y - 1):y + 2, max(0, x - 1):x + 2] = True
            region = (lab == lab[y, x]) if fg[y, x] else ~fg
            for (bx, by), lbl in zip(pts[k, 1:].astype(int), labels[k, 1:]):
                if lbl == 0:
                    region &= ~np.all(image == image[by, bx], -1)
            masks[k, 1], masks[k, 2] = region, True
        return masks, np.tile(np.array([0.85, 0.97, 0.5], np.float32), (len(pts), 1))


def _arrival_beside_unchanged(monkeypatch, blob_x0=37):
    render = np.full((H, W, 3), GRAY, np.uint8)
    render[40:70, 40:70] = (40, 40, 220)      # a blue object that stays
    capture = render.copy()
    capture[40:70, 70:100] = (220, 40, 40)    # a red one arrives, touching it
    blob = np.zeros((H, W), bool)
    blob[37:73, blob_x0:103] = True           # the coarse change (from x 37: it spans both)
    monkeypatch.setattr(c2, "otsu_change_mask", lambda sim, valid, ceiling: (blob & valid, 0.5))
    return render, capture


def test_point_prompts_find_an_arrival_merged_with_an_unchanged_neighbour(monkeypatch):
    render, capture = _arrival_beside_unchanged(monkeypatch)
    seg = _TouchingSegmenter()
    red = np.zeros((H, W), bool)
    red[40:70, 70:100] = True
    # Boxes alone: the box's mask merges blue and red, half of it kept its colour: dropped.
    r = c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False, max_point_prompts=0))
    assert len(r.move_in_masks) == 0 and r.stats["dropped_color_in"] == 1
    # A point on the red object asks again with a background point on the blue one.
    r = c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False))
    assert len(r.move_in_masks) == 1 and (r.move_in_masks[0] == red).all()
    assert len(r.move_out_masks) == 0  # on the render the point is on the background
    assert len(r.points) >= 1 and red[int(r.points[0, 1]), int(r.points[0, 0])]
    assert r.move_in_box[0] == len(r.boxes)  # the first point prompt
    # Without the correction the point's candidates are the merged region or a 3x3 part.
    r = c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False, point_refinements=0))
    assert len(r.move_in_masks) == 0


class _BackgroundSegmenter(_ColourSegmenter):
    """`_ColourSegmenter` whose background is each image's most frequent colour (any exposure)."""

    def segment(self, image, boxes, embedding=None):
        cols, counts = np.unique(image.reshape(-1, 3), axis=0, return_counts=True)
        bg = tuple(int(x) for x in cols[counts.argmax()])
        masks, scores = np.zeros((len(boxes), H, W), bool), np.zeros(len(boxes), np.float32)
        for k, (x1, y1, x2, y2) in enumerate(np.asarray(boxes, int)):
            best, n_best = None, 0
            for c in cols:
                m = np.all(image == c, -1)
                n = m[y1:y2, x1:x2].sum()
                if tuple(int(x) for x in c) != bg and n > n_best:
                    best, n_best = m, n
            if best is not None:
                masks[k], scores[k] = best, 0.99
        return masks, scores


def test_surround_test_matches_exposures_first(monkeypatch):
    """A capture 1.3x brighter than the render differs all around an arrived object; the
    surround test compares after matching the exposures, so the object's mask stays."""
    from gscd.change.prompts import surround_change

    render = np.full((H, W, 3), GRAY, np.uint8)
    capture = np.full((H, W, 3), 117, np.uint8)  # 90 x 1.3
    capture[40:70, 40:70] = (220, 40, 40)
    blob = np.zeros((H, W), bool)
    blob[38:72, 38:72] = True
    monkeypatch.setattr(c2, "otsu_change_mask", lambda sim, valid, ceiling: (blob & valid, 0.5))
    p = c2.Change2dParams(prealign=False, reprompt_rounds=0, max_point_prompts=0, color_cue=None)
    r = c2.detect_changes(render, capture, _BackgroundSegmenter(), None, p)
    assert len(r.move_in_masks) == 1 and r.move_in_masks[0].sum() == 30 * 30
    assert r.stats["dropped_surround_in"] == 0
    mask = r.move_in_masks[0]
    none, every = np.zeros((H, W), bool), np.ones((H, W), bool)
    assert surround_change(c2.blur(capture), c2.blur(render), mask, none, every, 4, 12) > 20  # raw: dropped


def test_point_prompts_correct_a_candidate_that_spilled_outside_the_change(monkeypatch):
    render, capture = _arrival_beside_unchanged(monkeypatch, blob_x0=67)  # the change: the red one only
    seg = _TouchingSegmenter()
    red = np.zeros((H, W), bool)
    red[40:70, 70:100] = True
    # The point's confident candidate is blue + red: half of it outside the change, so it is
    # neither kept nor corrected, and the red object has no mask.
    r = c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False))
    assert len(r.move_in_masks) == 0 and len(r.points) >= 1
    # Corrected with a background point on the part that kept its colour (blue): red alone.
    r = c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False, point_refine_spilled=True))
    assert len(r.move_in_masks) == 1 and (r.move_in_masks[0] == red).all()
    assert len(r.move_out_masks) == 0


def test_point_seeds_and_point_masks_have_their_own_area_bounds(monkeypatch):
    # The change no box mask explains is the whole 36 x 66 blob (the box's mask merged blue and
    # red and was dropped); the point's mask is the red object, 900 px. A seed needs an
    # unexplained part of point_seed_min_area_frac H W, the kept mask point_min_area_frac H W.
    render, capture = _arrival_beside_unchanged(monkeypatch)
    seg = _TouchingSegmenter()
    red, blob = 900 / (H * W), 36 * 66 / (H * W)

    def run(**kw):
        return c2.detect_changes(render, capture, seg, None, c2.Change2dParams(prealign=False, **kw))

    r = run(point_min_area_frac=0.5 * red, point_seed_min_area_frac=0.5 * red)
    assert len(r.points) >= 1 and len(r.move_in_masks) == 1
    r = run(point_min_area_frac=0.5 * red, point_seed_min_area_frac=1.1 * blob)  # no part that large
    assert len(r.points) == 0 and len(r.move_in_masks) == 0
    r = run(point_min_area_frac=1.5 * red, point_seed_min_area_frac=0.5 * red)  # seeded, mask too small
    assert len(r.points) >= 1 and len(r.move_in_masks) == 0
    # None: the seed's bound is the mask's.
    assert len(run(point_min_area_frac=1.1 * blob, point_seed_min_area_frac=None).points) == 0
