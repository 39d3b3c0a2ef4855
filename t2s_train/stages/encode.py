"""The `encode` stage: cache every object's VQ-VAE latent (un-quantised) and code indices in the store.

Imports torch only inside its functions, so listing the `t2s-data` commands stays torch-free.
A task encodes a batch of object indices; it writes each object's `latent` and `latent_codes`
chunks, then its error and finally its status, and records a per-object failure.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from t2s_data.errors import ConfigError, StoreError
from t2s_data.runfolder import sha256_file
from t2s_data.layout import create_object_array, put, put_object
from t2s_data.locking import holds_store_lock
from t2s_data.runner import ExecConfig, kernel_threads_for, run_tasks
from t2s_data.stages.sdf import StageResult
from t2s_data.store import FAILED, OK, as_location, begin_stage, check_workers, open_group, open_store, stage_summary

log = logging.getLogger(__name__)

STAGE = "encode"


@dataclass(frozen=True)
class EncodeConfig:
    store: Path  # or an fsspec URL (str)
    checkpoint: Path  # a step-*.ckpt file or a run folder (its latest checkpoint)
    batch_size: int = 8
    device: str = "auto"

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size must be ≥ 1, got {self.batch_size}")


def _checkpoint_info(path: Path) -> tuple[Path, str, dict[str, Any]]:
    from ..checkpoint import load_checkpoint, resolve_checkpoint

    from ..errors import CheckpointError

    p = resolve_checkpoint(path).absolute()
    payload = load_checkpoint(p)
    kind = payload.get("model_name", "vqvae")
    if kind != "vqvae":  # refused before any object is touched (and before the store records it)
        raise CheckpointError(f"checkpoint {p} holds a {kind!r} model, not a VQ-VAE; `t2s-data encode` needs a "
                              "VQ-VAE run (`t2s-train vqvae --out RUN ...`, then --checkpoint RUN)")
    try:
        from ..models.vqvae import VQVAEConfig

        VQVAEConfig.from_dict(dict(payload["model_config"]))
    except Exception as exc:
        raise CheckpointError(f"checkpoint {p} has no usable VQ-VAE model config ({type(exc).__name__}: {exc}); "
                              "give the checkpoint of a `t2s-train vqvae` run") from None
    return p, sha256_file(p), dict(payload["model_config"])


def check_compatible(model_config: dict[str, Any], sdf_shape: tuple[int, ...], checkpoint: Path, store: Path) -> tuple:
    """The latent shape (C, r, r, r) of the model, or CheckpointError if it does not fit the store."""
    from ..errors import CheckpointError
    from ..models.vqvae import VQVAEConfig

    mc = VQVAEConfig.from_dict(model_config)
    R = int(sdf_shape[1])
    if mc.resolution != R:
        raise CheckpointError(f"checkpoint {checkpoint} was trained on {mc.resolution}³ T-SDFs, store {store} holds "
                              f"{R}³ ones; train a VQ-VAE on this store (`t2s-train vqvae --store {store}`)")
    return mc.latent_shape


def _ensure_arrays(g, n: int, latent_shape: tuple, sha: str, model_config: dict, ckpt: Path, force: bool) -> None:
    from zarr.codecs import BloscCodec, Crc32cCodec

    c, r = latent_shape[0], latent_shape[1]
    # latent_* dimension names: x, y, z and channel of the root group are the T-SDF grid's and the charts' (xarray)
    lat = ["latent_x", "latent_y", "latent_z"]
    want = {"latent": ((n, *latent_shape), "float32", (1, *latent_shape), ["object", "latent_channel", *lat]),
            "latent_codes": ((n, r, r, r), "int32", (1, r, r, r), ["object", *lat])}
    attrs = {"checkpoint_sha256": sha, "checkpoint": str(ckpt), "model_config": model_config,
             "index_order": "xyz", "units": "latent (un-quantised encoder output, after quant_conv)"}
    for name, (shape, dtype, chunks, dims) in want.items():
        if name in g:
            a = g[name]
            if tuple(a.shape) != shape or str(a.dtype) != dtype:
                if not force:
                    raise StoreError(f"store array {name!r} has shape {tuple(a.shape)}, this checkpoint gives {shape}; "
                                     "use --force to replace it")
                del g[name]
            elif a.attrs.get("checkpoint_sha256") not in (None, sha) and not force:
                raise StoreError(f"store array {name!r} was written by checkpoint "
                                 f"{a.attrs.get('checkpoint_sha256')[:12]}… ({a.attrs.get('checkpoint')}), not by "
                                 f"{sha[:12]}… ({ckpt}); use --force to re-encode every object with the new one")
        if name not in g:
            create_object_array(g, name, shape, dtype, chunks=chunks, fill_value=0, dimension_names=dims,
                                compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle"), Crc32cCodec()])
        g[name].attrs.update({**attrs, **({"n_embed": model_config.get("n_embed")} if name == "latent_codes" else {})})


def _model(ckpt: str, sha: str, device: str):
    from ..runs import stage_model

    return stage_model(ckpt, sha, device, "vqvae")


def encode_batch(model, sdf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T-SDFs (B, R, R, R) → (latent (B, C, r, r, r) float32, codes (B, r, r, r) int32)."""
    import torch

    p = next(model.parameters())
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(sdf, np.float32))[:, None].to(p.device)
        z = model.encode(x)
        codes = model.quantize.codes(z)
    return z.float().cpu().numpy(), codes.to(torch.int32).cpu().numpy()


def process_batch(store_path: str, indices: list[int], ckpt: str, sha: str, device: str, threads: int) -> dict[str, Any]:
    """Encode and write a batch of objects (runs on a worker). Returns {indices, ok, failed, seconds}."""
    import torch

    t0 = time.perf_counter()
    torch.set_num_threads(threads)
    g = open_group(store_path, "r+")
    results: dict[int, str] = {}

    def write(i: int, z: np.ndarray, c: np.ndarray) -> None:
        if not np.isfinite(z).all():
            raise ValueError("latent has non-finite values")
        put_object(g, i, {"latent": z, "latent_codes": c, f"errors/{STAGE}": ""})
        put(g, f"status/{STAGE}", i, OK)  # last: the object is done only once its data is written
        results[i] = ""

    def fail(i: int, exc: Exception) -> None:
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:500]
        log.warning("encode: object %d failed: %s", i, reason)
        put(g, f"errors/{STAGE}", i, reason)
        put(g, f"status/{STAGE}", i, FAILED)
        results[i] = reason

    try:
        model = _model(ckpt, sha, device)
        sdf = np.stack([np.asarray(g["sdf"][i], np.float32) for i in indices])
        z, c = encode_batch(model, sdf)
        for j, i in enumerate(indices):
            try:
                write(i, z[j], c[j])
            except Exception as exc:  # one object's failure must not stop the others
                fail(i, exc)
    except Exception:  # the batch as a whole failed: retry one by one to isolate the culprit
        log.exception("encode: batch %s failed, retrying one by one", indices)
        for i in indices:
            if i in results:
                continue
            try:
                z, c = encode_batch(_model(ckpt, sha, device), np.asarray(g["sdf"][i], np.float32)[None])
                write(i, z[0], c[0])
            except Exception as exc:
                fail(i, exc)
    ok = [i for i, e in results.items() if not e]
    return {"indices": list(indices), "ok": len(ok), "failed": len(results) - len(ok),
            "seconds": time.perf_counter() - t0}


@holds_store_lock(lambda cfg: STAGE)
def run(cfg: EncodeConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    """Encode every object with an ok T-SDF whose `encode` status is not ok; record the rest as failed."""
    from ..checkpoint import resolve_device

    cfg.validate()
    t0 = time.perf_counter()
    store = as_location(cfg.store)
    execution = check_workers(store, execution)
    g = open_store(store, "r+")
    if "sdf" not in g or "status/sdf" not in g:
        raise StoreError(f"store {store} has no T-SDFs (array `sdf`); run `t2s-data sdf --store {store} ...` first")
    device = str(resolve_device(cfg.device))
    ckpt, sha, model_config = _checkpoint_info(cfg.checkpoint)
    latent_shape = check_compatible(model_config, tuple(g["sdf"].shape), ckpt, store)
    n = int(g.attrs["objects"])
    old = dict(g.attrs.get("stages", {})).get(STAGE)
    if old is not None and old.get("config", {}).get("checkpoint_sha256") != sha and not execution.force:
        where = g["latent"].attrs.get("checkpoint", "?") if "latent" in g else "?"
        raise StoreError(f"the latents of {store} were written by checkpoint {where} "
                         f"(SHA-256 {str(old['config'].get('checkpoint_sha256'))[:12]}…), not by {ckpt} "
                         f"({sha[:12]}…); use --force to re-encode every object with the new checkpoint")
    identity = {"checkpoint_sha256": sha, "model_config": model_config, "latent_shape": list(latent_shape)}
    _ensure_arrays(g, n, latent_shape, sha, model_config, ckpt, execution.force)
    begin_stage(g, STAGE, identity, execution.force)
    from t2s_data.integrity import reset_damaged
    from t2s_data.lineage import sync_inputs

    reset_damaged(g, STAGE)  # finished objects whose chunks were lost are redone
    sync_inputs(g, STAGE, ["sdf"])  # latents of a changed T-SDF are stale: reset to pending, redone below
    sdf_status = g["status/sdf"][:] if n else np.zeros(0, np.uint8)
    status = g[f"status/{STAGE}"][:] if n else np.zeros(0, np.uint8)
    skipped = int(((status == OK) & (sdf_status == OK)).sum())
    for i in np.flatnonzero(sdf_status != OK):  # no T-SDF to encode: fail with the reason
        put(g, f"errors/{STAGE}", int(i), f"no T-SDF (sdf status {int(sdf_status[i])}): run or fix `t2s-data sdf` first")
        put(g, f"status/{STAGE}", int(i), FAILED)
    todo = [int(i) for i in range(n) if sdf_status[i] == OK and status[i] != OK]
    batches = [todo[s:s + cfg.batch_size] for s in range(0, len(todo), cfg.batch_size)]
    threads = kernel_threads_for(execution)
    tasks = [(str(store), b, str(ckpt), sha, device, threads) for b in batches]
    log.info("encode: %d objects, %d done before, %d to encode in %d batches", n, skipped, len(todo), len(batches))
    done = {"ok": 0}

    from contextlib import nullcontext

    with (progress(len(todo)) if progress is not None else nullcontext(lambda k=1: None)) as advance:

        def on_result(res: dict[str, Any]) -> None:
            done["ok"] += res["ok"]
            advance(len(res["indices"]))

        run_tasks(process_batch, tasks, execution, on_result)
    summary = stage_summary(g, STAGE)
    return StageResult(STAGE, n, done["ok"], summary["failed"], skipped, time.perf_counter() - t0,
                       summary["failures"], store)
