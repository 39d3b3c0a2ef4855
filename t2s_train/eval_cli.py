"""`t2s-eval`: evaluation (Chamfer, EMD, policy comparisons) with the compared papers' conventions."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._cli_util import guarded
from ._planned import add_planned

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Evaluate reconstructions and policies.")


@app.command()
@guarded
def vqvae(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with T-SDFs"),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="a step-*.ckpt file or a run folder (its latest)"),
    split: str = typer.Option("val", "--split", help="val (val/valid), test, train or all"),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N"),
    points: int = typer.Option(30_000, "--points", help="surface samples per mesh for Chamfer"),
    draws: int = typer.Option(3, "--draws", help="Chamfer averaged over this many seeded draws"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N objects of the split only"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="write OUT.csv (per object) and OUT.json (summary)"),
) -> None:
    """IoU of (sdf ≤ 0) voxels and Chamfer (ActiveVT units) of decoded vs stored shapes."""
    from rich.table import Table

    from t2s_data.ui import console

    from .evaluate import CHAMFER_UNIT, EvalConfig, run, write

    res = run(EvalConfig(store=store.expanduser().absolute(), checkpoint=checkpoint.expanduser(), split=split,
                         device=device, points=points, draws=draws, limit=limit))
    t = Table(title=f"VQ-VAE reconstruction, split {split}: {res.summary['checkpoint']}")
    for col in ("object", "IoU (sdf ≤ 0)", "Chamfer", "L1 (canonical)"):
        t.add_column(col, justify="right" if col != "object" else "left")
    for r in res.rows:
        t.add_row(r["id"], f"{r['iou']:.3f}", f"{r['chamfer']:.3f}", f"{r['l1']:.4f}")
    s = res.summary
    t.add_row("[bold]mean[/]", f"[bold]{s['iou_mean']:.3f}[/]", f"[bold]{s['chamfer_mean']:.3f}[/]", f"{s['l1_mean']:.4f}")
    console.print(t)
    console.print(f"Chamfer unit: {CHAMFER_UNIT}; {points} points per mesh, mean of {draws} draws"
                  + (f"; {s['no_surface']} decoded shapes without a surface" if s["no_surface"] else ""))
    if out is not None:
        for p in write(res, out):
            console.print(f"wrote [green]{p}[/]")


add_planned(app, {
    "metric": "Chamfer (ActiveVT units) and EMD (TouchSDF) between reconstructions and ground truth",
    "policy": "Random / Even / Oracle / RL grasp policies",
    "ablation": "the paper's ablation table",
})


def main() -> None:
    app()
