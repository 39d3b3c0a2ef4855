"""The registry of pipeline step kinds: built-in ones, and those of installed packages' entry points.

A package (t2s_train, or a user's plugin) declares its kinds in its pyproject.toml under the
entry-point group ``t2s.steps``: ``<kind name> = "module:attribute"``, the attribute being a
``StepKind`` (or a function returning one). They are listed without importing anything and loaded
when a pipeline file uses them (docs/extending.md).
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Iterator

from ..errors import ConfigError
from ..plugins import entry_points
from .vocabulary import (Opt, Resource, StepKind, StepState, build_from_dataclass, data_stage_state,
                         options_from_dataclass, resolve, store_loc)

log = logging.getLogger(__name__)
GROUP = "t2s.steps"

_REGISTRY: dict[str, StepKind] = {}
COMMON_OPTIONS = {"stage": Opt("str", required=True), "name": Opt("str"), "workers": Opt("int"),
                  "fail_on_object_errors": Opt("bool", False)}


def register(kind: StepKind) -> None:
    """Add (or replace) a step kind."""
    _REGISTRY[kind.name] = kind


def _entry_points() -> dict[str, Any]:
    return {n: ep for n, ep in entry_points(GROUP).items() if n not in _REGISTRY}


def available() -> list[str]:
    """Every kind's name: registered in code and declared by entry points (none imported)."""
    return sorted(set(_REGISTRY) | set(_entry_points()))


def has_kind(name: str) -> bool:
    return name in _REGISTRY or name in _entry_points()


def get_kind(name: str) -> StepKind:
    """The kind ``name``, loading its entry point on first use; ConfigError naming the available ones."""
    if name not in _REGISTRY:
        ep = _entry_points().get(name)
        if ep is None:
            raise ConfigError(f"unknown pipeline stage {name!r}; available: {', '.join(available())}")
        try:
            obj = ep.load()
        except Exception as exc:
            raise ConfigError(f"pipeline stage {name!r} (entry point {ep.value} of group {GROUP}) cannot be loaded: "
                              f"{type(exc).__name__}: {exc}; reinstall the package that provides it") from None
        kind = obj() if callable(obj) and not isinstance(obj, StepKind) else obj
        if not isinstance(kind, StepKind) or kind.name != name:
            raise ConfigError(f"entry point {name} = {ep.value} of group {GROUP} is not the StepKind {name!r}")
        _REGISTRY[name] = kind
    return _REGISTRY[name]


def kinds_writing(stage: str) -> list[str]:
    """Names of the kinds declared to write store stage ``stage`` (``StepKind.writes``; for hints)."""
    out = []
    for name in available():
        try:
            kind = get_kind(name)
        except ConfigError:
            continue
        if stage in kind.writes or (not kind.writes and name == stage):
            out.append(name)
    return out


def data_stage_kind(name: str, config: str, run: str, *, stage: str | Callable[[Any], str] | None = None,
                        needs: tuple[str, ...] = ("sdf",), extra_needs: Callable[[Any], list[Resource]] | None = None,
                        summary: str = "", exclude: tuple[str, ...] = (), default_workers: int | None = None,
                        build: Callable[[dict[str, Any]], Any] | None = None,
                        options: Callable[[], dict[str, Opt]] | None = None,
                        state: Callable[[Any], StepState] | None = None,
                        writes: tuple[str, ...] = ()) -> StepKind:
    """The step kind of a per-object stage whose config dataclass (``"module:Class"``) has a ``store`` field,
    ``validate()`` and ``identity()``, and whose ``run`` (``"module:function"``) returns a StageResult.

    Options are the config's flat fields; ``stage`` is the store's stage name (default ``name``, or a
    function of the config; then ``writes`` lists its possible values); ``needs`` are stages of the
    same store that must exist before it.
    """
    stage_of = stage if callable(stage) else (lambda cfg, s=stage or name: s)

    def _needs(cfg: Any) -> list[Resource]:
        out = [Resource("stage", store_loc(cfg.store), n) for n in needs]
        return out + (extra_needs(cfg) if extra_needs else [])

    return StepKind(
        name=name, summary=summary,
        options=options or (lambda: options_from_dataclass(resolve(config), exclude)),
        build=build or (lambda opts: build_from_dataclass(resolve(config))(opts)),
        run=lambda cfg, execution, progress: resolve(run)(cfg, execution, progress),
        needs=_needs,
        produces=lambda cfg: [Resource("stage", store_loc(cfg.store), stage_of(cfg))],
        state=state or (lambda cfg: data_stage_state(store_loc(cfg.store), stage_of(cfg), cfg.identity())),
        default_workers=default_workers, writes=writes or ((stage or name,) if not callable(stage) else ()),
    )


def register_data_stage(name: str, config: str, run: str, **kw: Any) -> None:
    """Register ``data_stage_kind(name, config, run, **kw)`` in this process (a package declares the
    kind as a ``t2s.steps`` entry point instead)."""
    register(data_stage_kind(name, config, run, **kw))


def describe_kinds() -> Iterator[tuple[str, str]]:
    for name in available():
        yield name, get_kind(name).summary
