"""bf16 against fp32 on a small diffusion (issue 18's precision bar), side by side in one run, CPU.

The `tiny` preset's diffusion (3 × 16³ latents) runs at ≈ 0.03 steps/s in bf16 on this project's CPUs
(docs/benchmarks.md, "Training"), so a few hundred steps take hours; this benchmark trains the overfit
set-up of tests/test_diffusion_learns.py instead (6 synthetic shapes, their own VQ-VAE, 3 × 8³ latents, a
16-channel UNet with the `tiny` preset's schedule and conditioning) for N steps in fp32 and in bf16
(autocast) from the same seed, and compares the loss on fixed (t, ε) draws under each object's own
grasps and under the null condition (``t2s_train.diffusion_eval.condition_losses``, evaluated in fp32).
Target: the conditional loss of bf16 within 5 % of fp32's.

Usage: python benchmarks/bench_precision.py [--steps 300] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    import test_diffusion_learns as setup  # the overfit set-up of the suite (tests/shapes.py)

    work = Path(tempfile.mkdtemp(prefix="t2s-bench-precision-"))
    world = setup.make_world(work)
    out = {}
    for p in ("fp32", "bf16"):
        t0 = time.perf_counter()
        run = setup._train(world, work / f"run-{p}", steps=args.steps, precision=p)
        secs = time.perf_counter() - t0
        L = setup._condition_losses(run, world)
        out[p] = {"seconds": secs, "steps_per_s": args.steps / secs, "own": float(L["own"].mean()),
                  "null": float(L["null"].mean())}
        print(f"{p}: {args.steps} steps in {secs:.0f} s ({args.steps / secs:.2f} steps/s); loss own grasps "
              f"{out[p]['own']:.4f}, null {out[p]['null']:.4f}")
    rel = abs(out["bf16"]["own"] - out["fp32"]["own"]) / out["fp32"]["own"]
    print(f"{'PASS' if rel <= 0.05 else 'MISS'}: bf16's conditional loss within {100 * rel:.1f} % of fp32 (target ≤ 5 %); "
          f"bf16 {out['fp32']['seconds'] and out['bf16']['seconds'] / out['fp32']['seconds']:.1f}× the fp32 time")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
