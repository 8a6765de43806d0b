"""COLMAP sparse model (``cameras``, ``images``, ``points3D``; binary or text) <-> `CameraSet`.

COLMAP uses OpenCV camera axes, world-to-camera poses and the +0.5 pixel-centre convention, so
K and w2c pass unchanged. pycolmap's ``Rotation3d.quat`` is (x, y, z, w); we go through the 3x4
``matrix()`` to avoid the quaternion order entirely.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet, check_rigid, make_K

MODEL_FILES = ("cameras", "images", "points3D")
# Undistorted pinhole models and models whose extra (distortion) parameters must be zero.
_PINHOLE = {"SIMPLE_PINHOLE": "f cx cy", "PINHOLE": "fx fy cx cy"}
_ZERO_EXTRA = {"SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}


def find_model(root: Path) -> Path | None:
    """The first folder among ``root/sparse/0``, ``root/sparse``, ``root/colmap``, ``root`` that
    holds a COLMAP model (all three files, ``.bin`` or ``.txt``), else None."""
    for d in (root / "sparse" / "0", root / "sparse", root / "colmap", root):
        for ext in (".bin", ".txt"):
            if all((d / f"{m}{ext}").is_file() for m in MODEL_FILES):
                return d
    return None


def intrinsics_of(camera, where: str) -> tuple[np.ndarray, np.ndarray]:
    """pycolmap Camera -> (K (3, 3), distortion (4,) k1 k2 p1 p2). ValueError for other models."""
    model = camera.model_name if hasattr(camera, "model_name") else str(camera.model)
    p = np.asarray(camera.params, np.float64)
    if model == "SIMPLE_PINHOLE" or model == "SIMPLE_RADIAL" or model == "RADIAL":
        K = make_K(p[0], p[0], p[1], p[2])
        extra = p[3:]
        dist = np.array([extra[0] if len(extra) > 0 else 0.0, extra[1] if len(extra) > 1 else 0.0, 0.0, 0.0])
    elif model == "PINHOLE" or model == "OPENCV":
        K = make_K(p[0], p[1], p[2], p[3])
        dist = np.zeros(4) if model == "PINHOLE" else p[4:8].copy()
    else:
        raise ValueError(
            f"{where}: camera {camera.camera_id} has model {model}; expected one of "
            f"{sorted([*_PINHOLE, *_ZERO_EXTRA])} (undistort the images first)"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: camera {camera.camera_id} has non-finite parameters {p.tolist()}")
    return K, dist


def read_model(model_dir: Path):
    """Load a pycolmap.Reconstruction from a folder; ValueError naming the folder on failure."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises its own C++ exception types
        raise ValueError(f"{model_dir}: cannot read the COLMAP model ({str(e).splitlines()[0][:200]})") from None


def cameras_from_reconstruction(rec, where: str = "COLMAP model") -> dict[str, dict]:
    """Reconstruction -> {image name: {K, width, height, distortion, w2c}} for registered images."""
    out = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        K, dist = intrinsics_of(cam, where)
        T = np.eye(4)
        T[:3, :] = np.asarray(image.cam_from_world().matrix(), np.float64)
        check_rigid(T, f"{where}: image {image.name!r} pose")
        if image.name in out:
            raise ValueError(f"{where}: duplicate image name {image.name!r}")
        out[image.name] = {"K": K, "width": int(cam.width), "height": int(cam.height), "distortion": dist, "w2c": T}
    return out


def points_from_reconstruction(rec) -> dict[str, np.ndarray]:
    """3D points: ``xyz`` (N, 3) float64, ``rgb`` (N, 3) uint8, ``error`` (N,), ``track_length`` (N,)."""
    pts = list(rec.points3D.values())
    return {
        "xyz": np.array([p.xyz for p in pts], np.float64).reshape(-1, 3),
        "rgb": np.array([p.color for p in pts], np.uint8).reshape(-1, 3),
        "error": np.array([p.error for p in pts], np.float64),
        "track_length": np.array([p.track.length() for p in pts], np.int64),
    }


def reconstruction_from_cameras(cams: CameraSet, points: np.ndarray | None = None):
    """CameraSet (posed frames) -> pycolmap.Reconstruction with one PINHOLE/OPENCV camera per
    distinct intrinsics; ``points`` (N, 3) optional world points (no tracks)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for i, name in enumerate(cams.names):
        if not cams.has_pose[i]:
            continue
        K, d = cams.K[i], cams.distortion[i]
        key = (int(cams.width[i]), int(cams.height[i]), *K[[0, 1, 0, 1], [0, 1, 2, 2]].tolist(), *d.tolist())
        if key not in cam_ids:
            cid = len(cam_ids) + 1
            params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
            model = "PINHOLE" if not np.any(d) else "OPENCV"
            if model == "OPENCV":
                params += d.tolist()
            cam = pycolmap.Camera.create_from_model_name(cid, model, float(K[0, 0]), key[0], key[1])
            cam.params = params
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cid
        image = pycolmap.Image(name=name, camera_id=cam_ids[key], image_id=i + 1)
        T = cams.w2c[i]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T[:3, :]))
    if points is not None:
        for p in np.asarray(points, np.float64).reshape(-1, 3):
            rec.add_point3D(p, pycolmap.Track(), np.zeros(3, np.uint8))
    return rec
