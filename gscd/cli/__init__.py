"""The ``gscd`` command line: ``gscd dag ...``, ``gscd cache ...``, ``gscd artifact ...``, ``gscd scene ...``.

Exit codes: 0 ok, 1 a stage failed, 2 bad input (one line on stderr, no traceback).
Heavy libraries (zarr, pyarrow, dask, torch) load only inside commands that need them.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import List, Optional

import typer
from typer.core import TyperGroup

SCENE_HELP = "Scene tools (list, validate, synthesise) from gscd.scene."


class _RootGroup(TyperGroup):
    """Mounts ``gscd scene`` from gscd.scene.cli lazily: imported only when invoked."""

    _resolving = False

    def list_commands(self, ctx):
        names = list(super().list_commands(ctx))
        if "scene" not in names and _scene_cli_exists():
            names.append("scene")
        return names

    def resolve_command(self, ctx, args):
        self._resolving = True
        try:
            return super().resolve_command(ctx, args)
        finally:
            self._resolving = False

    def get_command(self, ctx, name):
        if name != "scene":
            return super().get_command(ctx, name)
        if not _scene_cli_exists():
            return None
        if not self._resolving:  # help listing: a placeholder keeps `gscd --help` light
            import click

            return click.Command("scene", help=SCENE_HELP, short_help=SCENE_HELP)
        from gscd.scene.cli import app as scene_app

        cmd = typer.main.get_command(scene_app)
        cmd.name = "scene"
        return cmd


@functools.lru_cache(maxsize=1)
def _scene_cli_exists() -> bool:
    import gscd

    return (Path(gscd.__file__).parent / "scene" / "cli.py").is_file()


app = typer.Typer(cls=_RootGroup, no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="gscd: 3D Gaussian Splatting change detection as a stage-cached DAG.")
dag_app = typer.Typer(no_args_is_help=True, help="Run and inspect the stage DAG.")
cache_app = typer.Typer(no_args_is_help=True, help="Inspect and maintain the artifact store.")
artifact_app = typer.Typer(no_args_is_help=True, help="Export artifacts to common formats.")
app.add_typer(dag_app, name="dag")
app.add_typer(cache_app, name="cache")
app.add_typer(artifact_app, name="artifact")


def _fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _guard(fn):
    """Turn InputError (and bad-input ValueErrors from the engine) into one line + exit 2."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from gscd.engine import InputError

        try:
            return fn(*a, **kw)
        except InputError as e:
            _fail(str(e))

    return wrapper


ScenOpt = typer.Option(..., "--scene", help="Scene NAME (workflows/scenes/NAME.toml) or a scene folder PATH.")
WfOpt = typer.Option(None, "--workflow", help="Workflow TOML (default: workflows/cd.toml).")
CacheOpt = typer.Option(None, "--cache", help="Store root, a path or fsspec URL (default: cache/, env GSCD_CACHE).")
DataOpt = typer.Option(None, "--data-root", help="Root for relative scene paths (default: env GSCD_DATA, else ./data).")
SetOpt = typer.Option(None, "--set", help="Param override STAGE.PARAM=VALUE (repeatable).")
WithOpt = typer.Option(None, "--with", help="Also run this optional stage of the workflow, e.g. update (repeatable).")


def _pipeline(scene: str, workflow: Optional[Path], data_root: Optional[str], sets=None, enable=None):
    from gscd.engine.workflow import load_pipeline, resolve_scene

    return load_pipeline(workflow, resolve_scene(scene, data_root), list(sets or []), list(enable or []))


def _store(cache: Optional[str]):
    from gscd.engine.store import Store, default_cache_url

    return Store(cache or default_cache_url())


# ------------------------------------------------------------------------------------- dag
@dag_app.command("run")
@_guard
def dag_run(scene: str = ScenOpt, until: Optional[str] = typer.Option(None, help="Run this stage and its ancestors."),
            only: Optional[str] = typer.Option(None, help="Run only this stage (its inputs must be cached)."),
            force: Optional[List[str]] = typer.Option(None, help="Rebuild this stage even if cached (repeatable)."),
            set_: Optional[List[str]] = SetOpt, with_: Optional[List[str]] = WithOpt,
            executor: str = typer.Option("local", help="local (threads) or dask (Dask distributed)."),
            scheduler: Optional[str] = typer.Option(None, help="Dask scheduler address (default: a LocalCluster on 127.0.0.1)."),
            jobs: int = typer.Option(1, help="Independent stages run at once."),
            report: Optional[Path] = typer.Option(None, help="Write [{stage, status, seconds, key}, ...] JSON here."),
            strict_code: bool = typer.Option(False, "--strict-code", help="Make the stage code fingerprint part of the key."),
            workflow: Optional[Path] = WfOpt, cache: Optional[str] = CacheOpt, data_root: Optional[str] = DataOpt):
    """Run the DAG in topological order; print per stage hit / ran / skipped / failed and why."""
    from gscd.engine import run_dag

    if executor not in ("local", "dask"):
        _fail(f"--executor {executor}: expected 'local' or 'dask'")
    if jobs < 1:
        _fail(f"--jobs {jobs}: expected a positive int")
    colors = {"hit": "green", "ran": "cyan", "skipped": "yellow", "failed": "red"}

    def show(r):
        key = (r.key or "-")[:12]
        typer.echo(f"{r.stage:<12} " + typer.style(f"{r.status:<7}", fg=colors[r.status]) +
                   f" {r.seconds:7.2f}s  {key:<12}  {r.reason}")

    results = run_dag(scene, workflow=workflow, cache=cache, sets=set_, until=until, only=only, force=force or (),
                      executor=executor, jobs=jobs, scheduler=scheduler, data_root=data_root, strict_code=strict_code,
                      quiet=False, on_result=show, enable=with_ or ())
    if report:
        report.write_text(json.dumps([{"stage": r.stage, "status": r.status, "seconds": r.seconds, "key": r.key}
                                      for r in results], indent=1) + "\n")
    ev = next((r for r in results if r.stage == "evaluate" and r.status in ("hit", "ran")), None)
    if ev is not None:
        from gscd.engine.artifacts import read_output

        store = _store(cache)
        m = store.manifest(ev.key)
        if m and m["outputs"].get("summary", {}).get("kind") == "json":
            summary = read_output(store, ev.key, "summary", "json")
            typer.echo("--- summary")
            for k, v in (summary.items() if isinstance(summary, dict) else enumerate(summary)):
                typer.echo(f"{k}: {v}")
    input_errors = [r for r in results if r.input_error]
    if input_errors:
        _fail(input_errors[0].reason, 2)
    if any(r.status == "failed" for r in results):
        raise typer.Exit(1)
    if only and any(r.status == "skipped" and r.stage == only for r in results):
        _fail(f"--only {only}: its inputs are not all cached; run without --only first", 1)


@dag_app.command("status")
@_guard
def dag_status(scene: str = ScenOpt, set_: Optional[List[str]] = SetOpt, with_: Optional[List[str]] = WithOpt,
               strict_code: bool = typer.Option(False, "--strict-code"),
               workflow: Optional[Path] = WfOpt, cache: Optional[str] = CacheOpt, data_root: Optional[str] = DataOpt):
    """Per stage: cached / stale (with the reason) / missing. Builds nothing."""
    from gscd.engine.runner import Engine

    engine = Engine(_pipeline(scene, workflow, data_root, set_, with_), _store(cache), strict_code=strict_code, quiet=True)
    for name, state, detail, key in engine.status():
        typer.echo(f"{name:<12} {state:<8} {(key or '-')[:12]:<12}  {detail}")


@dag_app.command("show")
@_guard
def dag_show(dot: bool = typer.Option(False, "--dot", help="Graphviz dot output."),
             scene: Optional[str] = typer.Option(None, help="Scene (adds `synth` for synthetic scenes)."),
             workflow: Optional[Path] = WfOpt, data_root: Optional[str] = DataOpt):
    """The stages in topological order with their inputs and outputs."""
    from gscd.engine.workflow import SceneInfo, load_pipeline, resolve_scene

    sc = resolve_scene(scene, data_root) if scene else SceneInfo("-", None, {})
    pl = load_pipeline(workflow, sc)
    if dot:
        typer.echo("digraph gscd {\n  rankdir=LR;")
        for n in pl.order:
            for arg, src in pl.nodes[n].inputs.items():
                if src is not None and not src.is_scene:
                    typer.echo(f'  "{src.stage}" -> "{n}" [label="{src.output}"];')
                elif src is not None:
                    typer.echo(f'  "scene" -> "{n}";')
        typer.echo("}")
        return
    for n in pl.order:
        node = pl.nodes[n]
        ins = ", ".join(f"{a}<-{s if s else '(absent)'}" for a, s in node.inputs.items()) or "-"
        outs = ", ".join(f"{o}:{k}" for o, k in node.spec.outputs.items())
        typer.echo(f"{n} (v{node.spec.version})\n  in:  {ins}\n  out: {outs}")


@dag_app.command("explain")
@_guard
def dag_explain(stage: str, scene: Optional[str] = typer.Option(None, help="Scene whose overrides to apply."),
                set_: Optional[List[str]] = SetOpt, workflow: Optional[Path] = WfOpt, data_root: Optional[str] = DataOpt):
    """A stage's params: type, default, current value, docstring."""
    from gscd.engine.workflow import SceneInfo, load_pipeline, resolve_scene

    sc = resolve_scene(scene, data_root) if scene else SceneInfo("-", None, {})
    pl = load_pipeline(workflow, sc, list(set_ or []))
    node = pl.nodes[pl.check_stage(stage, "explain")]
    spec = node.spec
    typer.echo(f"{stage} v{spec.version} ({spec.module}.{spec.fn.__name__})")
    doc = (spec.fn.__doc__ or "").strip()
    if doc:
        typer.echo(f"  {doc.splitlines()[0]}")
    typer.echo(f"  inputs: {', '.join(f'{a}<-{s}' for a, s in node.inputs.items()) or '-'}")
    typer.echo(f"  outputs: {', '.join(f'{o}:{k}' for o, k in spec.outputs.items())}")
    if spec.env:
        typer.echo(f"  env: {', '.join(spec.env)}")
    if spec.resources:
        typer.echo(f"  resources: {spec.resources}")
    from gscd.engine.spec import _type_name

    for p in spec.param_info:
        cur = node.params_json.get(p.name)
        mark = "" if cur == p.default or (isinstance(p.default, tuple) and list(p.default) == cur) else "  (changed)"
        typer.echo(f"  {p.name}: {_type_name(p.type)} = {json.dumps(cur)}  [default {json.dumps(p.default)}]{mark}")
        for line in p.doc.splitlines():
            typer.echo(f"      {line}")


# ------------------------------------------------------------------------------------- cache
def _resolve_target(store, target: str) -> tuple[str, dict]:
    from gscd.engine import InputError

    if ":" in target:
        scene, stage = target.split(":", 1)
        stage = stage.split("/", 1)[0]
        ref = store.ref_get(scene, stage)
        if not ref:
            raise InputError(f"{target}: no ref for scene {scene!r} stage {stage!r} in {store.url} (run the stage first)")
        key = ref["key"]
    else:
        matches = [k for k in store.keys() if k.startswith(target)] if target else []
        if len(matches) != 1:
            raise InputError(f"{target}: {'no' if not matches else 'ambiguous'} key prefix in {store.url}")
        key = matches[0]
    m = store.manifest(key)
    if m is None:
        raise InputError(f"{target}: entry {key} is missing from {store.url} (deleted or quarantined)")
    return key, m


@cache_app.command("ls")
@_guard
def cache_ls(scene: Optional[str] = typer.Option(None, help="Only this scene's refs."), cache: Optional[str] = CacheOpt):
    """Refs (scene, stage, current key, entry size) and unreferenced entry count."""
    store = _store(cache)
    referenced = set()
    for sc, st, doc in store.refs():
        referenced.update(h["key"] for h in doc["history"])
        if scene and sc != scene:
            continue
        ok = "ok" if store.has(doc["key"]) else "MISSING"
        typer.echo(f"{sc:<20} {st:<12} {doc['key'][:12]}  {ok}  history={len(doc['history'])}")
    if not scene:
        typer.echo(f"entries: {len(store.keys())} ({len(set(store.keys()) - referenced)} unreferenced)")


@cache_app.command("show")
@_guard
def cache_show(target: str = typer.Argument(..., help="KEY (or unique prefix) or SCENE:STAGE."), cache: Optional[str] = CacheOpt):
    """The manifest plus one summary line per artifact (shapes, dtypes, row counts)."""
    from gscd.engine.artifacts import summarize

    store = _store(cache)
    key, m = _resolve_target(store, target)
    typer.echo(f"key: {key}\nstage: {m['stage']} v{m['version']} (scene {m['scene']})")
    typer.echo(f"params: {json.dumps(m['params'])}")
    for a, i in m["inputs"].items():
        typer.echo(f"input {a}: {i['source']} digest={i['digest']}")
    typer.echo(f"env: {json.dumps(m['key_doc']['env'])}\nseconds: {m['timings']['seconds']:.3f}")
    typer.echo(f"packages: {json.dumps(m['packages'])}")
    for name, o in m["outputs"].items():
        typer.echo(f"output {name}: {summarize(store, key, name, o['kind'])}")
    for line in m.get("log", []):
        typer.echo(f"log {line}")


@cache_app.command("verify")
@_guard
def cache_verify(cache: Optional[str] = CacheOpt):
    """Re-hash every entry; move corrupt ones to quarantine/. Exit 1 when any was corrupt."""
    store = _store(cache)
    bad = 0
    keys = store.keys()
    for key in keys:
        m = store.manifest(key)
        expected = {f: d for o in (m or {}).get("outputs", {}).values() for f, d in o["files"].items()}
        actual = store.file_digests(key) if m else {}
        if m is None or expected != actual:
            diff = sorted(set(expected.items()) ^ set(actual.items()))
            where = diff[0][0] if diff else "manifest.json"
            dest = store.quarantine(key)
            typer.echo(f"CORRUPT {key} ({where}) -> {dest}")
            bad += 1
    typer.echo(f"verified {len(keys)} entries, {bad} corrupt")
    if bad:
        raise typer.Exit(1)


@cache_app.command("gc")
@_guard
def cache_gc(keep_last: int = typer.Option(1, help="Entries kept per (scene, stage) ref history."),
             dry_run: bool = typer.Option(False, "--dry-run", help="Only list what would be deleted."),
             cache: Optional[str] = CacheOpt):
    """Delete entries not among the last N of any ref, and stale build folders."""
    if keep_last < 1:
        _fail(f"--keep-last {keep_last}: expected >= 1")
    store = _store(cache)
    keep = set()
    for _, _, doc in store.refs():
        keep.update(h["key"] for h in doc["history"][-keep_last:])
    doomed = [k for k in store.keys() if k not in keep]
    for k in doomed:
        typer.echo(f"{'would delete' if dry_run else 'deleted'} {k}")
        if not dry_run:
            store.delete(k)
    for t in store.stale_tmp():
        if not dry_run:
            store.fs.rm(t, recursive=True)
    typer.echo(f"{len(doomed)} entries {'to delete' if dry_run else 'deleted'}, {len(keep)} kept")


# ------------------------------------------------------------------------------------- artifact
@artifact_app.command("export")
@_guard
def artifact_export(target: str = typer.Argument(..., help="SCENE:STAGE/OUTPUT, or SCENE:STAGE when the stage has one output."),
                    out: Path = typer.Argument(..., help="Output file or folder (format from the suffix)."),
                    cache: Optional[str] = CacheOpt):
    """PNG per frame for image/mask stacks, Parquet/CSV/PLY for tables, copies for dirs and JSON."""
    from gscd.engine import InputError
    from gscd.engine.export import default_output, export_output

    store = _store(cache)
    key, m = _resolve_target(store, target)
    name = target.split(":", 1)[1].split("/", 1)[1] if "/" in target.split(":", 1)[-1] else None
    if name is None:
        name = default_output(m)
        if name is None:
            raise InputError(f"{target}: stage {m['stage']!r} has outputs {', '.join(m['outputs'])}; give SCENE:STAGE/OUTPUT")
    if name not in m["outputs"]:
        raise InputError(f"{target}: stage {m['stage']!r} has no output {name!r}; outputs: {', '.join(m['outputs'])}")
    written = export_output(store, key, m, name, out)
    typer.echo(f"wrote {len(written)} file(s) under {out}")


def main() -> None:  # pragma: no cover - console entry for `python -m gscd.cli`
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
