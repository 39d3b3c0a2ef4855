"""The `charts` stage: cache one touch chart (25 vertices + status) per touch of every object.

Three sources (``ChartsConfig.source``), each its own array and stage status:

- ``checkpoint``: TouchCNN's prediction from the tactile image (`t2s-train touch-cnn`);
- ``ground-truth``: the chart fitted to the GT patch (``t2s_train.charts.fit_charts``);
- ``points``: 25 raw contact points drawn (seeded) from the GT patch, for the paper's ablation.

Every array is (N, A, F, 25, 4) float32 in the **canonical frame**: channels x, y, z and status
(2 touch; 1 no touch, every vertex at the sensor position; 0 no intersection, zeros). Imports torch
only inside its functions. A task handles a batch of objects: it writes each
object's chunk, then its error, finally its status; a non-finite chart fails that object only.
"""

from __future__ import annotations

import logging
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from t2s_data.charts import SOURCES, array_name, assemble, chart_info, stage_name  # noqa: F401
from t2s_data.errors import ConfigError, StoreError
from t2s_data.runfolder import sha256_file
from t2s_data.layout import create_object_array, put, put_object
from t2s_data.locking import holds_store_lock
from t2s_data.runner import ExecConfig, kernel_threads_for, run_tasks
from t2s_data.stages.sdf import StageResult
from t2s_data.store import FAILED, OK, as_location, begin_stage, check_workers, open_group, open_store, stage_summary
from t2s_data.tactile import object_scale, tactile_images

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class ChartsConfig:
    store: Path  # or an fsspec URL (str)
    source: str = "checkpoint"
    checkpoint: Path | None = None  # a step-*.ckpt file or a TouchCNN run folder (its latest)
    mode: str = "grasp"
    batch_size: int = 4  # objects per task
    device: str = "auto"
    fit_steps: int = 40  # ground-truth: Adam steps of the chart fit
    seed: int = 0  # points: seed of the drawn contact points
    threads: int = 0  # torch threads per task (0 = the stage default: cores / workers)

    @property
    def array(self) -> str:
        return array_name(self.mode, self.source)

    @property
    def stage(self) -> str:
        return stage_name(self.mode, self.source)

    def validate(self) -> None:
        if self.source not in SOURCES:
            raise ConfigError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.mode not in ("grasp", "poke"):
            raise ConfigError(f"--mode must be grasp or poke, got {self.mode!r}")
        if (self.source == "checkpoint") != (self.checkpoint is not None):
            raise ConfigError("give exactly one of --checkpoint RUN, --ground-truth or --points")
        if self.batch_size < 1 or self.fit_steps < 0:
            raise ConfigError(f"--batch-size ≥ 1 and --fit-steps ≥ 0 expected, got {self.batch_size}, {self.fit_steps}")


# --- per object ------------------------------------------------------------------------------------

def _model(ckpt: str, sha: str, device: str):
    from ..runs import stage_model

    return stage_model(ckpt, sha, device, "touchcnn")


def predict_offsets(model, images_u8: np.ndarray, batch: int = 256) -> np.ndarray:
    """TouchCNN offsets (n, 25, 3) float64, sensor frame, metres, of tactile images (n, 3, S, S) uint8."""
    import torch

    p = next(model.parameters())
    out = []
    with torch.no_grad():
        for s in range(0, len(images_u8), batch):
            x = torch.as_tensor(images_u8[s:s + batch], device=p.device).float() / 255.0
            out.append(model(x).double().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, 25, 3))


def sdf_at(sdf: np.ndarray, attrs: dict[str, Any], points: np.ndarray) -> np.ndarray:
    """Trilinear T-SDF values at canonical points (n, 3) (the grid of docs/stores.md, [x, y, z] order)."""
    from scipy.ndimage import map_coordinates

    idx = (np.asarray(points, np.float64) - np.asarray(attrs.get("grid_origin", [-1, -1, -1]))) / float(
        attrs.get("voxel_size", 2 / (sdf.shape[0] - 1)))
    return map_coordinates(np.asarray(sdf, np.float64), idx.T, order=1, mode="nearest")


def process_batch(store_path: str, indices: list[int], cfg_d: dict[str, Any], ckpt: str | None, sha: str | None,
                  device: str, threads: int) -> dict[str, Any]:
    """Compute and write the charts of a batch of objects (runs on a worker)."""
    import torch

    t0 = time.perf_counter()
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _process(store_path, indices, cfg_d, ckpt, sha, device, t0)
    finally:
        torch.set_num_threads(threads_before)


def _process(store_path: str, indices: list[int], cfg_d: dict[str, Any], ckpt: str | None, sha: str | None,
             device: str, t0: float) -> dict[str, Any]:
    from ..charts import chart_to_world, fit_charts, sensor_to_world, world_to_sensor

    mode, source, name, stage = cfg_d["mode"], cfg_d["source"], cfg_d["array"], cfg_d["stage"]
    g = open_group(store_path, "r+")
    grp = g[f"touch/{mode}"]
    results: dict[int, str] = {}

    def fail(i: int, exc: Exception) -> None:
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:500]
        log.warning("%s: object %d failed: %s", stage, i, reason)
        put(g, f"errors/{stage}", i, reason)
        put(g, f"status/{stage}", i, FAILED)
        results[i] = reason

    objs: list[dict[str, Any]] = []
    for i in indices:
        try:
            st = np.asarray(grp["status"][i])
            m = st == 2
            o = {"i": i, "status": st, "mask": m, "pos": np.asarray(grp["sensor_pos"][i], np.float64),
                 "rot": np.asarray(grp["sensor_rot"][i], np.float64), "scale": object_scale(g, i)}
            if source == "checkpoint":
                o["images"] = tactile_images(g, mode, i, m)
            else:
                o["points"] = np.asarray(grp["points"][i])[m]
            objs.append(o)
        except Exception as exc:
            fail(i, exc)
    try:  # one batched computation over every valid touch of the batch's objects
        if source == "checkpoint":
            model = _model(ckpt, sha, device)
            off = predict_offsets(model, np.concatenate([o["images"] for o in objs])) if objs else None
            k = 0
            for o in objs:
                n = int(o["mask"].sum())
                o["charts"] = chart_to_world(off[k:k + n], o["pos"][o["mask"]], o["rot"][o["mask"]], o["scale"])
                k += n
        elif source == "ground-truth":
            loc = [world_to_sensor(o["points"], o["pos"][o["mask"]], o["rot"][o["mask"]], o["scale"]) for o in objs]
            allp = np.concatenate(loc) if loc else np.zeros((0, 1, 3))
            verts = np.zeros((0, 25, 3))
            if len(allp):  # in chunks of 256 touches (memory: a 256 × 320 × K distance matrix)
                verts = np.concatenate([fit_charts(allp[s:s + 256], steps=cfg_d["fit_steps"], device=device)[0]
                                        for s in range(0, len(allp), 256)])
            k = 0
            for o, lp in zip(objs, loc):
                n = len(lp)
                o["charts"] = sensor_to_world(verts[k:k + n], o["pos"][o["mask"]], o["rot"][o["mask"]], o["scale"])
                k += n
        else:
            for o in objs:
                a, f = np.nonzero(o["mask"])
                ch = np.zeros((len(a), 25, 3))
                ids = str(g["ids"][o["i"]])
                for j, (aa, ff) in enumerate(zip(a, f)):
                    rng = np.random.default_rng([cfg_d["seed"], zlib.crc32(ids.encode()), int(aa), int(ff)])
                    p = o["points"][j]
                    ch[j] = p[rng.choice(len(p), 25, replace=len(p) < 25)]
                o["charts"] = ch
    except Exception as exc:  # the batch as a whole failed: every object not yet written fails with it
        log.exception("%s: batch %s failed", stage, indices)
        for o in objs:
            fail(o["i"], exc)
        objs = []
    for o in objs:
        i = o["i"]
        try:
            if not np.isfinite(o["charts"]).all():
                raise ValueError(f"{int((~np.isfinite(o['charts'])).any(axis=(1, 2)).sum())} of "
                                 f"{len(o['charts'])} charts have non-finite vertices (NaN/inf prediction)")
            put_object(g, i, {name: assemble(o["status"], o["pos"], o["charts"]), f"errors/{stage}": ""})
            put(g, f"status/{stage}", i, OK)  # last: the object is done only once its data is written
            results[i] = ""
        except Exception as exc:
            fail(i, exc)
    ok = [i for i, e in results.items() if not e]
    return {"indices": list(indices), "ok": len(ok), "failed": len(results) - len(ok),
            "seconds": time.perf_counter() - t0}


# --- the stage -------------------------------------------------------------------------------------

def _checkpoint_info(path: Path) -> tuple[Path, str, dict[str, Any], dict[str, Any]]:
    from ..checkpoint import load_checkpoint, resolve_checkpoint
    from ..models.touchcnn import check_payload

    p = resolve_checkpoint(path).absolute()
    payload = load_checkpoint(p)
    check_payload(payload, p)
    return p, sha256_file(p), dict(payload["model_config"]), dict(payload["chart"])


@holds_store_lock(lambda cfg: cfg.stage)
def run(cfg: ChartsConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    """Write the charts of every object whose touch stage is ok and whose charts stage is not yet ok."""
    from zarr.codecs import BloscCodec, Crc32cCodec

    from ..checkpoint import resolve_device

    cfg.validate()
    t0 = time.perf_counter()
    store = as_location(cfg.store)
    execution = check_workers(store, execution)
    g = open_store(store, "r+")
    if f"touch/{cfg.mode}/status" not in g:
        raise StoreError(f"store {store} has no touches (`touch/{cfg.mode}`); run "
                         f"`t2s-data render-touch --store {store} --mode {cfg.mode}` first")
    device = str(resolve_device(cfg.device))
    attrs: dict[str, Any] = {"stage": cfg.stage, "source": cfg.source, "mode": cfg.mode, "frame": "canonical",
                             "channels": ["x", "y", "z", "status"],
                             "status_codes": {"2": "touch", "1": "no touch (vertices at the sensor position)",
                                              "0": "no intersection (zeros)"},
                             "chart": chart_info()}
    ckpt = sha = None
    if cfg.source == "checkpoint":
        ckpt, sha, model_config, _ = _checkpoint_info(cfg.checkpoint)
        identity = {"source": cfg.source, "mode": cfg.mode, "checkpoint_sha256": sha, "model_config": model_config}
        attrs.update({"checkpoint_sha256": sha, "checkpoint": str(ckpt), "model_config": model_config})
    elif cfg.source == "ground-truth":
        identity = {"source": cfg.source, "mode": cfg.mode, "fit_steps": cfg.fit_steps}
        attrs.update({"fit": "t2s_train.charts.fit_charts", "fit_steps": cfg.fit_steps})
    else:
        identity = {"source": cfg.source, "mode": cfg.mode, "seed": cfg.seed}
        attrs.update({"seed": cfg.seed, "points": "25 contact points drawn from touch/<mode>/points, "
                                                  "seed [seed, crc32(id), action, finger]"})
    n = int(g.attrs["objects"])
    A, F = (int(s) for s in g[f"touch/{cfg.mode}/status"].shape[1:3])
    shape = (n, A, F, 25, 4)
    old = dict(g.attrs.get("stages", {})).get(cfg.stage)
    if old is not None and old.get("config") != identity and not execution.force:
        raise StoreError(f"`{cfg.array}` of {store} was written with {old.get('config')}, not {identity}; use "
                         "--force to recompute every object")
    if cfg.array in g and (tuple(g[cfg.array].shape) != shape or execution.force):
        del g[cfg.array]
    if cfg.array not in g:
        # grasp and poke charts share the root group: their dimensions are named apart (xarray needs one size per name)
        dims = ["object", "action", "finger", "vertex", "channel"] if cfg.mode == "grasp" else \
            ["object", f"{cfg.mode}", f"{cfg.mode}_sensor", "vertex", "channel"]
        create_object_array(g, cfg.array, shape, "float32", fill_value=0, dimension_names=dims,
                            compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle"), Crc32cCodec()])
    g[cfg.array].attrs.update(attrs)
    begin_stage(g, cfg.stage, identity, execution.force)
    tname = f"status/touch-{cfg.mode}"
    if tname in g:
        touch_ok = g[tname][:] == OK
        upstream = [f"touch-{cfg.mode}"]
    elif "status/import-activevt" in g:
        touch_ok = g["status/import-activevt"][:] == OK
        upstream = ["import-activevt"]
    else:
        touch_ok = np.ones(n, bool)
        upstream = []
    from t2s_data.integrity import reset_damaged
    from t2s_data.lineage import stale_mask, sync_inputs

    reset_damaged(g, cfg.stage)  # finished objects whose chunks were lost are redone

    stale_touch = stale_mask(g, upstream[0]) if upstream else None
    if stale_touch is not None:
        touch_ok &= ~stale_touch  # touches computed from an older T-SDF are no input: rerun render-touch
    sync_inputs(g, cfg.stage, upstream)  # charts of changed touches are stale: redone below
    status = g[f"status/{cfg.stage}"][:] if n else np.zeros(0, np.uint8)
    skipped = int(((status == OK) & touch_ok).sum())
    for i in np.flatnonzero(~touch_ok):
        put(g, f"errors/{cfg.stage}", int(i), f"no touches: run or fix `t2s-data render-touch --mode {cfg.mode}` first")
        put(g, f"status/{cfg.stage}", int(i), FAILED)
    todo = [int(i) for i in range(n) if touch_ok[i] and status[i] != OK]
    batches = [todo[s:s + cfg.batch_size] for s in range(0, len(todo), cfg.batch_size)]
    threads = cfg.threads or kernel_threads_for(execution)
    cfg_d = {"mode": cfg.mode, "source": cfg.source, "array": cfg.array, "stage": cfg.stage,
             "fit_steps": cfg.fit_steps, "seed": cfg.seed}
    tasks = [(str(store), b, cfg_d, None if ckpt is None else str(ckpt), sha, device, threads) for b in batches]
    log.info("%s: %d objects, %d done before, %d to do in %d batches", cfg.stage, n, skipped, len(todo), len(batches))
    done = {"ok": 0}

    from contextlib import nullcontext

    with (progress(len(todo)) if progress is not None else nullcontext(lambda k=1: None)) as advance:

        def on_result(res: dict[str, Any]) -> None:
            done["ok"] += res["ok"]
            advance(len(res["indices"]))

        run_tasks(process_batch, tasks, execution, on_result)
    summary = stage_summary(g, cfg.stage)
    return StageResult(cfg.stage, n, done["ok"], summary["failed"], skipped, time.perf_counter() - t0,
                       summary["failures"], store)
