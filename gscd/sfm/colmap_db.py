"""Thin helpers around a pycolmap 4.x workspace: image folder, database, SIFT, matching.

A *workspace* is a scratch folder holding ``images/`` (PNG copies of the input frames, named
``<prefix>/<index:05d>.png``) and ``database.db`` (COLMAP's SQLite database). Everything here
takes and returns plain numpy arrays and pycolmap objects; nothing here knows about stages.

pycolmap 4.2.1 facts relied on (see ../shared/docs/field-notes.md): SIFT keypoints are stored
in the +0.5 pixel convention, the same as `gscd.cameras`, so intrinsics pass unchanged;
`Image.cam_from_world()` is a method returning world->camera; quaternions are xyzw.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet


@dataclass
class SiftConfig:
    """SIFT extraction and matching settings shared by `sfm` and `localize`."""

    max_num_features: int = 4096
    """Most SIFT features kept per image."""
    first_octave: int = -1
    """First SIFT octave; -1 upsamples once, which matters for small (<= 640 px) images."""
    peak_threshold: float = 0.0067
    """SIFT difference-of-Gaussian peak threshold (COLMAP's default). With `upsample` 320x240
    renders give ~1900 keypoints; 0.004 gave ~2400 and 1.7x the matching time for no gain."""
    max_ratio: float = 0.8
    """Lowe's ratio test threshold for matching."""
    num_threads: int = 1
    """CPU threads for extraction, matching and mapping (-1: all cores); more than one makes the
    matches, and so the points, vary from run to run."""
    upsample: float = 0.0
    """Extract SIFT on frames upsampled (bicubic) by this factor, keypoints scaled back to the
    frame's pixels; 0: auto, the smallest integer factor giving >= `upsample_min_side` px on the
    longer side. Measured on 320x240 renders: keypoint noise 0.37 -> 0.28 px at 2x (3x the
    extraction/matching time); at 160x120 it is what lets mapping start at all."""
    upsample_min_side: int = 640
    """Longer image side the auto `upsample` aims for (auto factors are capped at 4)."""


def upsample_factor(cfg: SiftConfig, width: int, height: int) -> int:
    """The integer feature-extraction upsampling factor for a ``width`` x ``height`` frame."""
    if cfg.upsample < 0 or (cfg.upsample and cfg.upsample != int(cfg.upsample)):
        raise ValueError(f"upsample: expected 0 (auto) or a positive integer factor, got {cfg.upsample}")
    if cfg.upsample:
        return int(cfg.upsample)
    # capped at 4: interpolation adds no detail, only time, beyond that
    return int(min(4, max(1, np.ceil(cfg.upsample_min_side / max(int(width), int(height))))))


def image_name(prefix: str, index: int) -> str:
    """Workspace-internal name of frame ``index`` of a stack (the scene's own names may contain
    characters COLMAP treats specially, so frames are renamed and mapped back by index)."""
    return f"{prefix}/{index:05d}.png"


def write_images(image_dir: Path, images, prefix: str, factor: int = 1) -> list[str]:
    """Write an image stack (N, H, W, 3) uint8 (array-like, e.g. zarr) as PNGs; return names.

    ``factor`` > 1 writes bicubic upsampled copies (for `extract` on small frames)."""
    import cv2

    n = len(images)
    names = []
    (image_dir / prefix).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.asarray(images[i])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images[{i}]: expected uint8 (H, W, 3), got {img.dtype} {img.shape}")
        name = image_name(prefix, i)
        if factor > 1:
            img = cv2.resize(img, (img.shape[1] * factor, img.shape[0] * factor), interpolation=cv2.INTER_CUBIC)
        if not cv2.imwrite(str(image_dir / name), img[..., ::-1]):
            raise OSError(f"could not write {image_dir / name}")
        names.append(name)
    return names


def write_upsampled(images, cams: CameraSet, image_dir: Path, prefix: str, cfg: SiftConfig) -> Path | None:
    """Write the upsampled copies `extract` runs SIFT on, in a folder next to ``image_dir``
    (returned); None when `upsample_factor` is 1."""
    f = upsample_factor(cfg, int(cams.width[0]), int(cams.height[0]))
    if f == 1:
        return None
    up_dir = Path(image_dir).parent / f"{Path(image_dir).name}_x{f}"
    write_images(up_dir, images, prefix, f)
    return up_dir


def intrinsics_known(cams: CameraSet) -> bool:
    """True when every frame has a usable pinhole K (finite, positive focal lengths)."""
    f = cams.K[:, [0, 1], [0, 1]]
    return bool(len(cams)) and bool(np.all(np.isfinite(cams.K)) and np.all(f > 0))


def _shared_K(cams: CameraSet) -> bool:
    return bool(
        np.allclose(cams.K, cams.K[0], rtol=0, atol=1e-9)
        and np.all(cams.width == cams.width[0])
        and np.all(cams.height == cams.height[0])
    )


def extract(
    database: Path,
    image_dir: Path,
    names: list[str],
    cams: CameraSet,
    known_intrinsics: bool,
    cfg: SiftConfig,
    existing_camera_id: int = -1,
    upsampled_dir: Path | None = None,
) -> None:
    """SIFT-extract ``names`` into ``database`` with the camera model the intrinsics allow.

    - ``existing_camera_id >= 0``: all images use that camera of the database (post images
      taken with the pre camera).
    - known intrinsics shared by all frames: one PINHOLE camera with ``cams.K[0]``.
    - known but differing: one PINHOLE camera per frame with its own K.
    - unknown: one shared SIMPLE_PINHOLE camera estimated by bundle adjustment (the focal
      length starts at COLMAP's 1.2 * max(W, H) guess; output stays undistorted).

    ``upsampled_dir``: a folder holding the same names written by `write_images` with
    ``factor = upsample_factor(cfg, W, H)``; SIFT runs there (None: on ``image_dir``).
    Keypoints and new cameras are scaled back to the frames' own pixels.
    """
    import pycolmap

    assert len(names) == len(cams), (len(names), len(cams))
    # Keypoints scale exactly by 1/f in the +0.5 convention (x_up = f x), so the database ends up
    # as if SIFT had run on the frames themselves, only with finer localisation.
    f = upsample_factor(cfg, int(cams.width[0]), int(cams.height[0])) if upsampled_dir is not None else 1
    if f > 1:
        cams = cams.subset(np.arange(len(cams)))
        K = cams.K.copy()
        K[:, :2, :] *= f
        cams.K, cams.width, cams.height = K, cams.width * f, cams.height * f
        image_dir = upsampled_dir
    reader = pycolmap.ImageReaderOptions()
    mode = pycolmap.CameraMode.SINGLE
    if existing_camera_id >= 0:
        if f > 1:  # the reader checks the frame size against the camera: scale it up meanwhile
            with pycolmap.Database.open(database) as db:
                cam = db.read_camera(existing_camera_id)
                cam.params = np.asarray(cam.params) * f
                cam.width, cam.height = cam.width * f, cam.height * f
                db.update_camera(cam)
        reader.existing_camera_id = int(existing_camera_id)
    elif known_intrinsics:
        reader.camera_model = "PINHOLE"
        K = cams.K[0]
        reader.camera_params = ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        if not _shared_K(cams):
            mode = pycolmap.CameraMode.PER_IMAGE
    else:
        reader.camera_model = "SIMPLE_PINHOLE"
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = cfg.num_threads
    opts.use_gpu = False
    opts.sift.max_num_features = cfg.max_num_features
    opts.sift.first_octave = cfg.first_octave
    opts.sift.peak_threshold = cfg.peak_threshold
    pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=mode, reader_options=reader,
        extraction_options=opts, device=pycolmap.Device.cpu,
    )
    if known_intrinsics and mode == pycolmap.CameraMode.PER_IMAGE and existing_camera_id < 0:
        # The reader gives every camera the first frame's parameters: set each frame's own K.
        with pycolmap.Database.open(database) as db:
            by_name = {im.name: im for im in db.read_all_images()}
            for i, name in enumerate(names):
                cam = db.read_camera(by_name[name].camera_id)
                K = cams.K[i]
                cam.width, cam.height = int(cams.width[i]), int(cams.height[i])
                cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
                db.update_camera(cam)
    if f > 1:
        _scale_back(database, names, 1.0 / f)


def _scale_back(database: Path, names: list[str], scale: float) -> None:
    import pycolmap

    with pycolmap.Database.open(database) as db:
        images = [db.read_image_with_name(n) for n in names]
        for im in images:
            kp = np.asarray(db.read_keypoints(im.image_id), np.float32)
            db.update_keypoints(im.image_id, kp * np.float32(scale))  # x, y and the affine shape
        for cam_id in sorted({im.camera_id for im in images}):
            cam = db.read_camera(cam_id)
            w, h = round(cam.width * scale), round(cam.height * scale)
            cam.params = np.asarray(cam.params) * scale  # focal lengths and principal point
            cam.width, cam.height = w, h
            db.update_camera(cam)


def keypoint_counts(database: Path, names: list[str]) -> np.ndarray:
    """(N,) number of SIFT keypoints per image name."""
    import pycolmap

    with pycolmap.Database.open(database) as db:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        return np.array([db.num_keypoints_for_image(by_name[n]) for n in names], np.int64)


def _matching_options(cfg: SiftConfig):
    import pycolmap

    m = pycolmap.FeatureMatchingOptions()
    m.num_threads = cfg.num_threads
    m.use_gpu = False
    m.sift.max_ratio = cfg.max_ratio
    v = pycolmap.TwoViewGeometryOptions()
    v.ransac.random_seed = 0
    return m, v


def match(database: Path, method: str, cfg: SiftConfig, overlap: int = 15) -> None:
    """Match all images of ``database``: 'exhaustive' (every pair) or 'sequential' (each image
    with its next ``overlap`` neighbours in name order, plus quadratic look-ahead)."""
    import pycolmap

    m, v = _matching_options(cfg)
    if method == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=m, verification_options=v, device=pycolmap.Device.cpu)
    elif method == "sequential":
        p = pycolmap.SequentialPairingOptions()
        p.overlap = int(overlap)
        p.quadratic_overlap = True
        p.loop_detection = False  # needs a vocabulary tree file, which we cannot download
        pycolmap.match_sequential(
            database, matching_options=m, pairing_options=p, verification_options=v, device=pycolmap.Device.cpu
        )
    else:
        raise ValueError(f"matcher: expected 'exhaustive' or 'sequential', got {method!r}")


def match_pairs(database: Path, pairs: list[tuple[str, str]], pair_file: Path, cfg: SiftConfig) -> None:
    """Match and geometrically verify the listed image-name pairs."""
    import pycolmap

    pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    m, v = _matching_options(cfg)
    p = pycolmap.ImportedPairingOptions()
    p.match_list_path = str(pair_file)
    pycolmap.match_image_pairs(
        database, matching_options=m, pairing_options=p, verification_options=v, device=pycolmap.Device.cpu
    )


def drop_matches(database: Path) -> None:
    """Remove raw and verified matches (kept artifacts need only keypoints and descriptors)."""
    import sqlite3

    import pycolmap

    with pycolmap.Database.open(database) as db:
        db.clear_matches()
        db.clear_two_view_geometries()
    con = sqlite3.connect(database)
    con.execute("VACUUM")
    con.close()
