"""Files in a store before / after sharding: `t2s-data sdf` + `render-touch --mode grasp` on N demo meshes.

    python benchmarks/bench_files.py --limit 50 --store /tmp/files.zarr [--project 26100]

Counts the files of the store it writes (chunks, shards, metadata, lock files) and projects the count
to ``--project`` objects from the store's own array layout: an array of one object per chunk has one
file per object, a sharded one one per ``objects_per_shard`` objects (t2s_data.layout); metadata
(zarr.json), the object table (one chunk each) and the lock files do not grow with N.
Run it with the code of the layout to measure (PYTHONPATH): docs/stores.md, "Sharding".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path


def count_files(root: Path) -> int:
    return sum(len(files) for _, _, files in os.walk(root))


def projection(root: Path, n_target: int) -> dict:
    """Files of a store of n_target objects with this store's arrays and layout."""
    import zarr

    g = zarr.open_group(str(root), mode="r", use_consolidated=False)
    n = int(g.attrs["objects"])
    fixed, per_object, rows = 0, 0.0, []

    def walk(group, prefix=""):
        nonlocal fixed, per_object
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            members = list(group.members())
        for name, node in members:
            path = prefix + name
            fixed += 1  # zarr.json
            if hasattr(node, "members"):
                walk(node, path + "/")
                continue
            shards = node.shards
            s = 1 if shards is None else int(shards[0])
            if node.ndim >= 1 and node.shape[0] == n and int(node.chunks[0]) == 1:
                per_object += 1.0 / s
                rows.append((path, s, math.ceil(n_target / s)))
            else:
                fixed += 1  # one chunk (object table, coordinates)

    walk(g)
    locks = sum(len(f) for _, _, f in os.walk(root / ".t2s-locks"))
    if (g.attrs.get("layout") or {}).get("sharded"):
        locks += 64  # .t2s-shard-locks/: at most t2s_data.layout.LOCK_STRIPES files, whatever N
    total = sum(r[2] for r in rows) + fixed + 1 + locks  # + the root zarr.json
    return {"objects": n_target, "files": total, "per_object_arrays": len(rows),
            "objects_per_shard": {p: s for p, s, _ in rows}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--limit", type=int, default=50)
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--project", type=int, default=26_100)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--count-only", action="store_true", help="count and project an existing store")
    args = ap.parse_args()
    if args.count_only:
        print(json.dumps({"store": str(args.store), "files": count_files(args.store),
                          "projected": projection(args.store, args.project)}, indent=1))
        return
    from t2s_data.datasets import DatasetConfig
    from t2s_data.runner import ExecConfig
    from t2s_data.stages.sdf import SdfConfig, run as run_sdf
    from t2s_data.stages.touch import TouchConfig, run as run_touch

    ex = ExecConfig(workers=args.workers, progress=False)
    t0 = time.perf_counter()
    r1 = run_sdf(SdfConfig(dataset="demo", store=args.store, data=DatasetConfig(limit=args.limit)), ex)
    t1 = time.perf_counter()
    r2 = run_touch(TouchConfig(store=args.store, mode="grasp"), ex)
    t2 = time.perf_counter()
    out = {"store": str(args.store), "limit": args.limit, "sdf_ok": r1.ok + r1.skipped, "touch_ok": r2.ok + r2.skipped,
           "sdf_s": round(t1 - t0, 1), "touch_s": round(t2 - t1, 1), "files": count_files(args.store),
           "bytes": sum(p.stat().st_size for p in args.store.rglob("*") if p.is_file()),
           "projected": projection(args.store, args.project)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
