"""`synthesize`: render a seeded tabletop change scene in the 3DGS-CD layout with exact ground truth.

Output folder (all paths relative to it):

- ``rgb/frame_%05d.png`` pre-change views; ``rgb_new/frame_%05d.png`` post-change views (even
  index = detection view, odd = evaluation view); ``masks_gt/frame_%05d.png`` (0/255) change
  masks of the evaluation views; ``transforms.json`` (nerfstudio: shared intrinsics, OpenGL
  camera-to-world per frame, ``train_filenames`` = pre + detection, ``val_filenames`` = evaluation).
- ``gt/objects.json``: scene metadata and per object id, name, shape, change type, ``T_pre``,
  ``T_post`` (4x4 object-to-world, null when absent) and ``dT = T_post @ inv(T_pre)`` (null
  unless present in both). ``gt/points_<id>.npy`` (N, 3) float64 surface samples in the object
  frame (world points: ``T @ p``).
- ``gt/pre/``, ``gt/post/``: ``depth_%05d.npy`` (H, W) float32 z-depth and ``ids_%05d.png``
  uint8 object ids (0 = room and table) of each pre / post frame; ``gt/post_in_pre/``: the same
  for the *pre-change* scene rendered at each post view (the move-out evidence).
- ``gt/move_out_%05d.png``, ``gt/move_in_%05d.png`` (0/255) at every post view: move-out =
  pixels whose visible pre-change surface belongs to a moved/removed object; move-in = pixels
  whose visible post-change surface belongs to a moved/inserted object; ``masks_gt`` = union.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from gscd.cameras import invert_rigid, make_K, project, w2c_to_opengl_c2w
from gscd.scene.synth import layout
from gscd.scene.synth.meshes import Box
from gscd.scene.synth.render import TinyRenderer
from gscd.scene.synth.textures import pattern_texture, tile_texture, value_noise, wood_texture

FOCAL_FACTOR = 1.0
"""fx = fy = FOCAL_FACTOR * width (53 degree horizontal field of view)."""
SUPERSAMPLE = 2
"""RGB is rendered at this many times the resolution and box-filtered (anti-aliasing)."""
N_SURFACE_POINTS = 4000


def _wall_texture(rng: np.random.Generator, tile: int) -> np.ndarray:
    """A 3x2 atlas of distinct wallpaper/floor tiles for the inward-facing room box."""
    rows = []
    for r in range(2):
        row = []
        for c in range(3):
            k = r * 3 + c
            if k == 5:  # face 5 = -z: the floor
                row.append(tile_texture(rng, tile, tile))
            elif k == 4:  # ceiling: low contrast noise
                n = value_noise(rng, tile, tile)[..., None]
                row.append((200 + 40 * n).astype(np.uint8).repeat(3, 2))
            else:
                row.append(pattern_texture(rng, tile, tile, n_shapes=300, scale=0.7))
        rows.append(np.concatenate(row, 1))
    # TinyRenderer reads texture row 0 at v = 1 (image rows run top-down, v bottom-up).
    return np.concatenate(rows[::-1], 0)


def _shape_json(shape) -> dict:
    if isinstance(shape, Box):
        return {"type": "box", "size": list(shape.size)}
    return {"type": "cylinder", "radius": shape.radius, "height": shape.height, "segments": shape.segments}


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = img[..., ::-1]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise OSError(f"{path}: could not write PNG")


def _changed_visible(K, w2c, objs, size, margin=0.08) -> bool:
    """All changed objects' centres (both states) project inside the image, in front."""
    W, H = size
    pts = [o.T_pre[:3, 3] for o in objs if o.change != "unchanged" and o.T_pre is not None]
    pts += [o.T_post[:3, 3] for o in objs if o.change != "unchanged" and o.T_post is not None]
    uv, z = project(np.array(pts), K, w2c)
    return bool(np.all(z > 0.2) and np.all((uv > [margin * W, margin * H]) & (uv < [(1 - margin) * W, (1 - margin) * H])))


def synthesize(
    out_dir,
    *,
    seed: int = 0,
    scenario: str = "mix",
    views_pre: int = 60,
    views_post: int = 8,
    size: tuple[int, int] = (320, 240),
) -> Path:
    """Render the synthetic scene into ``out_dir`` (created; must be empty or absent). Returns it.

    Args:
        seed: everything random (objects, placement, textures, cameras) follows it.
        scenario: ``mix`` (one moved, one removed, one inserted), ``swap``, ``multi_move``, ``insert_only``.
        views_pre: number of pre-change views (orbit around the table), >= 1.
        views_post: number of post-change views (even = detection, odd = evaluation), >= 1.
        size: (width, height) pixels, each >= 16.
    """
    W, H = (int(v) for v in size)
    if W < 16 or H < 16:
        raise ValueError(f"size: {W}x{H} is too small; expected width and height >= 16")
    if views_pre < 1 or views_post < 1:
        raise ValueError(f"views_pre/views_post: got {views_pre}/{views_post}; expected >= 1 each")
    if scenario not in layout.SCENARIOS:
        raise ValueError(f"scenario: {scenario!r} is not one of {list(layout.SCENARIOS)}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out}: output folder exists and is not empty")
    # Independent streams, so e.g. more pre views do not change the objects or their textures.
    rng_layout, rng_tex, rng_pre, rng_post, rng_pts = (np.random.default_rng([seed, k]) for k in range(5))
    objs = layout.layout_objects(rng_layout, scenario)
    K = make_K(FOCAL_FACTOR * W, FOCAL_FACTOR * W, W / 2, H / 2)
    ss = SUPERSAMPLE
    K_ss = make_K(K[0, 0] * ss, K[1, 1] * ss, K[0, 2] * ss, K[1, 2] * ss)  # exact in the +0.5 convention

    w2c_pre = layout.pre_orbit(rng_pre, views_pre)
    changed = [o for o in objs if o.change != "unchanged"]
    focus = np.mean([T[:3, 3] for o in changed for T in (o.T_pre, o.T_post) if T is not None], axis=0)
    w2c_post = []
    for j in range(views_post):
        for _try in range(100):
            cand = layout.post_views(rng_post, 1, focus)[0]
            if _changed_visible(K, cand, objs, (W, H)):
                break
        w2c_post.append(cand)
    w2c_post = np.stack(w2c_post)

    for sub in ("rgb", "rgb_new", "masks_gt", "gt/pre", "gt/post", "gt/post_in_pre"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="gscd_synth_tex_"))
    try:
        with TinyRenderer(tmp) as r:
            rx, ry, rz = layout.ROOM_SIZE
            room_T = np.eye(4)
            room_T[2, 3] = rz / 2
            r.add_body(Box((rx, ry, rz)).mesh(faces_inward=True), _wall_texture(rng_tex, 640), room_T)
            tx, ty, tt = layout.TABLE_SIZE
            top_T = np.eye(4)
            top_T[2, 3] = layout.TABLE_HEIGHT - tt / 2
            r.add_body(Box((tx, ty, tt)).mesh(), wood_texture(rng_tex, 1024, 1536), top_T)
            leg_h = layout.TABLE_HEIGHT - tt
            leg_tex = wood_texture(rng_tex, 256, 384)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    T = np.eye(4)
                    T[:3, 3] = [sx * (tx / 2 - 0.06), sy * (ty / 2 - 0.06), leg_h / 2]
                    r.add_body(Box((0.05, 0.05, leg_h)).mesh(), leg_tex, T)
            body_of = {}
            for o in objs:
                tex = pattern_texture(rng_tex, 512, 768, n_shapes=160, scale=1.2)
                body_of[o.id] = r.add_body(o.shape.mesh(), tex, o.T_pre)
            lut = {b: oid for oid, b in body_of.items()}

            def set_state(state: str) -> None:
                for o in objs:
                    r.set_pose(body_of[o.id], o.T_pre if state == "pre" else o.T_post)

            def shoot(w2c, with_rgb: bool):
                _, depth, seg = r.render(K, w2c, W, H)
                ids = np.zeros(seg.shape, np.uint8)
                for b, oid in lut.items():
                    ids[seg == b] = oid
                rgb = None
                if with_rgb:
                    big = r.render(K_ss, w2c, W * ss, H * ss)[0].astype(np.float32)
                    rgb = np.round(big.reshape(H, ss, W, ss, 3).mean((1, 3))).astype(np.uint8)
                return rgb, depth, ids

            set_state("pre")
            for i, w2c in enumerate(w2c_pre):
                rgb, depth, ids = shoot(w2c, True)
                _write_png(out / f"rgb/frame_{i:05d}.png", rgb)
                np.save(out / f"gt/pre/depth_{i:05d}.npy", depth)
                _write_png(out / f"gt/pre/ids_{i:05d}.png", ids)
            ids_in_pre = []
            for j, w2c in enumerate(w2c_post):
                _, depth, ids = shoot(w2c, False)
                ids_in_pre.append(ids)
                np.save(out / f"gt/post_in_pre/depth_{j:05d}.npy", depth)
                _write_png(out / f"gt/post_in_pre/ids_{j:05d}.png", ids)
            set_state("post")
            out_ids = [o.id for o in objs if o.change in ("moved", "removed")]
            in_ids = [o.id for o in objs if o.change in ("moved", "inserted")]
            for j, w2c in enumerate(w2c_post):
                rgb, depth, ids = shoot(w2c, True)
                _write_png(out / f"rgb_new/frame_{j:05d}.png", rgb)
                np.save(out / f"gt/post/depth_{j:05d}.npy", depth)
                _write_png(out / f"gt/post/ids_{j:05d}.png", ids)
                move_out = np.isin(ids_in_pre[j], out_ids)
                move_in = np.isin(ids, in_ids)
                _write_png(out / f"gt/move_out_{j:05d}.png", move_out.astype(np.uint8) * 255)
                _write_png(out / f"gt/move_in_{j:05d}.png", move_in.astype(np.uint8) * 255)
                if j % 2 == 1:
                    _write_png(out / f"masks_gt/frame_{j:05d}.png", (move_out | move_in).astype(np.uint8) * 255)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    frames = [{"file_path": f"rgb/frame_{i:05d}.png", "transform_matrix": w2c_to_opengl_c2w(T).tolist()} for i, T in enumerate(w2c_pre)]
    frames += [{"file_path": f"rgb_new/frame_{j:05d}.png", "transform_matrix": w2c_to_opengl_c2w(T).tolist()} for j, T in enumerate(w2c_post)]
    transforms = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "w": W, "h": H, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": frames,
        "train_filenames": [f["file_path"] for f in frames[:views_pre]]
        + [f"rgb_new/frame_{j:05d}.png" for j in range(0, views_post, 2)],
        "val_filenames": [f"rgb_new/frame_{j:05d}.png" for j in range(1, views_post, 2)],
    }
    (out / "transforms.json").write_text(json.dumps(transforms, indent=1) + "\n")

    obj_json = []
    for o in objs:
        pts = o.shape.sample_surface(N_SURFACE_POINTS, rng_pts)
        np.save(out / f"gt/points_{o.id}.npy", pts)
        dT = o.T_post @ invert_rigid(o.T_pre) if (o.T_pre is not None and o.T_post is not None) else None
        obj_json.append({
            "id": o.id, "name": o.name, "change": o.change, "shape": _shape_json(o.shape),
            "T_pre": None if o.T_pre is None else o.T_pre.tolist(),
            "T_post": None if o.T_post is None else o.T_post.tolist(),
            "dT": None if dT is None else dT.tolist(),
            "points": f"gt/points_{o.id}.npy",
        })
    meta = {
        "format": "gscd.synth", "version": 1,
        "params": {"seed": seed, "scenario": scenario, "views_pre": views_pre, "views_post": views_post, "width": W, "height": H},
        "units": "metres; world z up, floor at z = 0, table top at z = %g" % layout.TABLE_HEIGHT,
        "background_id": 0,
        "objects": obj_json,
    }
    (out / "gt/objects.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out
