"""Keys, cache lookups and builds of single stages (``Engine``), and the local executor."""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

from . import artifacts
from .ctx import Ctx
from .hashing import KEY_SCHEMA, canonical_json, digest_file, digest_files, digest_json
from .spec import ENV_FACTS, FilePath, InputError, resolve_file_param
from .store import Store
from .workflow import SYNTH_STAGE, Pipeline

_PACKAGES = ("gscd", "numpy", "zarr", "pyarrow", "torch", "blake3")


@lru_cache(maxsize=1)
def package_versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for p in _PACKAGES:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = None
    return out


@dataclass
class Result:
    stage: str
    status: str  # hit | ran | skipped | failed
    seconds: float = 0.0
    key: str | None = None
    reason: str = ""
    input_error: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


def explain_change(old: dict | None, new: dict) -> str:
    """Why ``new`` differs from ``old`` (both key documents), e.g. "param sigma: 1.0 -> 2.0"."""
    if old is None:
        return "new (no earlier build)"
    why = []
    if old.get("version") != new.get("version"):
        why.append(f"version {old.get('version')} -> {new.get('version')}")
    op, np_ = old.get("params", {}), new.get("params", {})
    for k in sorted(set(op) | set(np_)):
        if op.get(k) != np_.get(k):
            why.append(f"param {k}: {canonical_json(op.get(k))} -> {canonical_json(np_.get(k))}")
    oi, ni = old.get("inputs", {}), new.get("inputs", {})
    for k in sorted(set(oi) | set(ni)):
        if oi.get(k) != ni.get(k):
            why.append(f"input {k} changed")
    oe, ne = old.get("env", {}), new.get("env", {})
    for k in sorted(set(oe) | set(ne)):
        if oe.get(k) != ne.get(k):
            why.append(f"env {k}: {oe.get(k)} -> {ne.get(k)}")
    of, nf = old.get("files", {}), new.get("files", {})
    for k in sorted(set(of) | set(nf)):
        if of.get(k) != nf.get(k) and op.get(k) == np_.get(k):
            why.append(f"file {k} content changed")
    if old.get("code") != new.get("code"):
        why.append("code changed")
    if old.get("schema") != new.get("schema"):
        why.append("key schema changed")
    return "; ".join(why) or "same key document, entry missing (deleted or quarantined)"


class Engine:
    """Computes keys and builds stages of one pipeline against one store."""

    def __init__(self, pipeline: Pipeline, store: Store, strict_code: bool = False, force: set[str] | None = None,
                 quiet: bool = False):
        self.pl = pipeline
        self.store = store
        self.strict_code = strict_code
        self.force = set(force or ())
        self.quiet = quiet
        self._scene_digest: str | None = None
        self._env: dict[str, object] = {}

    # ---------------------------------------------------------------- keys
    def scene_digest(self) -> str:
        if self._scene_digest is None:
            self._scene_digest = self.store.file_index.folder_digest(self.pl.scene.path)
        return self._scene_digest

    def env_value(self, fact: str):
        if fact not in self._env:
            self._env[fact] = ENV_FACTS[fact]()
        return self._env[fact]

    def key_doc(self, name: str, up: dict[str, str]) -> dict | None:
        """Key document of ``name`` given upstream keys; None when an upstream is not built."""
        node = self.pl.nodes[name]
        inputs: dict[str, str | None] = {}
        for arg, src in node.inputs.items():
            if src is None:
                inputs[arg] = None
            elif src.is_scene:
                inputs[arg] = digest_json(self.pl.scene.config) if name == SYNTH_STAGE else self.scene_digest()
            else:
                m = self.store.manifest(up[src.stage]) if src.stage in up else None
                if m is None:
                    return None
                inputs[arg] = m["outputs"][src.output]["digest"]
        doc = {"schema": KEY_SCHEMA, "stage": name, "version": node.spec.version, "params": node.params_json,
               "inputs": inputs, "env": {f: self.env_value(f) for f in node.spec.env}}
        files = {}
        for p in node.spec.param_info:
            if p.type is FilePath:
                f = resolve_file_param(node.params_json.get(p.name) or "", self.pl.scene.path)
                files[p.name] = self.store.file_index.digest(f) if f is not None else None
        if files:
            doc["files"] = files
        if name == SYNTH_STAGE and "scene" not in node.inputs:
            doc["scene"] = self.pl.scene.name
        if self.strict_code:
            doc["code"] = node.spec.fingerprint
        return doc

    @staticmethod
    def key_of(doc: dict) -> str:
        return digest_json(doc)

    def previous_doc(self, name: str) -> dict | None:
        ref = self.store.ref_get(self.pl.scene.name, name)
        m = self.store.manifest(ref["key"]) if ref and ref.get("key") else None
        return m["key_doc"] if m else None

    def code_drift(self, name: str, key: str) -> bool:
        m = self.store.manifest(key)
        return bool(m) and m.get("fingerprint") != self.pl.nodes[name].spec.fingerprint

    # ---------------------------------------------------------------- one stage
    def process(self, name: str, up: dict[str, str], lookup_only: bool = False) -> Result:
        """Cache hit, or build (under the per-key lock). ``up``: keys of the upstream stages."""
        t0 = time.perf_counter()
        doc = self.key_doc(name, up)
        if doc is None:
            missing = [d for d in self.pl.nodes[name].deps if d not in up]
            return Result(name, "skipped", 0.0, None, f"upstream not built: {', '.join(missing)}")
        key = self.key_of(doc)
        forced = name in self.force
        if not forced and self.store.has(key):
            self.store.ref_set(self.pl.scene.name, name, key)
            return Result(name, "hit", time.perf_counter() - t0, key, "cached")
        if lookup_only:
            return Result(name, "skipped", 0.0, key, "not cached (--only runs just the selected stage)")
        reason = "forced (--force)" if forced else explain_change(self.previous_doc(name), doc)
        with self.store.lock(key):
            if not forced and self.store.has(key):  # a concurrent run built it while we waited
                self.store.ref_set(self.pl.scene.name, name, key)
                return Result(name, "hit", time.perf_counter() - t0, key, "built by a concurrent run")
            try:
                self._build(name, key, doc, up)
            except InputError as e:
                return Result(name, "failed", time.perf_counter() - t0, key, str(e), input_error=True)
            except Exception as e:  # noqa: BLE001 - a stage failure is reported, never raised
                tb = traceback.format_exc()
                log = self._write_failure_log(name, tb)
                if not self.quiet:
                    print(tb, file=sys.stderr)
                return Result(name, "failed", time.perf_counter() - t0, key,
                              f"{type(e).__name__}: {e}" + (f" (log: {log})" if log else ""))
            self.force.discard(name)
        self.store.ref_set(self.pl.scene.name, name, key)
        return Result(name, "ran", time.perf_counter() - t0, key, reason)

    def _inputs(self, name: str, up: dict[str, str]):
        node = self.pl.nodes[name]
        values = {}
        for arg, src in node.inputs.items():
            if src is None:
                values[arg] = None
            elif src.is_scene:
                values[arg] = self.pl.scene.ref()
            else:
                kind = self.pl.nodes[src.stage].spec.outputs[src.output]
                v = artifacts.read_output(self.store, up[src.stage], src.output, kind)
                if src.stage == SYNTH_STAGE and src.output == "scene" and self.pl.scene.synth is not None:
                    v = self.pl.scene.ref(Path(v))
                values[arg] = v
        return values

    def _scene_ref(self, up: dict[str, str]):
        sc = self.pl.scene
        if sc.synth is not None and SYNTH_STAGE in up:
            return sc.ref(artifacts.read_output(self.store, up[SYNTH_STAGE], "scene", "dir"))
        return sc.ref()

    def _build(self, name: str, key: str, doc: dict, up: dict[str, str]) -> None:
        from gscd.runtime import configure_threads, stage_running

        node = self.pl.nodes[name]
        spec = node.spec
        build = self.store.new_build_dir(key)
        try:
            values = self._inputs(name, up)
            dir_outs = {o for o, k in spec.outputs.items() if k == "dir"}
            ctx = Ctx(name, self._scene_ref(up), {f: doc["env"][f] for f in spec.env}, build, dir_outs, self.quiet)
            configure_threads()
            started = time.time()
            t0 = time.perf_counter()
            with stage_running():  # (parallel_map forks only while no other stage runs)
                result = spec.fn(ctx, node.params, **values)
            seconds = time.perf_counter() - t0
            if result is None and dir_outs == set(spec.outputs):
                result = {}
            if not isinstance(result, dict):
                raise TypeError(f"stage {name!r} returned {type(result).__name__}; expected a dict of outputs")
            extra = set(result) - set(spec.outputs)
            missing = {o for o in spec.outputs if o not in result and spec.outputs[o] != "dir"}
            if extra or missing:
                raise TypeError(f"stage {name!r} outputs: missing {sorted(missing)}, undeclared {sorted(extra)}; "
                                f"declared: {sorted(spec.outputs)}")
            if ctx._tmp is not None:
                shutil.rmtree(ctx._tmp, ignore_errors=True)
            outputs = {}
            for out, kind in spec.outputs.items():
                val = result.get(out)
                if kind != "dir" and val is None:
                    raise TypeError(f"stage {name!r} output {out!r}: returned None for a {kind} output")
                artifacts.write_output(kind, val, build, out, {"gscd.stage": name, "gscd.output": out})
                rel = artifacts.artifact_relpath(out, kind)
                p = build / rel
                files = ({f.relative_to(build).as_posix(): digest_file(f) for f in sorted(p.rglob("*")) if f.is_file()}
                         if p.is_dir() else {rel: digest_file(p)})
                inner = {k[len(rel) + 1:] if k != rel else "": v for k, v in files.items()}
                outputs[out] = {"kind": kind, "digest": digest_files({"kind": kind, **inner}), "files": files}
            manifest = {
                "key": key, "stage": name, "version": spec.version, "scene": self.pl.scene.name,
                "params": node.params_json, "key_doc": doc,
                "inputs": {a: {"source": str(s) if s else None, "digest": doc["inputs"][a],
                               "key": up.get(s.stage) if s is not None and not s.is_scene else None}
                           for a, s in node.inputs.items()},
                "outputs": outputs, "fingerprint": spec.fingerprint, "module": spec.module,
                "timings": {"started": started, "seconds": seconds}, "packages": package_versions(),
                "log": ctx.messages,
            }
            (build / "manifest.json").write_text(canonical_json(manifest))
            self.store.publish(build, key, replace=self.store.has(key))
        finally:
            if build.exists():
                shutil.rmtree(build, ignore_errors=True)

    def _write_failure_log(self, name: str, tb: str) -> str | None:
        if not self.store.local:
            return None
        try:
            d = Path(self.store.p("logs", self.pl.scene.name))
            d.mkdir(parents=True, exist_ok=True)
            p = d / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}.log"
            p.write_text(tb)
            return str(p)
        except OSError:
            return None

    # ---------------------------------------------------------------- status
    def status(self) -> list[tuple[str, str, str, str | None]]:
        """(stage, cached|stale|missing, detail, key) for every stage, in order, without building."""
        keys: dict[str, str] = {}
        rows = []
        for name in self.pl.order:
            doc = self.key_doc(name, keys)
            if doc is None:
                missing = [d for d in self.pl.nodes[name].deps if d not in keys]
                rows.append((name, "missing", f"upstream not built: {', '.join(missing)}", None))
                continue
            key = self.key_of(doc)
            if self.store.has(key):
                keys[name] = key
                drift = self.code_drift(name, key)
                rows.append((name, "cached", "WARNING: code changed without a version bump" if drift else "", key))
            else:
                prev = self.previous_doc(name)
                rows.append((name, "stale" if prev else "missing", explain_change(prev, doc) if prev else "never built", key))
        return rows


def plan_selection(pl: Pipeline, until: str | None, only: str | None) -> tuple[set[str], set[str]]:
    """(stages to run, stages only looked up in the cache)."""
    if only:
        pl.check_stage(only, "--only")
        return {only}, pl.ancestors(only)
    if until:
        pl.check_stage(until, "--until")
        return pl.ancestors(until) | {until}, set()
    return set(pl.order), set()


def run_local(engine: Engine, run: set[str], lookup: set[str], jobs: int = 1,
              on_result: Callable[[Result], None] | None = None) -> list[Result]:
    """Topological execution; up to ``jobs`` independent stages at once (threads)."""
    pl = engine.pl
    results: dict[str, Result] = {}
    keys: dict[str, str] = {}

    def ready(n: str) -> bool:
        return all(d in results for d in pl.nodes[n].deps)

    def finish(r: Result) -> None:
        results[r.stage] = r
        if r.status in ("hit", "ran") and r.key:
            keys[r.stage] = r.key
        if on_result:
            on_result(r)

    pending = [n for n in pl.order]
    from gscd.runtime import side_by_side

    # (Entered before any key is made: the torch_threads fact depends on it.)
    with side_by_side() if jobs > 1 else contextlib.nullcontext(), ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        running = {}
        while pending or running:
            for n in list(pending):
                if not ready(n):
                    continue
                pending.remove(n)
                if n not in run and n not in lookup:
                    finish(Result(n, "skipped", 0.0, None, "not selected"))
                    continue
                bad = [d for d in pl.nodes[n].deps if d not in keys]
                if bad:
                    finish(Result(n, "skipped", 0.0, None, f"upstream {', '.join(bad)} not available"))
                    continue
                up = {d: keys[d] for d in pl.nodes[n].deps}
                if jobs <= 1:
                    finish(engine.process(n, up, lookup_only=n in lookup))
                else:
                    running[pool.submit(engine.process, n, up, n in lookup)] = n
            if running:
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for f in done:
                    running.pop(f)
                    finish(f.result())
    return [results[n] for n in pl.order]
