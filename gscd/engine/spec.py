"""Stage declaration: the ``@stage`` decorator, ``StageSpec``, params validation, env facts.

This module is imported by every stage module, so it must stay light: no numpy, zarr, pyarrow
or torch at import time.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

OUTPUT_KINDS = ("array", "arrays", "table", "json", "dir")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class FilePath(str):
    """Param type for a path to an input file (a model to import, weights, ...).

    The file's *content* digest enters the stage's cache key (not just the path string), so an
    edited file reruns the stage. A relative path resolves against the scene folder first, then
    the working directory; the empty string means "no file".
    """


def resolve_file_param(value: str, scene_path: Path | None) -> Path | None:
    """The existing file a `FilePath` param names, or None (empty or not found)."""
    if not value:
        return None
    p = Path(value).expanduser()
    cands = [p] if p.is_absolute() else ([Path(scene_path) / p] if scene_path else []) + [p]
    return next((c for c in cands if c.is_file()), None)


class InputError(Exception):
    """Bad user input (scene, params, workflow, CLI): one line, exit code 2, nothing cached."""


@dataclass(frozen=True)
class SceneRef:
    """The scene a run works on.

    name: scene name (TOML name, or the folder name for a bare path).
    path: local folder in the 3DGS-CD layout (None only inside the ``synth`` stage, which makes it).
    config: the scene TOML as a dict ({} for a bare path).
    """

    name: str
    path: Path | None
    config: dict = field(default_factory=dict, hash=False, compare=False)


@dataclass(frozen=True)
class Source:
    """Where a stage input comes from: ``stage.output``, or the scene (``stage is None``)."""

    stage: str | None
    output: str | None
    optional: bool = False

    @property
    def is_scene(self) -> bool:
        return self.stage is None

    def __str__(self) -> str:
        return "scene" if self.is_scene else f"{'?' if self.optional else ''}{self.stage}.{self.output}"


def parse_source(text: str, where: str) -> Source:
    """Parse ``"STAGE.OUTPUT"``, ``"?STAGE.OUTPUT"`` or ``"scene"``."""
    if not isinstance(text, str):
        raise InputError(f"{where}: input source must be a string like 'stage.output' or 'scene', got {text!r}")
    if text == "scene":
        return Source(None, None)
    optional = text.startswith("?")
    body = text[1:] if optional else text
    parts = body.split(".")
    if len(parts) != 2 or not all(_NAME_RE.match(p) for p in parts):
        raise InputError(f"{where}: bad input source {text!r}; expected 'STAGE.OUTPUT', '?STAGE.OUTPUT' or 'scene'")
    return Source(parts[0], parts[1], optional)


# --------------------------------------------------------------------------- params

def _field_docs(cls: type) -> dict[str, str]:
    """Docstrings of dataclass fields: the string literal right after each annotated field, in
    the class or, for inherited fields, in the base that declares them."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            docs.update(_own_field_docs(base))
    docs.update(_own_field_docs(cls))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(src)
    cdef = next((n for n in tree.body if isinstance(n, ast.ClassDef)), None)
    docs: dict[str, str] = {}
    if cdef is None:
        return docs
    body = cdef.body
    for node, nxt in zip(body, body[1:] + [None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _parse_text(text: str) -> Any:
    """A CLI string as a JSON/TOML-ish literal (for non-str targets)."""
    import json

    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except ValueError:
        pass
    if "," in text:
        return [_parse_text(p) for p in text.split(",")]
    return text


def coerce(value: Any, tp: Any, where: str) -> Any:
    """Validate ``value`` against the annotation ``tp`` and return its canonical form.

    Canonical: ints for int fields (1.0 -> 1), floats for float fields (1 -> 1.0), lists for
    list/tuple fields. CLI strings are parsed for non-str targets.
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null") and type(None) in args):
            if type(None) in args:
                return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, where)
            except InputError:
                pass
        raise InputError(f"{where}: {value!r} is not a valid {_type_name(tp)}")
    if origin is Literal:
        for a in args:
            cand = value
            if isinstance(value, str) and not isinstance(a, str):
                cand = _parse_text(value)
            if type(cand) is type(a) and cand == a:
                return a
        raise InputError(f"{where}: {value!r} is not one of {list(args)}")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = _parse_text(value)
            if not isinstance(value, list):
                value = [value]
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list ({_type_name(tp)}), got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise InputError(f"{where}: expected {len(args)} items ({_type_name(tp)}), got {len(value)}")
            return [coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        item = args[0] if args else Any
        return [coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, str):
            value = _parse_text(value)
        if isinstance(value, bool):
            return value
        raise InputError(f"{where}: expected a bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, str):
            value = _parse_text(value)
        if isinstance(value, bool):
            raise InputError(f"{where}: expected an int, got the bool {value!r}")
        if isinstance(value, int):
            return int(value)
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise InputError(f"{where}: expected an int, got {value!r}")
    if tp is float:
        if isinstance(value, str):
            value = _parse_text(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a float, got {value!r}")
        return float(value)
    if tp is str or tp is FilePath:
        if isinstance(value, str):
            return str(value)
        raise InputError(f"{where}: expected a string, got {value!r}")
    raise InputError(f"{where}: unsupported param type {_type_name(tp)}")


@dataclass(frozen=True)
class ParamInfo:
    name: str
    type: Any
    default: Any
    doc: str


def params_info(cls: type) -> list[ParamInfo]:
    """Fields of a params dataclass with resolved types, defaults and docstrings."""
    hints = typing.get_type_hints(cls)
    docs = _field_docs(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = dataclasses.MISSING
        out.append(ParamInfo(f.name, hints.get(f.name, Any), default, docs.get(f.name, "")))
    return out


# --------------------------------------------------------------------------- spec

@dataclass
class StageSpec:
    """A declared stage. Built by ``@stage``; the engine reads everything from here."""

    name: str
    version: str
    fn: Callable
    params: type | None
    inputs: dict[str, Source]
    outputs: dict[str, str]
    env: tuple[str, ...] = ()
    resources: dict[str, float] = field(default_factory=dict)
    module: str = ""
    _fingerprint: str | None = field(default=None, repr=False)
    _info: list[ParamInfo] | None = field(default=None, repr=False)

    @property
    def param_info(self) -> list[ParamInfo]:
        if self._info is None:
            self._info = params_info(self.params) if self.params is not None else []
        return self._info

    def make_params(self, overrides: Mapping[str, Any], where: str = "") -> tuple[Any, dict]:
        """(dataclass instance, canonical JSON dict) from defaults + overrides (validated)."""
        where = where or f"stage {self.name}"
        info = {p.name: p for p in self.param_info}
        unknown = sorted(set(overrides) - set(info))
        if unknown:
            valid = ", ".join(info) or "(none)"
            raise InputError(f"{where}: unknown param {unknown[0]!r} for stage {self.name!r}; valid params: {valid}")
        canon = {}
        for name, p in info.items():
            val = overrides[name] if name in overrides else p.default
            canon[name] = coerce(val, p.type, f"{self.name}.{name}")
        if self.params is None:
            return None, {}
        kwargs = {}
        for name, p in info.items():
            v = canon[name]
            if typing.get_origin(p.type) is tuple and v is not None:
                v = tuple(v)
            kwargs[name] = v
        return self.params(**kwargs), canon

    @property
    def fingerprint(self) -> str:
        """blake3 of the function's AST (comments, docstrings, decorators ignored)."""
        if self._fingerprint is None:
            self._fingerprint = code_fingerprint(self.fn)
        return self._fingerprint


def code_fingerprint(fn: Callable) -> str:
    import blake3

    try:
        src = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError):
        return "unavailable"
    tree = ast.parse(src)
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            node.decorator_list = []
            b = node.body
            if b and isinstance(b[0], ast.Expr) and isinstance(b[0].value, ast.Constant) and isinstance(b[0].value.value, str):
                node.body = b[1:] or [ast.Pass()]
    return blake3.blake3(ast.dump(tree, include_attributes=False).encode()).hexdigest()[:32]


REGISTRY: dict[str, StageSpec] = {}


def stage(*, name: str, version: str, params: type | None = None, inputs: Mapping[str, str] | None = None,
          outputs: Mapping[str, str], env: tuple[str, ...] | list[str] = (), resources: Mapping[str, float] | None = None):
    """Declare a stage function ``fn(ctx, params, **inputs) -> dict[output name, value]``.

    See docs/architecture.md ("Writing a stage"). Registers a ``StageSpec`` under ``name``;
    the function itself is returned unchanged (with ``.spec`` set).
    """
    where = f"stage {name!r}"
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{where}: name must be an identifier")
    if not isinstance(version, str) or not version:
        raise ValueError(f"{where}: version must be a non-empty string")
    for out, kind in dict(outputs).items():
        if not _NAME_RE.match(out):
            raise ValueError(f"{where}: output name {out!r} must be an identifier")
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"{where}: output {out!r} has kind {kind!r}; valid kinds: {', '.join(OUTPUT_KINDS)}")
    srcs = {arg: parse_source(src, f"{where} input {arg!r}") for arg, src in dict(inputs or {}).items()}
    if params is not None:
        if not dataclasses.is_dataclass(params):
            raise ValueError(f"{where}: params must be a dataclass, got {params!r}")
        for p in params_info(params):
            if p.default is dataclasses.MISSING:
                raise ValueError(f"{where}: params field {p.name!r} has no default")

    def deco(fn: Callable) -> Callable:
        spec = StageSpec(name=name, version=version, fn=fn, params=params, inputs=srcs, outputs=dict(outputs),
                         env=tuple(env), resources=dict(resources or {}), module=getattr(fn, "__module__", ""))
        REGISTRY[name] = spec
        fn.spec = spec  # type: ignore[attr-defined]
        return fn

    return deco


# --------------------------------------------------------------------------- env facts and exporters

ENV_FACTS: dict[str, Callable[[], Any]] = {}


def env_fact(name: str):
    """Register a zero-argument function returning a JSON value as environment fact ``name``."""

    def deco(fn: Callable[[], Any]) -> Callable[[], Any]:
        ENV_FACTS[name] = fn
        return fn

    return deco


EXPORTERS: dict[tuple[str, str], Callable] = {}


def exporter(stage_name: str, output: str):
    """Register ``fn(value, out_path: Path) -> list[Path]`` to export ``stage.output`` in
    ``gscd artifact export`` (``value`` is what a downstream stage would receive)."""

    def deco(fn: Callable) -> Callable:
        EXPORTERS[(stage_name, output)] = fn
        return fn

    return deco


@env_fact("torch_threads")
def _torch_threads():
    from gscd.runtime import threads_fact

    return threads_fact()
