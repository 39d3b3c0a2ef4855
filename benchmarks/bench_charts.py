"""Chart caching throughput (touches/s, objects/s): TouchCNN inference and GT fitting, batched vs one-by-one.

    .venv/bin/python benchmarks/bench_charts.py --store demo.zarr [--objects 4] [--config tiny] [--json out.json]

Part 1 times the model alone on the store's tactile images (random weights of the ``--config``
preset: throughput does not depend on them): all of them in batches of 256 vs one image per call,
on the CPU (1 thread and torch's default) and on a GPU when there is one. Part 2 times the whole
`t2s-data charts` stage on a copy of the first ``--objects`` objects (``--checkpoint``: a freshly
saved random TouchCNN; ``--ground-truth``: 40 Adam steps), with ``--batch-size`` 4 vs 1 (one
object per task and model call). Always exits 0 (benchmarks report, they do not fail).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _images(store: str, objects: int) -> np.ndarray:
    import zarr

    from t2s_data.tactile import tactile_images

    g = zarr.open_group(store, mode="r")
    st = g["touch/grasp/status"]
    return np.concatenate([tactile_images(g, "grasp", i, np.asarray(st[i]) == 2) for i in range(objects)])


def _model_rates(images: np.ndarray, config: str) -> list[dict]:
    from t2s_train.stages.charts import predict_offsets
    from t2s_train.models.touchcnn import TouchCNN, get_preset

    rows = []
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        for threads in ([1, os.cpu_count() or 1] if dev == "cpu" else [None]):
            if threads:
                torch.set_num_threads(threads)
            m = TouchCNN(get_preset(config)).to(dev).eval()
            for batch in (256, 1):
                x = images if batch > 1 else images[: max(1, min(len(images), 64))]
                predict_offsets(m, x[:8], batch)  # warm-up
                if dev == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                predict_offsets(m, x, batch)
                if dev == "cuda":
                    torch.cuda.synchronize()
                dt = time.perf_counter() - t0
                rows.append({"part": "model", "device": dev, "threads": threads, "batch": batch, "touches": len(x),
                             "seconds": dt, "touches_per_s": len(x) / dt})
                print(f"model {config} {dev} threads={threads} batch={batch}: {len(x) / dt:,.0f} touches/s")
    return rows


def _stage_rates(store: str, objects: int, config: str, fit: bool) -> list[dict]:
    import zarr

    from t2s_data.runner import ExecConfig
    from t2s_train.stages.charts import ChartsConfig, run
    from t2s_train.checkpoint import save_checkpoint
    from t2s_train.models.touchcnn import TouchCNN, get_preset
    from t2s_train.recipes.touchcnn import MODEL_NAME, chart_info

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "step-000000000.ckpt"
        mc = get_preset(config)
        save_checkpoint(ckpt, {"model_name": MODEL_NAME, "model_config": mc.to_dict(), "chart": chart_info(),
                               "model": TouchCNN(mc).state_dict(), "step": 0})
        copy = Path(tmp) / "store.zarr"
        shutil.copytree(store, copy)
        g = zarr.open_group(str(copy), mode="r+")
        n = int(g.attrs["objects"])
        if "status/touch-grasp" in g:  # keep only the first `objects` objects as done
            st = g["status/touch-grasp"][:]
            st[objects:] = 0
            g["status/touch-grasp"][:] = st
        touches = int((g["touch/grasp/status"][:objects] == 2).sum())
        sources = [("checkpoint", ckpt)] + ([("ground-truth", None)] if fit else [])
        for source, c in sources:
            for bs in (4, 1):
                cfg = ChartsConfig(store=copy, source=source, checkpoint=c, batch_size=bs, device="cpu", threads=1)
                t0 = time.perf_counter()
                res = run(cfg, ExecConfig(workers=1, progress=False, force=True))
                dt = time.perf_counter() - t0
                rows.append({"part": "stage", "source": source, "batch_size": bs, "objects": res.ok,
                             "touches": touches, "seconds": dt, "objects_per_s": res.ok / dt,
                             "touches_per_s": touches / dt, "of": n})
                print(f"stage {source} batch-size={bs}: {res.ok} objects, {touches} touches in {dt:.1f} s "
                      f"({touches / dt:,.1f} touches/s)")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True, help="store with render-touch grasps")
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--config", default="tiny", help="TouchCNN preset (tiny, paper)")
    ap.add_argument("--no-fit", action="store_true", help="skip the --ground-truth stage timing")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows: list[dict] = []
    try:
        images = _images(a.store, a.objects)
        rows += _model_rates(images, a.config)
        rows += _stage_rates(a.store, a.objects, a.config, not a.no_fit)
    except Exception as exc:  # report, never fail
        print(f"bench_charts: {type(exc).__name__}: {exc}")
    info = {"machine": platform.node(), "cpus": os.cpu_count(), "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None, "rows": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(info, indent=2) + "\n")


if __name__ == "__main__":
    main()
