"""`t2s-data export`: a store's objects as mesh files and point clouds, for tools outside t2s.

Per object of a data store (ok `status/sdf`) or a reconstruction store (ok `status/reconstruct`):

- ``OUT/meshes/<id>.<obj|ply|glb>``: the marching-cubes mesh of the T-SDF at level 0
  (``t2s_data.preview.marching_cubes_mesh``, faces outward), moved from the canonical frame to ``frame``;
- ``OUT/contacts/<id>.ply``: the ground-truth contact points of the valid touches (status 2) of every
  touch set (`touch/grasp`, `touch/poke`), when the store has them; for a reconstruction store, those of
  the grasp actions it was given, read from its `gt_store`;
- ``OUT/charts/<id>.ply``: the vertices of the object's valid charts (`charts`, chart status 2);
- ``OUT/export.json``: the frame, its unit, and per object its files or why it was skipped.

Ids keep their ``/`` as sub-folders, so ``t2s-eval --pred OUT/meshes --gt STORE --pred-frame FRAME``
scores the meshes again. Frames (docs/conventions.md, "Frames"): canonical as stored; ``source`` =
canonical / norm_scale + norm_center (the input mesh files' units); ``sim`` = source mapped with
sim_center / sim_scale (simulator metres).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .choices import FRAMES, MESH_FORMATS, TOUCH_MODES
from .errors import ConfigError, StoreError
from .store import OK, find_object, is_reconstruction, open_store, reconstruction_status

log = logging.getLogger(__name__)

FORMATS = MESH_FORMATS
FRAME_UNITS = {"canonical": "canonical units (T-SDF grid [-1, 1]^3)", "sim": "simulator metres",
               "source": "the input mesh files' units"}
TOUCH_OK = 2  # touch and chart status "touch" (t2s_data.stages.touch.TOUCH)


@dataclass(frozen=True)
class ExportConfig:
    store: str
    out: Path
    ids: tuple[str, ...] | None = None  # None: every ok object
    format: str = "obj"
    frame: str = "canonical"
    level: float = 0.0

    def validate(self) -> None:
        if self.format not in FORMATS:
            raise ConfigError(f"--format {self.format!r} is not known; available: {', '.join(FORMATS)}")
        if self.frame not in FRAMES:
            raise ConfigError(f"--frame {self.frame!r} is not known; available: {', '.join(FRAMES)}")


@dataclass(frozen=True)
class ExportResult:
    out: Path
    meshes: list[Path] = field(default_factory=list)
    clouds: list[Path] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (id, reason)
    manifest: Path | None = None


def frame_map(g, index: int, frame: str) -> Callable[[np.ndarray], np.ndarray]:
    """canonical → ``frame`` for object ``index`` of a data store ``g`` (its norm_* / sim_* arrays)."""
    if frame == "canonical":
        return lambda p: np.asarray(p, np.float64)
    need = ("norm_center", "norm_scale") + (("sim_center", "sim_scale") if frame == "sim" else ())
    missing = [k for k in need if k not in g]
    if missing:
        raise StoreError(f"the store lacks {', '.join(missing)}: --frame {frame} needs a store written by "
                         "`t2s-data sdf` (a reconstruction store's `gt_store`)")
    nc, ns = np.asarray(g["norm_center"][index], np.float64), float(g["norm_scale"][index])
    if frame == "source":
        return lambda p: np.asarray(p, np.float64) / ns + nc
    sc, ss = np.asarray(g["sim_center"][index], np.float64), float(g["sim_scale"][index])
    return lambda p: (np.asarray(p, np.float64) / ns + nc - sc) * ss


def _grid(arr) -> tuple[np.ndarray, float]:
    r = int(arr.shape[1])
    return (np.asarray(arr.attrs.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64),
            float(arr.attrs.get("voxel_size", 2.0 / (r - 1))))


def _contacts(g, index: int, actions: list[int] | None) -> np.ndarray:
    """The valid touches' contact points (canonical) of every touch set of data store ``g``; (0, 3) if none."""
    parts = []
    for mode in TOUCH_MODES:
        base = f"touch/{mode}"
        if f"{base}/points" not in g or f"{base}/status" not in g:
            continue
        pts, st = np.asarray(g[f"{base}/points"][index]), np.asarray(g[f"{base}/status"][index])
        cnt = np.asarray(g[f"{base}/points_count"][index]) if f"{base}/points_count" in g else None
        for a, f in np.argwhere(st == TOUCH_OK):
            if actions is not None and mode == "grasp" and int(a) not in actions:
                continue
            k = pts.shape[-2] if cnt is None else max(0, min(int(cnt[a, f]), pts.shape[-2]))
            parts.append(pts[a, f][:k])
    return np.concatenate(parts).astype(np.float64) if parts else np.zeros((0, 3))


def _chart_points(g, index: int, actions: list[int] | None) -> np.ndarray:
    if "charts" not in g:
        return np.zeros((0, 3))
    ch = np.asarray(g["charts"][index])  # (actions, fingers, vertices, xyz + status)
    if actions is not None:
        ch = ch[[a for a in actions if 0 <= a < ch.shape[0]]]
    valid = ch[..., 0, 3] == TOUCH_OK
    return ch[valid][..., :3].reshape(-1, 3).astype(np.float64)


def _write_cloud(points: np.ndarray, path: Path) -> Path:
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.PointCloud(points).export(path)
    return path


def _object_path(root: Path, oid: str, suffix: str) -> Path:
    rel = Path(*[p for p in oid.split("/") if p not in ("", ".", "..")])
    return root / rel.parent / f"{rel.name}.{suffix}"


def export(cfg: ExportConfig) -> ExportResult:
    """Write the meshes, contact points and charts of ``cfg.store``'s objects under ``cfg.out``."""
    import trimesh

    from .preview import marching_cubes_mesh

    cfg.validate()
    g = open_store(cfg.store, "r")
    recon = is_reconstruction(g)
    if "sdf" not in g:
        raise StoreError(f"store {cfg.store} has no T-SDFs; run `t2s-data sdf --store {cfg.store}` first")
    if recon:
        status, errors = reconstruction_status(g)
    elif "status/sdf" in g:
        status, errors = np.asarray(g["status/sdf"][:]), [str(e) for e in g["errors/sdf"][:]]
    else:
        raise StoreError(f"store {cfg.store} has no T-SDFs yet; run `t2s-data sdf --store {cfg.store}` first")
    gt = None  # the data store the frames and touches of a reconstruction come from
    if recon and g.attrs.get("gt_store"):
        try:
            gt = open_store(g.attrs["gt_store"], "r")
        except StoreError as exc:
            if cfg.frame != "canonical":
                raise StoreError(f"--frame {cfg.frame}: the reconstruction's ground-truth store is needed: {exc}") from None
            log.warning("ground-truth store not opened (no contact points or charts exported): %s", exc)
    elif recon and cfg.frame != "canonical":
        raise StoreError(f"--frame {cfg.frame}: reconstruction store {cfg.store} names no `gt_store` to take the "
                         "object's transforms from; export with --frame canonical")
    ids = [str(x) for x in g["ids"][:]]
    wanted = [find_object(g, i) for i in cfg.ids] if cfg.ids else list(range(len(ids)))
    out = Path(cfg.out)
    origin, voxel = _grid(g["sdf"])
    meshes, clouds, skipped, manifest = [], [], [], []
    for index in wanted:
        oid = ids[index]
        entry: dict[str, Any] = {"id": oid}
        manifest.append(entry)
        if status[index] != OK:
            why = f"status {int(status[index])}" + (f": {errors[index]}" if errors[index] else "")
            skipped.append((oid, why))
            entry["skipped"] = why
            continue
        src, src_index, actions = g, index, None
        if recon:
            src = gt
            src_index = None
            if gt is not None:
                try:
                    src_index = find_object(gt, oid)
                except StoreError as exc:
                    if cfg.frame != "canonical":
                        raise
                    log.warning("%s", exc)
            if "actions" in g:
                actions = [int(a) for a in np.asarray(g["actions"][index]) if a >= 0]
        to_frame = frame_map(src, src_index, cfg.frame) if cfg.frame != "canonical" else frame_map(g, index, "canonical")
        try:
            v, f = marching_cubes_mesh(np.asarray(g["sdf"][index], np.float32), origin, voxel, cfg.level)
        except ValueError as exc:
            skipped.append((oid, str(exc)))
            entry["skipped"] = str(exc)
            continue
        path = _object_path(out / "meshes", oid, cfg.format)
        path.parent.mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(to_frame(v), f, process=False).export(path)
        meshes.append(path)
        entry["mesh"] = str(path.relative_to(out))
        if src is not None and src_index is not None:
            for name, pts in (("contacts", _contacts(src, src_index, actions)),
                              ("charts", _chart_points(src, src_index, actions))):
                if len(pts):
                    p = _write_cloud(to_frame(pts), _object_path(out / name, oid, "ply"))
                    clouds.append(p)
                    entry[name] = str(p.relative_to(out))
    path = out / "export.json"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"store": str(cfg.store), "kind": "reconstruction" if recon else "data",
                                "frame": cfg.frame, "unit": FRAME_UNITS[cfg.frame], "format": cfg.format,
                                "level": cfg.level, "objects": manifest}, indent=2) + "\n")
    return ExportResult(out, meshes, clouds, skipped, path)
