"""Loading a workflow TOML and a scene into a validated DAG (``Pipeline``)."""

from __future__ import annotations

import importlib
import os
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .spec import ENV_FACTS, REGISTRY, InputError, SceneRef, Source, StageSpec, parse_source

SYNTH_STAGE = "synth"
_STAGE_TABLE_KEYS = {"module", "inputs", "params"}


def workflows_dir() -> Path:
    env = os.environ.get("GSCD_WORKFLOWS")
    if env:
        return Path(env)
    import gscd

    return Path(gscd.__file__).resolve().parents[1] / "workflows"


def default_workflow() -> Path:
    return workflows_dir() / "cd.toml"


def data_root(cli_value: str | None) -> Path:
    return Path(cli_value or os.environ.get("GSCD_DATA") or "data")


def _read_toml(path: Path, what: str) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{what} {path}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{what} {path}: malformed TOML ({e})") from None


@dataclass
class SceneInfo:
    name: str
    path: Path | None
    config: dict
    synth: dict | None = None
    """The scene TOML's [synth] table when the scene is synthesised by the ``synth`` stage."""

    def ref(self, path: Path | None = None) -> SceneRef:
        return SceneRef(self.name, path if path is not None else self.path, self.config)


def known_scenes() -> list[str]:
    d = workflows_dir() / "scenes"
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def resolve_scene(arg: str, data_root_arg: str | None = None) -> SceneInfo:
    """``--scene NAME|PATH``: a NAME resolves workflows/scenes/NAME.toml; a PATH is a folder."""
    if not arg:
        raise InputError("--scene: a scene NAME or folder PATH is required")
    looks_like_path = os.sep in arg or arg.startswith(".") or Path(arg).is_dir()
    if looks_like_path:
        p = Path(arg).expanduser()
        if not p.is_dir():
            raise InputError(f"--scene {arg}: not a folder (expected a scene folder or a scene name "
                             f"from {workflows_dir() / 'scenes'}: {', '.join(known_scenes()) or 'none'})")
        p = p.resolve()
        return SceneInfo(p.name, p, {})
    toml_path = workflows_dir() / "scenes" / f"{arg}.toml"
    if not toml_path.is_file():
        raise InputError(f"--scene {arg}: no scene named {arg!r} (no {toml_path}); known scenes: "
                         f"{', '.join(known_scenes()) or 'none'}; or pass a scene folder path")
    cfg = _read_toml(toml_path, "scene")
    scene_tbl = cfg.get("scene", {})
    if "synth" in cfg:
        if not isinstance(cfg["synth"], dict):
            raise InputError(f"scene {toml_path}: [synth] must be a table")
        return SceneInfo(arg, None, cfg, synth=dict(cfg["synth"]))
    if "path" not in scene_tbl:
        raise InputError(f"scene {toml_path}: needs [scene] path = \"...\" or a [synth] table")
    p = Path(str(scene_tbl["path"])).expanduser()
    if not p.is_absolute():
        p = data_root(data_root_arg) / p
    if not p.is_dir():
        hint = scene_tbl.get("missing_hint", "")
        raise InputError(f"scene {arg}: folder {p} not found" + (f"; {hint}" if hint else ""))
    return SceneInfo(arg, p.resolve(), cfg)


@dataclass
class Node:
    name: str
    spec: StageSpec
    params: Any
    params_json: dict
    inputs: dict[str, Source | None]
    """Argument name -> source; None for an optional input whose stage is not in the workflow."""
    deps: list[str] = field(default_factory=list)


@dataclass
class Pipeline:
    workflow_path: Path
    scene: SceneInfo
    nodes: dict[str, Node]
    order: list[str]

    def ancestors(self, name: str) -> set[str]:
        seen: set[str] = set()
        todo = list(self.nodes[name].deps)
        while todo:
            n = todo.pop()
            if n not in seen:
                seen.add(n)
                todo.extend(self.nodes[n].deps)
        return seen

    def check_stage(self, name: str, flag: str) -> str:
        if name not in self.nodes:
            raise InputError(f"{flag} {name}: unknown stage; stages in this workflow: {', '.join(self.order)}")
        return name


def parse_sets(sets: list[str]) -> dict[str, dict[str, str]]:
    """``--set stage.param=value`` items -> {stage: {param: raw string}}."""
    out: dict[str, dict[str, str]] = {}
    for item in sets or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise InputError(f"--set {item}: expected STAGE.PARAM=VALUE")
        lhs, value = item.split("=", 1)
        st, param = lhs.split(".", 1)
        out.setdefault(st.strip(), {})[param.strip()] = value
    return out


def _import_stage(name: str, module: str, wf: Path) -> StageSpec:
    spec = REGISTRY.get(name)
    if spec is None or spec.module != module:
        try:
            if module in sys.modules:  # imported before, but another module took the name since: re-register
                importlib.reload(sys.modules[module])
            else:
                importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and (module == e.name or module.startswith(e.name + ".")):
                raise InputError(f"workflow {wf}: stage {name!r}: module {module!r} not found "
                                 f"(add stages/{name}.py or set [stages.{name}] module)") from None
            raise
        spec = REGISTRY.get(name)
    if spec is None or spec.module != module:
        raise InputError(f"workflow {wf}: module {module!r} declares no stage named {name!r}")
    return spec


def _authors_config_params(scene: SceneInfo, specs: dict[str, StageSpec]) -> dict[str, dict[str, Any]]:
    """Params from the 3DGS-CD authors' ``configs.json`` beside the scene's ``transforms.json``.

    They sit between the workflow's params and the scene TOML's ``[params]`` / ``--set`` in
    precedence. Keys that map nowhere, or onto a stage or param this workflow lacks, are reported
    on stderr rather than dropped silently.
    """
    if scene.path is None or not (scene.path / "configs.json").is_file():
        return {}
    import dataclasses
    import json

    from gscd.scene.configs_json import describe_unknown, params_from_configs

    path = scene.path / "configs.json"
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: malformed JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise InputError(f"{path}: expected a JSON object of hyper-parameters")
    try:
        overrides, unknown = params_from_configs(cfg)
    except ValueError as e:
        raise InputError(f"{path}: {e}") from None
    out: dict[str, dict[str, Any]] = {}
    skipped = []
    for stage_name, values in overrides.items():
        spec = specs.get(stage_name)
        fields = {f.name for f in dataclasses.fields(spec.params)} if spec is not None else set()
        for k, v in values.items():
            if k in fields:
                out.setdefault(stage_name, {})[k] = v
            else:
                skipped.append(f"{stage_name}.{k}")
    if unknown:
        for line in describe_unknown(unknown, cfg).splitlines():
            sys.stderr.write(f"warning: {path}: {line}\n")
    if skipped:
        sys.stderr.write(f"warning: {path}: targets not in this workflow, not applied: {', '.join(skipped)}\n")
    return out


def load_pipeline(workflow: Path | str | None, scene: SceneInfo, sets: list[str] | None = None,
                  enable: list[str] | None = None) -> Pipeline:
    """The validated DAG of ``workflow`` on ``scene``; ``enable`` adds stages listed in the
    workflow's ``[workflow] optional`` (off unless asked for, e.g. the slow ``update``)."""
    wf = Path(workflow) if workflow else default_workflow()
    doc = _read_toml(wf, "workflow")
    names = doc.get("workflow", {}).get("stages")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"workflow {wf}: needs [workflow] stages = [\"stage\", ...] (a list of stage names)")
    optional = doc.get("workflow", {}).get("optional", [])
    if not isinstance(optional, list) or not all(isinstance(n, str) for n in optional):
        raise InputError(f"workflow {wf}: [workflow] optional must be a list of stage names")
    names = list(dict.fromkeys(names))
    for e in enable or []:
        if e not in optional and e not in names:
            raise InputError(f"--with {e}: not an optional stage of workflow {wf}; optional: {', '.join(optional) or 'none'}")
        if e not in names:
            names.append(e)
    tables = doc.get("stages", {})
    if scene.synth is not None and SYNTH_STAGE not in names:
        names.append(SYNTH_STAGE)
    tables = {t: v for t, v in tables.items() if t in names or t not in optional}  # tables of disabled optional stages wait
    for t in tables:
        if t not in names:
            raise InputError(f"workflow {wf}: [stages.{t}] configures a stage not in [workflow] stages")
    set_params = parse_sets(sets or [])
    scene_params = scene.config.get("params", {})
    for label, src in (("--set", set_params), (f"scene {scene.name} [params]", scene_params)):
        for st in src:
            if st not in names:
                hint = f" (optional: add --with {st})" if st in optional else ""
                raise InputError(f"{label}: unknown stage {st!r}{hint}; stages in this workflow: {', '.join(names)}")

    specs: dict[str, StageSpec] = {}
    raw_inputs: dict[str, dict[str, str | Source]] = {}
    for name in names:
        tbl = tables.get(name, {})
        bad = set(tbl) - _STAGE_TABLE_KEYS
        if bad:
            raise InputError(f"workflow {wf}: [stages.{name}] unknown key {sorted(bad)[0]!r}; valid: module, inputs, params")
        default_mod = "stages.synth" if name == SYNTH_STAGE else f"stages.{name}"
        spec = _import_stage(name, tbl.get("module", default_mod), wf)
        specs[name] = spec
        inputs: dict[str, Source] = dict(spec.inputs)
        for arg, src in tbl.get("inputs", {}).items():
            if arg not in spec.inputs:
                raise InputError(f"workflow {wf}: [stages.{name}.inputs] {arg!r} is not an input of {name!r}; "
                                 f"inputs: {', '.join(spec.inputs) or 'none'}")
            inputs[arg] = parse_source(src, f"workflow {wf}: [stages.{name}.inputs] {arg}")
        raw_inputs[name] = inputs
        for fact in spec.env:
            if fact not in ENV_FACTS:
                raise InputError(f"stage {name!r}: unknown environment fact {fact!r}; registered: {', '.join(sorted(ENV_FACTS))}")

    authors_params = _authors_config_params(scene, specs)
    nodes: dict[str, Node] = {}
    for name in names:
        spec = specs[name]
        merged: dict[str, Any] = dict(tables.get(name, {}).get("params", {}))
        merged.update(authors_params.get(name, {}))
        if name == SYNTH_STAGE and scene.synth is not None:
            merged.update(scene.synth)
        merged.update(scene_params.get(name, {}))
        merged.update(set_params.get(name, {}))
        params, canon = spec.make_params(merged, where=f"stage {name!r} params")
        inputs: dict[str, Source | None] = {}
        deps: list[str] = []
        for arg, src in raw_inputs[name].items():
            if src.is_scene:
                if scene.synth is not None and name != SYNTH_STAGE:
                    if "scene" not in specs[SYNTH_STAGE].outputs:
                        raise InputError(f"stage {SYNTH_STAGE!r} declares no 'scene' output")
                    src = Source(SYNTH_STAGE, "scene")
                    deps.append(SYNTH_STAGE)
                inputs[arg] = src
                continue
            if src.stage not in specs:
                if src.optional:
                    inputs[arg] = None
                    continue
                raise InputError(f"workflow {wf}: stage {name!r} input {arg!r} reads {src}: unknown stage "
                                 f"{src.stage!r}; stages in this workflow: {', '.join(names)}")
            if src.output not in specs[src.stage].outputs:
                raise InputError(f"workflow {wf}: stage {name!r} input {arg!r} reads {src}: stage {src.stage!r} "
                                 f"has no output {src.output!r}; outputs: {', '.join(specs[src.stage].outputs)}")
            inputs[arg] = src
            deps.append(src.stage)
        nodes[name] = Node(name, spec, params, canon, inputs, sorted(set(deps)))

    order = _toposort(nodes, wf)
    return Pipeline(wf, scene, nodes, order)


def _toposort(nodes: dict[str, Node], wf: Path) -> list[str]:
    order: list[str] = []
    state: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(n: str, path: list[str]) -> None:
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cyc = path[path.index(n):] + [n]
            raise InputError(f"workflow {wf}: cycle {' -> '.join(cyc)}")
        state[n] = 1
        for d in nodes[n].deps:
            visit(d, path + [n])
        state[n] = 2
        order.append(n)

    for n in nodes:  # workflow order decides ties, so the order is stable
        visit(n, [])
    return order
