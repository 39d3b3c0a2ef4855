"""The Zarr v3 store of a data set: object table, per-object arrays, per-stage status and errors.

Contract (docs/stores.md): one group per data set; every per-object array has the object index
as its first axis and one object per chunk, so workers write disjoint chunks. A stage writes an
object's data first and its status last; status 1 (ok) is never set before the data is on disk.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import StoreError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
PENDING, OK, FAILED = 0, 1, 2
STATUS_NAMES = {PENDING: "pending", OK: "ok", FAILED: "failed"}


def _zarr():
    import zarr

    return zarr


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("t2s", "numpy", "numba", "trimesh", "zarr", "scipy", "pybullet", "dask"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


@dataclass(frozen=True)
class ObjectTable:
    ids: list[str]
    split: list[str]
    category: list[str]
    source: list[str]


def _check_writable(path: Path) -> None:
    """Create the store folder if needed and prove a file can be written there."""
    if path.exists() and not path.is_dir():
        raise StoreError(f"store path {path} exists and is not a Zarr directory; choose another --store")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".t2s-write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise StoreError(
            f"store path {path} is not writable ({exc.strerror or exc}); choose another --store"
        ) from None


def open_store(path: Path, mode: str = "r"):
    """Open an existing store group (mode 'r' or 'r+'); StoreError if it is not a t2s store."""
    zarr = _zarr()
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path} is not a t2s store (no zarr.json); create it with `t2s-data sdf --store {path}`")
    try:
        g = zarr.open_group(str(path), mode=mode)
    except Exception as exc:
        raise StoreError(f"cannot open store {path}: {exc}") from exc
    if g.attrs.get("t2s_schema_version") is None:
        raise StoreError(f"{path} is a Zarr group but not a t2s store (no t2s_schema_version attribute)")
    return g


def create_or_check_objects(path: Path, dataset: dict[str, Any], table: ObjectTable, force: bool):
    """Create the store with its object table, or check that an existing one lists the same objects.

    A store that lists other objects is refused (or, with force, rebuilt from scratch).
    """
    zarr = _zarr()
    path = Path(path)
    _check_writable(path)
    if (path / "zarr.json").is_file():
        g = open_store(path, "r+")
        stored = [str(x) for x in g["ids"][:]]
        if stored == list(table.ids):
            return g
        if not force:
            raise StoreError(
                f"store {path} holds {len(stored)} objects of data set {g.attrs.get('dataset', {}).get('name')!r}, "
                f"this run lists {len(table.ids)} different ones; use a new --store, or --force to rebuild it"
            )
        log.warning("rebuilding store %s: object list changed (--force)", path)
    n = len(table.ids)
    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({
        "t2s_schema_version": SCHEMA_VERSION,
        "dataset": dataset,
        "objects": n,
        "package_versions": package_versions(),
        "stages": {},
    })
    for name, values in (("ids", table.ids), ("split", table.split), ("category", table.category),
                         ("source", table.source)):
        a = g.create_array(name, shape=(n,), dtype=str, chunks=(max(n, 1),), dimension_names=["object"],
                           fill_value="")
        if n:
            a[:] = np.asarray(values, dtype=object)
    return g


def status_array(g, stage: str):
    return g[f"status/{stage}"]


def ensure_stage_arrays(g, stage: str, n: int) -> None:
    """Status (uint8) and error (str) arrays of a stage, one object per chunk."""
    if f"status/{stage}" not in g:
        g.create_array(f"status/{stage}", shape=(n,), dtype="uint8", chunks=(1,), fill_value=PENDING,
                       dimension_names=["object"], attributes={"codes": {str(k): v for k, v in STATUS_NAMES.items()}})
        g.create_array(f"errors/{stage}", shape=(n,), dtype=str, chunks=(1,), fill_value="",
                       dimension_names=["object"])


def begin_stage(g, stage: str, config: dict[str, Any], force: bool) -> None:
    """Record the stage's config; refuse a different stored config unless force (which resets)."""
    stages = dict(g.attrs.get("stages", {}))
    old = stages.get(stage)
    n = int(g.attrs["objects"])
    ensure_stage_arrays(g, stage, n)
    if old is not None and old.get("config") != config:
        if not force:
            diff = {k: (old["config"].get(k), v) for k, v in config.items() if old["config"].get(k) != v}
            raise StoreError(
                f"stage {stage!r} of this store ran with another config {json.dumps(diff)} (stored, asked); "
                "rerun with the stored options, use a new --store, or --force to redo every object"
            )
    if force and n:
        status_array(g, stage)[:] = np.zeros(n, np.uint8)
        g[f"errors/{stage}"][:] = np.full(n, "", dtype=object)
    stages[stage] = {"config": config, "package_versions": package_versions()}
    g.attrs["stages"] = stages


def stage_summary(g, stage: str) -> dict[str, Any]:
    n = int(g.attrs["objects"])
    if f"status/{stage}" not in g:
        return {"ok": 0, "failed": 0, "pending": n, "failures": []}
    st = status_array(g, stage)[:] if n else np.zeros(0, np.uint8)
    failed = np.flatnonzero(st == FAILED)
    ids = g["ids"][:] if n else []
    errs = g[f"errors/{stage}"]
    failures = [{"id": str(ids[i]), "error": str(errs[int(i)])} for i in failed]
    return {
        "ok": int((st == OK).sum()),
        "failed": int(len(failed)),
        "pending": int((st == PENDING).sum()),
        "failures": failures,
    }


def store_info(path: Path) -> dict[str, Any]:
    """The machine-readable summary of `t2s-data info --json`."""
    g = open_store(path, "r")
    stages = {name: stage_summary(g, name) for name in g.attrs.get("stages", {})}
    return {
        "store": str(path),
        "schema_version": g.attrs["t2s_schema_version"],
        "dataset": g.attrs.get("dataset", {}),
        "objects": int(g.attrs["objects"]),
        "splits": _counts(g["split"][:]) if int(g.attrs["objects"]) else {},
        "stages": stages,
    }


def _counts(values) -> dict[str, int]:
    u, c = np.unique(np.asarray([str(v) for v in values]), return_counts=True)
    return {str(k): int(v) for k, v in zip(u, c)}


def find_object(g, object_id: str) -> int:
    ids = [str(x) for x in g["ids"][:]]
    try:
        return ids.index(object_id)
    except ValueError:
        close = [i for i in ids if object_id in i][:5]
        hint = f"; similar: {', '.join(close)}" if close else f"; first ids: {', '.join(ids[:5])}"
        raise StoreError(f"no object {object_id!r} in the store{hint}") from None
