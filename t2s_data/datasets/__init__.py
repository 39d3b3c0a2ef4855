"""Registry of data set readers: name -> reader class (one module each)."""

from __future__ import annotations

from ..errors import ConfigError
from .base import DatasetConfig, DatasetReader, MeshRecord

_REGISTRY: dict[str, str] = {
    # name -> "module:Class"; imported lazily so a reader's imports cost nothing until used
    "abc": "t2s_data.datasets.abc:ABCReader",
    "shapenet": "t2s_data.datasets.shapenet:ShapeNetReader",
    "folder": "t2s_data.datasets.folder:FolderReader",
    "demo": "t2s_data.datasets.demo:DemoReader",
}


def register(name: str, target: str) -> None:
    """Add a reader: ``register("mine", "my_pkg.readers:MyReader")``."""
    _REGISTRY[name] = target


def available() -> list[str]:
    return sorted(_REGISTRY)


def get_reader(name: str) -> DatasetReader:
    if name not in _REGISTRY:
        raise ConfigError(
            f"unknown data set {name!r}; available: {', '.join(available())} "
            "(add one with t2s_data.datasets.register)"
        )
    import importlib

    mod, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(mod), cls)()


__all__ = ["DatasetConfig", "DatasetReader", "MeshRecord", "available", "get_reader", "register"]
