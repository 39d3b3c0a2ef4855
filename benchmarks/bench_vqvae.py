"""Encode throughput of the VQ-VAE (shapes/s): tiny and sdfusion, batched vs one-by-one, CPU and GPU.

    .venv/bin/python benchmarks/bench_vqvae.py [--store demo.zarr] [--shapes 16] [--json out.json]

Weights are random (throughput does not depend on them); inputs are the store's T-SDFs, or
analytic sphere T-SDFs without --store. On a GPU, fp32 and bf16 autocast are both timed. Always
exits 0 (benchmarks report, they do not fail).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch


def _inputs(store: str | None, n: int, R: int = 64) -> np.ndarray:
    if store:
        import zarr

        g = zarr.open_group(store, mode="r")
        ok = np.flatnonzero(g["status/sdf"][:] == 1)[:n]
        x = np.stack([g["sdf"][int(i)] for i in ok]).astype(np.float32)
        return np.concatenate([x] * int(np.ceil(n / len(x))))[:n]
    c = np.linspace(-1, 1, R)
    r = np.sqrt(sum(a ** 2 for a in np.meshgrid(c, c, c, indexing="ij")))
    return np.stack([np.clip(r - 0.3 - 0.4 * k / n, -0.2, 0.2) for k in range(n)]).astype(np.float32)


def _time(fn, repeat: int) -> float:
    fn()  # warm-up (allocator, cuDNN autotune)
    best = float("inf")
    for _ in range(repeat):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def bench(preset: str, x: np.ndarray, device: torch.device, batch: int, repeat: int, bf16: bool) -> dict:
    from t2s_train.models.vqvae import VQVAE, get_preset, parameter_count

    torch.manual_seed(0)
    model = VQVAE(get_preset(preset)).to(device).eval()
    xt = torch.from_numpy(x)[:, None].to(device)
    ctx = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if bf16 else (lambda: torch.autocast("cpu", enabled=False))

    def run(bs: int):
        def f():
            with torch.no_grad(), ctx():
                for s in range(0, len(xt), bs):
                    z = model.encode(xt[s:s + bs])
                    model.quantize.codes(z.float())
        return f

    one = _time(run(1), repeat)
    many = _time(run(batch), repeat)
    n = len(x)
    return {"model": preset, "params": parameter_count(model), "device": str(device), "dtype": "bf16" if bf16 else "fp32",
            "shapes": n, "batch": batch, "one_by_one_shapes_per_s": n / one, "batched_shapes_per_s": n / many,
            "batched_over_one": one / many}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default=None)
    ap.add_argument("--shapes", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    x = _inputs(args.store, args.shapes)
    rows = []
    cpu = torch.device("cpu")
    for preset, batch in (("tiny", 8), ("sdfusion", 4)):
        n = args.shapes if preset == "tiny" else max(4, args.shapes // 4)
        rows.append(bench(preset, x[:n], cpu, batch, args.repeat, False))
    if torch.cuda.is_available():
        gpu = torch.device("cuda")
        for preset, batch in (("tiny", 32), ("sdfusion", 16)):
            xs = np.concatenate([x] * 4)
            for bf16 in (False, True):
                rows.append(bench(preset, xs, gpu, batch, args.repeat, bf16))
    print(f"machine: {platform.processor() or platform.machine()}, os.cpu_count() = {os.cpu_count()}, "
          f"torch {torch.__version__}, threads {torch.get_num_threads()}"
          + (f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ", no GPU"))
    print(f"{'model':9} {'params':>10} {'device':6} {'dtype':5} {'shapes':>6} {'batch':>5} "
          f"{'1-by-1 /s':>10} {'batched /s':>11} {'ratio':>6}")
    for r in rows:
        print(f"{r['model']:9} {r['params']:>10,} {r['device']:6} {r['dtype']:5} {r['shapes']:>6} {r['batch']:>5} "
              f"{r['one_by_one_shapes_per_s']:>10.2f} {r['batched_shapes_per_s']:>11.2f} {r['batched_over_one']:>6.2f}")
    base = {(r["model"]): r["batched_shapes_per_s"] for r in rows if r["device"] == "cpu"}
    for r in rows:
        if r["device"] != "cpu":
            print(f"{r['model']} {r['dtype']} on GPU vs CPU batched: {r['batched_shapes_per_s'] / base[r['model']]:.1f}×")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
