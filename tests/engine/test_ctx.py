"""Ctx.progress / Ctx.status: the live status text rides on the running progress bar."""

import sys

from gscd.engine.ctx import Ctx
from gscd.engine.spec import SceneRef


def test_status_updates_the_running_bar_and_is_a_noop_without_one(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    ctx = Ctx("train", SceneRef("s", None, {}), {}, tmp_path, set())
    ctx.status("before any bar")  # no bar: nothing happens, nothing raised
    seen = []
    for i in ctx.progress(range(4), desc="steps"):
        ctx.status(f"loss {i}")
        bar, task = ctx._bar
        seen.append(bar.tasks[0].fields["status"])
    assert seen == ["loss 0", "loss 1", "loss 2", "loss 3"]
    assert ctx._bar is None
    ctx.status("after")  # the bar is gone: no-op again
