"""`t2s-eval`: evaluation (Chamfer, EMD, policy comparisons) with the compared papers' conventions."""

from __future__ import annotations

import typer

from ._planned import add_planned

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Evaluate reconstructions and policies.")
add_planned(app, {
    "metric": "Chamfer (ActiveVT units) and EMD (TouchSDF) between reconstructions and ground truth",
    "vqvae": "IoU and Chamfer of decoded shapes",
    "policy": "Random / Even / Oracle / RL grasp policies",
    "ablation": "the paper's ablation table",
})


def main() -> None:
    app()
