"""Benchmark the T-SDF (`t2s-data sdf`) against Open3D, libigl and mesh_to_sdf on the demo meshes.

    python benchmarks/bench_sdf.py [--limit 20] [--resolution 64] [--repeat 3] [--json out.json]
                                   [--no-open] [--no-cli] [--no-demo] [--no-mesh-to-sdf]

Also (issue 21): an open, many-component set (``open_mesh_set``: unwelded seam splits, punched
holes, nested shells, ShapeNet-like chair and car; plus open pybullet_data meshes, OPEN_REAL),
ours against Open3D with median / p95 / worst of the time ratio; and the whole CLI
(`t2s-data sdf --dataset folder --workers 2`) on 80 small random_urdfs meshes against Open3D
in one process.

Every method gets the same meshes: the first ``--limit`` demo records, loaded, cleaned and
normalised to the canonical frame exactly as the `sdf` stage does (``load_record`` then
``normalise(v, f, "unit-cube", seed=0).to_canonical``). Timings exclude loading and
normalisation (the stage is timed end to end separately) and the construction of the shared
query-point array; each competitor's own set-up (Open3D scene, libigl's trees) is included.

Sign errors are counted against the exact generalized winding number (``igl.winding_number``,
inside = w >= 1/2) on up to ``--samples`` seeded random grid points per mesh whose true distance
to the surface is more than one voxel. The benchmark reports; it exits 0 whether or not the
targets are met. mesh_to_sdf is optional: it runs in a subprocess (it renders depth scans through
pyrender/OpenGL, EGL when there is no display) and is skipped with a reason when it cannot run.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

warnings.filterwarnings("ignore", message=".*TBB threading layer.*")

TARGET_MEDIAN_S = 0.15  # ours, per ~10k-face mesh, on the 2-core machine (issue target)
BIG_FACES = 5_000  # the "~10k-face" subset: meshes with at least this many faces
METHODS = ("ours", "open3d", "libigl", "mesh_to_sdf")
M2S_GRID = ("mesh_to_sdf normalises itself: bbox centre at 0, longest side spanning [-1, 1] (no margin; "
            "ours spans [-0.9, 0.9]), grid linspace(-1, 1, R), untruncated, pad=False")


# --------------------------------------------------------------------------- machine / meshes


def machine_info() -> dict:
    import numba

    from _machine import machine_info as base

    info = base(("numpy", "numba", "trimesh", "open3d-cpu", "open3d", "libigl", "mesh-to-sdf"))
    return {"cpu_count": info.pop("cpu_count"), "numba_threads": numba.get_num_threads(), **info}


def load_meshes(limit: int) -> list[dict]:
    """The stage's inputs: id, canonical vertices and faces of the first ``limit`` demo records."""
    from t2s_data.datasets import DatasetConfig, get_reader
    from t2s_data.errors import MeshError
    from t2s_data.meshio import load_record
    from t2s_data.normalize import normalise
    from t2s_data.tsdf import boundary_cycle

    meshes = []
    for rec in get_reader("demo").list(DatasetConfig(limit=limit)):
        try:
            V, F, _ = load_record(rec)
        except MeshError as exc:
            print(f"  skipped {rec.id}: {exc}")
            continue
        Vc = np.ascontiguousarray(normalise(V, F, "unit-cube", 0).to_canonical(V))
        F = np.ascontiguousarray(F, dtype=np.int64)
        meshes.append({"id": rec.id, "V": Vc, "F": F, "faces": int(len(F)),
                       "boundary_edges": int(len(boundary_cycle(F)))})
    return meshes


def grid(R: int) -> np.ndarray:
    """(R^3, 3) float64 grid points, index order [x, y, z] (C order of an (R, R, R) array)."""
    ax = np.linspace(-1.0, 1.0, R)
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)


# --------------------------------------------------------------------------- open, many-component meshes

OPEN_REAL = ("franka_panda/meshes/visual/link6.obj", "franka_panda/meshes/visual/link5.obj",
             "husky/meshes/wheel.stl", "quadruped/microtaur/fr13_s102.stl", "kuka_iiwa/meshes/link_7.stl",
             "terrain.obj")
"""open pybullet_data meshes (not in the demo set): hundreds to thousands of boundary edges"""


def _face_adjacency_rings(faces: np.ndarray, seeds: np.ndarray, rings: int) -> np.ndarray:
    """Faces within ``rings`` vertex-sharing steps of the seed faces (bool mask)."""
    nv = int(faces.max()) + 1
    mask = np.zeros(len(faces), bool)
    mask[seeds] = True
    for _ in range(rings):
        hot = np.zeros(nv, bool)
        hot[faces[mask].reshape(-1)] = True
        mask |= hot[faces].any(axis=1)
    return mask


def cut_into_patches(V, F, n_patches: int, jitter: float, seed: int):
    """UV-seam split: faces grouped by the nearest of ``n_patches`` random seed points, each patch
    with its own copy of its vertices, the copies of seam vertices moved by ``jitter`` (x extent)
    so the seams stay open (as when a seam is not welded in the source file)."""
    rng = np.random.default_rng(seed)
    cen = V[F].mean(axis=1)
    seeds = cen[rng.choice(len(F), n_patches, replace=False)]
    label = np.argmin(((cen[:, None, :] - seeds[None]) ** 2).sum(-1), axis=1)
    ext = float(np.ptp(V, axis=0).max())
    Vs, Fs, off = [], [], 0
    for p in range(n_patches):
        fp = F[label == p]
        if not len(fp):
            continue
        used, inv = np.unique(fp, return_inverse=True)
        Vs.append(V[used] + jitter * ext * rng.standard_normal((len(used), 3)))
        Fs.append(inv.reshape(-1, 3) + off)
        off += len(used)
    return np.concatenate(Vs), np.concatenate(Fs)


def punch_holes(V, F, n_holes: int, rings: int, seed: int):
    """Remove ``n_holes`` small disks of faces (each a seed face and ``rings`` rings around it)."""
    rng = np.random.default_rng(seed)
    drop = _face_adjacency_rings(F, rng.choice(len(F), n_holes, replace=False), rings)
    return V, F[~drop]


def _sheet(nu: int, nv: int, fn):
    """A single-sided sheet: an nu x nv grid mapped through fn(u, v) -> (..., 3)."""
    u, v = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    P = fn(u, v).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return P, F


def _merge(parts):
    Vs, Fs, off = [], [], 0
    for v, f in parts:
        Vs.append(np.asarray(v, float))
        Fs.append(np.asarray(f, np.int64) + off)
        off += len(v)
    return np.concatenate(Vs), np.concatenate(Fs)


def _open_tube(radius, z0, z1, x, y, n=48, m=24):
    return _sheet(n + 1, m, lambda u, v: np.stack([x + radius * np.cos(2 * np.pi * u),
                                                    y + radius * np.sin(2 * np.pi * u),
                                                    z0 + (z1 - z0) * v], -1))


def shapenet_like_chair():
    """Seat and back as single-sided sheets, four open tubes as legs, an open box as a cushion."""
    import trimesh

    seat = _sheet(60, 60, lambda u, v: np.stack([u - 0.5, v - 0.5, 0.05 * np.sin(3 * u) + 0 * v], -1))
    back = _sheet(60, 50, lambda u, v: np.stack([u - 0.5, 0.5 + 0.05 * np.sin(4 * v) + 0 * u, 0.05 + 0.8 * v], -1))
    legs = [_open_tube(0.04, -0.7, 0.0, x, y) for x in (-0.42, 0.42) for y in (-0.42, 0.42)]
    box = trimesh.creation.box(extents=[0.8, 0.8, 0.12])
    box = box.subdivide().subdivide().subdivide()
    keep = box.triangles_center[:, 2] > -0.059  # drop the bottom face: an open box
    cushion = (box.vertices + [0, 0, 0.12], box.faces[keep])
    return _merge([seat, back, *legs, cushion])


def shapenet_like_car():
    """A body shell open underneath, four wheels as open tubes with separate disc sheets, windows cut out."""
    import trimesh

    s = trimesh.creation.icosphere(5)
    v = np.asarray(s.vertices) * [1.0, 0.45, 0.35]
    f = np.asarray(s.faces)
    c = v[f].mean(axis=1)
    keep = (c[:, 2] > -0.12) & ~((np.abs(c[:, 0]) < 0.35) & (c[:, 2] > 0.18) & (np.abs(c[:, 1]) > 0.2))
    body = (v, f[keep])
    parts = [body]
    for x in (-0.6, 0.6):
        for y in (-0.42, 0.42):
            tube = _sheet(49, 8, lambda u, w, x=x, y=y: np.stack([x + 0.18 * np.cos(2 * np.pi * u), y + 0.08 * (w - 0.5) + 0 * u,
                                                                 -0.2 + 0.18 * np.sin(2 * np.pi * u)], -1))
            disc = _sheet(49, 12, lambda u, r, x=x, y=y: np.stack([x + 0.18 * r * np.cos(2 * np.pi * u), y + 0.04 * np.sign(y) + 0 * u,
                                                                  -0.2 + 0.18 * r * np.sin(2 * np.pi * u)], -1))
            parts += [tube, disc]
    return _merge(parts)


def open_mesh_set():
    """The generated open, many-component meshes: [(id, V, F)], deterministic."""
    import trimesh

    sph = trimesh.creation.icosphere(5, radius=0.8)
    sph6 = trimesh.creation.icosphere(6, radius=0.8)
    tor = trimesh.creation.torus(major_radius=0.6, minor_radius=0.25, major_sections=160, minor_sections=64)
    cap = trimesh.creation.capsule(height=0.9, radius=0.35, count=[96, 96])
    S, S6, T, C = ((np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)) for m in (sph, sph6, tor, cap))
    out = [
        ("open/seams-sphere-12", *cut_into_patches(*S, 12, 1e-4, 1)),
        ("open/seams-sphere-48", *cut_into_patches(*S, 48, 1e-4, 2)),
        ("open/seams-torus-32", *cut_into_patches(*T, 32, 1e-4, 3)),
        ("open/seams-capsule-20", *cut_into_patches(*C, 20, 1e-3, 4)),
        ("open/holes-sphere-300", *punch_holes(*S, 300, 1, 5)),
        ("open/holes-sphere6-1000", *punch_holes(*S6, 1000, 1, 6)),
        ("open/holes-torus-150", *punch_holes(*T, 150, 2, 7)),
        ("open/seams+holes-sphere6", *punch_holes(*cut_into_patches(*S6, 40, 1e-4, 8), 200, 1, 9)),
        ("open/shells-nested-bowls", *_merge([(S[0] * r, S[1][S[0][S[1]].mean(axis=1)[:, 2] < 0.8 * r * zc])
                                              for r, zc in ((1.0, 0.3), (0.75, 0.1), (0.5, -0.2))])),
        ("open/shells-tubes", *_merge([_open_tube(0.1 + 0.08 * q, -0.6 + 0.05 * q, 0.6 - 0.07 * q, 0.0, 0.0, 64, 40)
                                       for q in range(8)])),
        ("open/shapenet-chair", *shapenet_like_chair()),
        ("open/shapenet-car", *shapenet_like_car()),
    ]
    return out


def load_open_meshes() -> list[dict]:
    """The open set, cleaned and normalised as the stage does: generated meshes + OPEN_REAL."""
    import pybullet_data

    from t2s_data.errors import MeshError
    from t2s_data.meshio import clean_mesh, load_mesh
    from t2s_data.normalize import normalise
    from t2s_data.tsdf import boundary_cycle

    items = list(open_mesh_set())
    for rel in OPEN_REAL:
        path = Path(pybullet_data.getDataPath()) / rel
        try:
            V, F = load_mesh(path)
        except (MeshError, OSError) as exc:
            print(f"  skipped {rel}: {exc}")
            continue
        items.append(("pybullet/" + rel.rsplit(".", 1)[0], V, F))
    meshes = []
    for oid, V, F in items:
        V, F = clean_mesh(V, F)
        Vc = np.ascontiguousarray(normalise(V, F, "unit-cube", 0).to_canonical(V))
        F = np.ascontiguousarray(F, dtype=np.int64)
        meshes.append({"id": oid, "V": Vc, "F": F, "faces": int(len(F)), "boundary_edges": int(len(boundary_cycle(F))),
                       "components": _components(F)})
    return meshes


def _components(F: np.ndarray) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = int(F.max()) + 1
    g = coo_matrix((np.ones(2 * len(F)), (np.concatenate([F[:, 0], F[:, 1]]), np.concatenate([F[:, 1], F[:, 2]]))), shape=(n, n))
    return int(connected_components(g, directed=False)[0])


# --------------------------------------------------------------------------- methods


def run_ours(V, F, R, trunc, P=None, P32=None):
    from t2s_data.tsdf import compute_tsdf

    return compute_tsdf(V, F, R, trunc).sdf.reshape(-1)


def run_open3d(V, F, R, trunc, P=None, P32=None):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    d = scene.compute_signed_distance(o3d.core.Tensor(P32)).numpy()
    return np.clip(d, -trunc, trunc)


def run_libigl(V, F, R, trunc, P=None, P32=None):
    import igl

    S, _, _, _ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    return np.clip(S, -trunc, trunc)


FAST = {"ours": run_ours, "open3d": run_open3d, "libigl": run_libigl}


def warm_up(trunc: float) -> None:
    """Compile (or load from numba's cache) every kernel compute_tsdf uses, closed and open."""
    import trimesh

    box = trimesh.creation.box()
    V, F = np.asarray(box.vertices, float) * 0.5, np.asarray(box.faces, np.int64)
    P = grid(8)
    for attempt in range(4):  # _sdf_kernels.py may be mid-edit by someone else: retry briefly
        try:
            run_ours(V, F, 8, trunc)
            run_ours(V, F[:-1], 8, trunc)  # an open mesh: the cap kernels
            break
        except (ImportError, SyntaxError, AttributeError, NameError) as exc:
            if attempt == 3:
                raise
            print(f"  compute_tsdf failed ({type(exc).__name__}: {exc}); retrying in 30 s")
            time.sleep(30)
            for name in [n for n in sys.modules if n.startswith("t2s_data._sdf_kernels")]:
                del sys.modules[name]
    run_open3d(V, F, 8, trunc, P, P.astype(np.float32))
    run_libigl(V, F, 8, trunc, P, P.astype(np.float32))


def best_of(fn, repeat: int, *args):
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
    return best, out


# --------------------------------------------------------------------------- mesh_to_sdf (subprocess)


def m2s_worker(folder: str, R: int) -> int:
    """Hidden mode: run mesh_to_voxels on meshes.npz in ``folder``; one result file per mesh."""
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless: pyrender through EGL
    import trimesh
    from mesh_to_sdf import mesh_to_voxels

    folder = Path(folder)
    mesh_to_voxels(trimesh.creation.box(), voxel_resolution=8)  # first-call set-up (GL context) excluded
    (folder / "ready").write_text("ok")
    data = np.load(folder / "meshes.npz")
    for i in range(int(data["n"])):
        mesh = trimesh.Trimesh(data[f"V{i}"], data[f"F{i}"], process=False)
        t0 = time.perf_counter()
        try:
            vox = mesh_to_voxels(mesh, voxel_resolution=R)
            dt = time.perf_counter() - t0
            np.save(folder / f"vox{i}.npy", np.asarray(vox, np.float32))
            (folder / f"time{i}.txt").write_text(repr(dt))
        except Exception as exc:  # report and go on with the next mesh
            (folder / f"error{i}.txt").write_text(" ".join(f"{type(exc).__name__}: {exc}".split())[:300])
    return 0


def run_mesh_to_sdf(meshes, R: int, timeout_s: float):
    """(per-mesh results, '') or (None, reason). Each result: {'seconds', 'vox'} or {'error'}."""
    import importlib.util

    if importlib.util.find_spec("mesh_to_sdf") is None:
        return None, "not installed (pip install mesh-to-sdf)"
    with tempfile.TemporaryDirectory(prefix="bench_m2s_") as tmp:
        arrays = {"n": np.array(len(meshes))}
        for i, m in enumerate(meshes):
            arrays[f"V{i}"], arrays[f"F{i}"] = m["V"], m["F"]
        np.savez(Path(tmp) / "meshes.npz", **arrays)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_m2s-worker", tmp, "--resolution", str(R)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
            rc, err = proc.returncode, proc.stderr
        except subprocess.TimeoutExpired:
            rc, err = "timeout", f"timed out after {timeout_s:.0f} s"
        if not (Path(tmp) / "ready").exists():
            lines = [ln.strip() for ln in (err or "").strip().splitlines() if ln.strip()]
            return None, (lines[-1] if lines else f"exit status {rc}")[:200]
        out = []
        for i in range(len(meshes)):
            t, v, e = (Path(tmp) / f"{k}{i}.{x}" for k, x in (("time", "txt"), ("vox", "npy"), ("error", "txt")))
            if t.exists() and v.exists():
                out.append({"seconds": float(t.read_text()), "vox": np.load(v).reshape(-1)})
            elif e.exists():
                out.append({"error": e.read_text()})
            else:
                out.append({"error": "no result (worker " + ("timed out)" if rc == "timeout" else f"exit status {rc})")})
        return out, ""


# --------------------------------------------------------------------------- accuracy


def truth_at(V, F, P):
    """Exact unsigned distance and exact inside (generalized winding number >= 1/2) at P."""
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(P, V, F)
    w = igl.winding_number(V, F, P)  # exact, not igl.fast_winding_number
    return np.sqrt(np.maximum(d2, 0.0)), w >= 0.5


def sample(candidates: np.ndarray, n: int, seed: int, i: int) -> np.ndarray:
    if len(candidates) <= n:
        return candidates
    return np.sort(np.random.default_rng([seed, i]).choice(candidates, size=n, replace=False))


# --------------------------------------------------------------------------- statistics


def median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def spread(xs) -> dict:
    """median, p95 and worst (max) of the non-None values."""
    xs = [x for x in xs if x is not None]
    if not xs:
        return {"median": None, "p95": None, "worst": None, "n": 0}
    return {"median": float(np.median(xs)), "p95": float(np.percentile(xs, 95)), "worst": float(np.max(xs)), "n": len(xs)}


def fmt_s(x):
    return "-" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.1f}")


def fmt_pct(x):
    return "-" if x is None else ("0" if x == 0 else f"{x:.2f}")


def fmt_x(x):
    return "-" if x is None else f"{x:.1f}"


def summarise(rows, methods):
    big = [r for r in rows if r["faces"] >= BIG_FACES]
    ours_all = median([r["time"].get("ours") for r in rows])
    ours_big = median([r["time"].get("ours") for r in big])
    out = {}
    for m in methods:
        t_all = median([r["time"].get(m) for r in rows])
        t_big = median([r["time"].get(m) for r in big])
        errs = [r["sign_err_pct"][m] for r in rows if r["sign_err_pct"].get(m) is not None]
        derr = [r["dist_err_vox"][m] for r in rows if r["dist_err_vox"].get(m) is not None]
        out[m] = {
            "meshes": sum(1 for r in rows if r["time"].get(m) is not None),
            "median_s": t_all,
            "median_s_big": t_big,
            "x_ours": t_all / ours_all if t_all is not None and ours_all else None,
            "x_ours_big": t_big / ours_big if t_big is not None and ours_big else None,
            "sign_err_mean_pct": float(np.mean(errs)) if errs else None,
            "sign_err_max_pct": float(np.max(errs)) if errs else None,
            "meshes_with_sign_err": int(sum(e > 0 for e in errs)),
            "dist_err_max_vox": float(np.max(derr)) if derr else None,
            "total_s": float(sum(r["time"][m] for r in rows if r["time"].get(m) is not None)),
        }
    return out, len(big)


# --------------------------------------------------------------------------- open set and CLI start-up

OPEN_RATIO_TARGET = 0.5  # ours / Open3D on every open mesh (issue 21)
CLI_RATIO_TARGET = 0.5  # CLI --workers 2 / Open3D in one process, 80 small meshes (issue 21)
CLI_URDFS = [f"{i:03d}" for i in range(100, 181) if i != 168]  # pybullet_data random_urdfs 100-180 without 168


def measure_open(meshes, R, trunc, repeat, samples, seed, P, P32, con) -> list[dict]:
    """ours and Open3D on the open set: best-of times, ratio, sign errors (exact winding number), distance error."""
    h = 2.0 / (R - 1)
    rows = []
    for i, m in enumerate(meshes):
        V, F = m["V"], m["F"]
        row = {k: m[k] for k in ("id", "faces", "boundary_edges", "components")}
        row["time"], values = {}, {}
        for name in ("ours", "open3d"):
            row["time"][name], values[name] = best_of(FAST[name], repeat, V, F, R, trunc, P, P32)
        row["ratio"] = row["time"]["ours"] / row["time"]["open3d"]
        idx = sample(np.flatnonzero(np.abs(values["ours"]) > h), samples, seed, 2000 + i)
        d, inside = truth_at(V, F, P[idx])
        row["points"] = int(len(idx))
        row["points_truth_within_voxel"] = int(np.sum(d <= h))
        dt = np.minimum(d, trunc)
        row["sign_err_count"] = {k: int(np.sum((v[idx] < 0) != inside)) for k, v in values.items()}
        row["sign_err_pct"] = {k: 100.0 * c / max(1, len(idx)) for k, c in row["sign_err_count"].items()}
        row["dist_err_vox"] = {k: float(np.max(np.abs(np.abs(v[idx].astype(np.float64)) - dt)) / h) if len(idx) else 0.0
                               for k, v in values.items()}
        rows.append(row)
        con.print(f"  [{i + 1:2d}/{len(meshes)}] {m['id']:<42} {m['faces']:>6} faces {m['boundary_edges']:>5} open edges "
                  f"{m['components']:>3} parts  ours {row['time']['ours']:.3f} s  open3d {row['time']['open3d']:.3f} s  "
                  f"ratio {row['ratio']:.2f}  ours sign err {row['sign_err_count']['ours']}", highlight=False)
    return rows


_O3D_IN_PROCESS = """
import sys, time
t0 = time.perf_counter()
from pathlib import Path
import numpy as np, open3d as o3d
from t2s_data.meshio import load_mesh
from t2s_data.normalize import normalise
R, trunc = int(sys.argv[2]), float(sys.argv[3])
ax = np.linspace(-1.0, 1.0, R)
P = o3d.core.Tensor(np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3).astype(np.float32))
n = 0
for path in sorted(Path(sys.argv[1]).rglob("*.obj")):
    v, f = load_mesh(path)
    V = normalise(v, f, "unit-cube", 0).to_canonical(v)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    np.clip(scene.compute_signed_distance(P).numpy(), -trunc, trunc).astype(np.float32)
    n += 1
print(n, time.perf_counter() - t0)
"""


def cli_startup(R: int, trunc: float, repeat: int, con) -> dict:
    """The whole CLI (`t2s-data sdf --dataset folder --workers 2`, a fresh store each time) against
    Open3D in one process (imports, loading, normalisation, signed distance), on the 80 small
    random_urdfs meshes: the wall time of a fresh subprocess each, run alternately, best of ``repeat``."""
    import pybullet_data

    src = Path(pybullet_data.getDataPath()) / "random_urdfs"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    out = {"meshes": 0, "cli_s": None, "open3d_in_process_s": None, "ratio": None, "cli_runs": [], "open3d_runs": []}
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        root = Path(tmp) / "meshes"
        for oid in CLI_URDFS:
            if (src / oid / f"{oid}.obj").exists():
                (root / oid).mkdir(parents=True)
                os.symlink(src / oid / f"{oid}.obj", root / oid / f"{oid}.obj")
        out["meshes"] = len(list(root.rglob("*.obj")))

        def cli(store, extra=()):
            cmd = [sys.executable, "-m", "t2s_data.cli", "sdf", "--dataset", "folder", "--root", str(root),
                   "--store", str(store), "--workers", "2", "--resolution", str(R), "--truncation", str(trunc), *extra]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
            return time.perf_counter() - t0, proc

        _, proc = cli(Path(tmp) / "warm.zarr", ("--limit", "2"))  # JIT cache filled, as after `make setup`
        if proc.returncode != 0:
            out["error"] = (proc.stderr or proc.stdout).strip().splitlines()[-1:]
            return out
        for r in range(max(1, repeat)):
            dt, proc = cli(Path(tmp) / f"run{r}.zarr")
            out["cli_runs"].append(dt if proc.returncode == 0 else None)
            t0 = time.perf_counter()
            o3 = subprocess.run([sys.executable, "-c", _O3D_IN_PROCESS, str(root), str(R), str(trunc)],
                                capture_output=True, text=True, env=env, check=False)
            out["open3d_runs"].append(time.perf_counter() - t0 if o3.returncode == 0 else None)
    ok = [x for x in out["cli_runs"] if x is not None]
    o3 = [x for x in out["open3d_runs"] if x is not None]
    out["cli_s"] = min(ok) if ok else None
    out["open3d_in_process_s"] = min(o3) if o3 else None
    if ok and o3:
        out["ratio"] = out["cli_s"] / out["open3d_in_process_s"]
    con.print(f"CLI on {out['meshes']} random_urdfs meshes, --workers 2: runs {', '.join(fmt_s(x) for x in out['cli_runs'])} s; "
              f"Open3D in one process: {', '.join(fmt_s(x) for x in out['open3d_runs'])} s", highlight=False)
    return out


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--limit", type=int, default=20, help="first N demo records (default 20)")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--truncation", type=float, default=0.2)
    ap.add_argument("--repeat", type=int, default=3, help="best of N for ours/Open3D/libigl (default 3)")
    ap.add_argument("--samples", type=int, default=20_000, help="grid points per mesh for the sign check")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write every number to this file")
    ap.add_argument("--no-mesh-to-sdf", action="store_true", help="skip mesh_to_sdf (slow: ~15-40 s/mesh)")
    ap.add_argument("--m2s-timeout", type=float, default=3600.0, help="seconds for all mesh_to_sdf runs")
    ap.add_argument("--no-stage", action="store_true", help="skip the end-to-end stage timing")
    ap.add_argument("--no-open", action="store_true", help="skip the open, many-component mesh set")
    ap.add_argument("--open-samples", type=int, default=5_000, help="sign-check points per open mesh")
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI start-up comparison (80 small meshes)")
    ap.add_argument("--cli-repeat", type=int, default=2, help="best of N for the CLI and Open3D runs")
    ap.add_argument("--no-demo", action="store_true", help="skip the demo set (and the stage timing)")
    ap.add_argument("--_m2s-worker", dest="m2s_worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.m2s_worker:
        return m2s_worker(args.m2s_worker, args.resolution)

    from rich.console import Console
    from rich.table import Table

    con = Console(width=None if sys.stdout.isatty() else 200)  # wide tables in logs too
    R, trunc = args.resolution, args.truncation
    h = 2.0 / (R - 1)
    date = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    info = machine_info()
    con.rule(f"T-SDF benchmark: {R}^3, truncation {trunc}, {date}")
    con.print(f"machine: {info['cpu_model']}, os.cpu_count()={info['cpu_count']}, "
              f"numba threads={info['numba_threads']}, {info['platform']}, Python {info['python']}", highlight=False)
    con.print("versions: " + ", ".join(f"{k} {v}" for k, v in info["versions"].items() if v != "-"), highlight=False)

    meshes = [] if args.no_demo else load_meshes(args.limit)
    con.print(f"{len(meshes)} demo meshes (loaded, cleaned, unit-cube normalised as the sdf stage does)")
    P = grid(R)
    P32 = P.astype(np.float32)
    t0 = time.perf_counter()
    warm_up(trunc)
    con.print(f"warm-up: compute_tsdf, Open3D and libigl each called first on a small closed and open box "
              f"({time.perf_counter() - t0:.1f} s), so numba JIT compilation / cache loading is excluded from the timings",
              highlight=False)
    con.print(f"timings: best of {args.repeat} per mesh for ours/Open3D/libigl, mesh_to_sdf once; "
              "loading and normalisation excluded (the stage timing below includes them)", highlight=False)

    rows = []
    for i, m in enumerate(meshes):
        V, F = m["V"], m["F"]
        row = {"id": m["id"], "faces": m["faces"], "boundary_edges": m["boundary_edges"],
               "time": {}, "sign_err_pct": {}, "sign_err_count": {}, "dist_err_vox": {}}
        values = {}
        for name, fn in FAST.items():
            row["time"][name], values[name] = best_of(fn, args.repeat, V, F, R, trunc, P, P32)
        idx = sample(np.flatnonzero(np.abs(values["ours"]) > h), args.samples, args.seed, i)
        d, inside = truth_at(V, F, P[idx])
        row["points"] = int(len(idx))
        row["inside_points"] = int(inside.sum())
        row["points_truth_within_voxel"] = int(np.sum(d <= h))  # 0 when ours' |sdf| is exact
        dt = np.minimum(d, trunc)
        for name, val in values.items():
            s = val[idx]
            wrong = int(np.sum((s < 0) != inside))
            row["sign_err_count"][name] = wrong
            row["sign_err_pct"][name] = 100.0 * wrong / max(1, len(idx))
            row["dist_err_vox"][name] = float(np.max(np.abs(np.abs(s.astype(np.float64)) - dt)) / h) if len(idx) else 0.0
        rows.append(row)
        con.print(f"  [{i + 1:2d}/{len(meshes)}] {m['id']:<34} {m['faces']:>6} faces  "
                  + "  ".join(f"{k} {row['time'][k]:.3f} s" for k in FAST), highlight=False)

    # ---- mesh_to_sdf
    m2s_ok, m2s_reason = False, "skipped (--no-mesh-to-sdf)"
    if not args.no_mesh_to_sdf and meshes:
        con.print("mesh_to_sdf: mesh_to_voxels in a subprocess (slow) ...")
        res, m2s_reason = run_mesh_to_sdf(meshes, R, args.m2s_timeout)
        if res is not None:
            m2s_ok = any("seconds" in r for r in res)
            if not m2s_ok:
                m2s_reason = res[0].get("error", "no result")[:200] if res else "no meshes"
            # Its grid in our canonical frame: it scales the bbox's longest side to [-1, 1] about
            # the bbox centre (ours to [-0.9, 0.9] about the same centre), so a point p of its grid
            # is p * (canonical half extent) here, and its voxel is h times that in our units.
            for i, (m, r, row) in enumerate(zip(meshes, res, rows)):
                if "seconds" not in r:
                    row["mesh_to_sdf_error"] = r.get("error", "")
                    continue
                row["time"]["mesh_to_sdf"] = r["seconds"]
                ext = float(np.ptp(m["V"], axis=0).max()) / 2.0
                vox = r["vox"]
                idx = sample(np.flatnonzero(np.abs(vox) > h * ext), 3 * args.samples, args.seed, 1000 + i)
                d, inside = truth_at(m["V"], m["F"], P[idx] * ext)
                keep = np.flatnonzero(d > h * ext)[: args.samples]  # truly beyond one of its voxels
                idx, inside = idx[keep], inside[keep]
                wrong = int(np.sum((vox[idx] < 0) != inside))
                row["sign_err_count"]["mesh_to_sdf"] = wrong
                row["sign_err_pct"]["mesh_to_sdf"] = 100.0 * wrong / max(1, len(idx))
                row["mesh_to_sdf_points"] = int(len(idx))
    if not m2s_ok:
        con.print(f"mesh_to_sdf: not available ({m2s_reason})", highlight=False)
    methods = [m for m in METHODS if m != "mesh_to_sdf" or m2s_ok]

    # ---- per-mesh table
    t = Table(title=f"Per mesh ({R}^3; s = best of {args.repeat}; sign% = sampled points beyond one voxel whose "
                    "sign differs from the exact winding number)")
    t.add_column("id")
    t.add_column("faces", justify="right")
    t.add_column("boundary edges", justify="right")
    for m in methods:
        t.add_column(f"{m} s", justify="right")
    for m in methods:
        t.add_column(f"{m} sign%", justify="right")
    t.add_column("ours dist err (vox)", justify="right")
    for r in rows:
        t.add_row(r["id"], str(r["faces"]), f"{r['boundary_edges']} open" if r["boundary_edges"] else "0",
                  *[fmt_s(r["time"].get(m)) for m in methods],
                  *[fmt_pct(r["sign_err_pct"].get(m)) for m in methods],
                  f"{r['dist_err_vox']['ours']:.1e}")
    con.print(t)

    summary, n_big = summarise(rows, methods)
    s = Table(title=f"Summary: {len(rows)} meshes, {n_big} with >= {BIG_FACES:,} faces")
    for c in ("method", "median s/mesh", f"median s/mesh (>= {BIG_FACES // 1000}k faces)",
              "x slower than ours", f"x slower (>= {BIG_FACES // 1000}k)", "sign err mean %",
              "sign err max %", "meshes with sign err", "max dist err (vox)"):
        s.add_column(c, justify="left" if c == "method" else "right")
    for m in methods:
        q = summary[m]
        s.add_row(m, fmt_s(q["median_s"]), fmt_s(q["median_s_big"]), fmt_x(q["x_ours"]), fmt_x(q["x_ours_big"]),
                  fmt_pct(q["sign_err_mean_pct"]), fmt_pct(q["sign_err_max_pct"]),
                  f"{q['meshes_with_sign_err']}/{q['meshes']}",
                  "-" if q["dist_err_max_vox"] is None else f"{q['dist_err_max_vox']:.2g}")
    con.print(s)
    if m2s_ok:
        con.print(f"note: {M2S_GRID}. Its signs are checked on its own grid points (mapped to the canonical "
                  "frame, beyond one of its voxels); its distances are not compared.", highlight=False)
    con.print(f"sign check: {sum(r['points'] for r in rows):,} points in all "
              f"({sum(r['inside_points'] for r in rows):,} inside); picked by |ours| > 1 voxel, of which "
              f"{sum(r['points_truth_within_voxel'] for r in rows)} have a true distance <= 1 voxel", highlight=False)

    # ---- the stage end to end
    stage = None
    if not args.no_stage and meshes:
        from t2s_data.datasets import DatasetConfig
        from t2s_data.runner import ExecConfig
        from t2s_data.stages.sdf import SdfConfig, run

        with tempfile.TemporaryDirectory(prefix="bench_sdf_") as tmp:
            store = Path(tmp) / "bench.zarr"
            cfg = SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=args.limit),
                            resolution=R, truncation=trunc)
            t0 = time.perf_counter()
            res = run(cfg, ExecConfig(workers=1, progress=False))
            wall = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in store.rglob("*") if p.is_file())
            same = None
            try:  # the stored T-SDFs should be the very arrays timed above
                import zarr

                g = zarr.open_group(str(store), mode="r")
                pos = {str(oid): j for j, oid in enumerate(g["ids"][:])}
                same = all(np.array_equal(np.asarray(g["sdf"][pos[m["id"]]]).reshape(-1),
                                          run_ours(m["V"], m["F"], R, trunc)) for m in meshes)
            except Exception:  # a bonus check; the store layout may change
                same = None
        stage = {"objects": res.total, "ok": res.ok, "failed": res.failed, "wall_s": wall,
                 "stage_seconds": res.seconds, "objects_per_s": res.ok / wall if wall > 0 else None,
                 "store_bytes": int(size), "identical_to_benchmark_ours": same}
        con.print(f"stage end to end (t2s_data.stages.sdf.run, workers=1, JIT already warm): "
                  f"{res.ok}/{res.total} objects ok, {res.failed} failed, {wall:.2f} s = "
                  f"{stage['objects_per_s']:.2f} objects/s (loading, normalisation, T-SDF, Zarr writes; "
                  f"store {size / 1e6:.1f} MB)"
                  + ("" if same is None else f"; stored T-SDFs identical to the timed ones: {'yes' if same else 'NO'}"),
                  highlight=False)

    demo_spread = {m: spread([r["time"].get(m) for r in rows]) for m in methods}
    if rows:
        con.print("demo set, s/mesh (median / p95 / worst): " + "; ".join(
            f"{m} {fmt_s(q['median'])} / {fmt_s(q['p95'])} / {fmt_s(q['worst'])}" for m, q in demo_spread.items()),
            highlight=False)

    # ---- the open, many-component set
    open_rows, open_summary = [], None
    if not args.no_open:
        con.rule("open, many-component meshes (generated seams / holes / shells, and open pybullet_data meshes)")
        omeshes = load_open_meshes()
        con.print(f"{len(omeshes)} open meshes (cleaned and unit-cube normalised as the sdf stage does); "
                  f"best of {args.repeat}; sign check on {args.open_samples:,} points per mesh", highlight=False)
        open_rows = measure_open(omeshes, R, trunc, args.repeat, args.open_samples, args.seed, P, P32, con)
        t = Table(title=f"Open meshes ({R}^3; s = best of {args.repeat}; ratio = ours / Open3D)")
        for c in ("id", "faces", "boundary edges", "parts", "ours s", "Open3D s", "ratio", "ours sign err",
                  "Open3D sign err %", "ours dist err (vox)"):
            t.add_column(c, justify="left" if c == "id" else "right")
        for r in open_rows:
            t.add_row(r["id"], str(r["faces"]), str(r["boundary_edges"]), str(r["components"]), fmt_s(r["time"]["ours"]),
                      fmt_s(r["time"]["open3d"]), f"{r['ratio']:.2f}", str(r["sign_err_count"]["ours"]),
                      fmt_pct(r["sign_err_pct"]["open3d"]), f"{r['dist_err_vox']['ours']:.1e}")
        con.print(t)
        open_summary = {"ours_s": spread([r["time"]["ours"] for r in open_rows]),
                        "open3d_s": spread([r["time"]["open3d"] for r in open_rows]),
                        "ratio": spread([r["ratio"] for r in open_rows]),
                        "ours_sign_errors": int(sum(r["sign_err_count"]["ours"] for r in open_rows)),
                        "points": int(sum(r["points"] for r in open_rows)),
                        "ours_dist_err_max_vox": max((r["dist_err_vox"]["ours"] for r in open_rows), default=None)}
        st = Table(title=f"Open set summary ({len(open_rows)} meshes)")
        for c in ("", "median", "p95", "worst"):
            st.add_column(c, justify="left" if not c else "right")
        for key, label in (("ours_s", "ours s/mesh"), ("open3d_s", "Open3D s/mesh"), ("ratio", "ours / Open3D")):
            q = open_summary[key]
            st.add_row(label, *([fmt_s(q[k]) for k in ("median", "p95", "worst")] if key != "ratio"
                                else [f"{q[k]:.2f}" for k in ("median", "p95", "worst")]))
        con.print(st)

    # ---- the CLI's start-up on many small meshes
    cli = None
    if not args.no_cli:
        con.rule("CLI end to end on 80 small meshes (pybullet_data random_urdfs 100-180 without 168)")
        cli = cli_startup(R, trunc, args.cli_repeat, con)

    # ---- targets
    ours = summary["ours"]
    total_wrong = sum(r["sign_err_count"]["ours"] for r in rows)
    total_pts = sum(r["points"] for r in rows)
    med_big = ours["median_s_big"]
    targets = {
        "ours_median_s_big_le_0.15": {"value": med_big, "target": TARGET_MEDIAN_S,
                                      "pass": None if med_big is None else bool(med_big <= TARGET_MEDIAN_S)},
        "ours_zero_sign_errors_beyond_1_voxel": {"value": total_wrong, "target": 0, "pass": total_wrong == 0},
    }
    if open_summary is not None:
        worst = open_summary["ratio"]["worst"]
        targets["open_ours_le_0.5_open3d_every_mesh"] = {"value": worst, "target": OPEN_RATIO_TARGET,
                                                         "pass": bool(worst <= OPEN_RATIO_TARGET)}
        targets["open_zero_sign_errors_beyond_1_voxel"] = {"value": open_summary["ours_sign_errors"], "target": 0,
                                                           "pass": open_summary["ours_sign_errors"] == 0}
    if cli is not None:
        targets["cli_80_small_le_0.5_open3d"] = {"value": cli["ratio"], "target": CLI_RATIO_TARGET,
                                                 "pass": None if cli["ratio"] is None else bool(cli["ratio"] <= CLI_RATIO_TARGET)}
    checks = {"ours_max_dist_err_vox": ours["dist_err_max_vox"],
              "open_ours_max_dist_err_vox": None if open_summary is None else open_summary["ours_dist_err_max_vox"]}

    def pm(p):
        return "[green]PASS[/green]" if p else ("[red]MISS[/red]" if p is not None else "n/a")

    con.rule("targets (from the issue)")
    con.print(f"{pm(targets['ours_median_s_big_le_0.15']['pass'])}  ours median <= {TARGET_MEDIAN_S} s/mesh on the "
              f"{n_big} meshes with >= {BIG_FACES:,} faces ({os.cpu_count()} cores): {fmt_s(med_big)} s", highlight=False)
    con.print(f"{pm(targets['ours_zero_sign_errors_beyond_1_voxel']['pass'])}  ours sign errors beyond one voxel: "
              f"{total_wrong} of {total_pts:,} points", highlight=False)
    if ours["dist_err_max_vox"] is not None:
        con.print(f"check: ours max | |sdf| - min(d, {trunc}) | = {ours['dist_err_max_vox']:.2e} voxel "
                  "(truth: igl.point_mesh_squared_distance)", highlight=False)
    if open_summary is not None:
        q = targets["open_ours_le_0.5_open3d_every_mesh"]
        con.print(f"{pm(q['pass'])}  open set: ours <= {OPEN_RATIO_TARGET} x Open3D on every mesh: worst ratio "
                  f"{q['value']:.2f} (median {open_summary['ratio']['median']:.2f}, p95 {open_summary['ratio']['p95']:.2f})",
                  highlight=False)
        q = targets["open_zero_sign_errors_beyond_1_voxel"]
        con.print(f"{pm(q['pass'])}  open set: ours sign errors beyond one voxel: {q['value']} of "
                  f"{open_summary['points']:,} points; max distance error "
                  f"{open_summary['ours_dist_err_max_vox']:.2e} voxel", highlight=False)
    if cli is not None:
        q = targets["cli_80_small_le_0.5_open3d"]
        con.print(f"{pm(q['pass'])}  CLI --workers 2 on {cli['meshes']} small meshes <= {CLI_RATIO_TARGET} x Open3D in "
                  f"one process: {fmt_s(cli['cli_s'])} s vs {fmt_s(cli['open3d_in_process_s'])} s = "
                  f"{'-' if cli['ratio'] is None else format(cli['ratio'], '.2f')}", highlight=False)

    if args.json:
        doc = {"date": date, "command": " ".join(["python"] + sys.argv),
               "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "m2s_worker"},
               "machine": info, "resolution": R, "truncation": trunc, "voxel": h,
               "big_faces_threshold": BIG_FACES, "methods": methods,
               "mesh_to_sdf": {"ran": m2s_ok, "reason": "" if m2s_ok else m2s_reason, "grid": M2S_GRID},
               "meshes": rows, "summary": summary, "demo_spread": demo_spread, "stage": stage,
               "open_meshes": open_rows, "open_summary": open_summary, "cli": cli,
               "targets": targets, "checks": checks}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2))
        con.print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
