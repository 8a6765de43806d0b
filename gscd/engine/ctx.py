"""``Ctx``: what a running stage gets from the engine besides its params and inputs."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

from .spec import SceneRef


class Ctx:
    """Per-build context.

    progress(iterable, total=None, desc=...): iterate with a rich progress bar on stderr.
    status(text): live text beside the running progress bar (e.g. "loss 0.031 PSNR 27.4").
    log(msg): a line to stderr and to the manifest's ``log``.
    out_dir(name) -> Path: the folder a ``dir`` output is written into.
    tmp -> Path: scratch folder, deleted after the build.
    scene: SceneRef; env: dict of the declared environment facts; stage_name: str.
    """

    def __init__(self, stage_name: str, scene: SceneRef, env: dict, build_dir: Path, dir_outputs: set[str],
                 quiet: bool = False):
        self.stage_name = stage_name
        self.scene = scene
        self.env = dict(env)
        self._build_dir = build_dir
        self._dir_outputs = dir_outputs
        self._tmp: Path | None = None
        self._quiet = quiet
        self.messages: list[str] = []
        self._bar = None  # (rich Progress, task id) while a progress bar is shown

    @property
    def tmp(self) -> Path:
        if self._tmp is None:
            self._tmp = self._build_dir / ".scratch"
            self._tmp.mkdir(parents=True, exist_ok=True)
        return self._tmp

    def out_dir(self, name: str) -> Path:
        if name not in self._dir_outputs:
            raise KeyError(f"stage {self.stage_name!r}: {name!r} is not one of its dir outputs "
                           f"({', '.join(sorted(self._dir_outputs)) or 'none'})")
        d = self._build_dir / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def log(self, msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        self.messages.append(line)
        if not self._quiet:
            print(f"  {self.stage_name}: {msg}", file=sys.stderr, flush=True)

    def progress(self, iterable: Iterable[Any], total: int | None = None, desc: str = "") -> Iterator[Any]:
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        if self._quiet or not sys.stderr.isatty():
            yield from iterable
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(TextColumn(f"{self.stage_name}: {desc}"), BarColumn(), MofNCompleteColumn(),
                      TimeRemainingColumn(), TextColumn("{task.fields[status]}"), console=Console(stderr=True),
                      transient=True) as bar:
            task = bar.add_task(desc, total=total, status="")
            self._bar = (bar, task)
            try:
                for item in iterable:
                    yield item
                    bar.advance(task)
            finally:
                self._bar = None

    def status(self, text: str) -> None:
        """Show ``text`` beside the running progress bar (no-op without one, e.g. when not a TTY)."""
        if self._bar is not None:
            bar, task = self._bar
            bar.update(task, status=text)
