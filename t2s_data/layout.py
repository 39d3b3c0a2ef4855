"""Store layout for other tools: sharded per-object arrays, coordinates, units, consolidated metadata.

**Sharding** (Zarr v3 ``sharding_indexed`` codec). A per-object array keeps one object per *chunk*
(``chunks = (1, …)``), but many chunks share one *shard* file: ``objects_per_shard`` objects, a power
of two chosen so that a shard holds at most ``SHARD_BYTES`` of uncompressed data and at most
``MAX_OBJECTS_PER_SHARD`` objects. A 26,100-object store then holds a few thousand files instead of
~700,000 (docs/stores.md, "Sharding").

A shard is rewritten as a whole when one of its objects is written (zarr reads it, replaces the
object's chunk and writes it back), so two workers writing different objects of one shard would lose
one of the writes. ``put`` therefore writes an object's chunk of a sharded array under an exclusive
``fcntl.flock`` lock on one of ``LOCK_STRIPES`` lock files ``<store>/.t2s-shard-locks/<k>.lock``
(k from the array path and shard number), held only for the read-modify-write; zarr's LocalStore
replaces the shard file atomically (temporary file + rename), so a reader or a SIGKILL never sees a
half-written shard. Stores are sharded only where such locks exist: local folders and ``file://``
URLs. Object stores (``s3://`` …) and ``memory://`` keep one file per chunk, as do stores created by
older t2s (no ``layout`` root attribute): every new array of such a store stays unsharded.

**xarray**. ``object`` (a copy of ``ids``) is the coordinate of the ``object`` dimension in every
group that holds per-object data (the root, ``touch/<mode>``, ``view``); ``x``, ``y``, ``z`` are the
canonical coordinates of the T-SDF grid; every array has a ``units`` attribute (``UNITS``); and
``finish_store`` consolidates the metadata (``zarr.consolidate_metadata``) at the end of every stage.
t2s itself always reads the per-node metadata (``use_consolidated=False``), so a stale consolidated
copy (an interrupted stage) never misleads it.
"""

from __future__ import annotations

import logging
import os
import warnings
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

log = logging.getLogger(__name__)

SHARD_BYTES = 128 * 2 ** 20
"""at most this many uncompressed bytes per shard"""
MAX_OBJECTS_PER_SHARD = 1024
LOCK_STRIPES = 64
_STR_BYTES = 64  # what a string element is taken to weigh when sizing shards
LAYOUT_ATTR = "layout"
SHARD_LOCK_DIR = ".t2s-shard-locks"


# --- which stores are sharded ----------------------------------------------------------------------

def shardable(location) -> bool:
    """Whether a store at this location gets sharded arrays: local folders and file:// URLs (flock works)."""
    from .locations import is_url, url_protocols

    if not is_url(location):
        return True
    return url_protocols(location) in (["file"], ["local"])


def new_layout(location) -> dict[str, Any]:
    """The root ``layout`` attribute of a new store at this location."""
    if not shardable(location):
        return {"sharded": False, "why": "no file locks on this kind of location: one file per chunk"}
    return {"sharded": True, "shard_bytes": SHARD_BYTES, "max_objects_per_shard": MAX_OBJECTS_PER_SHARD}


def store_layout(g) -> dict[str, Any] | None:
    """The store's sharding rule, or None (an unsharded store: older t2s, or an object-store URL)."""
    lay = g.attrs.get(LAYOUT_ATTR)
    return lay if isinstance(lay, dict) and lay.get("sharded") else None


def objects_per_shard(shape: tuple[int, ...], dtype, layout: dict[str, Any]) -> int:
    """Objects in one shard: the largest power of two with ≤ shard_bytes per shard, ≤ max_objects_per_shard."""
    item = _STR_BYTES if dtype in (str, "str", "string") else np.dtype(dtype).itemsize
    per_object = max(1, int(np.prod(shape[1:], dtype=np.int64)) * item)
    s = max(1, min(int(layout["max_objects_per_shard"]), int(layout["shard_bytes"]) // per_object))
    return 1 << (s.bit_length() - 1)


def create_object_array(g, path: str, shape: tuple[int, ...], dtype, **kwargs):
    """``g.create_array`` of a per-object array (one object per chunk); sharded when the store is."""
    shape = tuple(int(s) for s in shape)
    chunks = kwargs.pop("chunks", None) or (1,) + shape[1:]
    layout = store_layout(g)
    # sharded only where writers can lock a shard (a store whose attributes were copied elsewhere stays unsharded)
    if layout is not None and chunks[0] == 1 and tuple(chunks[1:]) == shape[1:] and _local_root(g.store) is not None:
        kwargs["shards"] = (objects_per_shard(shape, dtype, layout),) + shape[1:]
    return g.create_array(path, shape=shape, dtype=dtype, chunks=chunks, **kwargs)


# --- writes under a shard lock ---------------------------------------------------------------------

def _local_root(store) -> Path | None:
    """The folder of a local store (LocalStore, or FsspecStore on the local file system), else None."""
    from fsspec.implementations.local import LocalFileSystem
    from zarr.storage import FsspecStore, LocalStore

    if isinstance(store, LocalStore):
        return Path(store.root)
    if isinstance(store, FsspecStore):
        fs = getattr(store.fs, "sync_fs", store.fs)  # zarr wraps sync filesystems in AsyncFileSystemWrapper
        if isinstance(fs, LocalFileSystem):
            return Path(store.path)
    return None


@contextmanager
def shard_lock(node, index: int) -> Iterator[None]:
    """Hold the lock of the shard of ``node`` that holds object ``index`` (no-op for an unsharded array)."""
    shards = node.shards
    if shards is None:
        yield
        return
    root = _local_root(node.store)
    if root is None:  # pragma: no cover - sharded arrays are only created where locks exist
        log.warning("sharded array %s on a store without file locks: writes are not serialised", node.path)
        yield
        return
    import fcntl

    k = zlib.crc32(f"{node.path}:{int(index) // shards[0]}".encode()) % LOCK_STRIPES
    ldir = root / SHARD_LOCK_DIR
    ldir.mkdir(parents=True, exist_ok=True)
    fd = os.open(ldir / f"{k}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def put(g, path: str, index: int, value) -> None:
    """``g[path][index] = value``; for a sharded array under its shard's lock, and a shard whose index
    no longer decodes (damage, already reported by ``present``) is replaced rather than read."""
    node = g[path]
    if node.shards is None:
        node[int(index)] = value
        return
    with shard_lock(node, index):
        _replace_if_damaged(node, path, shard_key(node, index))
        node[int(index)] = value


def _replace_if_damaged(node, path: str, key: str, warn: bool = True) -> None:
    """Delete shard ``key`` when its index no longer decodes (damage, reported by ``present``), so the
    write that follows (under the shard's lock) starts a new shard instead of reading the broken one."""
    if _read_index(node, key) is _BROKEN:
        from zarr.core.sync import sync

        if warn:
            log.warning("%s: shard %s has a damaged index; rewriting it", path, key)
        sync(node.store.delete(key))


def put_many(g, path: str, values: dict[int, Any]) -> None:
    """``g[path][i] = v`` for many objects of a bookkeeping array (status, errors, inputs): one
    read-modify-write per shard, under its lock. Chunks missing from a shard are written with what they
    read as (the fill value), so use it only where a missing chunk is no damage (not for data arrays)."""
    node = g[path]
    if node.shards is None:
        for i, v in values.items():
            node[int(i)] = v
        return
    s, n = int(node.shards[0]), int(node.shape[0])
    by_shard: dict[int, list[int]] = {}
    for i in values:
        by_shard.setdefault(int(i) // s, []).append(int(i))
    for k, idx in sorted(by_shard.items()):
        with shard_lock(node, k * s):
            _replace_if_damaged(node, path, shard_key(node, k * s), warn=False)
            lo, hi = k * s, min((k + 1) * s, n)
            cur = node[lo:hi]
            if cur.dtype.kind in "TU" or cur.dtype == object:
                cur = np.asarray([str(x) for x in cur], dtype=object)
            for i in idx:
                cur[i - lo] = values[i]
            node[lo:hi] = cur


def put_object(g, index: int, values: dict[str, Any]) -> None:
    """Write one object's chunk of several arrays, in the given order (status last, by the caller)."""
    for path, value in values.items():
        put(g, path, index, value)


def put_batch(g, path: str, values: dict[int, Any]) -> None:
    """``g[path][i] = v`` for several objects: for a sharded array, under each shard's lock, one
    read-modify-write per run of consecutive objects instead of one per object. Only the given
    objects' chunks are written, so unlike ``put_many`` it is fit for data arrays: an object left
    out stays missing."""
    if not values:
        return
    node = g[path]
    idx = sorted(int(i) for i in values)
    if node.shards is None:
        for i in idx:
            node[i] = values[i]
        return
    text = node.dtype.kind in "TUO"
    s = int(node.shards[0])
    runs: dict[int, list[int]] = {}
    for i in idx:
        runs.setdefault(i // s, []).append(i)
    for k, group in runs.items():
        with shard_lock(node, k * s):
            _replace_if_damaged(node, path, shard_key(node, k * s))
            # one slice per run of consecutive objects (zarr 3's orthogonal setitem with an index
            # array fails on sharded arrays with more than one dimension)
            start = 0
            for end in range(1, len(group) + 1):
                if end < len(group) and group[end] == group[end - 1] + 1:
                    continue
                run = group[start:end]
                if len(run) == 1:
                    node[run[0]] = values[run[0]]
                elif text:
                    node[run[0]:run[-1] + 1] = np.asarray([str(values[i]) for i in run], dtype=object)
                else:
                    node[run[0]:run[-1] + 1] = np.stack([np.asarray(values[i], dtype=node.dtype) for i in run])
                start = end


def put_objects(g, rows: dict[int, dict[str, Any]]) -> None:
    """Write several objects' chunks of several arrays, array by array with ``put_batch``: in the
    order the rows name them, except that ``status/…`` arrays come last (an object is done only once
    its data is written). Rows may name different arrays (a failed object writes its error and status)."""
    paths: list[str] = []
    for values in rows.values():
        paths += [p for p in values if p not in paths]
    paths.sort(key=lambda p: p.startswith("status/"))  # stable: the rest keep their order
    for path in paths:
        put_batch(g, path, {i: v[path] for i, v in rows.items() if path in v})


# --- which objects' chunks are present -------------------------------------------------------------

_BROKEN = object()
_EMPTY = np.uint64(2 ** 64 - 1)


def chunk_key(node, index: int) -> str:
    """The store key of the file holding object ``index`` of an unsharded array."""
    return f"{node.path}/{node.metadata.encode_chunk_key((int(index),) + (0,) * (node.ndim - 1))}"


def object_key(node, index: int) -> str:
    """The store key of the file that holds object ``index`` of a per-object array: its shard, or its chunk."""
    return shard_key(node, index) if node.shards is not None else chunk_key(node, index)


def shard_key(node, index: int) -> str:
    s = node.shards[0]
    return f"{node.path}/{node.metadata.encode_chunk_key((int(index) // s,) + (0,) * (node.ndim - 1))}"


def _sharding_codec(node):
    from zarr.codecs import ShardingCodec

    codec = node.metadata.codecs[0]
    return codec if isinstance(codec, ShardingCodec) else None


def _read_index(node, key: str):
    """The (S, 2) offsets/lengths of a shard, None when the shard file is missing, _BROKEN when it does not decode."""
    from zarr.abc.store import SuffixByteRequest
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    codec = _sharding_codec(node)
    s = int(node.shards[0])
    names = [c.to_dict()["name"] for c in codec.index_codecs] if codec is not None else []
    if codec is None or names != ["bytes", "crc32c"] or str(codec.index_location.value) != "end":
        return _BROKEN  # pragma: no cover - t2s writes zarr's default index layout only
    size = 16 * s + 4
    try:
        buf = sync(node.store.get(key, prototype=default_buffer_prototype(), byte_range=SuffixByteRequest(size)))
    except Exception:
        return _BROKEN
    if buf is None:
        return None
    raw = bytes(buf.as_numpy_array())
    if len(raw) != size:
        return _BROKEN
    import google_crc32c

    if np.uint32(google_crc32c.value(raw[:-4])).tobytes() != raw[-4:]:
        return _BROKEN
    return np.frombuffer(raw[:-4], "<u8").reshape(s, 2)


def present(node, indices) -> dict[int, str | None]:
    """Per object index: None when its chunk is in the store, else why not ("chunk missing", or a shard
    whose index does not decode). Listing only for unsharded arrays; one small read per shard else."""
    from zarr.core.sync import sync

    out: dict[int, str | None] = {}
    if node.shards is None:
        for i in indices:
            out[int(i)] = None if sync(node.store.exists(chunk_key(node, i))) else "chunk missing"
        return out
    s = int(node.shards[0])
    cache: dict[int, Any] = {}
    for i in indices:
        i = int(i)
        k = i // s
        if k not in cache:
            cache[k] = _read_index(node, shard_key(node, i))
        idx = cache[k]
        if idx is None:
            out[i] = "chunk missing (no shard file)"
        elif idx is _BROKEN:
            out[i] = "unreadable shard index (the shard's bytes changed)"
        else:
            out[i] = "chunk missing" if idx[i % s, 0] == _EMPTY and idx[i % s, 1] == _EMPTY else None
    return out


# --- coordinates, units, consolidated metadata -----------------------------------------------------

_TEXT = "none"
_ONE = "1"
UNITS: dict[str, str] = {
    # object table and coordinates
    "ids": _TEXT, "split": _TEXT, "category": _TEXT, "source": _TEXT, "object": _TEXT,
    "x": "canonical", "y": "canonical", "z": "canonical",
    # sdf
    "sdf": "canonical", "norm_center": "original mesh units", "norm_scale": "canonical per original mesh unit",
    "sim_center": "original mesh units", "sim_scale": "m per original mesh unit", "source_sha256": _TEXT,
    "mesh_faces": _ONE, "mesh_boundary_edges": _ONE,
    # touches (touch/<mode>/<name>)
    "touch/status": _ONE, "touch/sensor_pos": "canonical", "touch/sensor_rot": _ONE,
    "touch/depth": "micrometres (sensor camera z)", "touch/points": "canonical", "touch/points_count": _ONE,
    "touch/hand_pos": "canonical", "touch/hand_rot": _ONE, "touch/joint_angles": "rad",
    "touch/direction": _ONE, "touch/travel": "sim metres", "touch/rgb": "8-bit colour",
    "view/rgb": "8-bit colour", "gt_points": "canonical",
    # model outputs
    "charts": "canonical (channels x, y, z); status code (channel 3)",
    "latent": "latent (un-quantised encoder output, after quant_conv)", "latent_codes": _ONE,
    "actions": _ONE,
}


def units_of(path: str, node) -> str | None:
    parts = path.split("/")
    if parts[0] in ("status", "errors", "inputs") and len(parts) == 2:
        return _ONE if parts[0] == "status" else _TEXT
    if parts[0] == "touch" and len(parts) == 3:
        return _TEXT if parts[2] == "object" else UNITS.get(f"touch/{parts[2]}")
    if parts[0] == "view" and len(parts) == 2:
        return _TEXT if parts[1] == "object" else UNITS.get(path)
    if parts[0].startswith("charts"):
        return UNITS["charts"]
    if len(parts) == 1:
        return UNITS.get(path)
    return None


def tree(g) -> list[tuple[str, Any]]:
    """(path, node) of every group and array below the root group ``g``, found by listing the store and
    reading each node's own zarr.json: never through a consolidated copy in a child group (zarr writes
    one there when a node is deleted through a group opened with consolidated metadata, and it then
    hides every later child; zarr's own ``members(use_consolidated_for_children=False)`` still does
    not descend into such a group in zarr 3.1.6)."""
    from zarr.core.sync import sync

    async def ls(prefix: str) -> list[str]:
        return [k async for k in g.store.list_dir(prefix)]

    out: list[tuple[str, Any]] = []

    def walk(prefix: str) -> None:
        for name in sorted(sync(ls(prefix))):
            if name.startswith(".") or name == "zarr.json":
                continue  # lock folders, the group's own metadata
            path = f"{prefix}/{name}" if prefix else name
            if not sync(g.store.exists(f"{path}/zarr.json")):
                continue
            node = g[path[len(g.path) + 1:] if g.path else path]
            out.append((path[len(g.path) + 1:] if g.path else path, node))
            if hasattr(node, "members"):
                walk(path)

    walk(g.path)
    return out


def _members(g) -> Iterator[tuple[str, Any]]:
    yield from tree(g)


def drop_nested_consolidated(g) -> int:
    """Remove consolidated metadata from the zarr.json of groups below the root (stale by nature: only the
    root's is kept current); returns how many groups had one."""
    import json

    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    fixed = 0
    for path, node in tree(g):
        if hasattr(node, "members") and node.metadata.consolidated_metadata is not None:
            key = f"{node.path}/zarr.json"
            meta = json.loads(sync(g.store.get(key, prototype=default_buffer_prototype())).to_bytes())
            meta.pop("consolidated_metadata", None)
            sync(g.store.set(key, default_buffer_prototype().buffer.from_bytes(json.dumps(meta, indent=2).encode())))
            fixed += 1
    if fixed:
        log.info("removed stale consolidated metadata from %d groups", fixed)
    return fixed


def grid_coordinates(g, origin, voxel: float, resolution: int) -> None:
    """Arrays ``x``, ``y``, ``z`` (R,) float64: canonical coordinates of the T-SDF grid's points."""
    for axis, name in enumerate(("x", "y", "z")):
        values = float(origin[axis]) + np.arange(resolution) * float(voxel)
        if name in g and (g[name].shape != (resolution,) or not np.array_equal(g[name][:], values)):
            del g[name]
        if name not in g:
            a = g.create_array(name, shape=(resolution,), dtype="float64", chunks=(max(resolution, 1),),
                               dimension_names=[name], fill_value=0.0,
                               attributes={"units": "canonical", "frame": "canonical", "t2s_role": "coordinate",
                                           "meaning": f"{name} of the T-SDF grid points: grid_origin[{axis}] + "
                                                      f"index * voxel_size"})
            a[:] = values


def _object_coordinate(g, group: str, ids: np.ndarray) -> None:
    path = f"{group}/object" if group else "object"
    if path in g and g[path].shape == (len(ids),):
        return
    if path in g:
        del g[path]
    a = g.create_array(path, shape=(len(ids),), dtype=str, chunks=(max(len(ids), 1),), dimension_names=["object"],
                       fill_value="", attributes={"units": _TEXT, "t2s_role": "coordinate",
                                                  "meaning": "object id (a copy of the root array ids)"})
    if len(ids):
        a[:] = ids


def data_groups(g) -> list[str]:
    """Groups holding per-object data, which get an ``object`` coordinate: the root, touch/<mode>, view."""
    groups = {path for path, node in tree(g) if hasattr(node, "members")}
    return [""] + sorted(p for p in groups if p.count("/") == 1 and p.startswith("touch/")) \
        + (["view"] if "view" in groups else [])


def finish_store(g) -> None:
    """Object coordinates, missing ``units`` attributes, then consolidated metadata (end of every stage)."""
    if "ids" not in g:
        return
    drop_nested_consolidated(g)
    n = int(g["ids"].shape[0])
    ids = np.asarray([str(x) for x in g["ids"][:]], dtype=object) if n else np.zeros(0, object)
    for group in data_groups(g):
        if not group or any(True for _ in g[group].array_keys()):
            _object_coordinate(g, group, ids)
    if "sdf" in g and "x" not in g and g["sdf"].ndim == 4:
        a = g["sdf"].attrs
        r = int(g["sdf"].shape[1])
        grid_coordinates(g, a.get("grid_origin", [-1.0, -1.0, -1.0]), a.get("voxel_size", 2.0 / max(r - 1, 1)), r)
    for path, node in _members(g):
        if hasattr(node, "members") or "units" in node.attrs:
            continue
        units = units_of(path, node)
        if units is not None:
            node.attrs["units"] = units
    consolidate(g)


def consolidate(g) -> None:
    """``zarr.consolidate_metadata`` of the store of group ``g`` (its root)."""
    import zarr

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Consolidated metadata is currently not part")
        warnings.filterwarnings("ignore", message=".*not recognized as a component of a Zarr hierarchy")
        zarr.consolidate_metadata(g.store)
