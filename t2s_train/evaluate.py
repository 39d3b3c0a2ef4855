"""Evaluation of a VQ-VAE on a store's held-out objects: occupancy IoU and Chamfer (ActiveVT units).

Per object of the split: x̂ = D(q(E(x))); IoU of the (sdf ≤ 0) voxels of x̂ and x; marching cubes
(level 0) of both; Chamfer = 9000 × (mean squared NN distance both ways) between area-weighted
surface samples of the two meshes, in ActiveVT simulator metres (canonical → sim with the store's
norm/sim centre and scale, docs/conventions.md), averaged over ``draws`` seeded draws
(PROTOCOLS.md, "Metrics").
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError

CHAMFER_UNIT = "ActiveVT: 9000 × mean squared NN distance both ways, simulator metres"


@dataclass(frozen=True)
class EvalConfig:
    store: Path
    checkpoint: Path
    split: str = "val"
    device: str = "auto"
    batch_size: int = 4
    points: int = 30_000
    draws: int = 3
    seed: int = 0
    limit: int | None = None

    def validate(self) -> None:
        if self.points < 100 or self.draws < 1 or self.batch_size < 1:
            raise ConfigError(f"--points ≥ 100, --draws ≥ 1, --batch-size ≥ 1 expected, got "
                              f"{self.points}, {self.draws}, {self.batch_size}")


@dataclass(frozen=True)
class EvalResult:
    rows: list[dict[str, Any]]
    summary: dict[str, Any]


def _chamfer(pred_sdf, gt_sdf, origin, h, to_sim, points: int, draws: int, seed: int) -> float:
    from t2s_data.preview import marching_cubes_mesh

    from .metrics import chamfer_activevt, sample_surface

    try:
        pv, pf = marching_cubes_mesh(pred_sdf, origin, h)
    except ValueError:
        return float("nan")  # the decoded field has no surface
    gv, gf = marching_cubes_mesh(gt_sdf, origin, h)
    pv, gv = to_sim(pv), to_sim(gv)
    vals = []
    for d in range(draws):
        rng = np.random.default_rng([seed, d])
        vals.append(chamfer_activevt(sample_surface(pv, pf, points, rng), sample_surface(gv, gf, points, rng)))
    return float(np.mean(vals))


def run(cfg: EvalConfig) -> EvalResult:
    import torch

    from .stages.encode import check_compatible

    from .checkpoint import resolve_device
    from .data import SdfDataset
    from .metrics import canonical_to_sim, occupancy_iou
    from .runs import load_run

    cfg.validate()
    device = resolve_device(cfg.device)
    ds = SdfDataset(cfg.store, cfg.split)
    vq = load_run(cfg.checkpoint, device, kind="vqvae")
    model, payload, ckpt = vq.model, vq.payload, vq.path
    check_compatible(payload["model_config"], (0, ds.resolution), ckpt, cfg.store)
    if len(ds) == 0:
        raise ConfigError(f"store {cfg.store} has no ok T-SDF in split {cfg.split!r}; see `t2s-data info {cfg.store}`")
    indices = ds.indices[: cfg.limit] if cfg.limit else ds.indices
    g = ds.group()
    ids = g["ids"][:]
    origin = np.asarray(ds.attrs.get("grid_origin", [-1, -1, -1]), np.float64)
    h = float(ds.attrs.get("voxel_size", 2 / (ds.resolution - 1)))
    rows = []
    t0 = time.perf_counter()
    for s in range(0, len(indices), cfg.batch_size):
        batch = [int(i) for i in indices[s:s + cfg.batch_size]]
        x = torch.from_numpy(np.stack([np.asarray(g["sdf"][i], np.float32) for i in batch]))[:, None].to(device)
        with torch.no_grad():
            rec = model(x)["rec"][:, 0].float().cpu().numpy()
        for j, i in enumerate(batch):
            nc, ns, sc, ss = g["norm_center"][i], float(g["norm_scale"][i]), g["sim_center"][i], float(g["sim_scale"][i])
            gt = x[j, 0].cpu().numpy()
            cd = _chamfer(rec[j], gt, origin, h, lambda p: canonical_to_sim(p, nc, ns, sc, ss),
                          cfg.points, cfg.draws, cfg.seed)
            rows.append({"id": str(ids[i]), "index": i, "iou": occupancy_iou(rec[j], gt), "chamfer": cd,
                         "l1": float(np.abs(rec[j] - gt).mean())})
    cds = [r["chamfer"] for r in rows if math.isfinite(r["chamfer"])]
    summary = {
        "store": str(cfg.store), "checkpoint": str(ckpt), "step": int(payload.get("step", -1)),
        "split": cfg.split, "objects": len(rows),
        "iou_mean": float(np.mean([r["iou"] for r in rows])),
        "iou_min": float(np.min([r["iou"] for r in rows])),
        "chamfer_mean": float(np.mean(cds)) if cds else float("nan"),
        "chamfer_median": float(np.median(cds)) if cds else float("nan"),
        "no_surface": len(rows) - len(cds),
        "l1_mean": float(np.mean([r["l1"] for r in rows])),
        "chamfer_unit": CHAMFER_UNIT, "points": cfg.points, "draws": cfg.draws,
        "seconds": time.perf_counter() - t0,
    }
    return EvalResult(rows, summary)


def _json_safe(v: Any) -> Any:
    """NaN/inf → None (JSON has no NaN; ``json.dumps`` would write the invalid token ``NaN``)."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def write(result: EvalResult, out: Path) -> list[Path]:
    """`out`.csv (per object) and `out`.json (summary + rows); `out` may end in .csv/.json or be a stem.

    The JSON is strict: a decoded shape without a surface has ``"chamfer": null`` (the CSV cell is
    empty), ``summary.no_surface`` counts them, and the Chamfer mean/median are over the others
    (``null`` when there are none).
    """
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".csv", ".json") else out
    stem.parent.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = stem.with_suffix(".csv"), stem.with_suffix(".json")
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["id", "index", "iou", "chamfer", "l1"])
        w.writeheader()
        w.writerows(_json_safe(result.rows))
    doc = _json_safe({"summary": result.summary, "objects": result.rows})
    json_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return [csv_path, json_path]
