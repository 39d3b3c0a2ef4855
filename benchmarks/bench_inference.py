"""Inference precision, side by side in one run: fp32 against bf16 autocast (`--precision bf16` of
t2s-reconstruct and t2s-eval policy) for the diffusion's UNet and the VQ-VAE decoder of a trained run.

    .venv/bin/python benchmarks/bench_inference.py --diffusion runs/cpu-protocol/runs/diffusion-T [--batch 8] [--json OUT]

Times one UNet forward (ε under the null condition, t = 500) and one VQ-VAE decode of a batch of
``--batch`` latents (best of ``--repeat`` after a warm-up), and reports bf16's relative L2 error on ε
and, on the decoded T-SDF, its largest absolute error and the share of voxels whose sign flips. Always
exits 0 (benchmarks report, they do not fail).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def _best(f, repeat: int) -> float:
    f()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--diffusion", type=Path, required=True, help="t2s-train diffusion run (its VQ-VAE is read too)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    from t2s_train.inference import Touch2ShapePipeline, inference_autocast

    pipe = Touch2ShapePipeline.from_runs(a.diffusion, device="cpu")
    unet, vq = pipe.diffusion.unet, pipe.vqvae
    c = unet.config
    gen = torch.Generator().manual_seed(0)
    x = torch.randn((a.batch, c.in_channels) + (c.latent_size,) * 3, generator=gen)
    t = torch.full((a.batch,), 500)
    z = torch.randn((a.batch, c.out_channels) + (c.latent_size,) * 3, generator=gen)
    from _machine import machine_info  # benchmarks/_machine.py: the facts every benchmark JSON records

    res: dict = {"machine": machine_info(("torch",)), "threads": torch.get_num_threads(), "batch": a.batch,
                 "diffusion": str(a.diffusion)}
    with torch.no_grad():
        ctx = unet.null(a.batch)
        outs = {}
        for prec in ("fp32", "bf16"):
            def eps(prec=prec):
                with inference_autocast("cpu", prec):
                    return unet(x, t, ctx).float()

            def dec(prec=prec):
                with inference_autocast("cpu", prec):
                    return vq.decode(z).float()

            res[f"unet_{prec}_s"] = _best(eps, a.repeat)
            res[f"decode_{prec}_s"] = _best(dec, max(1, a.repeat // 2))
            outs[prec] = (eps(), dec())
    (e32, d32), (e16, d16) = outs["fp32"], outs["bf16"]
    res["unet_speedup"] = res["unet_fp32_s"] / res["unet_bf16_s"]
    res["decode_speedup"] = res["decode_fp32_s"] / res["decode_bf16_s"]
    res["eps_rel_l2"] = float((e32 - e16).norm() / e32.norm())
    res["sdf_max_abs"] = float((d32 - d16).abs().max())
    res["sdf_sign_flips"] = float(((d32 > 0) != (d16 > 0)).float().mean())
    print(f"UNet forward (batch {a.batch}): fp32 {res['unet_fp32_s']:.3f} s, bf16 {res['unet_bf16_s']:.3f} s: "
          f"{res['unet_speedup']:.2f}x; relative L2 error of eps {res['eps_rel_l2']:.4f}")
    print(f"VQ-VAE decode (batch {a.batch}): fp32 {res['decode_fp32_s']:.3f} s, bf16 {res['decode_bf16_s']:.3f} s: "
          f"{res['decode_speedup']:.2f}x; T-SDF max |error| {res['sdf_max_abs']:.4f}, sign flips "
          f"{100 * res['sdf_sign_flips']:.2f} % of voxels")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
