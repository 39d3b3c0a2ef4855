"""The `sdf` stage: list a data set, normalise every mesh and write its 64^3 T-SDF to the store."""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..choices import SDF_DTYPES
from ..datasets import DatasetConfig, get_reader
from ..errors import ConfigError, MeshError
from ..layout import create_object_array, grid_coordinates
from ..locking import holds_store_lock
from ..runner import ExecConfig, kernel_threads_for, run_tasks
from ..store import (FAILED, OK, ObjectTable, StoreLocation, as_location, begin_stage, check_workers,
                     create_or_check_objects, encode_source, open_group, stage_summary)

log = logging.getLogger(__name__)

STAGE = "sdf"
DTYPES = SDF_DTYPES
_KERNEL_LOCK = threading.Lock()  # numba's parallel kernels are not re-entrant across threads


@dataclass(frozen=True)
class SdfConfig:
    """Everything that determines the stage's output (stored in the store's attrs)."""

    dataset: str
    store: Path  # or an fsspec URL (str), docs/stores.md "Store locations"
    data: DatasetConfig = field(default_factory=DatasetConfig)
    resolution: int = 64
    truncation: float = 0.2
    normalisation: str = "unit-cube"
    dtype: str = "float32"
    seed: int = 0
    max_faces: int = 5_000_000

    def validate(self) -> None:
        from ..normalize import PRESETS

        if not 8 <= self.resolution <= 512:
            raise ConfigError(f"--resolution must be in [8, 512], got {self.resolution}")
        if not 0 < self.truncation <= 2:
            raise ConfigError(f"--truncation must be in (0, 2] canonical units, got {self.truncation}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"--dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.normalisation not in PRESETS:
            raise ConfigError(f"--normalisation must be one of {', '.join(sorted(PRESETS))}, got {self.normalisation!r}")
        if self.max_faces < 1:
            raise ConfigError(f"--max-faces must be positive, got {self.max_faces}")

    def identity(self) -> dict[str, Any]:
        """The options a resumed run must share with the stored one."""
        return {
            "dataset": self.dataset,
            "resolution": self.resolution,
            "truncation": self.truncation,
            "normalisation": self.normalisation,
            "dtype": self.dtype,
            "seed": self.seed,
            "max_faces": self.max_faces,
        }


@dataclass(frozen=True)
class StageResult:
    stage: str
    total: int
    ok: int
    failed: int
    skipped: int
    seconds: float
    failures: list[dict[str, str]]
    store: StoreLocation

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def _ensure_arrays(g, n: int, cfg: SdfConfig) -> None:
    from ..tsdf import grid_points

    R = cfg.resolution
    origin, h = grid_points(R)
    specs = {
        "norm_center": ((n, 3), "float64", (1, 3), ["object", "xyz"]),
        "norm_scale": ((n,), "float64", (1,), ["object"]),
        "sim_center": ((n, 3), "float64", (1, 3), ["object", "xyz"]),
        "sim_scale": ((n,), "float64", (1,), ["object"]),
        "mesh_faces": ((n,), "int64", (1,), ["object"]),
        "mesh_boundary_edges": ((n,), "int64", (1,), ["object"]),
    }
    from ..integrity import checksummed, reset_damaged

    for name, (shape, dtype, chunks, dims) in specs.items():
        if name not in g:
            create_object_array(g, name, shape, dtype, chunks=chunks, fill_value=0, dimension_names=dims,
                                compressors=checksummed())
    if "source_sha256" not in g:
        create_object_array(g, "source_sha256", (n,), str, fill_value="", dimension_names=["object"],
                            compressors=checksummed())
    want = {
        "grid_origin": origin.tolist(),
        "voxel_size": h,
        "truncation": cfg.truncation,
        "sign": "negative_inside",
        "units": "canonical",
        "index_order": "xyz",
        "normalisation": cfg.normalisation,
    }
    if "sdf" in g and (g["sdf"].shape != (n, R, R, R) or str(g["sdf"].dtype) != cfg.dtype):
        del g["sdf"]  # only reached under --force (begin_stage refuses otherwise)
    if "sdf" not in g:
        from zarr.codecs import BloscCodec, Crc32cCodec

        create_object_array(
            g, "sdf", (n, R, R, R), cfg.dtype, fill_value=0,
            dimension_names=["object", "x", "y", "z"], compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle"), Crc32cCodec()],
        )
    g["sdf"].attrs.update(want)
    grid_coordinates(g, origin, h, R)  # x, y, z: the grid's canonical coordinates (for xarray)
    reset_damaged(g, STAGE)  # finished objects whose chunks were lost are redone


BATCH_MAX = 16
"""at most this many objects per task: their chunks are written with one read-modify-write per shard"""
FLUSH_S = 2.0
"""a task writes what it has computed at least this often, so a long task keeps little unwritten"""


def _compute_object(index: int, record, cfg: SdfConfig, threads: int) -> dict[str, Any]:
    """Load, normalise and compute one object. Returns {index, status, error, seconds, values}: the
    arrays to write (status last), or only the error and status of a failed object."""
    from ..meshio import load_record
    from ..normalize import normalise
    from ..tsdf import compute_tsdf

    t0 = time.perf_counter()
    try:
        V, F, sha = load_record(record, max_faces=cfg.max_faces)
        norm = normalise(V, F, cfg.normalisation, cfg.seed)
        with _KERNEL_LOCK:
            import numba

            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
            result = compute_tsdf(norm.to_canonical(V), F, cfg.resolution, cfg.truncation)
        if not np.isfinite(result.sdf).all():
            raise MeshError("T-SDF has non-finite values")
        values = {
            "sdf": result.sdf.astype(cfg.dtype), "norm_center": norm.center, "norm_scale": norm.scale,
            "sim_center": norm.sim_center, "sim_scale": norm.sim_scale, "mesh_faces": len(F),
            "mesh_boundary_edges": result.boundary_edges, "source_sha256": sha, f"errors/{STAGE}": "",
            f"status/{STAGE}": OK}  # last: the object is done only once its data is written
        return {"index": index, "status": OK, "error": "", "seconds": time.perf_counter() - t0, "values": values}
    except Exception as exc:  # one object's failure must not stop the others: record it
        reason = str(exc) if isinstance(exc, MeshError) else f"internal error: {type(exc).__name__}: {exc}"
        reason = " ".join(reason.split())[:500]
        if not isinstance(exc, MeshError):
            log.exception("object %s failed", record.id)
        return {"index": index, "status": FAILED, "error": reason, "seconds": time.perf_counter() - t0,
                "values": {f"errors/{STAGE}": reason, f"status/{STAGE}": FAILED}}


def _write(g, pending: list[dict[str, Any]]) -> None:
    from ..layout import put_objects

    put_objects(g, {r["index"]: r.pop("values") for r in pending})  # per array one write per shard


def process_objects(store_path: str, items: list[tuple[int, Any]], cfg: SdfConfig, threads: int) -> dict[str, Any]:
    """Compute and write a batch of objects (a task: runs on a worker, or in the driver).

    The objects' chunks are written together (one read-modify-write per shard and array, under its
    lock), at the latest FLUSH_S after the last write; an interrupted task loses only what it had
    not written, and a rerun computes the same bytes. Returns {"results": [{index, status, error,
    seconds}, ...]}."""
    g = open_group(store_path, "r+")
    done: list[dict[str, Any]] = []
    pending: list[dict[str, Any]] = []
    last = time.perf_counter()
    for index, record in items:
        pending.append(_compute_object(index, record, cfg, threads))
        if time.perf_counter() - last >= FLUSH_S:
            _write(g, pending)
            done += pending
            pending, last = [], time.perf_counter()
    _write(g, pending)
    return {"results": done + pending}


def batches(todo: list[int], per_shard: int, n_workers: int) -> list[list[int]]:
    """Consecutive runs of ``todo`` within one shard of ``per_shard`` objects, of at most
    min(BATCH_MAX, len(todo) / (4 workers)) objects: at least four tasks per worker to balance."""
    size = max(1, min(BATCH_MAX, -(-len(todo) // (4 * max(1, n_workers)))))
    out: list[list[int]] = []
    for i in todo:
        if out and len(out[-1]) < size and out[-1][-1] // per_shard == i // per_shard:
            out[-1].append(i)
        else:
            out.append([i])
    return out


@holds_store_lock(lambda cfg: STAGE)
def run(cfg: SdfConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    """Run the stage.

    ``progress(total)``, if given, returns a context manager that yields ``advance(n)``; the CLI
    passes a rich progress bar (``t2s_data.ui.progress_bar``).
    """
    cfg.validate()
    execution = check_workers(cfg.store, execution)
    t0 = time.perf_counter()
    records = get_reader(cfg.dataset).list(cfg.data)
    table = ObjectTable(
        ids=[r.id for r in records],
        split=[r.split for r in records],
        category=[r.category for r in records],
        source=[f"procedural:{r.procedural}" if r.procedural else encode_source(r.path) for r in records],
    )
    dataset = {"name": cfg.dataset, "root": str(cfg.data.root) if cfg.data.root else None,
               "categories": list(cfg.data.categories), "limit": cfg.data.limit,
               "split_file": str(cfg.data.split_file) if cfg.data.split_file else None}
    g = create_or_check_objects(cfg.store, dataset, table, execution.force)
    n = len(records)
    begin_stage(g, STAGE, cfg.identity(), execution.force)
    _ensure_arrays(g, n, cfg)
    status = g[f"status/{STAGE}"][:] if n else np.zeros(0, np.uint8)
    todo = [i for i in range(n) if status[i] != OK]
    skipped = n - len(todo)
    log.info("sdf: %d objects, %d already done, %d to compute", n, skipped, len(todo))
    threads = kernel_threads_for(execution)
    per_shard = int(g["sdf"].shards[0]) if g["sdf"].shards is not None else 1
    tasks = [(str(cfg.store), [(i, records[i]) for i in b], cfg, threads)
             for b in batches(todo, per_shard, execution.n_workers())]
    done = {"ok": 0, "failed": 0}

    from contextlib import nullcontext

    with (progress(len(todo)) if progress is not None else nullcontext(lambda n=1: None)) as advance:

        def on_result(res: dict[str, Any]) -> None:
            for r in res["results"]:
                done["ok" if r["status"] == OK else "failed"] += 1
            advance(len(res["results"]))

        cores = os.cpu_count() or 1

        def inline(task):  # in the driver: every core for the kernels
            return process_objects(*task[:-1], cores)

        run_tasks(process_objects, tasks, execution, on_result, inline=inline)
    summary = stage_summary(g, STAGE)
    _record_input_digest(g, n)
    return StageResult(STAGE, n, done["ok"], summary["failed"], skipped, time.perf_counter() - t0,
                       summary["failures"], as_location(cfg.store))


def _record_input_digest(g, n: int) -> None:
    """Root attr ``inputs_sha256``: one digest over every object's input hash, in object order."""
    import hashlib

    h = hashlib.sha256()
    for sha in (g["source_sha256"][:] if n else []):
        h.update(str(sha).encode() + b"\n")
    stages = dict(g.attrs["stages"])
    stages[STAGE] = {**stages[STAGE], "inputs_sha256": h.hexdigest()}
    g.attrs["stages"] = stages

