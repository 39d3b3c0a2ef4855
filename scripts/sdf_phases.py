"""Where the T-SDF time goes: each phase of ``compute_tsdf`` on the open benchmark meshes.

Diagnostic for issue 21 (docs/benchmarks.md, "T-SDF"): the BVH, the distance phase (``grid_distance``),
the caps (``close_with_caps``), the integer winding (``column_winding``), the wall groups and the sign
phase (``open_winding_sign``), each best of --repeat in this process, beside the whole ``compute_tsdf``.

    .venv/bin/python scripts/sdf_phases.py                 # all 18 open meshes
    .venv/bin/python scripts/sdf_phases.py --only tubes,chair --repeat 5
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))


def phases(V: np.ndarray, F: np.ndarray, R: int, trunc: float, repeat: int) -> dict[str, float]:
    from t2s_data import _sdf_kernels as K
    from t2s_data.tsdf import close_with_caps, compute_tsdf, grid_points

    origin, h = grid_points(R, -1.0, 1.0)
    compute_tsdf(V, F, R, trunc)  # compile (or load from the cache) every kernel first
    best: dict[str, float] = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        best[name] = min(best.get(name, np.inf), time.perf_counter() - t0)
        return out

    for _ in range(max(1, repeat)):
        tri = np.ascontiguousarray(V[F])
        bvh = timed("bvh", K.build_bvh, tri)
        dist = timed("distance", K.grid_distance, tri, *bvh, origin, h, R, trunc * (1.0 + 1e-6))
        V_all, F_all, Fc, cs, apex, radius, area, is_cone, _, offset = timed("caps", close_with_caps, V, F)
        wint = timed("winding", K.column_winding, V_all, F_all, origin, h, R)
        if len(Fc):
            groups = timed("groups", K.build_wall_groups, V_all, Fc, cs, is_cone)
            timed("sign", K.open_winding_sign, V_all, Fc, cs, apex, radius, area, is_cone, *groups, wint, origin, h,
                  R, dist, offset)
        timed("compute_tsdf", compute_tsdf, V, F, R, trunc)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated parts of mesh ids to keep")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--truncation", type=float, default=0.2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    import bench_sdf
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    con = Console()
    keep = [s for s in args.only.split(",") if s]
    names = ("bvh", "distance", "caps", "winding", "groups", "sign", "compute_tsdf")
    table = Table(title=f"compute_tsdf phases, s (best of {args.repeat}, {args.resolution}^3)")
    table.add_column("id", overflow="fold")
    for n in names:
        table.add_column(n, justify="right")
    for m in bench_sdf.load_open_meshes():
        if keep and not any(k in m["id"] for k in keep):
            continue
        t = phases(m["V"], m["F"], args.resolution, args.truncation, args.repeat)
        table.add_row(escape(m["id"]), *(f"{t[n]:.3f}" if n in t else "-" for n in names))
    con.print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
