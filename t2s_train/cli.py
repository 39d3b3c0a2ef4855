"""`t2s-train`: training entry points (each reads the Zarr stores written by t2s-data)."""

from __future__ import annotations

import typer

from ._planned import add_planned

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train Touch2Shape models on a t2s store.")
add_planned(app, {
    "vqvae": "3D VQ-VAE on the T-SDFs",
    "touch-cnn": "TouchCNN: tactile image -> touch chart",
    "contrastive": "MoCo contrastive touch encoder",
    "diffusion": "touch-conditioned latent diffusion",
    "fusion": "touch-shape fusion decoder",
    "policy": "DQN exploration policy",
})


def main() -> None:
    app()
