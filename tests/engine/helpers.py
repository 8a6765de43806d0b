"""Helpers shared by the engine tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
TOY = HERE / "toy.toml"
SLEEPY = HERE / "sleepy.toml"
REPO = HERE.parents[1]


def make_scene(root: Path, values=(1, 2, 3)) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "values.txt").write_text("\n".join(str(v) for v in values) + "\n")
    return root


def counts(path: Path) -> dict[str, int]:
    if not path.exists():
        return {}
    out: dict[str, int] = {}
    for line in path.read_text().split():
        out[line] = out.get(line, 0) + 1
    return out


def subprocess_env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def gscd_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "gscd.cli", *map(str, args)]


def run_gscd(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run(gscd_cmd(*args), env=env or subprocess_env(), capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)
