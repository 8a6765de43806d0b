"""Stage ``train``: the pre-change 3DGS model (method step 2), trained on the pre views or
imported from a 3DGS PLY (``source``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gscd.engine import Ctx, FilePath, InputError, exporter, stage


@dataclass
class TrainParams:
    iterations: int = 1200
    """Optimisation steps, one training view each (reference recipe: 30000). 1200 is sized for a
    CPU: with ``coarse_fraction`` 0.6 it costs ~270 s CPU at 320x240 with 30k Gaussians
    (docs/training.md); raise it freely on a GPU."""
    resolution_scale: float = 1.0
    """Train at this fraction of the input resolution. 1.0: the detail render_post renders and
    change detection compares at (0.5 trained at 160x120 left renders blurred by 2x upsampling:
    -1.1 dB held-out at 320x240 on the demo); lower it only for large frames."""
    coarse_fraction: float = 0.6
    """The first this fraction of the steps trains at ``coarse_scale`` x ``resolution_scale``
    (coarse-to-fine, as splatfacto's resolution schedule): the coarse steps cost ~1/3 and fix the
    geometry and densification (densification ends at half the run), the fine steps the detail
    (0: all steps at full size)."""
    coarse_scale: float = 0.5
    """Resolution factor of the coarse steps relative to ``resolution_scale``."""
    sh_degree: int = 3
    """Largest spherical-harmonic colour degree (0..3); bands are enabled progressively."""
    max_gaussians: int = 30_000
    """Cap on the Gaussian count during densification (0: none); bounds CPU time."""
    n_random: int = 20_000
    """Gaussians of the random initialisation, used when ``sfm.points`` is empty."""
    holdout_every: int = 8
    """Every k-th pre view (0, k, 2k, ...) is not trained on and gives the held-out PSNR (0: none)."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Background colour behind the Gaussians, RGB in [0, 1]."""
    backend: str = "auto"
    """Renderer backend: 'auto', 'cpu', 'torch' or 'gsplat'."""
    log_every: int = 50
    """A training-log row every this many steps."""
    seed: int = 0
    """Seed of the initialisation, the view order and the split samples."""
    source: FilePath = ""
    """Import this model instead of training: a 3DGS PLY (INRIA layout, in the frame of
    ``sfm.cameras``) or a nerfstudio splatfacto ``.ckpt``; absolute, or relative to the scene
    folder. Its content enters the cache key. Empty: train."""
    source_allow_pickle: bool = False
    """Let a ``.ckpt`` source run pickled code when ``torch.load(weights_only=True)`` refuses it
    (only for checkpoints from a trusted source)."""


_TRAIN_FIELDS = ("iterations", "resolution_scale", "coarse_fraction", "coarse_scale", "sh_degree", "max_gaussians", "n_random", "holdout_every",
                 "background", "backend", "log_every", "seed")


def _load_ply(path: Path, **_) -> dict[str, np.ndarray]:
    from gscd.splat.ply import read_ply

    return read_ply(path)


def _load_ckpt(path: Path, allow_pickle: bool = False, norm_from_input=None) -> dict[str, np.ndarray]:
    """nerfstudio splatfacto checkpoint: dataparser frame -> scene frame -> sfm's normalised frame."""
    from gscd.splat.checkpoint import import_splatfacto

    return import_splatfacto(path, allow_pickle=allow_pickle, norm_from_input=norm_from_input)[0].to_arrays()


# Model importers by file suffix.
MODEL_IMPORTERS = {".ply": _load_ply, ".ckpt": _load_ckpt}


def import_model(source: str, scene_path: Path | None, **opts) -> dict[str, np.ndarray]:
    """`model` arrays from a model file (``MODEL_IMPORTERS`` by suffix). Raises InputError."""
    from gscd.engine.spec import resolve_file_param

    path = resolve_file_param(source, scene_path)
    if path is None:
        where = f" (relative paths resolve against the scene folder {scene_path})" if scene_path else ""
        raise InputError(f"train.source: model file {source!r} not found{where}")
    loader = MODEL_IMPORTERS.get(path.suffix.lower())
    if loader is None:
        raise InputError(f"train.source: {path.name!r} has an unknown model format; expected one of "
                         f"{sorted(MODEL_IMPORTERS)}")
    try:
        return loader(path, **opts)
    except ValueError as e:
        raise InputError(f"train.source: {e}") from None


def _init_points(points) -> tuple[np.ndarray | None, np.ndarray | None]:
    """sfm.points table (x y z r g b ...) -> (xyz (M,3), rgb (M,3) uint8) or (None, None) when empty."""
    missing = [c for c in ("x", "y", "z", "r", "g", "b") if c not in points.column_names]
    if missing:
        raise InputError(f"sfm.points: missing column(s) {missing}; expected x y z r g b")
    if points.num_rows < 2:
        return None, None
    xyz = np.stack([points.column(c).to_numpy().astype(np.float64) for c in "xyz"], 1)
    rgb = np.stack([points.column(c).to_numpy() for c in "rgb"], 1).astype(np.float64)
    if rgb.max() > 1.0:  # 0..255 colours (COLMAP)
        rgb = rgb / 255.0
    return xyz, np.clip(rgb, 0.0, 1.0)


@stage(
    name="train",
    version="2",
    params=TrainParams,
    inputs={"cameras": "sfm.cameras", "points": "sfm.points", "images": "ingest.pre_images",
            "normalization": "?sfm.normalization"},
    outputs={"model": "arrays", "log": "table", "metrics": "json"},
    env=("torch_threads", "renderer"),
)
def train(ctx: Ctx, params: TrainParams, cameras, points, images, normalization=None) -> dict:
    import pyarrow as pa

    from gscd.cameras import CameraSet
    from gscd.runtime import configure_threads
    from gscd.splat.model import Gaussians
    from gscd.splat.train import TrainConfig, evaluate_views, split_holdout, train_gaussians

    configure_threads(import_torch=True)
    try:
        cams = CameraSet.from_table(cameras)
        config = TrainConfig(**{k: getattr(params, k) for k in _TRAIN_FIELDS})
    except ValueError as e:
        raise InputError(f"train: {e}") from None
    if len(images) != len(cams):
        raise InputError(f"ingest.pre_images: {len(images)} frames but sfm.cameras has {len(cams)} rows")

    if params.source:
        scene_path = getattr(ctx.scene, "path", None)
        arrays = import_model(params.source, scene_path, allow_pickle=params.source_allow_pickle,
                              norm_from_input=(normalization or {}).get("norm_from_input"))
        model = Gaussians.from_arrays(arrays)
        ctx.log(f"imported {len(model)} Gaussians (SH degree {model.sh_degree}) from {params.source}")
        _, held = split_holdout(len(cams), config.holdout_every)
        held = held if len(held) else np.arange(len(cams))
        try:  # at the native resolution, the one render_post and change detection use
            ev = evaluate_views(model, images, cams, held, config.background, config.backend)
        except ValueError as e:
            raise InputError(f"train: {e}") from None
        metrics = {"source": str(params.source), "holdout_psnr": ev["psnr"], "holdout_ssim": ev["ssim"],
                   "holdout_psnr_views": ev["psnr_views"], "n_gaussians": len(model),
                   "width": int(cams.width[0]), "height": int(cams.height[0])}
        return {"model": model.to_arrays(), "log": pa.table({"step": pa.array([], pa.int64())}), "metrics": metrics}

    xyz, rgb = _init_points(points)
    if xyz is None:
        ctx.log(f"sfm.points is empty: random initialisation with {params.n_random} Gaussians")

    def on_log(row: dict) -> None:
        ctx.status(f"loss {row['loss']:.4f}  PSNR {row['psnr']:.2f} dB  {row['n_gaussians']} G")
        if row["step"] % (params.log_every * 10) == 0 or row["step"] == params.iterations - 1:
            ctx.log(f"step {row['step']}: loss {row['loss']:.4f}, PSNR {row['psnr']:.2f} dB, "
                    f"{row['n_gaussians']} Gaussians")

    try:
        model, log, metrics = train_gaussians(images, cams, xyz, rgb, config, progress=ctx.progress, on_log=on_log)
    except ValueError as e:
        raise InputError(f"train: {e}") from None
    ctx.log(f"held-out PSNR {metrics['holdout_psnr']:.2f} dB on {metrics['n_holdout_views']} views, "
            f"{metrics['n_gaussians']} Gaussians, {metrics['train_seconds']:.0f} s" if metrics["holdout_psnr"]
            is not None else f"trained {metrics['n_gaussians']} Gaussians (no held-out views)")
    table = pa.table({k: [row[k] for row in log] for k in log[0]}, metadata={"gscd.schema": "gscd.train_log"})
    return {"model": model.to_arrays(), "log": table, "metrics": metrics}


def write_model_ply(value, out_path: Path, artifact: str) -> list[Path]:
    """Write `model` arrays (the artifact ``artifact``, e.g. "train.model", named in errors) as a
    3DGS PLY (INRIA layout) at ``out_path``."""
    from gscd.splat.ply import write_ply

    out_path = Path(out_path)
    if out_path.suffix.lower() != ".ply":
        raise InputError(f"export {artifact}: expected a .ply output path, got {out_path.name!r}")
    return [write_ply(out_path, {k: np.asarray(value[k]) for k in value})]


@exporter("train", "model")
def export_model_ply(value, out_path: Path) -> list[Path]:
    """Write the `model` arrays as a 3DGS PLY (INRIA layout) at ``out_path``."""
    return write_model_ply(value, out_path, "train.model")

