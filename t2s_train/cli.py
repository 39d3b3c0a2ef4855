"""`t2s-train`: training entry points (each reads the Zarr stores written by t2s-data).

A command's options are its recipe config's fields (``recipe_options``: defaults and help live in the
config dataclass and its preset table, ``t2s_train/recipes/*.py``); a command here only runs the recipe
and prints its result table.
"""

from __future__ import annotations

import functools
from pathlib import Path

import typer
from rich.markup import escape
from t2s_data.cli_common import version_option

from ._cli_util import SIMULATE_HELP, TOUCH_CNN_HELP, CliExtras, guarded, recipe_options, simulate_config
from .recipes import contrastive as _contrastive
from .recipes import diffusion as _diffusion
from .recipes import fusion as _fusion
from .recipes import policy as _policy
from .recipes import touchcnn as _touchcnn
from .recipes import vqvae as _vqvae

app = typer.Typer(no_args_is_help=True, help="Train Touch2Shape models on a t2s store.")


@app.callback()
def _root(version: bool = version_option()) -> None:
    """Train Touch2Shape models on a t2s store."""


def _cell(metrics: dict, key: str, fmt: str = "{:.4g}") -> str:
    return fmt.format(metrics[key]) if key in metrics else "—"


@app.command()
@guarded
@recipe_options(_vqvae.TrainConfig, _vqvae.DEFAULTS)
def vqvae(cli: CliExtras) -> None:
    """Train the 3D VQ-VAE on a store's T-SDFs (resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config()
    res = _vqvae.run(cfg, progress=functools.partial(progress_bar, f"vqvae ({cfg.preset})"))
    t = Table(title=escape(f"vqvae ({cfg.preset}): {res.out}"))
    for col in ("step", "resumed from", "loss", "rec L1", "dead codes", "val L1", "val IoU", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    t.add_row(str(res.step), str(res.resumed_from), _cell(m, "loss"), _cell(m, "rec_loss"),
              _cell(m, "dead_codes", "{:.0f}"), _cell(m, "val_rec_loss"), _cell(m, "val_iou", "{:.3f}"),
              f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]"
                  + (f"  preview [green]{escape(str(res.preview))}[/]" if res.preview else ""))


@app.command()
@guarded
@recipe_options(_diffusion.DiffusionTrainConfig, _diffusion.DEFAULTS, short={"mode": "-m"})
def diffusion(cli: CliExtras) -> None:
    """Train the conditional latent diffusion (resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config()
    res = _diffusion.run(cfg, progress=functools.partial(progress_bar, f"diffusion ({cfg.preset}, {cfg.mode})"))
    t = Table(title=escape(f"diffusion ({cfg.preset}, mode {cfg.mode}): {res.out}"))
    for col in ("step", "resumed from", "loss", "parameters", "time"):
        t.add_column(col, justify="right")
    t.add_row(str(res.step), str(res.resumed_from), _cell(res.metrics, "loss"), f"{res.parameters:,}",
              f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command("touch-cnn")
@guarded
@recipe_options(_touchcnn.TouchTrainConfig, _touchcnn.DEFAULTS)
def touch_cnn(cli: CliExtras) -> None:
    """Train TouchCNN (tactile image -> touch chart) on a store's touches (resumes from --out's latest)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config()
    res = _touchcnn.run(cfg, progress=functools.partial(progress_bar, f"touch-cnn ({cfg.preset})"))
    t = Table(title=escape(f"touch-cnn ({cfg.preset}): {res.out}"))
    for col in ("step", "resumed from", "loss", "val CD mm²", "flat template CD mm²", "improvement", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    t.add_row(str(res.step), str(res.resumed_from), _cell(m, "loss"), _cell(m, "val_chamfer_mm2"),
              _cell(m, "val_flat_chamfer_mm2"), _cell(m, "val_improvement", "{:.1%}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]"
                  + (f"  preview [green]{escape(str(res.preview))}[/]" if res.preview else ""))


@app.command()
@guarded
@recipe_options(_contrastive.ContrastiveTrainConfig, _contrastive.DEFAULTS)
def contrastive(cli: CliExtras) -> None:
    """Train the MoCo contrastive touch (or view) encoder (Eq. 3; resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config()
    name = f"contrastive {cfg.modality} ({cfg.preset})"
    res = _contrastive.run(cfg, progress=functools.partial(progress_bar, name))
    t = Table(title=escape(f"{name}: {res.out}"))
    for col in ("step", "resumed from", "loss", "train acc", "val top-1", "chance", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    t.add_row(str(res.step), str(res.resumed_from), _cell(m, "loss"), _cell(m, "acc", "{:.2f}"),
              _cell(m, "val_top1", "{:.2f}"), _cell(m, "val_chance", "{:.2f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command()
@guarded
@recipe_options(_fusion.FusionTrainConfig, _fusion.DEFAULTS)
def fusion(cli: CliExtras) -> None:
    """Fine-tune the VQ-VAE decoder with touch-shape fusion (Eq. 4; resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config()
    res = _fusion.run(cfg, progress=functools.partial(progress_bar, f"fusion ({cfg.preset})"))
    t = Table(title=escape(f"fusion ({cfg.preset}): {res.out}"))
    for col in ("step", "resumed from", "loss", "mean λ", "val L1", "val L1 VQ-VAE", "val L1 near touches "
                "(other latent): with / without them", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    t.add_row(str(res.step), str(res.resumed_from), _cell(m, "loss"), _cell(m, "lambda"), _cell(m, "val_l1"),
              _cell(m, "val_l1_vqvae"), f"{_cell(m, 'val_near_touch')} / {_cell(m, 'val_near_none')}",
              f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command()
@guarded
@recipe_options(_policy.PolicyTrainConfig, _policy.DEFAULTS)
def policy(
    cli: CliExtras,
    simulate_missing: bool = typer.Option(False, "--simulate-missing", help=SIMULATE_HELP),
    touch_cnn: Path | None = typer.Option(None, "--touch-cnn", help=TOUCH_CNN_HELP),
    ground_truth_charts: bool = typer.Option(False, "--ground-truth-charts",
                                             help="on-the-fly charts fitted to the simulated contact points"),
) -> None:
    """Train the DQN grasp policy (Eqs. 5-6; resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    cfg = cli.config(simulate=simulate_config(simulate_missing, touch_cnn, ground_truth_charts))
    res = _policy.run(cfg, progress=functools.partial(progress_bar, f"policy ({cfg.preset}) rounds"))
    t = Table(title=escape(f"policy ({cfg.preset}): {res.out}"))
    for col in ("round", "resumed from", "episodes", "ε", "DQN loss", "mean reward", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    t.add_row(str(res.step), str(res.resumed_from), str(res.episodes), _cell(m, "epsilon", "{:.2f}"), _cell(m, "loss"),
              _cell(m, "reward", "{:.2f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


def main() -> None:
    app()
