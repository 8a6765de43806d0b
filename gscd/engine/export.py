"""``gscd artifact export``: artifacts to PNG / NPY / Parquet / CSV / PLY / plain copies.

A stage may register its own exporter for an output with ``@gscd.engine.exporter(stage, output)``
(e.g. ``train.model`` -> 3DGS PLY); it takes precedence over the generic rules below.
"""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

from .artifacts import read_output
from .spec import EXPORTERS, InputError


def _png_stack(a, out: Path) -> list[Path]:
    """(N,H,W) or (N,H,W,3|4) -> out/frame_%05d.png. uint8 as is (0/1 masks -> 0/255); other
    dtypes min-max normalised per stack (the raw values also go to out/array.npy)."""
    import cv2
    import numpy as np

    a = np.asarray(a)
    if a.ndim == 2:
        a = a[None]
    if a.ndim not in (3, 4) or (a.ndim == 4 and a.shape[-1] not in (1, 3, 4)):
        raise InputError(f"export: array of shape {a.shape} is not an image stack (N,H,W[,3]); use a .npy OUT")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if a.dtype == np.bool_ or (a.dtype == np.uint8 and a.ndim == 3 and a.size and a.max() <= 1):
        img = a.astype(np.uint8) * 255
    elif a.dtype == np.uint8:
        img = a
    else:
        f = a.astype(np.float64)
        finite = np.isfinite(f)
        lo, hi = (f[finite].min(), f[finite].max()) if finite.any() else (0.0, 1.0)
        img = np.where(finite, (f - lo) / max(hi - lo, 1e-12) * 255, 0).round().astype(np.uint8)
        np.save(out / "array.npy", a)
        written.append(out / "array.npy")
    for i, frame in enumerate(img):
        p = out / f"frame_{i:05d}.png"
        if frame.ndim == 3 and frame.shape[-1] >= 3:
            frame = frame[..., [2, 1, 0, *range(3, frame.shape[-1])]]  # cv2 writes BGR
        cv2.imwrite(str(p), frame)
        written.append(p)
    return written


def _write_ply(table, out: Path) -> list[Path]:
    import numpy as np

    names = table.column_names
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"export: a PLY needs x, y, z columns; table has {', '.join(names)}")
    xyz = np.stack([table.column(c).to_numpy().astype(np.float32) for c in "xyz"], 1)
    has_rgb = {"r", "g", "b"} <= set(names)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z"]
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if has_rgb:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        dtype += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    rec = np.zeros(len(xyz), dtype=dtype)
    rec["x"], rec["y"], rec["z"] = xyz.T
    if has_rgb:
        for c in "rgb":
            v = table.column(c).to_numpy()
            rec[c] = np.clip(v * 255 if v.dtype.kind == "f" and v.max(initial=0) <= 1.0 else v, 0, 255).astype(np.uint8)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        f.write(("\n".join(header + ["end_header"]) + "\n").encode())
        f.write(rec.tobytes())
    return [out]


def _register_exporters(manifest: dict) -> None:
    if manifest.get("module"):
        try:  # registers the stage's own exporters, if any
            importlib.import_module(manifest["module"])
        except ImportError:
            pass


def default_output(manifest: dict) -> str | None:
    """The output ``SCENE:STAGE`` (no ``/OUTPUT``) exports: the only one, else the only one with a
    stage-registered exporter (e.g. ``train`` -> its model as a 3DGS PLY); None if ambiguous."""
    outs = list(manifest["outputs"])
    if len(outs) == 1:
        return outs[0]
    _register_exporters(manifest)
    with_exporter = [o for o in outs if (manifest["stage"], o) in EXPORTERS]
    return with_exporter[0] if len(with_exporter) == 1 else None


def export_output(store, key: str, manifest: dict, name: str, out: Path) -> list[Path]:
    stage = manifest["stage"]
    kind = manifest["outputs"][name]["kind"]
    _register_exporters(manifest)
    value = read_output(store, key, name, kind)
    out.parent.mkdir(parents=True, exist_ok=True)
    if (stage, name) in EXPORTERS:
        return list(EXPORTERS[(stage, name)](value, out))
    suffix = out.suffix.lower()
    if kind == "array":
        import numpy as np

        if suffix == ".npy":
            out.parent.mkdir(parents=True, exist_ok=True)
            np.save(out, np.asarray(value))
            return [out]
        return _png_stack(value, out)
    if kind == "arrays":
        import numpy as np

        out.mkdir(parents=True, exist_ok=True)
        written = []
        for k, a in value.items():
            np.save(out / f"{k}.npy", np.asarray(a))
            written.append(out / f"{k}.npy")
        return written
    if kind == "table":
        out.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".ply":
            return _write_ply(value, out)
        if suffix == ".csv":
            import pyarrow.csv as pcsv

            pcsv.write_csv(value, out)
            return [out]
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            pq.write_table(value, out, compression="zstd")
            return [out]
        raise InputError(f"export {out}: a table exports to .parquet, .csv or .ply (x,y,z[,r,g,b] columns)")
    if kind == "json":
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(value, indent=1, sort_keys=True) + "\n")
        return [out]
    if kind == "dir":
        shutil.copytree(value, out, dirs_exist_ok=True)
        return [p for p in out.rglob("*") if p.is_file()]
    raise ValueError(kind)
