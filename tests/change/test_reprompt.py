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
