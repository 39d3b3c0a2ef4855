"""Declarative pipelines: an ordered list of registered steps read from a TOML file, checked whole, run in order.

A pipeline file (``pipelines/*.toml``, docs/cli.md "t2s-data pipeline") holds ``[vars]`` with
defaults and ``[[step]]`` tables, each ``stage = "<registered step kind>"`` plus that kind's
options. ``load`` reads it, substitutes ``${var}`` (``--set`` overrides), resolves relative paths
against the ``workdir`` var (itself relative to the file's folder) or, without one, the file's
folder, builds every step's frozen config and checks the whole file (unknown stage or option,
missing variable, missing input, a store holding another config) before anything runs. ``run``
runs the steps in order, skips finished ones and stops at the first failing step.

Step kinds live in a registry (``register`` / ``register_data_stage``, docs/extending.md): each
names its config, its run function, what it needs and produces (``Resource``) and how to tell
whether it is finished (``StepState``), read from the store or the run folder.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib
import json
import os
import re
import socket
import time
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import T2SError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    try:
        import tomli as tomllib  # type: ignore[no-redef]
    except ModuleNotFoundError:
        tomllib = None  # type: ignore[assignment]


class PipelineError(T2SError):
    """A pipeline file that cannot run as written (every problem found, with its line and fix)."""


# ---------------------------------------------------------------------------------------------------
# What steps need and produce, and whether they are finished


@dataclass(frozen=True)
class Resource:
    """Something a step reads or writes.

    kind : ``stage`` (stage ``name`` of the store at ``path``), ``run`` (a training run folder with
    a ``step-*.ckpt``, or a checkpoint file), ``file``, ``dir`` (an input folder, e.g. a data set root)
    """

    kind: str
    path: Path | str  # a str only for a store at an fsspec URL
    name: str = ""

    def exists(self) -> bool:
        if self.kind == "stage":  # name "a|b": either stage will do
            attrs = _store_attrs(self.path)
            return attrs is not None and any(n in attrs.get("stages", {}) for n in self.name.split("|"))
        p = Path(self.path)
        if self.kind == "run":
            return p.is_file() or _latest_checkpoint(p) is not None
        if self.kind == "dir":
            return p.is_dir()
        return p.exists()

    def keys(self) -> list[tuple[str, str, str]]:
        """The (kind, path, name) keys that satisfy this need (one per alternative stage)."""
        names = self.name.split("|") if self.kind == "stage" else [self.name]
        return [(self.kind, str(self.path), n) for n in names]

    def describe(self) -> str:
        if self.kind == "stage":
            return " or ".join(f"stage {n!r}" for n in self.name.split("|")) + f" in store {self.path}"
        if self.kind == "run":
            return f"a checkpoint (step-*.ckpt) in {self.path}"
        return f"{'folder' if self.kind == 'dir' else 'file'} {self.path}"


@dataclass(frozen=True)
class StepState:
    """done: finished; partial: started, not finished (running now or interrupted); pending: not
    started (or its input is not there yet); conflict: the store / run folder holds another config."""

    state: str
    ok: int | None = None
    failed: int | None = None
    pending: int | None = None
    detail: str = ""


_CKPT_RE = re.compile(r"^step-(\d{9})\.ckpt$")


def _checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in run_dir.iterdir() if (m := _CKPT_RE.match(p.name)))


def _latest_checkpoint(path: Path) -> Path | None:
    """A checkpoint file as given, or a run folder's latest ``step-*.ckpt`` (no torch import)."""
    path = Path(path)
    if path.is_file():
        return path
    cks = _checkpoints(path)
    return cks[-1][1] if cks else None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _loc(store: Any) -> Any:
    """A store location: an fsspec URL (str) kept as given, anything else a Path."""
    return store if isinstance(store, str) and "://" in store else Path(store)


def _store_attrs(path: Any) -> dict[str, Any] | None:
    """The root attributes of a store (its zarr.json, read without zarr; through fsspec for a URL), or None."""
    try:
        if isinstance(path, str) and "://" in path:
            import fsspec

            with fsspec.open(path.rstrip("/") + "/zarr.json", "rt") as f:
                meta = json.loads(f.read())
        else:
            meta = json.loads((Path(path) / "zarr.json").read_text())
    except (OSError, ValueError):
        return None
    return meta.get("attributes", {})


def _normalise(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))  # as stored in the attrs (tuples become lists)


def data_stage_state(store: Path, stage: str, identity: dict[str, Any] | None) -> StepState:
    """State of a per-object stage from the store: done when every object is ok or failed for it and
    its stored config equals ``identity`` (None: not compared)."""
    import numpy as np

    from .store import FAILED, OK, PENDING, open_store

    attrs = _store_attrs(store)
    if attrs is None or stage not in attrs.get("stages", {}):
        return StepState("pending")
    stored = attrs["stages"][stage].get("config")
    if identity is not None and stored != _normalise(identity):
        diff = {k: (stored.get(k) if isinstance(stored, dict) else None, v) for k, v in _normalise(identity).items()
                if not isinstance(stored, dict) or stored.get(k) != v}
        return StepState("conflict", detail=f"stage {stage!r} of {store} ran with another config "
                                            f"{json.dumps(diff)} (stored, asked)")
    g = open_store(store, "r")
    n = int(g.attrs["objects"])
    st = g[f"status/{stage}"][:] if (n and f"status/{stage}" in g) else np.zeros(n, np.uint8)
    ok, failed, pending = int((st == OK).sum()), int((st == FAILED).sum()), int((st == PENDING).sum())
    return StepState("done" if pending == 0 else ("partial" if ok + failed else "pending"), ok, failed, pending)


# ---------------------------------------------------------------------------------------------------
# The registry of step kinds


@dataclass(frozen=True)
class Opt:
    """One option of a step kind. type: str, int, float, bool, path, list, paths (a list of paths)."""

    type: str
    default: Any = None
    required: bool = False


@dataclass(frozen=True)
class StepKind:
    """A kind of pipeline step.

    options : the TOML keys a step of this kind accepts (a callable is called once, lazily)
    build : resolved options (paths absolute, types checked) -> the frozen config, validated
    run : (config, ExecConfig, progress) -> result (a StageResult has ``failed``)
    needs / produces : config -> Resources; a need must exist or be produced by an earlier step
    state : config -> StepState (whether the step is finished), read from what it wrote
    data : a per-object data stage (objects may fail alone; ``fail_on_object_errors`` applies)
    """

    name: str
    summary: str
    options: dict[str, Opt] | Callable[[], dict[str, Opt]]
    build: Callable[[dict[str, Any]], Any]
    run: Callable[[Any, Any, Any], Any]
    needs: Callable[[Any], list[Resource]]
    produces: Callable[[Any], list[Resource]]
    state: Callable[[Any], StepState]
    data: bool = True
    default_workers: int | None = None

    def option_specs(self) -> dict[str, Opt]:
        return self.options() if callable(self.options) else self.options


_REGISTRY: dict[str, StepKind] = {}
COMMON_OPTIONS = {"stage": Opt("str", required=True), "name": Opt("str"), "workers": Opt("int"),
                  "fail_on_object_errors": Opt("bool", False)}


def register(kind: StepKind) -> None:
    """Add (or replace) a step kind."""
    _REGISTRY[kind.name] = kind


def available() -> list[str]:
    return sorted(_REGISTRY)


def get_kind(name: str) -> StepKind:
    return _REGISTRY[name]


def _resolve(target: str) -> Any:
    mod, attr = target.split(":")
    return getattr(importlib.import_module(mod), attr)


def _opt_type(hint: Any) -> str | None:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _opt_type(args[0]) if len(args) == 1 else None
    if origin in (tuple, list):
        return "list"
    return {int: "int", float: "float", bool: "bool", str: "str", Path: "path"}.get(hint)


def options_from_dataclass(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Opt]:
    """The options of a frozen config dataclass: its flat fields (nested configs are not settable)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        t = _opt_type(hints[f.name])
        if f.name in exclude or t is None:
            continue
        missing = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if missing else (f.default if f.default is not dataclasses.MISSING else f.default_factory())
        out[f.name] = Opt(t, default, required=missing)
    return out


def _build_from_dataclass(cls: type) -> Callable[[dict[str, Any]], Any]:
    def build(opts: dict[str, Any]) -> Any:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}
        cfg = cls(**kw)
        if hasattr(cfg, "validate"):
            cfg.validate()
        return cfg

    return build


def register_data_stage(name: str, config: str, run: str, *, stage: str | Callable[[Any], str] | None = None,
                        needs: tuple[str, ...] = ("sdf",), extra_needs: Callable[[Any], list[Resource]] | None = None,
                        summary: str = "", exclude: tuple[str, ...] = (), default_workers: int | None = None,
                        build: Callable[[dict[str, Any]], Any] | None = None,
                        options: Callable[[], dict[str, Opt]] | None = None,
                        state: Callable[[Any], StepState] | None = None) -> None:
    """Register a per-object stage whose config dataclass (``"module:Class"``) has a ``store`` field,
    ``validate()`` and ``identity()``, and whose ``run`` (``"module:function"``) returns a StageResult.

    Options are the config's flat fields; ``stage`` is the store's stage name (default ``name``, or a
    function of the config); ``needs`` are stages of the same store that must exist before it.
    """
    stage_of = stage if callable(stage) else (lambda cfg, s=stage or name: s)

    def _needs(cfg: Any) -> list[Resource]:
        out = [Resource("stage", _loc(cfg.store), n) for n in needs]
        return out + (extra_needs(cfg) if extra_needs else [])

    register(StepKind(
        name=name, summary=summary,
        options=options or (lambda: options_from_dataclass(_resolve(config), exclude)),
        build=build or (lambda opts: _build_from_dataclass(_resolve(config))(opts)),
        run=lambda cfg, execution, progress: _resolve(run)(cfg, execution, progress),
        needs=_needs,
        produces=lambda cfg: [Resource("stage", _loc(cfg.store), stage_of(cfg))],
        state=state or (lambda cfg: data_stage_state(_loc(cfg.store), stage_of(cfg), cfg.identity())),
        default_workers=default_workers,
    ))


# --- built-in kinds -----------------------------------------------------------------------------------

def _sdf_options() -> dict[str, Opt]:
    from .stages.sdf import SdfConfig

    opts = options_from_dataclass(SdfConfig)
    opts.update(root=Opt("path"), categories=Opt("list", ()), split_file=Opt("path"), limit=Opt("int"))
    return opts


def _sdf_build(opts: dict[str, Any]) -> Any:
    from .datasets import DatasetConfig, get_reader
    from .stages.sdf import SdfConfig

    data = DatasetConfig(root=opts.pop("root", None), categories=tuple(opts.pop("categories", ())),
                         split_file=opts.pop("split_file", None), limit=opts.pop("limit", None))
    get_reader(opts["dataset"])  # unknown data set: ConfigError naming the available ones
    cfg = SdfConfig(data=data, **opts)
    cfg.validate()
    return cfg


def _sdf_state(cfg: Any) -> StepState:
    attrs = _store_attrs(_loc(cfg.store))
    if attrs is not None:
        want = {"name": cfg.dataset, "root": str(cfg.data.root) if cfg.data.root else None,
                "categories": list(cfg.data.categories), "limit": cfg.data.limit,
                "split_file": str(cfg.data.split_file) if cfg.data.split_file else None}
        have = attrs.get("dataset", {})

        def same(k: str) -> bool:
            a, b = have.get(k), want[k]
            if k in ("root", "split_file") and a and b:  # the CLI stores absolute(), the pipeline normpath()
                return Path(a).resolve() == Path(b).resolve()
            return a == b

        diff = {k: (have.get(k), v) for k, v in want.items() if not same(k)}
        if diff:
            return StepState("conflict", detail=f"store {cfg.store} holds another object list {json.dumps(diff)} "
                                                "(stored, asked)")
    return data_stage_state(_loc(cfg.store), "sdf", cfg.identity())


def _sdf_needs(cfg: Any) -> list[Resource]:
    return [Resource("dir", Path(cfg.data.root))] if cfg.data.root is not None else []


def _touch_stage(cfg: Any) -> str:
    return f"touch-{cfg.mode}"


def _activevt_needs(cfg: Any) -> list[Resource]:
    return [Resource("dir", Path(cfg.root))]


def _encode_state(cfg: Any) -> StepState:
    ckpt = _latest_checkpoint(Path(cfg.checkpoint))
    if ckpt is None:
        return StepState("pending", detail="waits for a checkpoint")
    st = data_stage_state(_loc(cfg.store), "encode", None)
    if st.state == "pending":
        return st
    stored = (_store_attrs(_loc(cfg.store)) or {}).get("stages", {}).get("encode", {}).get("config", {})
    if stored.get("checkpoint_sha256") != _sha256(ckpt):
        return StepState("conflict", st.ok, st.failed, st.pending,
                         f"the latents of {cfg.store} were written by another checkpoint than {ckpt}; "
                         f"re-encode with `t2s-data encode --store {cfg.store} --checkpoint {ckpt} --force`")
    return st


def _eval_build(opts: dict[str, Any]) -> Any:
    from t2s_train.evaluate import EvalConfig

    out = opts.pop("out")
    cfg = EvalConfig(**opts)
    cfg.validate()
    return _EvalStep(cfg, Path(out))


@dataclass(frozen=True)
class _EvalStep:
    eval: Any  # t2s_train.evaluate.EvalConfig
    out: Path  # OUT.csv / OUT.json

    @property
    def json(self) -> Path:
        stem = self.out.with_suffix("") if self.out.suffix in (".csv", ".json") else self.out
        return stem.with_suffix(".json")


def _eval_state(step: _EvalStep) -> StepState:
    ckpt = _latest_checkpoint(Path(step.eval.checkpoint))
    try:
        summary = json.loads(step.json.read_text())["summary"]
    except (OSError, ValueError, KeyError):
        return StepState("pending")
    e = step.eval
    same = (ckpt is not None and summary.get("checkpoint") == str(ckpt.absolute())
            and summary.get("store") == str(e.store) and summary.get("split") == e.split
            and summary.get("points") == e.points and summary.get("draws") == e.draws)
    if not same:  # evaluation is cheap and writes nothing else: rerun it rather than refuse
        return StepState("pending", detail=f"{step.json} is of another checkpoint or options")
    return StepState("done", detail=f"{summary.get('objects')} objects, IoU {summary.get('iou_mean', float('nan')):.3f}")


def _eval_run(step: _EvalStep, execution: Any, progress: Any) -> Any:
    from t2s_train.evaluate import run, write

    res = run(step.eval)
    write(res, step.out)
    return res


def _register_builtins() -> None:
    register(StepKind(
        "sdf", "meshes of a data set -> normalised 64³ T-SDFs (t2s-data sdf)", _sdf_options, _sdf_build,
        lambda cfg, ex, pr: _resolve("t2s_data.stages.sdf:run")(cfg, ex, pr), _sdf_needs,
        lambda cfg: [Resource("stage", _loc(cfg.store), "sdf")], _sdf_state))
    register_data_stage("render-touch", "t2s_data.stages.touch:TouchConfig", "t2s_data.stages.touch:run",
                        stage=_touch_stage, summary="simulated grasps or pokes (t2s-data render-touch)")
    register_data_stage("render-view", "t2s_data.stages.view:ViewConfig", "t2s_data.stages.view:run",
                        stage="view", summary="initial RGB view (t2s-data render-view)")
    register_data_stage("import-activevt", "t2s_data.stages.activevt:ImportConfig", "t2s_data.stages.activevt:run",
                        extra_needs=_activevt_needs, summary="ActiveVT's pre-rendered grasps (t2s-data import-activevt)")
    register_data_stage("encode", "t2s_data.stages.encode:EncodeConfig", "t2s_data.stages.encode:run",
                        extra_needs=lambda cfg: [Resource("run", Path(cfg.checkpoint))], default_workers=1,
                        state=_encode_state, summary="VQ-VAE latents of every object (t2s-data encode)")
    from .pipeline_steps import register_all, register_training

    register_training("train-vqvae", "train the 3D VQ-VAE (t2s-train vqvae); done when its final checkpoint exists",
                      "t2s_train.recipes.vqvae:TrainConfig", "t2s_train.recipes.vqvae:run",
                      positional=("store", "out"), needs=lambda cfg: [Resource("stage", _loc(cfg.store), "sdf")])
    register_all()
    register(StepKind(
        "eval-vqvae", "IoU / Chamfer of decoded shapes (t2s-eval vqvae --out OUT)",
        lambda: {**options_from_dataclass(_resolve("t2s_train.evaluate:EvalConfig")), "out": Opt("path", required=True)},
        _eval_build, _eval_run,
        lambda s: [Resource("stage", _loc(s.eval.store), "sdf"), Resource("run", Path(s.eval.checkpoint))],
        lambda s: [Resource("file", s.json)], _eval_state, data=False))


_register_builtins()


# ---------------------------------------------------------------------------------------------------
# Reading a pipeline file


@dataclass
class Step:
    index: int  # 1-based
    kind: StepKind
    config: Any
    label: str
    line: int
    fail_on_object_errors: bool = False
    workers: int | None = None

    @property
    def title(self) -> str:
        return f"step {self.index} ({self.label}, line {self.line})"


@dataclass
class Pipeline:
    path: Path
    base: Path  # relative paths of the file are relative to this folder
    vars: dict[str, Any]
    steps: list[Step]
    description: str = ""

    @property
    def state_path(self) -> Path:
        return self.base / f".t2s-pipeline-{self.path.stem}.json"


_VAR_RE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_KEY_RE = re.compile(r"""^\s*(?:"([^"]+)"|'([^']+)'|([A-Za-z0-9_-]+))\s*=""")
_HEADER_RE = re.compile(r"^\s*\[(\[)?\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]")


@dataclass
class _Lines:
    """Line numbers (1-based) of tables and keys, found in the TOML text."""

    steps: list[int] = field(default_factory=list)
    step_keys: list[dict[str, int]] = field(default_factory=list)
    vars: dict[str, int] = field(default_factory=dict)
    top: dict[str, int] = field(default_factory=dict)

    @classmethod
    def scan(cls, text: str) -> "_Lines":
        out, section = cls(), "top"
        for no, line in enumerate(text.splitlines(), 1):
            if line.lstrip().startswith("#"):
                continue
            h = _HEADER_RE.match(line)
            if h:
                name = h.group(2).strip()
                if h.group(1) and name == "step":
                    out.steps.append(no)
                    out.step_keys.append({})
                    section = "step"
                else:
                    section = "vars" if name == "vars" else "other"
                    out.top.setdefault(name.split(".")[0], no)
                continue
            k = _KEY_RE.match(line)
            if k:
                key = next(g for g in k.groups() if g)
                if section == "step":
                    out.step_keys[-1].setdefault(key, no)
                elif section == "vars":
                    out.vars.setdefault(key, no)
                elif section == "top":
                    out.top.setdefault(key, no)
        return out

    def step_line(self, i: int, key: str | None = None) -> int:
        if i >= len(self.steps):
            return 0
        return self.step_keys[i].get(key, self.steps[i]) if key else self.steps[i]


def parse_set(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["root=/data", "limit=4"]`` -> ``{"root": "/data", "limit": 4}`` (TOML scalars typed, else strings)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise PipelineError(f"--set {item!r}: expected NAME=VALUE, e.g. --set root=/data/ActiveDataset")
        out[key] = _scalar(value.strip())
    return out


def _scalar(text: str) -> Any:
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except Exception:
        return text
    return v if isinstance(v, (bool, int, float)) else text


def _substitute(value: Any, variables: dict[str, Any], missing: set[str]) -> Any:
    if isinstance(value, str):
        m = _VAR_RE.fullmatch(value)
        if m:  # the whole string is one variable: keep its type (an int stays an int)
            name = m.group(1)
            if name not in variables:
                missing.add(name)
                return value
            return variables[name]

        def repl(m: re.Match) -> str:
            if m.group(1) not in variables:
                missing.add(m.group(1))
                return m.group(0)
            return str(variables[m.group(1)])

        return _VAR_RE.sub(repl, value)
    if isinstance(value, list):
        return [_substitute(v, variables, missing) for v in value]
    if isinstance(value, dict):
        return {k: _substitute(v, variables, missing) for k, v in value.items()}
    return value


def _resolve_vars(raw: dict[str, Any], overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, set[str]]]:
    """Variables with overrides, each ``${other}`` inside substituted; the missing names per variable."""
    values = {**raw, **overrides}
    missing: dict[str, set[str]] = {}
    for _ in range(len(values) + 1):
        changed = False
        for k, v in values.items():
            miss: set[str] = set()
            new = _substitute(v, {n: x for n, x in values.items() if n != k}, miss)
            if new != v:
                values[k], changed = new, True
            if miss:
                missing[k] = miss
        if not changed:
            break
    for k, v in values.items():
        if isinstance(v, str) and _VAR_RE.search(v) and k not in missing:
            missing[k] = set(_VAR_RE.findall(v))  # a cycle
    return values, missing


def _coerce(value: Any, opt: Opt, base: Path) -> Any:
    t = opt.type
    if t == "path":
        if not isinstance(value, str):
            raise ValueError(f"a path (string) expected, got {value!r}")
        if "://" in value:  # an fsspec URL (a store location, docs/stores.md): kept as given
            return value.rstrip("/") if not value.endswith("://") else value
        p = Path(value).expanduser()
        return Path(os.path.normpath(p if p.is_absolute() else base / p))
    if t == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if not isinstance(value, bool):
            raise ValueError(f"true or false expected, got {value!r}")
        return value
    if t == "int":
        if isinstance(value, str) and re.fullmatch(r"[+-]?\d+", value.strip()):
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"an integer expected, got {value!r}")
        return value
    if t == "float":
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"a number expected, got {value!r}")
        return float(value)
    if t in ("list", "paths"):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list):
            raise ValueError(f"a list expected, got {value!r}")
        return [_coerce(v, Opt("path"), base) for v in value] if t == "paths" else value
    if not isinstance(value, str):
        raise ValueError(f"a string expected, got {value!r}")
    return value


def _close(name: str, choices) -> str:
    m = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {m[0]!r}?)" if m else ""


def load(path: Path, overrides: dict[str, Any] | None = None, check_conflicts: bool = True) -> Pipeline:
    """Read and check a whole pipeline file; PipelineError lists every problem, each with its line and fix.

    ``check_conflicts=False`` (``pipeline status``) leaves a store holding another config to the
    step's state ("conflict") instead of refusing the file.
    """
    path = Path(path).expanduser().absolute()
    if tomllib is None:
        raise PipelineError("reading pipeline files on Python 3.10 needs tomli: `pip install tomli`")
    try:
        text = path.read_text()
    except OSError as exc:
        raise PipelineError(f"cannot read pipeline file {path} ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"{path} is not valid TOML: {exc}") from None
    lines = _Lines.scan(text)
    overrides = dict(overrides or {})
    errors: list[str] = []
    where = lambda no: f"{path.name}:{no}" if no else path.name  # noqa: E731

    for key in doc:
        if key not in ("vars", "step", "description"):
            errors.append(f"{where(lines.top.get(key, 0))}: unknown top-level key {key!r}{_close(key, ['vars', 'step'])}; "
                          "a pipeline holds `description`, a vars table and step tables")
    raw_vars = doc.get("vars", {})
    if not isinstance(raw_vars, dict):
        raise PipelineError(f"{where(lines.top.get('vars', 0))}: `vars` must be a table")
    referenced = set(_VAR_RE.findall(text))
    for k in overrides:
        if k not in raw_vars and k not in referenced:
            errors.append(f"--set {k}=…: the pipeline has no variable {k!r}{_close(k, list(raw_vars) + list(referenced))}; "
                          f"its variables: {', '.join(sorted(set(raw_vars) | referenced)) or 'none'}")
    variables, var_missing = _resolve_vars(raw_vars, overrides)
    for k, miss in var_missing.items():
        for m in sorted(miss):
            errors.append(f"{where(lines.vars.get(k, 0))}: variable {k!r} uses ${{{m}}}, which is not defined; "
                          f"add `{m} = ...` to the vars table or run with --set {m}=VALUE")
    base = path.parent
    if "workdir" in variables and not var_missing.get("workdir"):
        wd = Path(str(variables["workdir"])).expanduser()
        base = Path(os.path.normpath(wd if wd.is_absolute() else path.parent / wd))

    raw_steps = doc.get("step", [])
    if not isinstance(raw_steps, list) or not raw_steps:
        errors.append(f"{path.name}: no steps; add step tables (double-bracketed `step`) with `stage = \"...\"` "
                      f"(available: {', '.join(available())})")
        raw_steps = []
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps):
        no = lines.step_line(i)
        stage = raw.get("stage")
        if not isinstance(stage, str):
            errors.append(f"{where(no)}: step {i + 1} has no `stage = \"...\"` (available: {', '.join(available())})")
            continue
        if stage not in _REGISTRY:
            errors.append(f"{where(lines.step_line(i, 'stage'))}: step {i + 1}: unknown stage {stage!r}"
                          f"{_close(stage, _REGISTRY)}; available: {', '.join(available())}")
            continue
        kind = _REGISTRY[stage]
        specs = kind.option_specs()
        allowed = {**specs, **COMMON_OPTIONS}
        label = raw.get("name") if isinstance(raw.get("name"), str) else stage
        title = f"step {i + 1} ({label})"
        opts: dict[str, Any] = {}
        bad = False
        for key, value in raw.items():
            kno = lines.step_line(i, key)
            if key not in allowed:
                errors.append(f"{where(kno)}: {title}: unknown option {key!r}{_close(key, allowed)}; "
                              f"{stage} accepts {', '.join(sorted(specs))}")
                bad = True
                continue
            miss: set[str] = set()
            value = _substitute(value, variables, miss)
            for m in sorted(miss):
                errors.append(f"{where(kno)}: {title}: option {key!r} uses ${{{m}}}, which is not defined; "
                              f"run with --set {m}=VALUE (or add `{m} = ...` to the vars table)")
            if miss:
                bad = True
                continue
            try:
                opts[key] = _coerce(value, allowed[key], base)
            except ValueError as exc:
                errors.append(f"{where(kno)}: {title}: option {key!r}: {exc}")
                bad = True
        for key, spec in specs.items():
            if spec.required and key not in opts and key not in raw:
                errors.append(f"{where(no)}: {title}: option {key!r} is required")
                bad = True
        if not kind.data and "fail_on_object_errors" in raw:
            errors.append(f"{where(lines.step_line(i, 'fail_on_object_errors'))}: {title}: fail_on_object_errors "
                          f"applies to per-object data stages, not to {stage}")
        if bad:
            continue
        common = {k: opts.pop(k) for k in list(opts) if k in COMMON_OPTIONS}
        try:
            cfg = kind.build(dict(opts))
        except T2SError as exc:
            errors.append(f"{where(no)}: {title}: {exc}")
            continue
        except (TypeError, ValueError) as exc:
            errors.append(f"{where(no)}: {title}: cannot build its config: {exc}")
            continue
        steps.append(Step(i + 1, kind, cfg, label, no, bool(common.get("fail_on_object_errors", False)),
                          common.get("workers")))

    if not errors:
        errors += _check_inputs(steps, path.name, check_conflicts)
    if errors:
        raise PipelineError(f"pipeline {path} cannot run ({len(errors)} problem{'s' * (len(errors) > 1)}, "
                            "nothing was run):\n  " + "\n  ".join(errors))
    return Pipeline(path, base, variables, steps, str(doc.get("description", "")))


def _check_inputs(steps: list[Step], fname: str, check_conflicts: bool = True) -> list[str]:
    """Every need exists or is produced by an earlier step; no store holds another config."""
    errors: list[str] = []
    produced: dict[tuple, Step] = {}
    unfinished: set[tuple] = set()  # produced by an earlier step that is not done yet
    for s in steps:
        needs = s.kind.needs(s.config)
        for r in needs:
            if any(k in produced for k in r.keys()) or r.exists():
                continue
            kinds = " or ".join(repr(_stage_kind(n)) for n in r.name.split("|"))
            hint = {"stage": f"add a step with stage = {kinds} writing store = \"{r.path}\" before it, "
                             "or point this step's store at a store that has it",
                    "run": "add the training step (train-vqvae, train-touch-cnn, train-diffusion, ...) with out = that "
                           "folder before it, or point this option at an existing run",
                    "dir": "fix the path or set the variable that holds it, e.g. --set root=/data/...",
                    }.get(r.kind, "create it, or add a step that writes it before this one")
            errors.append(f"{fname}:{s.line}: {s.title}: needs {r.describe()}, which does not exist and no earlier "
                          f"step produces; {hint}")
        depends_on_unfinished = any(k in unfinished for r in needs for k in r.keys())
        st = None
        if not depends_on_unfinished:
            st = safe_state(s)
            if st.state == "conflict" and check_conflicts:
                errors.append(f"{fname}:{s.line}: {s.title}: {st.detail}; change this step's options back, or use "
                              "another store / out folder (e.g. --set workdir=...)")
        for r in s.kind.produces(s.config):
            key = (r.kind, str(r.path), r.name)
            produced[key] = s
            if depends_on_unfinished or st is None or st.state != "done":
                unfinished.add(key)
    return errors


def _stage_kind(stage: str) -> str:
    return {"view": "render-view", "touch-grasp": "render-touch", "touch-poke": "render-touch"}.get(stage, stage)


def safe_state(step: Step) -> StepState:
    try:
        return step.kind.state(step.config)
    except T2SError as exc:
        return StepState("conflict", detail=str(exc))


# ---------------------------------------------------------------------------------------------------
# Running


@dataclass(frozen=True)
class StepOutcome:
    step: Step
    action: str  # "skipped" (done before), "ran", "failed"
    state: StepState
    result: Any = None
    error: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class PipelineResult:
    outcomes: list[StepOutcome]

    @property
    def failed(self) -> StepOutcome | None:
        return next((o for o in self.outcomes if o.action == "failed"), None)

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def _read_state_file(p: Pipeline) -> dict[str, Any]:
    try:
        return json.loads(p.state_path.read_text())
    except (OSError, ValueError):
        return {}


def _write_state_file(p: Pipeline, **updates: Any) -> None:
    d = {**_read_state_file(p), **updates}
    p.base.mkdir(parents=True, exist_ok=True)
    tmp = p.state_path.with_name(p.state_path.name + ".tmp")
    tmp.write_text(json.dumps(d, indent=2, default=str) + "\n")
    os.replace(tmp, p.state_path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run(pipeline: Pipeline, execution: Any = None, progress: Callable[[str], Any] | None = None,
        echo: Callable[[str], None] = lambda msg: None,
        on_step: Callable[[StepOutcome], None] = lambda outcome: None) -> PipelineResult:
    """Run the steps in order; skip finished ones; stop at the first failing one.

    ``execution`` (ExecConfig) applies to every data step (a step's ``workers`` is the default when
    it gives none); ``progress(label)`` returns a stage progress callback (``t2s_data.ui.progress_bar``);
    ``on_step(outcome)`` is called after each step that ran.
    A step is skipped when its state is done and no step producing its inputs ran in this call (a
    done data step with failed objects and ``fail_on_object_errors`` reruns, retrying them).
    """
    from .runner import ExecConfig

    execution = execution or ExecConfig()
    outcomes: list[StepOutcome] = []
    changed: set[tuple] = set()  # resources rewritten in this call
    for s in pipeline.steps:
        needs = {k for r in s.kind.needs(s.config) for k in r.keys()}
        produces = [(r.kind, str(r.path), r.name) for r in s.kind.produces(s.config)]
        before = safe_state(s)
        strict_retry = s.kind.data and s.fail_on_object_errors and bool(before.failed)  # retry the failed ones
        if before.state == "done" and not (needs & changed) and not strict_retry:
            echo(f"{s.title}: done before ({_counts(before)}), skipped")
            outcomes.append(StepOutcome(s, "skipped", before))
            continue
        ex = execution
        if execution.workers is None and (s.workers or s.kind.default_workers):
            ex = dataclasses.replace(execution, workers=s.workers or s.kind.default_workers)
        echo(f"{s.title}: running {s.kind.name}")
        _write_state_file(pipeline, pid=os.getpid(), host=socket.gethostname(), step=s.index,
                          started=time.time(), failed=None)
        t0 = time.perf_counter()
        try:
            result = s.kind.run(s.config, ex, progress(s.label) if progress else None)
        except T2SError as exc:
            msg = f"{s.title} failed: {exc}"
            _write_state_file(pipeline, pid=None, failed={"step": s.index, "error": str(exc), "at": time.time()})
            outcomes.append(StepOutcome(s, "failed", safe_state(s), error=msg, seconds=time.perf_counter() - t0))
            return PipelineResult(outcomes)
        except BaseException as exc:
            if not isinstance(exc, KeyboardInterrupt):
                _write_state_file(pipeline, failed={"step": s.index, "error": f"{type(exc).__name__}: {exc}",
                                                    "at": time.time()})
            _write_state_file(pipeline, pid=None)
            raise
        changed.update(produces)
        after = safe_state(s)
        failed = int(getattr(result, "failed", 0) or 0)
        if s.kind.data and s.fail_on_object_errors and failed:
            msg = (f"{s.title} failed: {failed} objects failed and the step says fail_on_object_errors = true; "
                   f"see `t2s-data info {getattr(s.config, 'store', '')}` for the reasons")
            _write_state_file(pipeline, pid=None, failed={"step": s.index, "error": msg, "at": time.time()})
            outcomes.append(StepOutcome(s, "failed", after, result, msg, time.perf_counter() - t0))
            return PipelineResult(outcomes)
        _write_state_file(pipeline, pid=None)
        outcomes.append(StepOutcome(s, "ran", after, result, seconds=time.perf_counter() - t0))
        on_step(outcomes[-1])
    return PipelineResult(outcomes)


def _counts(st: StepState) -> str:
    if st.ok is None:
        return st.detail or st.state
    return f"{st.ok} ok, {st.failed} failed" + (f", {st.pending} pending" if st.pending else "")


def status(pipeline: Pipeline) -> list[tuple[Step, StepState]]:
    """Each step's state: done, running (a live `pipeline run` is on it), running? (started, not
    finished: interrupted, or running elsewhere), pending, failed (the last run stopped there), conflict."""
    rec = _read_state_file(pipeline)
    live = rec.get("pid") and rec.get("host") == socket.gethostname() and _alive(int(rec["pid"]))
    out = []
    for s in pipeline.steps:
        st = safe_state(s)
        if st.state == "done" and s.kind.data and s.fail_on_object_errors and st.failed:
            st = dataclasses.replace(st, state="failed", detail="objects failed and fail_on_object_errors = true")
        elif st.state != "done":
            if live and rec.get("step") == s.index:
                st = dataclasses.replace(st, state="running")
            elif (rec.get("failed") or {}).get("step") == s.index:
                st = dataclasses.replace(st, state="failed", detail=rec["failed"]["error"])
            elif st.state == "partial":
                st = dataclasses.replace(st, state="running?", detail=st.detail or "started, not finished "
                                         "(interrupted, or running elsewhere): `pipeline run` resumes it")
        out.append((s, st))
    return out


def describe_kinds() -> Iterator[tuple[str, str]]:
    for name in available():
        yield name, _REGISTRY[name].summary
