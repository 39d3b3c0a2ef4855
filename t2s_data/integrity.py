"""Store damage: checksummed chunks, missing chunks of finished objects, `t2s-data verify`.

Every data array is written with a Zarr v3 ``crc32c`` codec after its compressor (``checksummed``),
so a flipped or truncated chunk fails to decode instead of reading as other numbers; and every
chunk is written even when it equals the fill value (``array.write_empty_chunks``, set when
``t2s_data.store`` opens a store), so a finished object whose chunk is missing was damaged, not
"all zeros". ``damaged_objects`` finds, per stage, the objects that are ok but whose chunks are
missing or do not decode; ``verify_store`` is `t2s-data verify`; ``reset_damaged`` (called by every
stage before it picks its work) turns a stage's damaged ok objects back to pending, so the stage's
next run recomputes them. docs/stores.md, "Checksums, damage and verify".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from .status_codes import OK, PENDING

log = logging.getLogger(__name__)

_SDF_ARRAYS = ("sdf", "norm_center", "norm_scale", "sim_center", "sim_scale", "mesh_faces", "mesh_boundary_edges",
               "source_sha256")
_BOOKKEEPING = ("status", "errors", "inputs")


def checksummed(shuffle: str = "shuffle") -> list:
    """The compressors of a data array: Blosc zstd, then a crc32c checksum of the compressed chunk."""
    from zarr.codecs import BloscCodec, Crc32cCodec

    return [BloscCodec(cname="zstd", clevel=5, shuffle=shuffle), Crc32cCodec()]


def _walk(g) -> Iterator[tuple[str, Any]]:
    """(path, array) of every array below g, from the nodes' own metadata (t2s_data.layout.tree)."""
    from .layout import tree

    for path, node in tree(g):
        if not hasattr(node, "members"):
            yield path, node


def array_stage(g, path: str, node) -> str | None:
    """The stage that writes a per-object array (None: not per-object data, e.g. ``ids``)."""
    parts = path.split("/")
    if parts[0] in _BOOKKEEPING and len(parts) == 2:
        return parts[1]
    if parts[0] in _SDF_ARRAYS:
        return "sdf"
    if node.attrs.get("t2s_role") == "coordinate":  # object, x, y, z (t2s_data.layout): no stage's data
        return None
    stage = node.attrs.get("stage")
    if stage:
        return str(stage)
    if node.attrs.get("source") == "activevt" or path == "gt_points":
        return "import-activevt"
    if parts[0] == "touch" and len(parts) == 3:
        return f"touch-{parts[1]}"
    if path == "view/rgb":
        return "view"
    if parts[0] in ("latent", "latent_codes"):
        return "encode"
    return None


def _per_object(node, n: int) -> bool:
    shape, chunks = tuple(node.shape), tuple(node.chunks)
    return len(shape) >= 1 and shape[0] == n and chunks[0] == 1 and chunks[1:] == shape[1:]


@dataclass(frozen=True)
class Damage:
    stage: str
    index: int
    array: str
    reason: str


def _status(g, stage: str, n: int) -> tuple[np.ndarray, list[Damage]]:
    """The stage's status, object by object where the array does not read whole (a damaged chunk: pending)."""
    name = f"status/{stage}"
    try:
        return np.asarray(g[name][:]), []
    except Exception:
        pass
    st, bad = np.zeros(n, np.uint8), []
    arr = g[name]
    for i in range(n):
        try:
            st[i] = arr[i]
        except Exception as exc:
            bad.append(Damage(stage, i, name, _reason(exc)))
    return st, bad


def _reason(exc: Exception) -> str:
    msg = " ".join(str(exc).split())[:200]
    if "checksum" in msg.lower():
        return "checksum mismatch (the chunk's bytes changed)"
    return f"unreadable chunk ({type(exc).__name__}: {msg})"


def damaged_objects(g, stages: list[str] | None = None, read: bool = True) -> list[Damage]:
    """Ok objects whose chunks are missing, or (``read``) do not decode; arrays whose metadata is
    unreadable damage every ok object of their stage."""
    from .layout import present

    n = int(g.attrs["objects"])
    known = list(dict(g.attrs.get("stages", {})))
    stages = known if stages is None else [s for s in stages if s in known]
    out: list[Damage] = []
    status: dict[str, np.ndarray] = {}
    for s in stages:
        if f"status/{s}" in g:
            status[s], bad = _status(g, s, n)
            out += bad
    try:
        members = list(_walk(g))
    except Exception as exc:  # a group's metadata does not parse
        return out + [Damage(s, int(i), "?", _reason(exc)) for s in status for i in np.flatnonzero(status[s] == OK)]
    for path, node in members:
        s = array_stage(g, path, node)
        if s not in status or path.startswith("status/") or not _per_object(node, n):
            continue
        if path.startswith("errors/") or path.startswith("inputs/"):
            continue  # bookkeeping: an empty reason is its fill value; a lost input digest makes the object stale
        ok = np.flatnonzero(status[s] == OK)
        try:
            missing = present(node, ok)  # listing (one small index read per shard of a sharded array)
        except Exception as exc:
            out += [Damage(s, int(i), path, _reason(exc)) for i in ok]
            continue
        for i in ok:
            if missing[int(i)] is not None:
                out.append(Damage(s, int(i), path, missing[int(i)]))
                continue
            try:
                if read:
                    node[int(i)]
            except Exception as exc:
                out.append(Damage(s, int(i), path, _reason(exc)))
    return out


def metadata_damage(location) -> list[tuple[str, str]]:
    """(node path, reason) of every group or array whose zarr.json does not parse. Walks the group
    folders only (never the chunk folders), so it is cheap; URL stores are not checked (empty list)."""
    import json
    from pathlib import Path

    if isinstance(location, str) and "://" in location:  # an fsspec URL (t2s_data.store.is_url)
        return []
    root = Path(location)
    bad: list[tuple[str, str]] = []
    todo = [root]
    while todo:
        d = todo.pop()
        for child in sorted(p for p in d.iterdir() if p.is_dir()) if d.is_dir() else []:
            meta = child / "zarr.json"
            if not meta.exists():
                continue
            rel = child.relative_to(root).as_posix()
            try:
                node = json.loads(meta.read_bytes())
                kind = node["node_type"]
            except Exception as exc:
                bad.append((rel, f"zarr.json unreadable ({type(exc).__name__})"))
                continue
            if kind == "group":
                todo.append(child)
    return bad


def _path_stage(path: str) -> str | None:
    parts = path.split("/")
    if parts[0] in _BOOKKEEPING and len(parts) == 2:
        return parts[1]
    if parts[0] in _SDF_ARRAYS:
        return "sdf"
    if parts[0] == "touch" and len(parts) >= 2:
        return f"touch-{parts[1]}"
    if path == "view/rgb":
        return "view"
    if parts[0] in ("latent", "latent_codes"):
        return "encode"
    return None


def reset_damaged(g, stage: str) -> int:
    """Turn the stage's ok objects with missing chunks back to pending (checked by listing, no reads)."""
    try:
        bad = damaged_objects(g, [stage], read=False)
    except Exception as exc:  # pragma: no cover - a store this damaged fails in the stage itself
        log.warning("%s: cannot check the store for damage: %s", stage, exc)
        return 0
    from .layout import put

    idx = sorted({d.index for d in bad if d.stage == stage})
    for i in idx:
        put(g, f"status/{stage}", i, PENDING)
        put(g, f"errors/{stage}", i, "")
    if idx:
        log.warning("%s: %d finished objects have missing chunks and are recomputed", stage, len(idx))
    return len(idx)


def read_object(g, path: str, index: int):
    """One object's chunk of an array; StoreError (naming `t2s-data verify`) if it is missing or damaged."""
    from .errors import StoreError
    from .layout import present

    node = g[path]
    try:
        missing = present(node, [int(index)])[int(index)]
        value = node[int(index)] if missing is None else None
    except Exception as exc:
        missing, value = None, exc
    if missing is not None or isinstance(value, Exception):
        why = ("its chunk is missing" if missing.startswith("chunk missing") else missing) if missing is not None \
            else _reason(value)
        oid = str(g["ids"][int(index)])
        raise StoreError(f"object {oid!r}: {path} is damaged ({why}); run `t2s-data verify` on the store to mark "
                         "the damaged objects, then rerun the stage that writes it")
    return value
