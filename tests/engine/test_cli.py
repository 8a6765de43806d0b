"""The gscd CLI: exit codes and one-line errors, verify/quarantine, export, scene TOMLs, import cost."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import TOY, make_scene, subprocess_env
from typer.testing import CliRunner

from gscd.cli import app
from gscd.engine.store import Store

runner = CliRunner()


def gscd(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env, catch_exceptions=False)


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene_a")


@pytest.fixture
def wf_dir(tmp_path, monkeypatch):
    d = tmp_path / "wf"
    (d / "scenes").mkdir(parents=True)
    (d / "cd.toml").write_text(TOY.read_text())
    monkeypatch.setenv("GSCD_WORKFLOWS", str(d))
    return d


def test_run_report_and_summary(scene, tmp_path):
    cache, report = tmp_path / "cache", tmp_path / "r.json"
    r = gscd("dag", "run", "--scene", scene, "--workflow", TOY, "--cache", cache, "--report", report)
    assert r.exit_code == 0, r.output
    rows = json.loads(report.read_text())
    assert [(x["stage"], x["status"]) for x in rows] == [("src", "ran"), ("double", "ran"), ("clip", "ran"), ("evaluate", "ran")]
    assert set(rows[0]) == {"stage", "status", "seconds", "key"}
    assert "total: 240.0" in r.stdout  # the evaluate summary, 2 * 20 * (1+2+3)
    r = gscd("dag", "status", "--scene", scene, "--workflow", TOY, "--cache", cache, "--set", "double.factor=4")
    lines = {l.split()[0]: l for l in r.stdout.splitlines()}
    assert "cached" in lines["src"] and "stale" in lines["double"] and "param factor: 2 -> 4" in lines["double"]
    assert "missing" in lines["clip"]


def _cycle(d):
    (d / "cyc.toml").write_text('[workflow]\nstages = ["src", "double"]\n[stages.src]\nmodule = "toystages"\n'
                                 '[stages.double]\nmodule = "toystages"\ninputs = { arr = "double.out" }\n')
    return ["--workflow", d / "cyc.toml"]


def _unknown_input(d):
    (d / "ui.toml").write_text('[workflow]\nstages = ["double"]\n[stages.double]\nmodule = "toystages"\n')
    return ["--workflow", d / "ui.toml"]


def _bad_output(d):
    (d / "bo.toml").write_text('[workflow]\nstages = ["src", "double"]\n[stages.src]\nmodule = "toystages"\n'
                                '[stages.double]\nmodule = "toystages"\ninputs = { arr = "src.nope" }\n')
    return ["--workflow", d / "bo.toml"]


def _malformed_toml(d):
    (d / "bad.toml").write_text("[workflow\nstages = 1")
    return ["--workflow", d / "bad.toml"]


def _missing_module(d):
    (d / "mm.toml").write_text('[workflow]\nstages = ["nosuchstage"]\n')
    return ["--workflow", d / "mm.toml"]


@pytest.mark.parametrize("case, extra, expect", [
    ("unknown --set stage", ["--set", "nope.x=1"], "unknown stage 'nope'"),
    ("unknown param", ["--set", "double.nope=1"], "unknown param 'nope' for stage 'double'; valid params: factor"),
    ("wrong type", ["--set", "double.factor=abc"], "double.factor: expected an int"),
    ("malformed --set", ["--set", "double.factor"], "expected STAGE.PARAM=VALUE"),
    ("unknown --only", ["--only", "zzz"], "--only zzz: unknown stage"),
    ("missing scene path", ["--scene-override", "./no/such/dir"], "not a folder"),
    ("unknown scene name", ["--scene-override", "nosuchscene"], "no scene named 'nosuchscene'"),
    ("cycle", _cycle, "cycle double -> double"),
    ("unknown input stage", _unknown_input, "unknown stage 'src'"),
    ("unknown output", _bad_output, "has no output 'nope'"),
    ("malformed workflow", _malformed_toml, "malformed TOML"),
    ("missing stage module", _missing_module, "module 'stages.nosuchstage' not found"),
    ("input error in stage", "rm-values", "values.txt: missing"),
    ("unwritable store", "file-cache", "not writable"),
])
def test_bad_input_exit_2_one_line_nothing_cached(case, extra, expect, scene, tmp_path, wf_dir):
    cache = tmp_path / "cache"
    scene_arg = scene
    args = ["--workflow", TOY]
    if callable(extra):
        args = extra(tmp_path)
    elif extra == "rm-values":
        (scene / "values.txt").unlink()
    elif extra == "file-cache":
        cache = tmp_path / "afile"
        cache.write_text("x")
        cache = cache / "sub"
    elif extra[0] == "--scene-override":
        scene_arg = extra[1]
    else:
        args += extra
    r = gscd("dag", "run", "--scene", scene_arg, "--cache", cache, *args)
    assert r.exit_code == 2, r.output
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and expect in err[0], r.stderr
    assert "Traceback" not in r.output
    if cache.parent.is_dir():
        assert Store(str(cache)).keys() == []


def test_stage_failure_exit_1(scene, tmp_path):
    r = gscd("dag", "run", "--scene", scene, "--workflow", TOY, "--cache", tmp_path / "c", "--set", "clip.mode=fail")
    assert r.exit_code == 1
    assert "clip asked to fail" in r.output


def test_scene_toml_resolution_and_precedence(tmp_path, wf_dir, monkeypatch):
    make_scene(tmp_path / "data" / "sc1", values=(1, 1))
    (wf_dir / "scenes" / "sc1.toml").write_text('[scene]\npath = "sc1"\n\n[params.double]\nfactor = 5\n')
    (wf_dir / "scenes" / "gone.toml").write_text('[scene]\npath = "gone"\nmissing_hint = "run gscd scene fetch gone"\n')
    monkeypatch.setenv("GSCD_DATA", str(tmp_path / "data"))
    cache = tmp_path / "cache"
    r = gscd("dag", "explain", "double", "--scene", "sc1")
    assert "factor: int = 5  [default 2]  (changed)" in r.stdout and "Multiplier." in r.stdout
    r = gscd("dag", "run", "--scene", "sc1", "--cache", cache, "--set", "double.factor=7")
    assert r.exit_code == 0 and "total: 280.0" in r.stdout  # 2 values * 20 px * 7; --set beats the scene TOML
    r = gscd("dag", "run", "--scene", "gone", "--cache", cache)
    assert r.exit_code == 2 and "run gscd scene fetch gone" in r.stderr


def test_verify_finds_flipped_byte_and_quarantines(scene, tmp_path):
    cache = tmp_path / "cache"
    assert gscd("dag", "run", "--scene", scene, "--workflow", TOY, "--cache", cache).exit_code == 0
    store = Store(str(cache))
    key = store.ref_get("scene_a", "double")["key"]
    chunk = next(p for p in (cache / "entries" / key / "out.zarr").rglob("*") if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    r = gscd("cache", "verify", "--cache", cache)
    assert r.exit_code == 1 and f"CORRUPT {key}" in r.stdout and "4 entries, 1 corrupt" in r.stdout
    assert not (cache / "entries" / key).exists() and len(list((cache / "quarantine").iterdir())) == 1
    r = gscd("dag", "run", "--scene", scene, "--workflow", TOY, "--cache", cache, "--report", tmp_path / "r.json")
    st = {x["stage"]: x["status"] for x in json.loads((tmp_path / "r.json").read_text())}
    assert st == {"src": "hit", "double": "ran", "clip": "hit", "evaluate": "hit"}
    assert gscd("cache", "verify", "--cache", cache).exit_code == 0


def test_cache_show_ls_gc(scene, tmp_path):
    cache = tmp_path / "cache"
    base = ["--scene", scene, "--workflow", TOY, "--cache", cache]
    gscd("dag", "run", *base)
    gscd("dag", "run", *base, "--set", "double.factor=3")
    r = gscd("cache", "show", "scene_a:src", "--cache", cache)
    assert "output arr: array shape=(3, 4, 5) dtype=float32 chunks=(3, 4, 5)" in r.stdout
    assert "output tab: table rows=3" in r.stdout and "'gscd.stage': 'src'" in r.stdout
    assert "scene_a              double" in gscd("cache", "ls", "--cache", cache).stdout
    assert len(Store(str(cache)).keys()) == 7
    r = gscd("cache", "gc", "--keep-last", "1", "--cache", cache)
    assert "3 entries deleted, 4 kept" in r.stdout and len(Store(str(cache)).keys()) == 4
    r = gscd("dag", "run", *base, "--set", "double.factor=3", "--report", tmp_path / "r.json")
    assert {x["status"] for x in json.loads((tmp_path / "r.json").read_text())} == {"hit"}


def test_export(scene, tmp_path):
    cache = tmp_path / "cache"
    gscd("dag", "run", "--scene", scene, "--workflow", TOY, "--cache", cache)
    out = tmp_path / "out"
    assert gscd("artifact", "export", "scene_a:src/tab", out / "t.csv", "--cache", cache).exit_code == 0
    assert (out / "t.csv").read_text().splitlines()[0] == '"x","y","z"'
    gscd("artifact", "export", "scene_a:src/tab", out / "t.ply", "--cache", cache)
    head, _, body = (out / "t.ply").read_bytes().partition(b"end_header\n")
    assert b"element vertex 3" in head and len(body) == 3 * 12
    assert np.allclose(np.frombuffer(body, "<f4").reshape(3, 3)[:, 0], [1, 2, 3])
    import cv2

    gscd("artifact", "export", "scene_a:clip/out", out / "frames", "--cache", cache)
    f0 = cv2.imread(str(out / "frames" / "frame_00000.png"), cv2.IMREAD_UNCHANGED)
    f2 = cv2.imread(str(out / "frames" / "frame_00002.png"), cv2.IMREAD_UNCHANGED)
    assert f0.shape == (4, 5) and f0.max() == 0 and f2.min() == 255  # float stack normalised to 0..255
    assert np.load(out / "frames" / "array.npy").shape == (3, 4, 5)
    gscd("artifact", "export", "scene_a:double", out / "d.txt", "--cache", cache)  # the stage's own exporter
    assert float((out / "d.txt").read_text()) == 2 * 20 * 6
    gscd("artifact", "export", "scene_a:src/files", out / "files", "--cache", cache)
    assert (out / "files" / "copy.txt").read_text() == (scene / "values.txt").read_text()
    r = gscd("artifact", "export", "scene_a:src", out / "x", "--cache", cache)
    assert r.exit_code == 2 and "give SCENE:STAGE/OUTPUT" in r.stderr


def test_help_does_not_import_heavy_modules():
    code = ("import sys\nfrom gscd.cli import app\ntry:\n    app(['--help'], prog_name='gscd')\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('zarr', 'distributed', 'torch', 'pyarrow', 'dask') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=subprocess_env(), timeout=60)
    assert "HEAVY []" in out.stdout, out.stdout + out.stderr
    assert "dag" in out.stdout and "cache" in out.stdout and "artifact" in out.stdout


def _command_paths(group, prefix=()):
    for name, cmd in group.commands.items():
        yield (*prefix, name)
        if hasattr(cmd, "commands"):  # a group (typer ships its own click)
            yield from _command_paths(cmd, (*prefix, name))


def test_every_command_prints_its_help():
    # Help texts go through rich markup: a "[/...]" in one (as "SCENE:STAGE[/OUTPUT]" was)
    # raised MarkupError instead of printing the help.
    import typer

    root = typer.main.get_command(app)
    paths = list(_command_paths(root))
    assert ("artifact", "export") in paths and ("dag", "run") in paths
    for path in paths:
        res = runner.invoke(app, [*path, "--help"])
        assert res.exit_code == 0, (path, res.output, res.exception)
        assert "Usage" in res.output, path


@pytest.mark.parametrize("var", ["GSCD_TORCH_THREADS", "GSCD_WORKERS", "GSCD_RENDER_THREADS"])
def test_a_bad_thread_or_worker_count_is_named_before_anything_runs(var, scene, tmp_path, monkeypatch):
    monkeypatch.setenv(var, "two")
    r = gscd("dag", "run", "--scene", scene, "--cache", tmp_path / "cache", "--workflow", TOY)
    assert r.exit_code == 2, r.output
    assert r.stderr.strip() == f"error: {var}: expected a positive int or 'auto', got 'two'"
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").rglob("manifest.json"))
