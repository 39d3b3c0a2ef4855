"""The vocabulary of pipelines: what a step needs and produces (``Resource``), whether it is finished
(``StepState``), its options (``Opt``) and its kind (``StepKind``), with the helpers that read them
from a store or a config dataclass without torch. docs/extending.md shows how a plugin uses them.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import T2SError
from ..runfolder import latest_checkpoint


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
            attrs = store_attrs(self.path)
            return attrs is not None and any(n in attrs.get("stages", {}) for n in self.name.split("|"))
        p = Path(self.path)
        if self.kind == "run":
            return p.is_file() or latest_checkpoint(p) is not None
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


def store_loc(store: Any) -> Any:
    """A store location: an fsspec URL (str) kept as given, anything else a Path."""
    return store if isinstance(store, str) and "://" in store else Path(store)


def store_attrs(path: Any) -> dict[str, Any] | None:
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


def normalise(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))  # as stored in the attrs (tuples become lists)


def data_stage_state(store: Path, stage: str, identity: dict[str, Any] | None) -> StepState:
    """State of a per-object stage from the store: done when every object is ok or failed for it and
    its stored config equals ``identity`` (None: not compared)."""
    import numpy as np

    from ..store import FAILED, OK, PENDING, open_store

    attrs = store_attrs(store)
    if attrs is None or stage not in attrs.get("stages", {}):
        return StepState("pending")
    stored = attrs["stages"][stage].get("config")
    if identity is not None and stored != normalise(identity):
        diff = {k: (stored.get(k) if isinstance(stored, dict) else None, v) for k, v in normalise(identity).items()
                if not isinstance(stored, dict) or stored.get(k) != v}
        return StepState("conflict", detail=f"stage {stage!r} of {store} ran with another config "
                                            f"{json.dumps(diff)} (stored, asked)")
    g = open_store(store, "r")
    n = int(g.attrs["objects"])
    st = g[f"status/{stage}"][:] if (n and f"status/{stage}" in g) else np.zeros(n, np.uint8)
    ok, failed, pending = int((st == OK).sum()), int((st == FAILED).sum()), int((st == PENDING).sum())
    from ..lineage import stale_mask

    stale = stale_mask(g, stage)
    if stale is not None and stale.any():  # computed from inputs that changed since: to be redone
        ok, pending = ok - int(stale.sum()), pending + int(stale.sum())
    return StepState("done" if pending == 0 else ("partial" if ok + failed else "pending"), ok, failed, pending)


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
    writes : the store stages it writes (named in the hint when a later step needs one of them)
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
    writes: tuple[str, ...] = ()

    def option_specs(self) -> dict[str, Opt]:
        return self.options() if callable(self.options) else self.options


def resolve(target: str) -> Any:
    """The object named by ``"module:attribute"`` (imported on first use)."""
    mod, attr = target.split(":")
    return getattr(importlib.import_module(mod), attr)


def opt_type(hint: Any) -> str | None:
    """The pipeline option type ("int", "float", "bool", "str", "path", "list") of an annotation or a type
    (``X | None`` as X); None when it is none of those (a dict: not settable from a pipeline file)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return opt_type(args[0]) if len(args) == 1 else None
    if origin in (tuple, list):
        return "list"
    return {int: "int", float: "float", bool: "bool", str: "str", Path: "path"}.get(hint)


def options_from_dataclass(cls: type, exclude: tuple[str, ...] = ()) -> dict[str, Opt]:
    """The options of a frozen config dataclass: its flat fields (nested configs are not settable)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        t = opt_type(hints[f.name])
        if f.name in exclude or t is None:
            continue
        missing = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if missing else (f.default if f.default is not dataclasses.MISSING else f.default_factory())
        out[f.name] = Opt(t, default, required=missing)
    return out


def build_from_dataclass(cls: type) -> Callable[[dict[str, Any]], Any]:
    def build(opts: dict[str, Any]) -> Any:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}
        cfg = cls(**kw)
        if hasattr(cfg, "validate"):
            cfg.validate()
        return cfg

    return build


def safe_state(step: Any) -> StepState:
    """A step's state; a T2SError while reading it is a conflict with its message as the detail."""
    try:
        return step.kind.state(step.config)
    except T2SError as exc:
        return StepState("conflict", detail=str(exc))
