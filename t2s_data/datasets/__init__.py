"""Registry of data set readers: name -> reader class (one module each).

Built-in readers are listed here; other packages add theirs through the ``t2s.datasets`` entry-point
group (``<name> = "module:ReaderClass"`` in their pyproject.toml, docs/extending.md).
"""

from __future__ import annotations

from ..errors import ConfigError
from ..plugins import entry_points
from .base import DatasetConfig, DatasetReader, MeshRecord

_REGISTRY: dict[str, str] = {
    # name -> "module:Class"; imported lazily so a reader's imports cost nothing until used
    "abc": "t2s_data.datasets.abc:ABCReader",
    "shapenet": "t2s_data.datasets.shapenet:ShapeNetReader",
    "folder": "t2s_data.datasets.folder:FolderReader",
    "demo": "t2s_data.datasets.demo:DemoReader",
}


GROUP = "t2s.datasets"


def register(name: str, target: str) -> None:
    """Add a reader in code: ``register("mine", "my_pkg.readers:MyReader")`` (for this process only;
    a package declares it as an entry point instead, so every ``t2s-data`` command sees it)."""
    _REGISTRY[name] = target


def _targets() -> dict[str, str]:
    return {**{n: ep.value for n, ep in entry_points(GROUP).items()}, **_REGISTRY}


def available() -> list[str]:
    return sorted(_targets())


def get_reader(name: str) -> DatasetReader:
    targets = _targets()
    if name not in targets:
        raise ConfigError(
            f"unknown data set {name!r}; available: {', '.join(available())} "
            f"(a package adds one through the {GROUP!r} entry-point group, docs/extending.md)"
        )
    import importlib

    mod, _, cls = targets[name].partition(":")
    try:
        reader = getattr(importlib.import_module(mod.strip()), cls.strip())
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"data set reader {name!r} ({targets[name]}) cannot be loaded: {type(exc).__name__}: {exc}; "
                          "reinstall the package that provides it") from None
    return reader()


__all__ = ["DatasetConfig", "DatasetReader", "MeshRecord", "available", "get_reader", "register"]
