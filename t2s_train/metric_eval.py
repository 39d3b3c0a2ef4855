"""`t2s-eval --metric cd|emd`: per-object Chamfer / EMD between predicted and ground-truth shapes.

Inputs are stores (a t2s store with T-SDFs, or a reconstruction store, docs/stores.md) or folders of
meshes / point clouds matched by relative file stem. Per object: the shape of each side (marching
cubes of the T-SDF at level 0, or the file), both moved into the frame of ``--frame`` with the
**ground truth's** transform, ``points`` seeded area-weighted surface samples per draw, the metric,
averaged over draws. Conventions: docs/conventions.md ("Metrics"), docs/cli.md.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .choices import CD_UNITS, GT_POINTS, METRIC_FRAMES, METRICS, PRED_FRAMES
from .errors import ConfigError, StoreError

log = logging.getLogger(__name__)

FRAMES = METRIC_FRAMES
SIZE_RATIO_WARNING = 2.0  # a prediction whose bounding-box diagonal differs from the GT's by more is flagged
GRID_TOLERANCE = 0.05  # … or that leaves the ground truth's grid box by more than this share of its side
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
CLOUD_SUFFIXES = (".npy", ".xyz")
DEFAULT_POINTS = {"cd": 30_000, "emd": 2_048}
DEFAULT_DRAWS = {"cd": 3, "emd": 1}
NO_CATEGORY = "-"


def category_of(object_id: str) -> str:
    """The id's prefix before its first '/' (ShapeNet synset, demo group `pybullet`/`procedural`,
    a folder's top-level sub-folder); ``-`` for ids without one (ActiveVT ABC stems)."""
    return object_id.split("/", 1)[0] if "/" in object_id else NO_CATEGORY


class Degenerate(Exception):
    """A shape with nothing to sample (no surface, no area, no points)."""


@dataclass
class Shape:
    """A mesh (faces given) or a point cloud (faces None), in its source's frame."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray | None  # (m, 3) int64 or None
    sdf: np.ndarray | None = None  # the T-SDF it came from (stores), for IoU

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        from .metrics import sample_surface

        if self.faces is None:
            if len(self.vertices) == 0:
                raise Degenerate("point cloud holds no points")
            idx = rng.choice(len(self.vertices), size=n, replace=len(self.vertices) < n)
            return self.vertices[idx]
        try:
            return sample_surface(self.vertices, self.faces, n, rng)
        except ValueError as exc:
            raise Degenerate(str(exc)) from None


# ----------------------------------------------------------------------------- sources


class StoreSource:
    """A store with an `ids` table and `sdf` T-SDFs (a t2s store or a reconstruction store)."""

    kind = "store"

    def __init__(self, path: Path):
        from t2s_data.store import open_store

        self.path = path
        g = open_store(path)
        if "ids" not in g or "sdf" not in g:
            raise StoreError(f"{path} has no `ids` and `sdf` arrays: not a T-SDF or reconstruction store "
                             "(docs/stores.md, 'Reconstruction store')")
        self.g = g
        self.ids = [str(i) for i in g["ids"][:]]
        if len(set(self.ids)) != len(self.ids):
            raise StoreError(f"{path}: object ids are not unique")
        self.index = {oid: i for i, oid in enumerate(self.ids)}
        status = None
        for stage in ("reconstruct", "sdf"):
            if f"status/{stage}" in g:
                status, self.stage = g[f"status/{stage}"][:], stage
                break
        self.status = np.ones(len(self.ids), np.uint8) if status is None else np.asarray(status)
        if status is None:
            self.stage = None
        a = g["sdf"].attrs
        r = g["sdf"].shape[1]
        self.stored_points = False  # True: load() gives the store's gt_points (import-activevt), not mesh samples
        self.origin = np.asarray(a.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64)
        self.voxel = float(a.get("voxel_size", 2.0 / (r - 1)))
        self.grid_box = (self.origin, self.origin + self.voxel * (r - 1))

    def require_frame_arrays(self, pred_frame: str) -> None:
        """--pred-frame sim / source map files with this (ground-truth) store's per-object transforms."""
        need = ("norm_center", "norm_scale") + (("sim_center", "sim_scale") if pred_frame == "sim" else ())
        missing = [k for k in need if k not in self.g]
        if missing:
            raise StoreError(f"{self.path} lacks {', '.join(missing)}: --pred-frame {pred_frame} needs a t2s store "
                             "written by `t2s-data sdf` as --gt")

    def to_canonical(self, oid: str, pred_frame: str) -> Callable[[np.ndarray], np.ndarray]:
        """``pred_frame`` → this object's canonical frame (docs/conventions.md, "Frames"):
        source: canonical = (p − norm_center) × norm_scale; sim: original = p / sim_scale + sim_center first."""
        if pred_frame == "canonical":
            return lambda p: p
        i = self.index[oid]
        nc, ns = np.asarray(self.g["norm_center"][i], np.float64), float(self.g["norm_scale"][i])
        if pred_frame == "source":
            return lambda p: (np.asarray(p, np.float64) - nc) * ns
        sc, ss = np.asarray(self.g["sim_center"][i], np.float64), float(self.g["sim_scale"][i])
        return lambda p: (np.asarray(p, np.float64) / ss + sc - nc) * ns

    def load(self, oid: str) -> Shape:
        from t2s_data.preview import marching_cubes_mesh

        i = self.index[oid]
        if self.status[i] != 1:
            err = ""
            if self.stage and f"errors/{self.stage}" in self.g:
                err = str(self.g[f"errors/{self.stage}"][i])
            raise Degenerate(f"status/{self.stage} is not ok" + (f": {err}" if err else ""))
        sdf = np.asarray(self.g["sdf"][i], np.float32)
        if self.stored_points:  # ActiveVT's own ground-truth points (canonical frame; docs/stores.md gt_points)
            pts = np.asarray(self.g["gt_points"][i], np.float64)
            pts = pts[np.isfinite(pts).all(axis=1)]
            if not len(pts):
                raise Degenerate("gt_points holds no finite point")
            return Shape(pts, None, sdf)
        try:
            v, f = marching_cubes_mesh(sdf, self.origin, self.voxel)
        except ValueError as exc:
            raise Degenerate(str(exc)) from None
        return Shape(v, f, sdf)

    def transform(self, oid: str, shape: Shape, frame: str) -> Callable[[np.ndarray], np.ndarray]:
        """Canonical (the T-SDF frame) → ``frame``; sim needs the store's norm_*/sim_* arrays."""
        if frame in ("canonical", "none"):
            return lambda p: p
        from .metrics import canonical_to_sim

        need = ("norm_center", "norm_scale", "sim_center", "sim_scale")
        if not all(k in self.g for k in need):
            raise StoreError(f"{self.path} lacks {', '.join(need)}: --frame sim needs a t2s store written by `t2s-data sdf`")
        i = self.index[oid]
        nc, ns = self.g["norm_center"][i], float(self.g["norm_scale"][i])
        sc, ss = self.g["sim_center"][i], float(self.g["sim_scale"][i])
        return lambda p: canonical_to_sim(p, nc, ns, sc, ss)


class FolderSource:
    """Meshes / point clouds under a folder; id = relative path without suffix (posix)."""

    kind = "folder"

    def __init__(self, path: Path):
        self.path = path
        files: dict[str, Path] = {}
        for p in sorted(path.rglob("*")):
            if p.is_file() and p.suffix.lower() in MESH_SUFFIXES + CLOUD_SUFFIXES:
                oid = p.relative_to(path).with_suffix("").as_posix()
                if oid in files:
                    raise ConfigError(f"{path}: two files for object {oid!r} ({files[oid].name}, {p.name}); keep one")
                files[oid] = p
        if not files:
            raise ConfigError(f"{path} holds no meshes or point clouds ({', '.join(MESH_SUFFIXES + CLOUD_SUFFIXES)})")
        self.files = files
        self.ids = list(files)

    def load(self, oid: str) -> Shape:
        p = self.files[oid]
        if p.suffix.lower() in CLOUD_SUFFIXES:
            try:
                pts = np.load(p) if p.suffix.lower() == ".npy" else np.loadtxt(p, ndmin=2)[:, :3]
            except Exception as exc:
                raise Degenerate(f"unreadable point cloud {p.name}: {exc}") from None
            pts = np.asarray(pts, np.float64).reshape(-1, 3) if np.size(pts) % 3 == 0 else None
            if pts is None or not len(pts) or not np.isfinite(pts).all():
                raise Degenerate(f"{p.name} is not a finite (n, 3) point array")
            return Shape(pts, None)
        import trimesh

        from t2s_data.errors import MeshError
        from t2s_data.meshio import load_mesh

        try:
            loaded = trimesh.load(p, process=False, skip_materials=True)
        except Exception as exc:
            raise Degenerate(f"unreadable {p.name}: {type(exc).__name__}") from None
        if isinstance(loaded, trimesh.PointCloud):
            pts = np.asarray(loaded.vertices, np.float64)
            if not len(pts):
                raise Degenerate(f"{p.name} holds no points")
            return Shape(pts, None)
        try:
            v, f = load_mesh(p)
        except MeshError as exc:
            raise Degenerate(str(exc)) from None
        return Shape(v, f)

    grid_box = None  # files have no grid

    def transform(self, oid: str, shape: Shape, frame: str) -> Callable[[np.ndarray], np.ndarray]:
        """From the files' frame: canonical = unit-cube preset of the GT (bbox centre → 0, longest
        half-extent → 0.9); sim = ActiveVT (bbox centre → 0, longest side → 1/3.1 m); none = as is."""
        if frame == "none":
            return lambda p: p
        from t2s_data.normalize import normalise

        faces = shape.faces if shape.faces is not None else np.zeros((0, 3), np.int64)
        nrm = normalise(shape.vertices, faces, "unit-cube")
        return nrm.to_canonical if frame == "canonical" else nrm.to_sim


def open_source(path: Path):
    path = Path(path).expanduser()
    if not path.exists():
        raise ConfigError(f"{path} does not exist; pass a store (.zarr) or a folder of meshes / point clouds")
    if (path / "zarr.json").is_file():
        return StoreSource(path)
    if path.is_dir():
        return FolderSource(path)
    raise ConfigError(f"{path} is a file; pass a store or a folder of meshes / point clouds")


# ----------------------------------------------------------------------------- config / run


@dataclass(frozen=True)
class MetricConfig:
    metric: str
    pred: Path
    gt: Path
    points: int | None = None  # default: 30,000 (cd), 2,048 (emd)
    frame: str | None = None  # default: sim (cd activevt), canonical otherwise
    units: str | None = None  # cd only: activevt (default) or l2
    draws: int | None = None  # default: 3 (cd), 1 (emd)
    seed: int = 0
    fscore_threshold: float | None = None
    approx_eps: float | None = None
    limit: int | None = None
    jobs: int | None = None  # worker processes for objects; default: min(2, CPUs) from 4 objects on
    pred_frame: str | None = None  # frame of --pred files (PRED_FRAMES); None: canonical (store GT) / the GT files'
    gt_points: str = "auto"  # GT_POINTS: stored = the GT store's gt_points (ActiveVT's 30,000, import-activevt);
    # mesh = samples of the GT T-SDF's marching-cubes mesh; auto = stored when the GT store has them

    def resolved(self) -> "MetricConfig":
        m = self.metric
        if m not in METRICS:
            raise ConfigError(f"--metric {m!r} is not known; available: {', '.join(METRICS)}")
        units = self.units
        if m == "cd":
            units = units or "activevt"
            if units not in CD_UNITS:
                raise ConfigError(f"--units {units!r} is not known for cd; available: {', '.join(CD_UNITS)}")
        elif units not in (None, "emd"):
            raise ConfigError(f"--units {units!r} does not apply to emd (EMD is in the units of --frame)")
        else:
            units = "emd"
        frame = self.frame or ("sim" if units == "activevt" else "canonical")
        if frame not in FRAMES:
            raise ConfigError(f"--frame {frame!r} is not known; available: {', '.join(FRAMES)}")
        if units == "activevt" and frame != "sim":
            raise ConfigError(f"--units activevt is defined in simulator metres; it needs --frame sim, got --frame {frame}"
                              " (use --units l2 for a Chamfer in another frame)")
        points = DEFAULT_POINTS[m] if self.points is None else self.points  # 0 is a bad value, not "unset"
        draws = DEFAULT_DRAWS[m] if self.draws is None else self.draws
        if points < 1 or draws < 1:
            raise ConfigError(f"--points and --draws must be ≥ 1, got {points}, {draws}")
        if self.fscore_threshold is not None and not self.fscore_threshold > 0:
            raise ConfigError(f"--fscore-threshold must be positive, got {self.fscore_threshold}")
        if self.approx_eps is not None and (m != "emd" or not self.approx_eps > 0):
            raise ConfigError("--approx EPS applies to --metric emd only and must be positive")
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit must be ≥ 1, got {self.limit}")
        if self.jobs is not None and self.jobs < 1:
            raise ConfigError(f"jobs must be ≥ 1, got {self.jobs}")
        if self.pred_frame is not None and self.pred_frame not in PRED_FRAMES:
            raise ConfigError(f"--pred-frame {self.pred_frame!r} is not known; available: {', '.join(PRED_FRAMES)}")
        if self.gt_points not in GT_POINTS:
            raise ConfigError(f"--gt-points {self.gt_points!r} is not known; available: {', '.join(GT_POINTS)}")
        return MetricConfig(m, self.pred, self.gt, points, frame, units, draws, self.seed,
                            self.fscore_threshold, self.approx_eps, self.limit, self.jobs, self.pred_frame,
                            self.gt_points)

    @property
    def unit(self) -> str:
        from .shape_metrics import UNITS

        if self.metric == "emd":
            u = UNITS["emd-approx"].replace("ε", f"ε = {self.approx_eps:g}") if self.approx_eps else UNITS["emd"]
        else:
            u = UNITS[self.units]
        return u + ("" if self.units == "activevt" else f" ({self.frame} frame)")


@dataclass
class MetricResult:
    config: MetricConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    missing_in_pred: list[str] = field(default_factory=list)
    missing_in_gt: list[str] = field(default_factory=list)


def _seed(seed: int, oid: str, draw: int, side: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(oid.encode()), draw, side])


def _value(cfg: MetricConfig, p: np.ndarray, g: np.ndarray) -> tuple[float, float]:
    """(metric value, certificate bound) of two sample sets in the target frame."""
    from .shape_metrics import CHAMFER_SCALE, chamfer_l2, emd_with_certificate

    if cfg.metric == "emd":
        r = emd_with_certificate(p, g, cfg.approx_eps)
        return r.emd, r.bound
    v = chamfer_l2(p, g)
    return (CHAMFER_SCALE * v if cfg.units == "activevt" else v), 0.0


def penalty_value(cfg: MetricConfig, g: np.ndarray) -> float:
    """The score of an empty / degenerate prediction: that of predicting N copies of the frame's
    origin ("only the centre": finite, shape-dependent, comparable). Chamfer: (min_g |g|)² + mean_g |g|²
    (× 9000 in ActiveVT units); EMD: mean_g |g|."""
    r = np.linalg.norm(g, axis=1)
    if cfg.metric == "emd":
        return float(r.mean())
    v = float(r.min() ** 2 + np.mean(r * r))
    from .shape_metrics import CHAMFER_SCALE

    return CHAMFER_SCALE * v if cfg.units == "activevt" else v


def evaluate_object(cfg: MetricConfig, oid: str, pred_src, gt_src) -> dict[str, Any]:
    """One row: id, category, value, status (ok | degenerate | gt_error), note, [iou, fscore]."""
    row: dict[str, Any] = {"id": oid, "category": category_of(oid), "value": float("nan"), "status": "ok",
                           "note": "", "bound": 0.0}
    if cfg.fscore_threshold is not None:
        row.update(fscore=float("nan"), precision=float("nan"), recall=float("nan"))
    try:
        gt = gt_src.load(oid)
        to_frame = gt_src.transform(oid, gt, cfg.frame)
    except Degenerate as exc:
        row.update(status="gt_error", note=f"ground truth unusable: {exc}")
        return row
    try:
        pred = pred_src.load(oid)
    except Degenerate as exc:
        pred, row["status"], row["note"] = None, "degenerate", f"prediction: {exc}"
    if pred is not None:
        pf = cfg.pred_frame or "canonical"
        if pred_src.kind == "folder" and gt_src.kind == "store" and pf != "canonical":
            pred = Shape(gt_src.to_canonical(oid, pf)(pred.vertices), pred.faces)
        row["frame_warning"] = frame_warning(pred.vertices, gt.vertices, gt_src.grid_box)
    if pred is not None and pred.sdf is not None and gt.sdf is not None and pred.sdf.shape == gt.sdf.shape:
        from .shape_metrics import tsdf_iou

        row["iou"] = tsdf_iou(pred.sdf, gt.sdf)
    vals, bounds, fs = [], [], []
    for d in range(cfg.draws):
        try:
            g = to_frame(gt.sample(cfg.points, _seed(cfg.seed, oid, d, 1)))
        except Degenerate as exc:
            row.update(status="gt_error", note=f"ground truth unusable: {exc}", value=float("nan"))
            return row
        p = None
        if pred is not None:
            try:
                p = to_frame(pred.sample(cfg.points, _seed(cfg.seed, oid, d, 0)))
            except Degenerate as exc:
                pred, row["status"], row["note"] = None, "degenerate", f"prediction: {exc}"
        if p is None:
            vals.append(penalty_value(cfg, g))
            bounds.append(0.0)
            if cfg.fscore_threshold is not None:
                fs.append((0.0, 0.0, 0.0))
            continue
        v, b = _value(cfg, p, g)
        vals.append(v)
        bounds.append(b)
        if cfg.fscore_threshold is not None:
            from .shape_metrics import fscore

            fs.append(fscore(p, g, cfg.fscore_threshold))
    row["value"] = float(np.mean(vals))
    row["bound"] = float(max(bounds))
    if fs:
        row.update(fscore=float(np.mean([f[0] for f in fs])), precision=float(np.mean([f[1] for f in fs])),
                   recall=float(np.mean([f[2] for f in fs])))
    if row["status"] == "degenerate":
        row["note"] += "; penalty: the metric of a prediction at the frame's origin (F-score 0)"
    return row


def frame_warning(pred: np.ndarray, gt: np.ndarray, grid_box: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """Why a prediction looks like it is in another frame than the ground truth ("" when it does not):
    its bounding-box diagonal differs from the GT's by more than ``SIZE_RATIO_WARNING``× either way, or
    its bounding box leaves the GT's grid box (stores) by more than ``GRID_TOLERANCE`` of the box's side.
    Both point sets are in the frame the ground truth is read in (canonical for stores)."""
    if not len(pred) or not len(gt):
        return ""
    lo, hi = pred.min(axis=0), pred.max(axis=0)
    dp, dg = float(np.linalg.norm(hi - lo)), float(np.linalg.norm(gt.max(axis=0) - gt.min(axis=0)))
    notes = []
    ratio = math.inf if min(dp, dg) <= 0 else max(dp / dg, dg / dp)
    if ratio > SIZE_RATIO_WARNING:
        notes.append(f"bounding-box diagonal {dp:.4g} vs the ground truth's {dg:.4g} ({ratio:.3g}× apart)")
    if grid_box is not None:
        g0, g1 = grid_box
        tol = GRID_TOLERANCE * (g1 - g0)
        if (lo < g0 - tol).any() or (hi > g1 + tol).any():
            fmt = lambda a: "(" + ", ".join(f"{x:.3g}" for x in a) + ")"
            notes.append(f"bounding box {fmt(lo)}–{fmt(hi)} leaves the grid {fmt(g0)}–{fmt(g1)}")
    return "; ".join(notes)


_POOL_STATE: tuple | None = None  # (cfg, pred_src, gt_src) of a worker process, opened by _init_worker


def _init_worker(cfg: MetricConfig, stored_points: bool) -> None:
    global _POOL_STATE
    gt = open_source(cfg.gt)
    gt.stored_points = stored_points  # resolve_gt_points's answer in the parent process
    _POOL_STATE = (cfg, open_source(cfg.pred), gt)


def resolve_gt_points(cfg: MetricConfig, gt_src) -> str:
    """stored or mesh: "auto" is stored when --gt is a store with `gt_points` (import-activevt)."""
    has = gt_src.kind == "store" and "gt_points" in gt_src.g
    if cfg.gt_points == "stored" and not has:
        raise ConfigError(f"--gt-points stored: --gt {cfg.gt} has no `gt_points` array (only stores made by "
                          "`t2s-data import-activevt` carry ActiveVT's ground-truth points); use mesh")
    return "stored" if cfg.gt_points == "stored" or (cfg.gt_points == "auto" and has) else "mesh"


def gt_points_label(cfg: MetricConfig, gt_src) -> str:
    """What the ground-truth side samples, in words (the summary's and the report's)."""
    if getattr(gt_src, "stored_points", False):
        n = int(gt_src.g["gt_points"].shape[1])
        return (f"the GT store's own ground-truth points (`gt_points`: ActiveVT's point_cloud_info, {n:,} per "
                f"object; {min(cfg.points, n):,} used)")
    if gt_src.kind == "store":
        return f"{cfg.points:,} area-weighted samples of the GT T-SDF's marching-cubes mesh (level 0) per draw"
    return f"{cfg.points:,} samples of the ground-truth files per draw (area-weighted on meshes)"


def _evaluate_pooled(oid: str) -> dict[str, Any]:
    cfg, pred_src, gt_src = _POOL_STATE
    return evaluate_object(cfg, oid, pred_src, gt_src)


def _evaluate_all(cfg: MetricConfig, ids: list[str], pred_src, gt_src):
    """Rows in the order of ``ids``. Objects are independent and seeded by id, so the rows are
    identical whatever the number of worker processes (``cfg.jobs``).

    Workers start from a fresh interpreter (forkserver where available, else spawn) and open the
    sources themselves: a forked copy of a process that already ran zarr's I/O thread or torch's
    thread pools (a pipeline that trained a model first) can deadlock.
    """
    import multiprocessing as mp
    import os

    jobs = cfg.jobs if cfg.jobs is not None else (min(2, os.cpu_count() or 1) if len(ids) >= 4 else 1)
    jobs = min(jobs, len(ids))
    if jobs <= 1:
        for oid in ids:
            yield evaluate_object(cfg, oid, pred_src, gt_src)
        return
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    pool = mp.get_context(method).Pool(jobs, initializer=_init_worker,
                                       initargs=(cfg, bool(getattr(gt_src, "stored_points", False))))
    try:
        yield from pool.imap(_evaluate_pooled, ids, chunksize=1)
        pool.close()  # workers exit on their own: no semaphore left for the resource tracker to report
    except BaseException:  # an error, Ctrl-C or a consumer that stopped early (GeneratorExit)
        pool.terminate()
        raise
    finally:
        pool.join()


def _stats(values: list[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    if not v.size:
        return {"count": 0, "mean": None, "median": None}
    return {"count": int(v.size), "mean": float(v.mean()), "median": float(np.median(v))}


def run(cfg: MetricConfig, progress: Callable[[int], None] | None = None,
        on_start: Callable[[int], None] | None = None) -> MetricResult:
    cfg = cfg.resolved()
    pred_src, gt_src = open_source(cfg.pred), open_source(cfg.gt)
    gt_mode = resolve_gt_points(cfg, gt_src)  # the config keeps what was asked ("auto"): steps compare it
    gt_src.stored_points = gt_mode == "stored"
    pf = cfg.pred_frame
    if pf is not None and gt_src.kind != "store":
        raise ConfigError(f"--pred-frame {pf} maps predictions with a t2s store's per-object transforms; --gt "
                          f"{cfg.gt} is a folder, whose files' own frame the predictions are read in: drop --pred-frame")
    if pf not in (None, "canonical"):
        if pred_src.kind != "folder":
            raise ConfigError(f"--pred-frame {pf}: --pred {cfg.pred} is a store, whose T-SDFs are in the canonical "
                              "frame; drop --pred-frame")
        gt_src.require_frame_arrays(pf)
    pred_frame = (pf or "canonical") if gt_src.kind == "store" else "the ground-truth files' frame"
    gt_ids, pred_ids = set(gt_src.ids), set(pred_src.ids)
    missing_in_pred = [i for i in gt_src.ids if i not in pred_ids]
    missing_in_gt = [i for i in pred_src.ids if i not in gt_ids]
    common = [i for i in gt_src.ids if i in pred_ids]
    if not common:
        raise ConfigError(f"no object id is in both --pred {cfg.pred} ({len(pred_ids)} ids, e.g. "
                          f"{sorted(pred_ids)[:3]}) and --gt {cfg.gt} ({len(gt_ids)} ids, e.g. {sorted(gt_ids)[:3]})")
    if cfg.limit:
        common = common[: cfg.limit]
    if on_start:
        on_start(len(common))
    t0 = time.perf_counter()
    rows = []
    for row in _evaluate_all(cfg, common, pred_src, gt_src):
        rows.append(row)
        if progress:
            progress(1)
    warned = [r for r in rows if r.get("frame_warning")]
    for r in warned[:10]:
        log.warning("prediction %s does not look like it is in the ground truth's frame (--pred-frame %s): %s",
                    r["id"], pred_frame, r["frame_warning"])
    if len(warned) > 10:
        log.warning("… and %d more predictions with such a warning (frame_warning column)", len(warned) - 10)
    scored = [r for r in rows if r["status"] != "gt_error"]
    ok = [r for r in scored if r["status"] == "ok"]
    cats = sorted({r["category"] for r in scored})
    summary = {
        "metric": cfg.metric, "unit": cfg.unit, "frame": cfg.frame, "units": cfg.units,
        "exact": cfg.approx_eps is None, "points": cfg.points, "draws": cfg.draws, "seed": cfg.seed,
        "pred": str(cfg.pred), "gt": str(cfg.gt), "pred_kind": pred_src.kind, "gt_kind": gt_src.kind,
        "gt_points": gt_mode, "gt_samples": gt_points_label(cfg, gt_src),
        "objects": len(rows),
        "all": _stats([r["value"] for r in scored]),
        "ok_only": _stats([r["value"] for r in ok]),
        "degenerate": [r["id"] for r in scored if r["status"] == "degenerate"],
        "gt_error": [r["id"] for r in rows if r["status"] == "gt_error"],
        "per_category": {c: _stats([r["value"] for r in scored if r["category"] == c]) for c in cats},
        "missing_in_pred": missing_in_pred, "missing_in_gt": missing_in_gt,
        "pred_frame": pred_frame, "frame_warnings": [r["id"] for r in warned],
        "penalty": "a degenerate prediction (no surface / no area / unreadable / failed status) is scored as a "
                   "prediction of N copies of the frame's origin; counted in `all`, excluded from `ok_only`",
        "seconds": time.perf_counter() - t0,
    }
    if cfg.metric == "emd":
        summary["max_certificate_bound"] = max([r["bound"] for r in scored], default=0.0)
    if cfg.fscore_threshold is not None:
        summary["fscore_threshold"] = cfg.fscore_threshold
        summary["fscore"] = _stats([r["fscore"] for r in scored])
    if any("iou" in r for r in rows):
        summary["iou"] = _stats([r.get("iou", float("nan")) for r in scored])
    return MetricResult(cfg, rows, summary, missing_in_pred, missing_in_gt)


# ----------------------------------------------------------------------------- outputs


def write(result: MetricResult, out: Path) -> list[Path]:
    """OUT/<metric>_per_object.csv, OUT/<metric>_summary.json, OUT/<metric>_hist.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    m = result.config.metric
    csv_path, json_path, png_path = out / f"{m}_per_object.csv", out / f"{m}_summary.json", out / f"{m}_hist.png"
    cols = ["id", "category", "value", "unit", "status", "note"]
    extra = [c for c in ("iou", "fscore", "precision", "recall", "bound") if any(c in r for r in result.rows)]
    extra += ["frame_warning"] if any(r.get("frame_warning") for r in result.rows) else []
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols + extra, extrasaction="ignore")
        w.writeheader()
        for r in result.rows:
            w.writerow({**r, "unit": result.config.unit})
    cfg = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(result.config).items()}
    json_path.write_text(json.dumps({"summary": result.summary, "config": cfg}, indent=2) + "\n")
    plot(result, png_path)
    return [csv_path, json_path, png_path]


def plot(result: MetricResult, path: Path) -> None:
    """Histogram of the per-object values (ok and degenerate stacked), mean and median marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r["value"] for r in result.rows if r["status"] == "ok" and math.isfinite(r["value"])]
    bad = [r["value"] for r in result.rows if r["status"] == "degenerate" and math.isfinite(r["value"])]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    data = [d for d in (ok, bad) if d]
    if data:
        labels = [lab for lab, d in (("ok", ok), ("degenerate (penalty)", bad)) if d]
        ax.hist(data, bins=max(5, min(40, len(ok) + len(bad))), stacked=True, label=labels,
                color=["tab:blue", "tab:red"][: len(data)])
        s = result.summary["all"]
        ax.axvline(s["mean"], color="k", ls="--", label=f"mean {s['mean']:.4g}")
        ax.axvline(s["median"], color="k", ls=":", label=f"median {s['median']:.4g}")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no object could be scored", ha="center", transform=ax.transAxes)
    cfg = result.config
    ax.set_title(f"{cfg.metric.upper()} per object ({len(result.rows)} objects, {cfg.points} points, "
                 f"{cfg.draws} draw{'s' if cfg.draws > 1 else ''})", fontsize=10)
    ax.set_xlabel(cfg.unit, fontsize=8)
    ax.set_ylabel("objects")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
