"""Toy stages for the engine tests (registered under names that the real pipeline never uses).

Every build appends "<stage>" to the file named by env GSCD_TOY_COUNTER (when set), so tests
can count how often each stage really ran, across processes.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from gscd.engine import Ctx, FilePath, InputError, env_fact, exporter, stage


def _count(ctx: Ctx) -> None:
    path = os.environ.get("GSCD_TOY_COUNTER")
    if path:
        with open(path, "a") as f:
            f.write(ctx.stage_name + "\n")


@env_fact("toy_fact")
def _toy_fact() -> str:
    return os.environ.get("GSCD_TOY_FACT", "a")


@dataclass
class SrcParams:
    offset: float = 0.0
    """Added to every value read from the scene's values.txt."""
    tags: list[str] = field(default_factory=lambda: ["x"])
    """Free-form tags stored in the meta output."""
    extra: FilePath = ""
    """Optional text file whose line count is stored in the meta output (its content enters the key)."""


def _line_count(extra: str, scene_path) -> int | None:
    from gscd.engine.spec import resolve_file_param

    if not extra:
        return None
    f = resolve_file_param(extra, scene_path)
    if f is None:
        raise InputError(f"src.extra: file {extra!r} not found")
    return len(f.read_text().splitlines())


@stage(name="src", version="1", params=SrcParams, inputs={"scene": "scene"},
       outputs={"arr": "array", "tab": "table", "meta": "json", "files": "dir"}, env=("toy_fact",))
def src(ctx: Ctx, params: SrcParams, scene) -> dict:
    _count(ctx)
    f = scene.path / "values.txt"
    if not f.is_file():
        raise InputError(f"{f}: missing; expected a values.txt with one number per line")
    vals = np.array([float(x) for x in f.read_text().split()], dtype=np.float32) + params.offset
    frames = np.repeat(vals[:, None, None], 4, axis=1).repeat(5, axis=2)  # (N, 4, 5)
    (ctx.out_dir("files") / "copy.txt").write_text(f.read_text())
    ctx.log(f"read {len(vals)} values")
    return {"arr": frames, "tab": {"x": vals, "y": vals * 2, "z": vals * 0}, "meta": {"n": len(vals), "tags": params.tags,
            "extra_lines": _line_count(params.extra, scene.path),
            "fact": ctx.env["toy_fact"]}}


@dataclass
class DoubleParams:
    factor: int = 2
    """Multiplier."""


@stage(name="double", version="1", params=DoubleParams, inputs={"arr": "src.arr"}, outputs={"out": "array"})
def double(ctx: Ctx, params: DoubleParams, arr) -> dict:
    _count(ctx)
    return {"out": np.asarray(arr) * params.factor}


@dataclass
class ClipParams:
    high: float = 1000.0
    """Upper clip value; above the data's maximum the output is unchanged (early cutoff)."""
    mode: str = "clip"
    """'clip' or 'fail' (raises a RuntimeError: a stage failure)."""


@stage(name="clip", version="1", params=ClipParams, inputs={"x": "double.out"}, outputs={"out": "array", "stats": "arrays"},
       resources={"TOYRES": 1})  # a dask worker resource: the LocalCluster must advertise it
def clip(ctx: Ctx, params: ClipParams, x) -> dict:
    _count(ctx)
    if params.mode == "fail":
        raise RuntimeError("clip asked to fail")
    if params.mode != "clip":
        raise InputError(f"clip.mode: {params.mode!r} is not valid; expected 'clip' or 'fail'")
    out = np.minimum(np.asarray(x), params.high).astype(np.float32)
    return {"out": out, "stats": {"max": np.array([out.max()]), "mask": (out > 1).astype(np.uint8)}}


@dataclass
class SummaryParams:
    label: str = "toy"
    """Label written into the summary."""


@stage(name="evaluate", version="1", params=SummaryParams,
       inputs={"x": "clip.out", "tab": "src.tab", "extra": "?nothere.out", "meta": "src.meta", "files": "src.files"},
       outputs={"summary": "json"})
def evaluate(ctx: Ctx, params: SummaryParams, x, tab, extra, meta, files) -> dict:
    _count(ctx)
    assert extra is None
    return {"summary": {"label": params.label, "total": float(np.asarray(x).sum()), "rows": tab.num_rows,
                        "n": meta["n"], "copied": (files / "copy.txt").exists()}}


@dataclass
class SleepParams:
    seconds: float = 0.0
    """How long to sleep before writing the output."""


@stage(name="sleeper", version="1", params=SleepParams, inputs={"x": "src.meta"}, outputs={"done": "json"})
def sleeper(ctx: Ctx, params: SleepParams, x) -> dict:
    _count(ctx)
    marker = os.environ.get("GSCD_TOY_STARTED")
    if marker:
        open(marker, "w").close()
    # The real sleep may come from env GSCD_TOY_SLEEP so a rerun can have the same key but be fast.
    time.sleep(float(os.environ.get("GSCD_TOY_SLEEP", params.seconds)))
    return {"done": {"slept": params.seconds}}


@dataclass
class SynthParams:
    n: int = 3
    """Number of values written to the synthesised scene's values.txt."""


@stage(name="synth", version="1", params=SynthParams, outputs={"scene": "dir"})
def synth(ctx: Ctx, params: SynthParams) -> dict:
    _count(ctx)
    assert ctx.scene.path is None
    (ctx.out_dir("scene") / "values.txt").write_text("\n".join(str(i + 1) for i in range(params.n)) + "\n")
    return {}


@exporter("double", "out")
def _export_double(value, out):
    out.write_text(str(float(np.asarray(value).sum())))
    return [out]
