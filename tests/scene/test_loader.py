"""load_scene on good scenes of each format, and one clear ValueError per kind of bad scene."""

import json

import cv2
import numpy as np
import pytest

from gscd.cameras import CameraSet
from gscd.scene import load_scene
from gscd.scene.colmap import reconstruction_from_cameras


def _edit_transforms(root, fn):
    p = root / "transforms.json"
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))


def test_load_synthetic(tiny_scene):
    sc = load_scene(tiny_scene)
    assert sc.format == "transforms" and sc.intrinsics_known
    assert sc.pre_images.shape == (6, 60, 80, 3) and sc.pre_images.dtype == np.uint8
    assert sc.post_images.shape == (4, 60, 80, 3)
    assert sc.pre_cameras.split == ["pre"] * 6 and sc.post_cameras.split == ["det", "eval", "det", "eval"]
    assert sc.post_cameras.names[1] == "rgb_new/frame_00001.png"
    assert sc.gt_masks.shape == (2, 60, 80) and set(np.unique(sc.gt_masks)) <= {0, 1}
    assert sc.gt["objects"] and sc.config == {}
    assert np.all(sc.pre_cameras.has_pose)
    img = cv2.imread(str(tiny_scene / "rgb_new/frame_00002.png"))[..., ::-1]
    np.testing.assert_array_equal(sc.post_images[2], img)


def test_bare_folders(scene_copy):
    (scene_copy / "transforms.json").unlink()
    sc = load_scene(scene_copy)
    assert sc.format == "folders" and not sc.intrinsics_known
    assert not sc.pre_cameras.has_pose.any() and not sc.post_cameras.has_pose.any()
    assert sc.post_cameras.split == ["det", "eval", "det", "eval"]
    assert sc.pre_cameras.width[0] == 80 and sc.pre_cameras.K[0, 0, 2] == 40
    assert sc.gt_masks.shape == (2, 60, 80)


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_colmap_model(tiny_scene, scene_copy, fmt):
    ref = load_scene(tiny_scene)
    (scene_copy / "transforms.json").unlink()
    model = scene_copy / "sparse" / "0"
    model.mkdir(parents=True)
    # Only the pre frames are in the model, named relative to rgb/ as COLMAP usually has them.
    pre = ref.pre_cameras
    renamed = CameraSet([n.split("/")[1] for n in pre.names], pre.width, pre.height, pre.K, pre.w2c, pre.has_pose)
    rec = reconstruction_from_cameras(renamed, points=np.array([[0.0, 0.0, 0.8], [0.1, 0.0, 0.8]]))
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(model))
    sc = load_scene(scene_copy)
    assert sc.format == "colmap"
    assert sc.pre_cameras.names == pre.names and sc.pre_cameras.has_pose.all()
    np.testing.assert_allclose(sc.pre_cameras.w2c, pre.w2c, atol=1e-9)
    np.testing.assert_allclose(sc.pre_cameras.K, pre.K, atol=1e-9)
    assert not sc.post_cameras.has_pose.any()
    assert sc.points["xyz"].shape == (2, 3)


BAD = {
    "missing image": (lambda r: (r / "rgb/frame_00001.png").unlink(), "rgb/frame_00001.png: image file is missing"),
    "unreadable image": (lambda r: (r / "rgb_new/frame_00002.png").write_bytes(b"not a png"),
                         "rgb_new/frame_00002.png: cannot be read as an image"),
    "wrong size": (lambda r: cv2.imwrite(str(r / "rgb/frame_00003.png"), np.zeros((30, 40, 3), np.uint8)),
                   r"rgb/frame_00003.png: image is 40x30 but its intrinsics say 80x60"),
    "non-finite pose": (lambda r: _edit_transforms(r, lambda d: d["frames"][2]["transform_matrix"][0].__setitem__(1, float("nan"))),
                        r"transforms.json frames\[2\] \(rgb/frame_00002.png\) transform_matrix: matrix has non-finite"),
    "non-rigid pose": (lambda r: _edit_transforms(r, lambda d: d["frames"][0].__setitem__(
        "transform_matrix", (np.array(d["frames"][0]["transform_matrix"]) * [[2], [2], [2], [1]]).tolist())),
                       r"frames\[0\] \(rgb/frame_00000.png\) transform_matrix: rotation part is not a proper rotation"),
    "duplicate frame": (lambda r: _edit_transforms(r, lambda d: d["frames"].append(dict(d["frames"][1]))),
                        r"transforms.json: duplicate frame name 'rgb/frame_00001.png'"),
    "split names missing file": (lambda r: _edit_transforms(r, lambda d: d["val_filenames"].append("rgb_new/frame_00099.png")),
                                 r"transforms.json: val_filenames names 'rgb_new/frame_00099.png', which is not one of the frames"),
    "malformed json": (lambda r: (r / "transforms.json").write_text((r / "transforms.json").read_text()[:-40]),
                       r"transforms.json: malformed JSON"),
    "distortion": (lambda r: _edit_transforms(r, lambda d: d.__setitem__("k1", 0.05)),
                   r"transforms.json: frame 'rgb/frame_00000.png' has non-zero distortion"),
    "missing intrinsic": (lambda r: _edit_transforms(r, lambda d: d.pop("fl_y")),
                          r"transforms.json: field 'fl_y' must be a finite number"),
    "missing gt mask": (lambda r: (r / "masks_gt/frame_00003.png").unlink(),
                        r"masks_gt: no ground-truth mask for evaluation view 'rgb_new/frame_00003.png'"),
    "malformed configs.json": (lambda r: (r / "configs.json").write_text("{oops"), r"configs.json: malformed JSON"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scene(scene_copy, case):
    corrupt, message = BAD[case]
    corrupt(scene_copy)
    with pytest.raises(ValueError, match=message) as e:
        load_scene(scene_copy)
    assert "\n" not in str(e.value)


def test_missing_folder(tmp_path):
    with pytest.raises(ValueError, match="scene folder does not exist"):
        load_scene(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no transforms.json and no images"):
        load_scene(tmp_path / "empty")
