"""Training speed and memory of every recipe on the Trainer (issue 18), side by side in one run.

1. Steps/s and peak memory (VmHWM of a fresh process) of each recipe's tiny preset on CPU, on a
   small store built by tests/data/tiny-pipeline.toml (3 demo objects: T-SDFs, grasps, views, charts,
   latents).
2. The TouchCNN's peak memory on synthetic stores of 100 and 1,000 objects (10 grasps × 4 fingers of
   121² tactile depth each, every touch valid): its touches stream from the store, so memory must not
   grow with the store (the recipe before the Trainer held every touch in memory).
3. Precision: the tiny diffusion trained N steps in fp32 and in bf16 (autocast) from the same seed;
   the final training loss (mean of the last 20 steps) of bf16 against fp32 (target: within 5 %).
   On a GPU (when one is present) the `paper` presets' steps/s in fp32 and bf16 too.

Usage: python benchmarks/bench_train.py [--json OUT.json] [--steps 20] [--precision-steps 200]
Prints a table and PASS/MISS against the targets; exits 0 (benchmarks report, they do not fail).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, sys, time
from pathlib import Path
import torch
torch.set_num_threads(int(sys.argv[4]))
kind, store, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
extra = json.loads(sys.argv[5])
work = store.parent
if kind == "vqvae":
    from t2s_train.recipes.vqvae import TrainConfig as C, run
    cfg = C.for_preset("tiny", store, out, **extra)
elif kind == "touch-cnn":
    from t2s_train.recipes.touchcnn import TouchTrainConfig as C, run
    cfg = C.for_preset("tiny", store, out, **extra)
elif kind == "contrastive":
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig as C, run
    cfg = C.for_preset("tiny", store, out, work / "runs" / "vqvae", **extra)
elif kind == "diffusion":
    from t2s_train.recipes.diffusion import DiffusionTrainConfig as C, run
    cfg = C.for_preset("tiny", store, out, work / "runs" / "vqvae", **extra)
elif kind == "fusion":
    from t2s_train.recipes.fusion import FusionTrainConfig as C, run
    cfg = C.for_preset("tiny", store, out, work / "runs" / "vqvae", **extra)
elif kind == "policy":
    from t2s_train.recipes.policy import PolicyTrainConfig as C, run
    cfg = C.for_preset("tiny", store, work / "runs" / "diffusion", out, **extra)
t0 = time.perf_counter()
res = run(cfg)
dt = time.perf_counter() - t0
rows = [l.split(",") for l in (out / "metrics.csv").read_text().splitlines()]
head = rows[0]
losses = [float(r[head.index("loss")]) for r in rows[1:] if r[head.index("loss")] not in ("", "nan")]
# VmHWM: this process's peak resident memory (ru_maxrss would carry the forking parent's over exec)
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) / 1024
print(json.dumps({"steps": res.step, "seconds": dt, "max_rss_mb": hwm,
                  "loss_tail": sum(losses[-20:]) / max(1, len(losses[-20:])), "losses": len(losses)}))
'''


def child(kind: str, store: Path, out: Path, threads: int, **extra) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", CHILD, kind, str(store), str(out), str(threads), json.dumps(extra)],
                       capture_output=True, text=True, env=env, timeout=3600)
    if r.returncode != 0:
        return {"error": (r.stderr or r.stdout).strip().splitlines()[-1][:300]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def tiny_store(work: Path) -> Path:
    """sdf → touches → views → charts → VQ-VAE → latents → diffusion (3 steps), as the tests' pipeline."""
    from t2s_data.pipeline import load, run

    shutil.copy(ROOT / "tests" / "data" / "tiny-pipeline.toml", work / "p.toml")
    p = load(work / "p.toml", {"workdir": str(work / "w")})
    p.steps = [s for s in p.steps if s.kind.name not in ("train-contrastive", "train-policy", "reconstruct",
                                                          "eval-metric", "train-fusion")]
    res = run(p)
    if res.failed:
        raise SystemExit(f"building the store failed: {res.failed.error}")
    return work / "w" / "tiny.zarr"


def synthetic_touch_store(path: Path, n: int) -> Path:
    """A store of ``n`` objects whose 10 × 4 touches are all valid, each tactile depth a smooth bump at a
    random place, and 32-point patches (T-SDF arrays are not needed by the TouchCNN)."""
    import numpy as np
    import zarr

    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({"objects": n, "t2s_schema_version": 1, "stages": {"touch-grasp": {"config": {"synthetic": True}}},
                    "dataset": {"name": "synthetic"}})
    ids = g.create_array("ids", shape=(n,), dtype=str)
    ids[:] = np.array([f"obj{i:05d}" for i in range(n)])
    sp = g.create_array("split", shape=(n,), dtype=str)
    sp[:] = np.array(["train" if i % 10 < 8 else "val" for i in range(n)])
    for name in ("norm_scale", "sim_scale"):
        a = g.create_array(name, shape=(n,), dtype="float64")
        a[:] = np.ones(n)
    st = g.create_array("status/touch-grasp", shape=(n,), dtype="uint8", chunks=(1,))
    st[:] = np.ones(n, np.uint8)
    t = g.require_group("touch/grasp")
    A, F, S, K = 10, 4, 121, 32
    depth = t.create_array("depth", shape=(n, A, F, S, S), dtype="uint16", chunks=(1, A, F, S, S))
    status = t.create_array("status", shape=(n, A, F), dtype="uint8", chunks=(1, A, F))
    pos = t.create_array("sensor_pos", shape=(n, A, F, 3), dtype="float32", chunks=(1, A, F, 3))
    rot = t.create_array("sensor_rot", shape=(n, A, F, 3, 3), dtype="float32", chunks=(1, A, F, 3, 3))
    pts = t.create_array("points", shape=(n, A, F, K, 3), dtype="float32", chunks=(1, A, F, K, 3))
    from t2s_data.sensor import quantise_depth

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:S, :S]
    for i in range(n):
        cx, cy = rng.uniform(30, 90, 2)
        bump = 0.025 - 0.004 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 400.0)
        depth[i] = quantise_depth(np.broadcast_to(bump, (A, F, S, S)))
        status[i] = np.full((A, F), 2, np.uint8)
        pos[i] = rng.normal(0, 0.1, (A, F, 3))
        rot[i] = np.broadcast_to(np.eye(3), (A, F, 3, 3))
        pts[i] = rng.normal(0, 3e-3, (A, F, K, 3))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--steps", type=int, default=20, help="steps of each recipe's speed run")
    ap.add_argument("--precision-steps", type=int, default=200, help="steps of the fp32 / bf16 diffusion runs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-memory", action="store_true")
    args = ap.parse_args()
    import torch

    out: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
                             "cuda": torch.cuda.is_available()}, "recipes": {}}
    work = Path(tempfile.mkdtemp(prefix="t2s-bench-train-"))
    try:
        t0 = time.perf_counter()
        store = tiny_store(work)
        print(f"tiny store built in {time.perf_counter() - t0:.0f} s: {store}")
        speed = {"vqvae": {"steps": args.steps, "val_every": 10_000}, "touch-cnn": {"steps": args.steps, "val_every": 10_000},
                 "contrastive": {"steps": args.steps, "val_every": 10_000}, "diffusion": {"steps": args.steps},
                 "fusion": {"steps": args.steps, "val_every": 10_000}, "policy": {"epochs": 1, "envs": 2, "budget": 2}}
        print(f"\n{'recipe':<12} {'steps':>6} {'steps/s':>8} {'peak MB':>8}")
        for kind, extra in speed.items():
            r = child(kind, store, work / "runs" / f"bench-{kind}", args.threads, device="cpu", **extra)
            out["recipes"][kind] = r
            if "error" in r:
                print(f"{kind:<12} error: {r['error']}")
                continue
            print(f"{kind:<12} {r['steps']:>6} {r['steps'] / r['seconds']:>8.2f} {r['max_rss_mb']:>8.0f}")
        if not args.skip_memory:
            mem = {}
            for n in (100, 1000):
                t0 = time.perf_counter()
                s = synthetic_touch_store(work / f"touch{n}.zarr", n)
                r = child("touch-cnn", s, work / "runs" / f"mem{n}", args.threads, device="cpu", steps=30,
                          val_every=10_000, batch_size=16)
                mem[n] = r
                print(f"touch-cnn on {n} objects ({n * 40} touches, store built in {time.perf_counter() - t0:.0f} s): "
                      f"peak {r.get('max_rss_mb', float('nan')):.0f} MB, {r.get('steps', 0) / max(r.get('seconds', 1), 1e-9):.2f} steps/s"
                      if "error" not in r else f"touch-cnn on {n} objects: error {r['error']}")
            out["touchcnn_memory"] = mem
            if all("max_rss_mb" in mem[n] for n in mem):
                grow = mem[1000]["max_rss_mb"] / mem[100]["max_rss_mb"]
                print(f"{'PASS' if grow < 1.25 else 'MISS'}: TouchCNN peak memory 1,000 / 100 objects = {grow:.2f} "
                      "(target: does not grow)")
        prec = {}
        for p in ("fp32", "bf16"):
            r = child("diffusion", store, work / "runs" / f"prec-{p}", args.threads, device="cpu",
                      steps=args.precision_steps, precision=p, log_every=1)
            prec[p] = r
            print(f"diffusion tiny {args.precision_steps} steps {p}: "
                  + (f"loss(last 20) {r['loss_tail']:.4f}, {r['steps'] / r['seconds']:.2f} steps/s"
                     if "error" not in r else f"error {r['error']}"))
        out["precision"] = prec
        if all("loss_tail" in prec[p] for p in prec):
            rel = abs(prec["bf16"]["loss_tail"] - prec["fp32"]["loss_tail"]) / prec["fp32"]["loss_tail"]
            print(f"{'PASS' if rel <= 0.05 else 'MISS'}: bf16 loss within {100 * rel:.1f} % of fp32 (target ≤ 5 %)")
        if torch.cuda.is_available():
            gpu = {}
            for p in ("fp32", "bf16"):
                gpu[p] = child("diffusion", store, work / "runs" / f"gpu-{p}", 0, device="cuda", steps=args.steps,
                               precision=p)
                print(f"GPU diffusion tiny {p}: {gpu[p]}")
            out["gpu"] = gpu
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
