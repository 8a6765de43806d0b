"""``gscd scene ...`` commands (the engine's CLI mounts `app` as ``gscd scene``)."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import typer

app = typer.Typer(help="Scene tools: synthesise the built-in PyBullet change scenes.", no_args_is_help=True)


@app.callback()
def _scene() -> None:
    """Scene tools."""


def _parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise typer.BadParameter(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 320x240")
    return int(m.group(1)), int(m.group(2))


@app.command("synth")
def synth(
    name: str = typer.Argument(..., help="Scene name; the folder is OUT/NAME."),
    out: Path = typer.Option(Path("scenes"), "--out", help="Parent folder of the scene folder."),
    seed: int = typer.Option(0, "--seed", help="Seed of objects, placement, textures and cameras."),
    scenario: str = typer.Option("mix", "--scenario", help="mix | swap | multi_move | insert_only."),
    views_pre: int = typer.Option(60, "--views-pre", help="Pre-change views (orbits)."),
    views_post: int = typer.Option(8, "--views-post", help="Post-change views (even = detection, odd = evaluation)."),
    size: str = typer.Option("320x240", "--size", help="Image size WIDTHxHEIGHT."),
) -> None:
    """Render a synthetic scene in the 3DGS-CD layout with exact ground truth under gt/."""
    from gscd.scene.synth import synthesize

    wh = _parse_size(size)
    t0 = time.perf_counter()
    try:
        path = synthesize(out / name, seed=seed, scenario=scenario, views_pre=views_pre, views_post=views_post, size=wh)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {path} ({views_pre} pre + {views_post} post views, {wh[0]}x{wh[1]}) in "
               f"{time.perf_counter() - t0:.1f} s", err=True)
    print(path, file=sys.stdout)
