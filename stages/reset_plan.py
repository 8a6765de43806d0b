"""Stage ``reset_plan``: the robot workspace-reset plan (paper VI.B) in the scene's input frame.

Inputs:

- `pair.objects` (classify's table after pairing): ``id``, ``class``, ``dT`` (16 floats, row-major) — `gscd.change.classify.objects_table`.
- `segment3d.grids`: arrays ``o<id>.grid`` (Nx, Ny, Nz) uint8 and ``o<id>.box`` (2, 3) per
  object with a 3D mask (read by `stages.segment3d.read_grids`); an object whose 3D
  segmentation failed has no keys and is left out of the plan (logged).
- `refine.objects` (optional): table ``id``, ``dT`` (16 floats) of the refined pose changes;
  absent -> the initial `classify` pose changes.
- `sfm.normalization`: ``{"scale", "center", "norm_from_input"}``.

Output: ``plan`` table (`gscd.apps.reset_plan.plan_table`, Parquet in the store);
``gscd artifact export SCENE:reset_plan plan.json`` writes the robot-readable JSON
(`gscd.apps.reset_plan.plan_to_json`), ``plan.parquet`` / ``plan.csv`` the table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, InputError, exporter, stage


def read_objects(table, what: str = "pair.objects") -> list[dict]:
    """-> [{"id": int, "cls": str, "dT": (4, 4) float64}] in table order."""
    missing = [c for c in ("id", "class", "dT") if c not in table.column_names]
    if missing:
        raise InputError(f"{what}: missing column(s) {missing}; expected id, class, dT")
    d = table.to_pydict()
    out = []
    for i, (oid, cls, dT) in enumerate(zip(d["id"], d["class"], d["dT"])):
        dT = np.asarray(dT, np.float64)
        if dT.size != 16:
            raise InputError(f"{what}: row {i} dT has {dT.size} values; expected 16 (row-major 4x4)")
        out.append({"id": int(oid), "cls": str(cls), "dT": dT.reshape(4, 4)})
    return out


def apply_refined(objects: list[dict], poses, what: str = "refine.objects") -> list[dict]:
    """Replace each object's dT by its refined one where ``poses`` (table id, dT) has a row."""
    if poses is None:
        return objects
    missing = [c for c in ("id", "dT") if c not in poses.column_names]
    if missing:
        raise InputError(f"{what}: missing column(s) {missing}; expected id, dT")
    d = poses.to_pydict()
    refined = {}
    for i, (oid, dT) in enumerate(zip(d["id"], d["dT"])):
        dT = np.asarray(dT, np.float64)
        if dT.size != 16:
            raise InputError(f"{what}: row {i} dT has {dT.size} values; expected 16 (row-major 4x4)")
        refined[int(oid)] = dT.reshape(4, 4)
    return [dict(o, dT=refined.get(o["id"], o["dT"])) for o in objects]


def read_object_grids(grids, objects: list[dict], what: str = "segment3d.grids") -> dict:
    """`segment3d.grids` (``o<id>.grid`` / ``o<id>.box``) -> {object id: VoxelGrid}."""
    from stages.segment3d import read_grids

    for o in objects:
        if f"o{o['id']}.grid" in grids and f"o{o['id']}.box" not in grids:
            raise InputError(f"{what}: o{o['id']}.grid has no matching 'o{o['id']}.box' (2, 3) array")
    try:
        return read_grids(grids, [o["id"] for o in objects])
    except ValueError as e:
        raise InputError(f"{what}: {e}") from None


@dataclass
class ResetPlanStageParams:
    grasp_rpy_deg: tuple[float, float, float] | None = None
    """Grasp orientation (roll, pitch, yaw degrees, extrinsic x-y-z, input frame); None: top-down."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The input frame's up direction (the top-down grasp approaches along -up)."""
    grasp_yaw_deg: float = 0.0
    """Top-down grasp: rotation of the gripper about the vertical, degrees."""


def plan_objects(objects: list[dict], grids: dict, log=lambda msg: None) -> list:
    """-> `gscd.apps.reset_plan.ObjectChange` per object that has a 3D mask (occupied nodes)."""
    from gscd.apps.reset_plan import ObjectChange

    out = []
    for o in objects:
        grid = grids.get(o["id"])
        pts = None if grid is None else grid.occupied_points()
        if pts is None or len(pts) == 0:
            log(f"object {o['id']} ({o['cls']}): no 3D mask; left out of the plan")
            continue
        out.append(ObjectChange(o["id"], o["cls"], pts, o["dT"] if o["cls"] == "moved" else None))
    return out


@stage(
    name="reset_plan",
    version="1",
    params=ResetPlanStageParams,
    inputs={"objects": "pair.objects", "grids": "segment3d.grids", "poses": "?refine.objects",
            "normalization": "sfm.normalization"},
    outputs={"plan": "table"},
)
def reset_plan(ctx: Ctx, params: ResetPlanStageParams, objects, grids, poses, normalization) -> dict:
    from gscd.apps.reset_plan import ResetPlanParams, build_reset_plan, plan_table

    objs = apply_refined(read_objects(objects), poses)
    changes = plan_objects(objs, read_object_grids(grids, objs), ctx.log)
    try:
        plan = build_reset_plan(changes, normalization,
                                ResetPlanParams(params.grasp_rpy_deg, params.up, params.grasp_yaw_deg))
    except ValueError as e:
        raise InputError(f"reset_plan: {e}") from None
    for e in plan:
        where = "" if e.pick is None else f" pick at {np.round(e.pick[:3, 3], 3).tolist()}"
        ctx.log(f"object {e.id}: {e.action}{where}")
    return {"plan": plan_table(plan, normalization, getattr(ctx.scene, "name", ""))}


@exporter("reset_plan", "plan")
def export_plan(value, out_path: Path) -> list[Path]:
    """``.json``: the robot-readable plan; ``.parquet`` / ``.csv``: the table as is."""
    from gscd.apps.reset_plan import plan_from_table, plan_to_json, write_plan_json

    out_path = Path(out_path)
    suffix = out_path.suffix.lower()
    if suffix == ".json":
        try:
            plan, norm, scene = plan_from_table(value)
        except ValueError as e:
            raise InputError(f"export reset_plan.plan: {e}") from None
        return [write_plan_json(plan_to_json(plan, norm, scene), out_path)]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        pq.write_table(value, out_path, compression="zstd")
        return [out_path]
    if suffix == ".csv":
        import pyarrow.csv as pcsv

        pcsv.write_csv(value.drop_columns([c for c in value.column_names if c not in ("id", "class", "action")])
                       .append_column("plan_json_steps", [[json.dumps(s) for s in plan_to_json(plan_from_table(value)[0])["steps"]]]),
                       out_path)
        return [out_path]
    raise InputError(f"export reset_plan.plan: expected a .json, .parquet or .csv output path, got {out_path.name!r}")
