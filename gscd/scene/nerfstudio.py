"""nerfstudio ``transforms.json`` <-> `CameraSet` (the 3DGS-CD dataset's camera file).

nerfstudio stores shared intrinsics ``fl_x fl_y cx cy w h`` (optionally per frame), distortion
``k1 k2 p1 p2`` and per frame ``file_path`` + ``transform_matrix`` = OpenGL camera-to-world.
Its principal point uses the same +0.5 pixel-centre convention as gscd, so K passes unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gscd.cameras import CameraSet, check_rigid, make_K, opengl_c2w_to_w2c, w2c_to_opengl_c2w

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


def read_json(path: Path) -> dict:
    """Parse a JSON object file; ValueError naming the file when unreadable or malformed."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot be read ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def normalize_name(file_path: str) -> str:
    """``./rgb/frame_00001.png`` -> ``rgb/frame_00001.png`` (POSIX, relative to the scene folder)."""
    p = Path(str(file_path).replace("\\", "/"))
    parts = [s for s in p.parts if s not in (".", "")]
    return "/".join(parts)


def _number(d: dict, key: str, where: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"{where}: field {key!r} must be a finite number, got {v!r}")
    return float(v)


def cameras_from_transforms(data: dict, where: str = "transforms.json") -> CameraSet:
    """Parsed transforms.json -> CameraSet over its ``frames`` (names normalised; split ``pre``
    for frames outside ``rgb_new/``, otherwise ``det``/``eval`` by ``val_filenames``).

    Raises ValueError naming ``where`` and the field for a missing/non-finite intrinsic, a
    non-rigid or non-finite pose, a duplicate frame or a split list naming no frame.
    Distortion is returned as read (the caller decides whether non-zero is acceptable).
    """
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{where}: field 'frames' must be a non-empty list")
    names, K, size, dist, w2c = [], [], [], [], []
    seen: set[str] = set()
    for i, f in enumerate(frames):
        fw = f"{where} frames[{i}]"
        if not isinstance(f, dict) or "file_path" not in f:
            raise ValueError(f"{fw}: expected an object with 'file_path'")
        name = normalize_name(f["file_path"])
        if name in seen:
            raise ValueError(f"{where}: duplicate frame name {name!r} (frames[{i}])")
        seen.add(name)
        src = {**data, **{k: f[k] for k in (*INTRINSIC_KEYS, *DISTORTION_KEYS) if k in f}}
        fx, fy, cx, cy, w, h = (_number(src, k, f"{fw} ({name})" if k in f else where) for k in INTRINSIC_KEYS)
        if w != int(w) or h != int(h) or w < 1 or h < 1:
            raise ValueError(f"{fw} ({name}): w/h must be positive integers, got {w}x{h}")
        dist.append([_number(src, k, where) if k in src else 0.0 for k in DISTORTION_KEYS])
        T = f.get("transform_matrix")
        try:
            T = np.asarray(T, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{fw} ({name}): transform_matrix is not a numeric 4x4 matrix") from None
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1]])
        check_rigid(T, f"{fw} ({name}) transform_matrix")
        names.append(name)
        K.append(make_K(fx, fy, cx, cy))
        size.append((int(w), int(h)))
        w2c.append(opengl_c2w_to_w2c(T))
    for key in ("train_filenames", "val_filenames"):
        if key in data:
            if not isinstance(data[key], list):
                raise ValueError(f"{where}: field {key!r} must be a list of file paths")
            for s in data[key]:
                if normalize_name(s) not in seen:
                    raise ValueError(f"{where}: {key} names {s!r}, which is not one of the frames")
    val = {normalize_name(s) for s in data.get("val_filenames", [])}
    split = ["pre" if not n.startswith("rgb_new/") else ("eval" if n in val else "det") for n in names]
    if "val_filenames" not in data:
        split = [s if s == "pre" else _split_by_index(n) for s, n in zip(split, names)]
    size = np.asarray(size)
    return CameraSet(names, size[:, 0], size[:, 1], np.stack(K), np.stack(w2c), np.ones(len(names), bool), split, np.asarray(dist))


def _split_by_index(name: str) -> str:
    """3DGS-CD convention without split lists: even frame number = detection, odd = evaluation."""
    digits = "".join(c for c in Path(name).stem if c.isdigit())
    if not digits:
        raise ValueError(f"{name}: cannot tell detection from evaluation view (no frame number, no val_filenames)")
    return "det" if int(digits) % 2 == 0 else "eval"


def transforms_from_cameras(cams: CameraSet) -> dict:
    """CameraSet (shared intrinsics, all posed) -> transforms.json dict (inverse of the above)."""
    if len(cams) == 0:
        raise ValueError("transforms_from_cameras: empty CameraSet")
    if not np.all(cams.has_pose):
        raise ValueError("transforms_from_cameras: every frame needs a pose")
    K0, w0, h0 = cams.K[0], int(cams.width[0]), int(cams.height[0])
    shared = np.allclose(cams.K, K0) and np.all(cams.width == w0) and np.all(cams.height == h0)
    out = {"camera_model": "OPENCV"}
    if shared:
        out.update(fl_x=float(K0[0, 0]), fl_y=float(K0[1, 1]), cx=float(K0[0, 2]), cy=float(K0[1, 2]), w=w0, h=h0)
        d = cams.distortion[0]
        out.update({k: float(v) for k, v in zip(DISTORTION_KEYS, d)})
    frames = []
    for i, name in enumerate(cams.names):
        f = {"file_path": name, "transform_matrix": w2c_to_opengl_c2w(cams.w2c[i]).tolist()}
        if not shared:
            K = cams.K[i]
            f.update(fl_x=float(K[0, 0]), fl_y=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                     w=int(cams.width[i]), h=int(cams.height[i]))
            f.update({k: float(v) for k, v in zip(DISTORTION_KEYS, cams.distortion[i])})
        frames.append(f)
    out["frames"] = frames
    out["train_filenames"] = [n for n, s in zip(cams.names, cams.split) if s in ("pre", "det")]
    out["val_filenames"] = [n for n, s in zip(cams.names, cams.split) if s == "eval"]
    return out
