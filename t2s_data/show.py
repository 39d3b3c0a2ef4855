"""`t2s-data show`: read one object from a store and render its PNG preview."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import StoreError
from .store import OK, find_object, open_store

log = logging.getLogger(__name__)


def show_object(store: Path, object_id: str | None, out: Path) -> Path:
    from .preview import render_sdf_preview

    g = open_store(store, "r")
    if "status/sdf" not in g:
        raise StoreError(f"store {store} has no T-SDFs yet; run `t2s-data sdf --store {store} ...` first")
    status = g["status/sdf"][:]
    if object_id is None:
        done = np.flatnonzero(status == OK)
        if not len(done):
            raise StoreError(f"no object of {store} has a T-SDF yet (see `t2s-data info {store}`)")
        index = int(done[0])
    else:
        index = find_object(g, object_id)
    oid = str(g["ids"][index])
    if status[index] != OK:
        err = str(g["errors/sdf"][index])
        raise StoreError(f"object {oid!r} has no T-SDF (status {int(status[index])}{': ' + err if err else ''})")
    arr = g["sdf"]
    sdf = np.asarray(arr[index], dtype=np.float32)
    mesh = _normalised_input(g, index)
    return render_sdf_preview(sdf, np.asarray(arr.attrs["grid_origin"]), float(arr.attrs["voxel_size"]),
                              float(arr.attrs["truncation"]), Path(out), title=oid, mesh=mesh)


def _normalised_input(g, index: int):
    """The input mesh in the canonical frame, if its source is still readable (else None)."""
    from .datasets.base import MeshRecord
    from .errors import MeshError
    from .meshio import load_record

    source = str(g["source"][index])
    rec = (MeshRecord(id="", path=None, procedural=source.split(":", 1)[1]) if source.startswith("procedural:")
           else MeshRecord(id="", path=Path(source)))
    try:
        v, f, _ = load_record(rec)
    except MeshError as exc:
        log.warning("input mesh not shown: %s", exc)
        return None
    v = (v - np.asarray(g["norm_center"][index])) * float(g["norm_scale"][index])
    return v, f
