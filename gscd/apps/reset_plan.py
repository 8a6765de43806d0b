"""Robot workspace-reset plan (paper VI.B): pick / place poses that undo each detected change.

Everything the change-detection stages produce lives in the *normalised* world frame of the
`sfm` stage (``X_norm = N X_in`` with ``N = norm_from_input``, a similarity ``s R (.) + t``;
gscd's own normalisation has ``R = I``: ``X_norm = s (X_in - c)``). A robot works in the
scene's *input* frame (the frame of the given camera poses, metres for the synthetic scenes),
so the plan is expressed there:

- a pose change ``dT_norm`` (``X_new = dT X_old``) becomes ``dT_in = N^-1 dT_norm N`` (rigid:
  the scale cancels);
- points and box centres map by ``N^-1``; lengths divide by ``s``.

Per object (``ObjectChange``):

- ``moved`` -> action ``"move_back"``: the **pick** pose grasps the object at its centroid at
  the *new* location with the grasp orientation (default top-down: gripper z axis along
  ``-up``); the **place** pose is the same grasp carried back by the inverse change,
  ``T_place = dT_in^-1 T_pick``. The gripper-to-object transform is constant while it holds the
  object, so the pick-to-place motion ``T_place T_pick^-1 = dT_in^-1`` returns every object
  point to where it was before the change.
- ``removed`` -> ``"missing"``: the object's old box (nothing to pick; a person must bring it back).
- ``inserted`` -> ``"extra"``: its box and a pick pose at its centroid (to clear it away).

Poses are 4x4 gripper-to-world matrices (X_world = T X_gripper), row-major in JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from gscd.cameras import invert_rigid

CLASSES = ("moved", "removed", "inserted")
ACTIONS = {"moved": "move_back", "removed": "missing", "inserted": "extra"}
PLAN_FORMAT = "gscd.reset_plan"
PLAN_VERSION = 1


@dataclass
class ResetPlanParams:
    grasp_rpy_deg: tuple[float, float, float] | None = None
    """Grasp orientation as roll, pitch, yaw in degrees (extrinsic x-y-z, gripper-to-world, in
    the input frame). None: a top-down grasp, the gripper z axis pointing along ``-up``."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The input frame's up direction (synthetic scenes and most robot bases: +z)."""
    grasp_yaw_deg: float = 0.0
    """Top-down grasp only: rotation of the gripper about the vertical, in degrees."""


@dataclass
class ObjectChange:
    """One detected change, in the normalised frame (the stages' outputs)."""

    id: int
    """Object id (the `id` column of `pair.objects`)."""
    cls: str
    """Change class: 'moved', 'removed' or 'inserted'."""
    points: np.ndarray
    """(M, 3) points of the object's 3D mask (e.g. occupied voxel nodes), in the frame the mask
    was built in: pre-change for moved/removed, post-change for inserted."""
    dT: np.ndarray | None = None
    """(4, 4) pose change X_new = dT X_old (moved objects only)."""


@dataclass
class Box:
    """An oriented 3D box in the input frame."""

    center: np.ndarray
    """(3,) centre."""
    size: np.ndarray
    """(3,) edge lengths along the box's own axes."""
    rotation: np.ndarray
    """(3, 3) box axes as columns (box-to-world rotation)."""

    def to_json(self) -> dict:
        return {"center": self.center.tolist(), "size": self.size.tolist(), "rotation": self.rotation.tolist()}


@dataclass
class PlanEntry:
    """One step of the reset plan (input frame)."""

    id: int
    cls: str
    action: str
    """'move_back' (moved), 'missing' (removed) or 'extra' (inserted)."""
    box: Box
    """The object's box where it is now (moved: new location; inserted: where it appeared;
    removed: where it was)."""
    box_target: Box | None
    """Moved objects: the box at the location to restore; None otherwise."""
    pick: np.ndarray | None
    """(4, 4) gripper pose to grasp the object at (moved, inserted); None for removed."""
    place: np.ndarray | None
    """(4, 4) gripper pose to release it at (moved); None otherwise."""
    dT: np.ndarray | None
    """(4, 4) the pose change in the input frame (moved); None otherwise."""

    @property
    def pick_to_place(self) -> np.ndarray | None:
        """(4, 4) the rigid motion the gripper applies to the held object: ``T_place T_pick^-1``."""
        if self.pick is None or self.place is None:
            return None
        return self.place @ invert_rigid(self.pick)


# ---- frames ------------------------------------------------------------------------------------
def norm_matrix(normalization: dict) -> np.ndarray:
    """The `sfm.normalization` json -> (4, 4) similarity ``N`` (X_norm = N X_in).

    Uses ``norm_from_input`` when given (checked against scale/center if both exist), else builds
    ``[[s I, -s c], [0, 1]]``. Raises ValueError naming the bad field.
    """
    if not isinstance(normalization, dict):
        raise ValueError(f"normalization: expected a dict with 'scale' and 'center', got {type(normalization).__name__}")
    N = None
    if normalization.get("norm_from_input") is not None:
        N = np.asarray(normalization["norm_from_input"], np.float64)
        if N.shape != (4, 4) or not np.all(np.isfinite(N)) or not np.allclose(N[3], [0, 0, 0, 1]):
            raise ValueError(f"normalization.norm_from_input: expected a finite 4x4 similarity, got {N.tolist()}")
        A = N[:3, :3]
        s = np.cbrt(np.linalg.det(A))
        if not s > 0 or not np.allclose(A @ A.T, s * s * np.eye(3), atol=1e-6 * s * s):
            raise ValueError("normalization.norm_from_input: the 3x3 block is not a positive scale times a rotation")
    if "scale" in normalization and "center" in normalization:
        try:
            s = float(normalization["scale"])
            c = np.asarray(normalization["center"], np.float64).reshape(3)
        except (TypeError, ValueError) as e:
            raise ValueError(f"normalization: 'scale' must be a number and 'center' 3 numbers ({e})") from None
        if not (np.isfinite(s) and s > 0 and np.all(np.isfinite(c))):
            raise ValueError(f"normalization: scale must be finite and > 0, center finite; got {s}, {c.tolist()}")
        built = np.eye(4)
        built[:3, :3] *= s
        built[:3, 3] = -s * c
        if N is None:
            N = built
        elif not np.allclose(N, built, rtol=1e-6, atol=1e-9 * max(1.0, s)):
            raise ValueError("normalization: norm_from_input disagrees with scale/center (X_norm = s (X_in - c))")
    if N is None:
        raise ValueError("normalization: needs 'norm_from_input' or both 'scale' and 'center'")
    return N


def _scale_of(N: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(N[:3, :3])))


def points_to_input(points: np.ndarray, N: np.ndarray) -> np.ndarray:
    """(M, 3) normalised points -> (M, 3) input-frame points (``N^-1 X``)."""
    Ni = np.linalg.inv(N)
    return np.asarray(points, np.float64) @ Ni[:3, :3].T + Ni[:3, 3]


def pose_change_to_input(dT_norm: np.ndarray, N: np.ndarray) -> np.ndarray:
    """(4, 4) pose change in the normalised frame -> the same change in the input frame,
    ``N^-1 dT N``; re-orthonormalised (SVD) so float noise of the scale leaves it rigid."""
    dT_norm = np.asarray(dT_norm, np.float64)
    if dT_norm.shape != (4, 4) or not np.all(np.isfinite(dT_norm)):
        raise ValueError(f"pose change: expected a finite 4x4 matrix, got shape {dT_norm.shape}")
    R = dT_norm[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError("pose change: the rotation block is not a proper rotation (|R R^T - I| > 1e-4)")
    out = np.linalg.inv(N) @ dT_norm @ N
    U, _, Vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = U @ Vt
    out[3] = [0, 0, 0, 1]
    return out


# ---- grasps ------------------------------------------------------------------------------------
def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Extrinsic x-y-z angles (radians) -> (3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def grasp_rotation(params: ResetPlanParams) -> np.ndarray:
    """(3, 3) gripper-to-world rotation of the grasp (input frame)."""
    if params.grasp_rpy_deg is not None:
        if len(params.grasp_rpy_deg) != 3:
            raise ValueError(f"grasp_rpy_deg: expected 3 angles, got {params.grasp_rpy_deg}")
        return rpy_to_matrix(*np.deg2rad(np.asarray(params.grasp_rpy_deg, np.float64)))
    up = np.asarray(params.up, np.float64).reshape(3)
    if not np.linalg.norm(up) > 0:
        raise ValueError(f"up: expected a non-zero vector, got {params.up}")
    z = -up / np.linalg.norm(up)  # approach: the gripper's z axis points down
    ref = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    yaw = np.deg2rad(params.grasp_yaw_deg)
    c, s = np.cos(yaw), np.sin(yaw)
    return R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # turn about the gripper's own z


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _box(points_in: np.ndarray, N: np.ndarray) -> Box:
    # Axis-aligned in the normalised frame, so its axes in the input frame are N's rotation^T.
    R_in = (N[:3, :3] / _scale_of(N)).T
    local = points_in @ R_in  # coordinates along the box axes
    lo, hi = local.min(0), local.max(0)
    return Box(R_in @ ((lo + hi) / 2), hi - lo, R_in)


def _moved_box(box: Box, dT: np.ndarray) -> Box:
    return Box(dT[:3, :3] @ box.center + dT[:3, 3], box.size.copy(), dT[:3, :3] @ box.rotation)


# ---- the plan ----------------------------------------------------------------------------------
def build_reset_plan(objects: Sequence[ObjectChange], normalization: dict,
                     params: ResetPlanParams = ResetPlanParams()) -> list[PlanEntry]:
    """The reset plan, one entry per object, in the order given (see the module docstring).

    Args:
        objects: K changes (normalised frame). normalization: the `sfm.normalization` json.
    Returns:
        K `PlanEntry` in the input frame.
    """
    N = norm_matrix(normalization)
    R_grasp = grasp_rotation(params)
    plan = []
    for o in objects:
        if o.cls not in CLASSES:
            raise ValueError(f"object {o.id}: class {o.cls!r}; expected one of {CLASSES}")
        pts = np.asarray(o.points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise ValueError(f"object {o.id}: points must be a non-empty finite (M, 3) array, got {pts.shape}")
        pts_in = points_to_input(pts, N)
        box = _box(pts_in, N)
        centroid = pts_in.mean(0)
        if o.cls == "moved":
            if o.dT is None:
                raise ValueError(f"object {o.id}: a moved object needs its pose change dT")
            dT_in = pose_change_to_input(o.dT, N)
            new_centroid = dT_in[:3, :3] @ centroid + dT_in[:3, 3]
            pick = _pose(R_grasp, new_centroid)
            place = invert_rigid(dT_in) @ pick
            plan.append(PlanEntry(o.id, o.cls, ACTIONS[o.cls], _moved_box(box, dT_in), box, pick, place, dT_in))
        elif o.cls == "inserted":
            plan.append(PlanEntry(o.id, o.cls, ACTIONS[o.cls], box, None, _pose(R_grasp, centroid), None, None))
        else:
            plan.append(PlanEntry(o.id, o.cls, ACTIONS[o.cls], box, None, None, None, None))
    return plan


def _mat(T):
    return None if T is None else np.asarray(T, np.float64).tolist()


def plan_to_json(plan: Sequence[PlanEntry], normalization: dict | None = None, scene: str = "") -> dict:
    """The plan as a JSON-serialisable dict a robot program reads (format ``gscd.reset_plan`` v1):
    ``{"format", "version", "frame": "input", "pose_convention", "scene", "normalization",
    "steps": [{"id", "class", "action", "box", "box_target", "pick", "place", "pick_to_place",
    "dT"}]}`` with 4x4 matrices as row-major nested lists (null where not applicable)."""
    steps = []
    for e in plan:
        steps.append({
            "id": int(e.id), "class": e.cls, "action": e.action, "box": e.box.to_json(),
            "box_target": None if e.box_target is None else e.box_target.to_json(),
            "pick": _mat(e.pick), "place": _mat(e.place), "pick_to_place": _mat(e.pick_to_place), "dT": _mat(e.dT),
        })
    return {
        "format": PLAN_FORMAT, "version": PLAN_VERSION, "frame": "input",
        "pose_convention": "4x4 gripper-to-world (X_world = T @ X_gripper), row-major; boxes: centre, "
                           "edge lengths, axes as rotation columns; dT: X_new = dT @ X_old",
        "scene": scene, "normalization": normalization or {}, "steps": steps,
    }


def plan_from_json(doc: dict) -> list[PlanEntry]:
    """Inverse of `plan_to_json` (for robot-side code and tests). Raises ValueError on a bad format."""
    if not isinstance(doc, dict) or doc.get("format") != PLAN_FORMAT:
        raise ValueError(f"reset plan: expected format {PLAN_FORMAT!r}, got {doc.get('format') if isinstance(doc, dict) else doc!r}")

    def box(b):
        return None if b is None else Box(np.asarray(b["center"], float), np.asarray(b["size"], float), np.asarray(b["rotation"], float))

    def mat(m):
        return None if m is None else np.asarray(m, np.float64).reshape(4, 4)

    return [PlanEntry(int(s["id"]), s["class"], s["action"], box(s["box"]), box(s["box_target"]),
                      mat(s["pick"]), mat(s["place"]), mat(s["dT"])) for s in doc["steps"]]


def plan_table(plan: Sequence[PlanEntry], normalization: dict | None = None, scene: str = ""):
    """The plan as a pyarrow table (schema metadata ``gscd.schema = gscd.reset_plan``, plus
    ``gscd.normalization`` (JSON) and ``gscd.scene`` so `plan_from_table` loses nothing).

    Columns: id int64, class, action string; box_center, box_size fixed_size_list<f64>[3],
    box_rotation [9]; target_center [3] / target_rotation [9] (null unless moved); pick, place,
    dT fixed_size_list<f64>[16] row-major (null where not applicable).
    """
    import pyarrow as pa

    def fixed(values, n):
        flat = [None if v is None else np.asarray(v, np.float64).reshape(n).tolist() for v in values]
        return pa.array(flat, pa.list_(pa.float64(), n))

    cols = {
        "id": pa.array([int(e.id) for e in plan], pa.int64()),
        "class": pa.array([e.cls for e in plan], pa.string()),
        "action": pa.array([e.action for e in plan], pa.string()),
        "box_center": fixed([e.box.center for e in plan], 3),
        "box_size": fixed([e.box.size for e in plan], 3),
        "box_rotation": fixed([e.box.rotation for e in plan], 9),
        "target_center": fixed([None if e.box_target is None else e.box_target.center for e in plan], 3),
        "target_rotation": fixed([None if e.box_target is None else e.box_target.rotation for e in plan], 9),
        "pick": fixed([e.pick for e in plan], 16),
        "place": fixed([e.place for e in plan], 16),
        "dT": fixed([e.dT for e in plan], 16),
    }
    meta = {"gscd.schema": PLAN_FORMAT, "gscd.schema_version": str(PLAN_VERSION),
            "gscd.normalization": json.dumps(normalization or {}), "gscd.scene": scene}
    return pa.table(cols, metadata=meta)


def plan_from_table(table) -> tuple[list[PlanEntry], dict, str]:
    """Inverse of `plan_table`: (entries, normalization, scene). Raises ValueError on a bad table."""
    meta = table.schema.metadata or {}
    if meta.get(b"gscd.schema") != PLAN_FORMAT.encode():
        raise ValueError(f"reset plan table: schema metadata gscd.schema is {meta.get(b'gscd.schema')!r}; expected {PLAN_FORMAT!r}")
    d = table.to_pydict()

    def arr(v, shape):
        return None if v is None else np.asarray(v, np.float64).reshape(shape)

    plan = []
    for i in range(table.num_rows):
        box = Box(arr(d["box_center"][i], 3), arr(d["box_size"][i], 3), arr(d["box_rotation"][i], (3, 3)))
        target = None if d["target_center"][i] is None else Box(arr(d["target_center"][i], 3), box.size.copy(),
                                                                  arr(d["target_rotation"][i], (3, 3)))
        plan.append(PlanEntry(d["id"][i], d["class"][i], d["action"][i], box, target, arr(d["pick"][i], (4, 4)),
                              arr(d["place"][i], (4, 4)), arr(d["dT"][i], (4, 4))))
    return plan, json.loads(meta.get(b"gscd.normalization", b"{}")), meta.get(b"gscd.scene", b"").decode()


def write_plan_json(doc: dict, path) -> Path:
    """Write a `plan_to_json` dict to ``path`` (indented, trailing newline)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path
