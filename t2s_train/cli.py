"""`t2s-train`: training entry points (each reads the Zarr stores written by t2s-data)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer

from ._planned import add_planned
from ._cli_util import guarded

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train Touch2Shape models on a t2s store.")


@app.command()
@guarded
def vqvae(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with T-SDFs (t2s-data sdf)"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv, previews"),
    config: str = typer.Option("tiny", "--config", "-c", help="model config: tiny or sdfusion"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    steps: Optional[int] = typer.Option(None, "--steps", help="total optimiser steps (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="T-SDFs per step (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    seed: int = typer.Option(0, "--seed", help="seed of initialisation, batch order and code restarts"),
    ckpt_every: int = typer.Option(200, "--ckpt-every", help="checkpoint every N steps (and at the end)"),
    val_every: int = typer.Option(200, "--val-every", help="validation IoU every N steps (and at the end)"),
) -> None:
    """Train the 3D VQ-VAE on a store's T-SDFs (resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.vqvae import TrainConfig, run

    cfg = TrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(), steps=steps,
                                 batch_size=batch_size, lr=lr, seed=seed, device=device, ckpt_every=ckpt_every,
                                 val_every=val_every)
    res = run(cfg, progress=functools.partial(progress_bar, f"vqvae ({config})"))
    t = Table(title=f"vqvae ({config}): {res.out}")
    for col in ("step", "resumed from", "loss", "rec L1", "dead codes", "val L1", "val IoU", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), f("loss"), f("rec_loss"), f("dead_codes", "{:.0f}"),
              f("val_rec_loss"), f("val_iou", "{:.3f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{res.checkpoint}[/]" + (f"  preview [green]{res.preview}[/]" if res.preview else ""))


add_planned(app, {
    "touch-cnn": "TouchCNN: tactile image -> touch chart",
    "contrastive": "MoCo contrastive touch encoder",
    "diffusion": "touch-conditioned latent diffusion",
    "fusion": "touch-shape fusion decoder",
    "policy": "DQN exploration policy",
})


def main() -> None:
    app()
