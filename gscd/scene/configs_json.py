"""The 3DGS-CD authors' per-scene ``configs.json`` (hyper-parameters beside ``transforms.json``)
-> gscd stage params.

`params_from_configs` maps every known key onto ``(stage, param)`` targets (some keys feed two
stages, some need a unit conversion) and returns the keys it could not apply, so a caller can
report them instead of ignoring them. Keys were collected from the authors' ``change_det.py``
defaults (all versions in 520xyxyzq/3DGS-CD) and its README.

| configs.json key | gscd target(s) | conversion | authors' meaning |
|---|---|---|---|
| ``sam_threshold`` | ``change2d.score_threshold``, ``segment3d.min_score`` | as is | keep SAM masks with predicted IoU above this |
| ``mask_refine_sparse_view`` | ``change2d.box_expand`` | as is | grow 2D change-detection box prompts |
| ``area_threshold`` | ``change2d.min_area_frac`` | as is | smallest changed region, fraction of H W |
| ``cd_kernel_ratio`` | ``change2d.blur_frac`` | as is | Gaussian blur kernel, fraction of W |
| ``pcd_filtering`` | ``associate.cloud_percentile`` | x 100 (0.98 -> 98.0) | percentile filter of mask clouds |
| ``pre_train_pred_bbox_expand`` | ``segment3d.box_grow`` | as is | grow box prompts on pre-change views |
| ``voxel_dim`` | ``segment3d.resolution`` | int | voxel nodes per axis (authors 300 on a GPU; ~5 min on one CPU core) |
| ``bbox3d_expand`` | ``segment3d.bbox_expand`` | as is | voxel-grid box growth factor |
| ``mask3d_dilate_uniform`` | ``segment3d.dilation``, ``project.check_dilation`` | int | 26-neighbourhood dilation passes of the 3D mask |
| ``pose_refine_lr`` | ``refine.lr`` | as is | Adam learning rate |
| ``pose_refine_epochs`` | ``refine.epochs`` | int | epochs |
| ``pose_refine_patience`` | ``refine.patience`` | int | early-stop patience |
| ``vis_check_threshold`` | ``segment3d.min_in_image``, ``segment3d.min_in_mask`` | as is | pre-view visibility / occlusion check |
| ``proj_check_cutoff`` | ``segment3d.vote_threshold`` | as is | multi-view fusion vote |

Keys accepted without effect when they hold the value gscd already behaves as (``NO_OP``):
``mask3d_dilate_top`` = 0 (no extra upward dilation), ``pose_change_break`` = null (no debug stop).
Any other value of these, the keys in ``UNSUPPORTED`` (behaviour gscd does not implement) and
any unknown key come back in ``unknown_keys``.

Targets ``segment3d``, ``refine`` and ``project`` use the field names of
`gscd.change.segment3d.Segment3DParams`, `gscd.change.refine.RefineParams` and
`gscd.change.project.ProjectParams`: their stages take those names.
"""

from __future__ import annotations

from typing import Any, Callable

Convert = Callable[[Any], Any]


def _as_is(v):
    return v


def _percent(v):
    return float(v) * 100.0


def _int(v):
    if isinstance(v, bool) or not float(v).is_integer():
        raise ValueError(f"expected an integer, got {v!r}")
    return int(v)


MAPPING: dict[str, tuple[tuple[str, str, Convert], ...]] = {
    "sam_threshold": (("change2d", "score_threshold", _as_is), ("segment3d", "min_score", _as_is)),
    "mask_refine_sparse_view": (("change2d", "box_expand", _as_is),),
    "area_threshold": (("change2d", "min_area_frac", _as_is),),
    "cd_kernel_ratio": (("change2d", "blur_frac", _as_is),),
    "pcd_filtering": (("associate", "cloud_percentile", _percent),),
    "pre_train_pred_bbox_expand": (("segment3d", "box_grow", _as_is),),
    "voxel_dim": (("segment3d", "resolution", _int),),
    "bbox3d_expand": (("segment3d", "bbox_expand", _as_is),),
    "mask3d_dilate_uniform": (("segment3d", "dilation", _int), ("project", "check_dilation", _int)),
    "pose_refine_lr": (("refine", "lr", _as_is),),
    "pose_refine_epochs": (("refine", "epochs", _int),),
    "pose_refine_patience": (("refine", "patience", _int),),
    "vis_check_threshold": (("segment3d", "min_in_image", _as_is), ("segment3d", "min_in_mask", _as_is)),
    "proj_check_cutoff": (("segment3d", "vote_threshold", _as_is),),
}
"""configs.json key -> ((stage, param, convert), ...)."""

NO_OP: dict[str, Any] = {"mask3d_dilate_top": 0, "pose_change_break": None}
"""Keys that change nothing when they hold this value (gscd's fixed behaviour)."""

UNSUPPORTED: dict[str, str] = {
    "mask3d_dilate_top": "extra dilation of the 3D mask's top layers only (gscd dilates uniformly)",
    "pose_change_break": "debug stop after the coarse pose change",
    "val_move_in_dilate_3d": "metric 3D dilation of move-in masks at evaluation views (gscd: project.check_dilation passes)",
    "val_move_out_dilate_3d": "metric 3D dilation of move-out masks at evaluation views (gscd: project.check_dilation passes)",
    "pre_train_refine_bbox_expand": "box growth of an older refinement pass (older code only)",
    "move_out_dilate": "2D move-out mask dilation (older code only)",
    "move_out_2D_dilate": "2D move-out mask dilation in pixels (older code only)",
    "move_in_2D_dilate": "2D move-in mask dilation in pixels (older code only)",
}
"""Known keys without a gscd equivalent (reported in ``unknown_keys`` with this reason)."""


def params_from_configs(config: dict) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """configs.json dict -> (overrides {stage: {param: value}}, unknown_keys).

    ``unknown_keys`` (sorted) holds keys with no gscd target, including `UNSUPPORTED` keys and
    `NO_OP` keys with another value; `describe_unknown` says why for each. Raises ValueError
    naming the key when a mapped value has the wrong type (e.g. a non-integer ``voxel_dim``).
    """
    if not isinstance(config, dict):
        raise ValueError(f"configs.json: expected a JSON object, got {type(config).__name__}")
    overrides: dict[str, dict[str, Any]] = {}
    unknown: list[str] = []
    for key, value in config.items():
        if key in MAPPING:
            if value is None or isinstance(value, (bool, str, list, dict)):
                raise ValueError(f"configs.json: {key!r} must be a number, got {value!r}")
            for stage, param, convert in MAPPING[key]:
                try:
                    overrides.setdefault(stage, {})[param] = convert(value)
                except (TypeError, ValueError) as e:
                    raise ValueError(f"configs.json: {key!r}: {e}") from None
        elif key in NO_OP and value == NO_OP[key] and type(value) is type(NO_OP[key]):
            continue
        else:
            unknown.append(key)
    return overrides, sorted(unknown)


def describe_unknown(keys: list[str], config: dict | None = None) -> str:
    """One line per unknown key: why it has no effect (for the run log)."""
    lines = []
    for k in keys:
        why = UNSUPPORTED.get(k, "not a key gscd knows")
        val = f" = {config[k]!r}" if config and k in config else ""
        lines.append(f"configs.json {k}{val}: ignored ({why})")
    return "\n".join(lines)

