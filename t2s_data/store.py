"""The Zarr v3 store of a data set: object table, per-object arrays, per-stage status and errors.

Contract (docs/stores.md): one group per data set; every per-object array has the object index
as its first axis and one object per chunk, so workers write disjoint chunks. A stage writes an
object's data first and its status last; status 1 (ok) is never set before the data is on disk.

A store location is a local folder (``Path``) or an fsspec URL (``str`` holding ``://``, e.g.
``file:///data/abc.zarr``, ``s3://bucket/abc.zarr``, ``memory://demo.zarr``): ``store_location``
turns a ``--store`` value into one, ``open_group`` opens either (plain paths exactly as before,
URLs through zarr's ``FsspecStore``). docs/stores.md, "Store locations".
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
from .status_codes import FAILED, OK, PENDING, STATUS_NAMES  # noqa: E402,F401  (re-exported: store.OK, …)

from .locations import StoreLocation, is_url, url_protocols  # noqa: E402,F401  (re-exported: the store's API)


def _zarr():
    import zarr

    # every chunk is written, also one equal to the fill value: a missing chunk of a finished object
    # is then damage, never "all zeros" (t2s_data.integrity, docs/stores.md "Checksums, damage and verify")
    zarr.config.set({"array.write_empty_chunks": True})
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


# --- text that may not be UTF-8 (file names) ------------------------------------------------------

_FSB64 = "fsbytes:"


def safe_text(text: str) -> str:
    """A str that encodes as UTF-8: a file name's undecodable bytes (surrogate escapes) become ``\\xff``."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def encode_source(path) -> str:
    """The ``source`` of a mesh file as stored: its path, or where that is not UTF-8 the base64 of its
    bytes behind ``fsbytes:`` (``decode_source`` gives the same path back)."""
    import base64
    import os

    text = str(path)
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return _FSB64 + base64.b64encode(os.fsencode(text)).decode("ascii")


def decode_source(text: str) -> Path:
    import base64
    import os

    if text.startswith(_FSB64):
        return Path(os.fsdecode(base64.b64decode(text[len(_FSB64):])))
    return Path(text)


# --- locations: local folders and fsspec URLs ------------------------------------------------------

def store_location(value: str | Path) -> StoreLocation:
    """A ``--store`` value as a location: a URL is kept as given (less a trailing ``/``), anything else
    becomes an absolute Path (``~`` expanded). Pass a URL as ``str``: ``Path("s3://b/x")`` loses a ``/``."""
    if is_url(value):
        s = str(value)
        return s if s.endswith("://") else s.rstrip("/")
    return Path(value).expanduser().absolute()


def as_location(value: StoreLocation) -> StoreLocation:
    return value if is_url(value) else Path(value)


def in_process_only(location: StoreLocation) -> bool:
    """A ``memory://`` store lives in the memory of one process: no worker process can see it."""
    return is_url(location) and "memory" in url_protocols(location)


def _storage_options(url: str) -> dict[str, Any]:
    # fsspec's local filesystem creates parent folders only when asked (zarr-python issue 2808)
    return {"auto_mkdir": True} if url.split("://", 1)[0] in ("file", "local") else {}


def _url_fs(url: str):
    """(filesystem, path) of a URL; StoreError naming the missing package or unknown protocol."""
    from fsspec.core import url_to_fs

    try:
        return url_to_fs(url, **_storage_options(url))
    except ImportError as exc:  # e.g. "Install s3fs to access S3"
        raise StoreError(f"cannot open store {url}: {exc} (the fsspec backend of "
                         f"{url_protocols(url)[-1]}:// is not installed)") from None
    except (ValueError, TypeError) as exc:  # "Protocol not known: …"
        raise StoreError(f"cannot open store {url}: {exc}; a --store is a local folder or an fsspec URL "
                         "such as file:///data/x.zarr, s3://bucket/x.zarr, memory://x.zarr") from None


def open_group(location: StoreLocation, mode: str = "r"):
    """``zarr.open_group`` of a location (what stage workers call).

    A plain path opens exactly as before (zarr's LocalStore, the fast path); a URL through
    ``zarr.storage.FsspecStore`` (zarr wraps a synchronous fsspec filesystem such as file:// or
    memory:// in fsspec's ``AsyncFileSystemWrapper``)."""
    zarr = _zarr()
    # t2s reads the per-node metadata, never the consolidated copy in the root zarr.json (written for
    # other tools at the end of each stage, t2s_data.layout): a stage adds arrays and attributes first
    if not is_url(location):
        return zarr.open_group(str(location), mode=mode, use_consolidated=False)
    from zarr.storage import FsspecStore

    _url_fs(location)  # a typed error for an unknown protocol or a missing backend
    store = FsspecStore.from_url(location, storage_options=_storage_options(location), read_only=mode == "r")
    return zarr.open_group(store, mode=mode, use_consolidated=False)


def has_store(location: StoreLocation) -> bool:
    """Whether the location holds a Zarr group (its zarr.json)."""
    if not is_url(location):
        return (Path(location) / "zarr.json").is_file()
    fs, root = _url_fs(location)
    return bool(fs.isfile(f"{root.rstrip('/')}/zarr.json"))


def _check_writable(location: StoreLocation) -> None:
    """Create the store folder if needed and prove a file can be written there."""
    if is_url(location):
        fs, root = _url_fs(location)
        root = root.rstrip("/")
        if fs.isfile(root):
            raise StoreError(f"store {location} exists and is not a Zarr group; choose another --store")
        try:
            probe = f"{root}/.t2s-write-probe"
            fs.pipe_file(probe, b"")
            fs.rm_file(probe)
        except Exception as exc:  # permissions, credentials, network: the backend's own message
            raise StoreError(f"store {location} is not writable ({type(exc).__name__}: {exc}); "
                             "check the URL and its credentials, or choose another --store") from None
        return
    path = Path(location)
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


def open_store(path: StoreLocation, mode: str = "r", check: bool = True):
    """Open an existing store group (mode 'r' or 'r+'); StoreError if it is not a t2s store, or (``check``)
    if the metadata of one of its groups or arrays does not parse (`t2s-data verify` repairs that)."""
    path = as_location(path)
    if not has_store(path):
        hint = " (a memory:// store lives only in the process that created it)" if in_process_only(path) else ""
        raise StoreError(f"{path} is not a t2s store (no zarr.json){hint}; create it with "
                         f"`t2s-data sdf --store {path}`")
    try:
        g = open_group(path, mode=mode)
    except StoreError:
        raise
    except Exception as exc:
        raise StoreError(f"cannot open store {path}: {exc}") from exc
    if g.attrs.get("t2s_schema_version") is None:
        raise StoreError(f"{path} is a Zarr group but not a t2s store (no t2s_schema_version attribute)")
    if check:
        from .integrity import metadata_damage

        bad = metadata_damage(path)
        if bad:
            where = ", ".join(f"{rel} ({why})" for rel, why in bad[:5])
            raise StoreError(f"store {path} is damaged: {where}; run `t2s-data verify {path}` to list the damaged "
                             "objects and remove the broken nodes, then rerun their stages")
    return g


def check_workers(location: StoreLocation, execution):
    """The ExecConfig to run a stage on this store with; ConfigError where its workers cannot reach it.

    A memory:// store is visible to this process only: ``--workers`` > 1 or ``--scheduler`` is
    refused, and the default (``workers=None``, all cores) runs in-process.
    """
    if not in_process_only(location):
        return execution
    from dataclasses import replace

    from .errors import ConfigError

    if execution.scheduler is not None or (execution.workers is not None and execution.workers > 1):
        asked = f"--scheduler {execution.scheduler}" if execution.scheduler else f"--workers {execution.workers}"
        raise ConfigError(f"store {location} is in this process's memory, which Dask worker processes cannot "
                          f"see ({asked}); run with --workers 1, or use a store that every worker can reach "
                          "(a local folder, file:///…, or an object store URL such as s3://…)")
    return replace(execution, workers=1)


def create_or_check_objects(path: StoreLocation, dataset: dict[str, Any], table: ObjectTable, force: bool):
    """Create the store with its object table, or check that an existing one lists the same objects.

    A store that lists other objects is refused (or, with force, rebuilt from scratch).
    """
    path = as_location(path)
    _check_writable(path)
    if has_store(path):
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
    from .integrity import checksummed
    from .layout import new_layout

    n = len(table.ids)
    g = open_group(path, mode="w")
    attrs = {
        "t2s_schema_version": SCHEMA_VERSION,
        "dataset": dataset,
        "objects": n,
        "package_versions": package_versions(),
        "stages": {},
    }
    layout = new_layout(path)  # sharding of the per-object arrays (t2s_data.layout)
    if layout is not None:
        attrs["layout"] = layout
    g.attrs.update(attrs)
    for name, values in (("ids", table.ids), ("split", table.split), ("category", table.category),
                         ("source", table.source)):
        a = g.create_array(name, shape=(n,), dtype=str, chunks=(max(n, 1),), dimension_names=["object"],
                           fill_value="", compressors=checksummed())
        if n:
            a[:] = np.asarray(values, dtype=object)
    return g


def status_array(g, stage: str):
    return g[f"status/{stage}"]


def ensure_stage_arrays(g, stage: str, n: int) -> None:
    """Status (uint8) and error (str) arrays of a stage, one object per chunk."""
    from .integrity import checksummed
    from .layout import create_object_array

    if f"status/{stage}" not in g:
        create_object_array(g, f"status/{stage}", (n,), "uint8", fill_value=PENDING, dimension_names=["object"],
                            attributes={"codes": {str(k): v for k, v in STATUS_NAMES.items()}, "units": "1"},
                            compressors=checksummed())
    if f"errors/{stage}" not in g:
        create_object_array(g, f"errors/{stage}", (n,), str, fill_value="", dimension_names=["object"],
                            attributes={"units": "none"}, compressors=checksummed())


def begin_stage(g, stage: str, config: dict[str, Any], force: bool) -> None:
    """Record the stage's config; refuse a different stored config unless force (which resets)."""
    from .layout import drop_nested_consolidated

    drop_nested_consolidated(g)  # a stale consolidated copy in a child group would hide its new children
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
    stages[stage] = {**(old or {}), "config": config, "package_versions": package_versions()}
    g.attrs["stages"] = stages


def stage_summary(g, stage: str) -> dict[str, Any]:
    """ok / failed / pending counts, failure reasons, and ``stale``: objects ok once but computed from
    inputs that changed since (t2s_data.lineage; not counted as ok; ``stale_ids`` lists them)."""
    from .lineage import stale_mask

    n = int(g.attrs["objects"])
    if f"status/{stage}" not in g:
        return {"ok": 0, "failed": 0, "pending": n, "stale": 0, "failures": [], "stale_ids": []}
    from .integrity import _status

    st = _status(g, stage, n)[0] if n else np.zeros(0, np.uint8)
    failed = np.flatnonzero(st == FAILED)
    ids = g["ids"][:] if n else []
    errs = g[f"errors/{stage}"]

    def reason(i: int) -> str:
        try:
            return str(errs[i])
        except Exception as exc:  # a damaged chunk of the errors array
            return f"(reason unreadable: {type(exc).__name__}; run `t2s-data verify`)"

    failures = [{"id": str(ids[i]), "error": reason(int(i))} for i in failed]
    stale = stale_mask(g, stage)
    stale = np.zeros(n, bool) if stale is None else stale
    return {
        "ok": int(((st == OK) & ~stale).sum()),
        "failed": int(len(failed)),
        "pending": int((st == PENDING).sum()),
        "stale": int(stale.sum()),
        "failures": failures,
        "stale_ids": [str(ids[i]) for i in np.flatnonzero(stale)],
    }


def is_reconstruction(g) -> bool:
    """A reconstruction store (docs/stores.md, "Reconstruction store"): `kind: "reconstruction"`, or the
    minimal layout (`ids`, `sdf`) without a data store's `objects` count."""
    return g.attrs.get("kind") == "reconstruction" or ("objects" not in g.attrs and "ids" in g and "sdf" in g)


def reconstruction_status(g) -> tuple[np.ndarray, list[str]]:
    """status/reconstruct (missing = all ok) and errors/reconstruct ("" where missing) of a reconstruction store."""
    n = int(g["ids"].shape[0])
    st = np.asarray(g["status/reconstruct"][:], np.uint8) if "status/reconstruct" in g else np.full(n, OK, np.uint8)
    errs = [str(e) for e in g["errors/reconstruct"][:]] if "errors/reconstruct" in g else [""] * n
    return st, errs


def reconstruction_info(g, path: StoreLocation) -> dict[str, Any]:
    """`t2s-data info --json` of a reconstruction store: its method, ground truth, grid and one stage."""
    ids = [str(x) for x in g["ids"][:]]
    st, errs = reconstruction_status(g)
    failed = np.flatnonzero(st == FAILED)
    settings = g.attrs.get("settings", {}) or {}
    a = g["sdf"].attrs
    r = int(g["sdf"].shape[1])
    return {
        "store": str(path),
        "schema_version": g.attrs["t2s_schema_version"],
        "kind": "reconstruction",
        "method": g.attrs.get("method"),
        "gt_store": g.attrs.get("gt_store"),
        "touch_points": g.attrs.get("touch_points"),
        "actions_used": settings.get("actions_used"),
        "grid": {"resolution": r, "grid_origin": list(a.get("grid_origin", [-1.0, -1.0, -1.0])),
                 "voxel_size": float(a.get("voxel_size", 2.0 / (r - 1))), "frame": "canonical"},
        "dataset": {},
        "objects": len(ids),
        "splits": {},
        "stages": {"reconstruct": {
            "ok": int((st == OK).sum()), "failed": len(failed), "pending": int((st == PENDING).sum()),
            "stale": 0, "failures": [{"id": ids[i], "error": errs[i]} for i in failed], "stale_ids": [],
            "damaged": 0, "damaged_objects": []}},
    }


def store_info(path: StoreLocation) -> dict[str, Any]:
    """The machine-readable summary of `t2s-data info --json` (a reconstruction store: ``reconstruction_info``)."""
    from .integrity import damaged_objects

    g = open_store(path, "r")
    if is_reconstruction(g):
        return reconstruction_info(g, path)
    stages = {name: stage_summary(g, name) for name in g.attrs.get("stages", {})}
    ids = g["ids"][:] if int(g.attrs["objects"]) else []
    for d in damaged_objects(g, read=False):  # missing chunks of finished objects, unreadable status chunks
        s = stages.get(d.stage)
        if s is None:
            continue
        if not any(x["index"] == d.index for x in s.setdefault("damaged_objects", [])):
            s["damaged_objects"].append({"index": d.index, "id": str(ids[d.index]), "array": d.array,
                                         "reason": d.reason})
    for s in stages.values():
        s["damaged"] = len(s.setdefault("damaged_objects", []))
        s["ok"] -= s["damaged"]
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
