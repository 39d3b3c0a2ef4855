"""The `t2s-data charts` and `t2s-data encode` commands, added to `t2s-data` through this package's
``t2s.stages`` entry points (pyproject.toml), as a plugin's stage command would be. Importing this
module imports no torch: the stages import it when they run.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer

from t2s_data.choices import TOUCH_MODES, choice
from t2s_data.cli_common import interruptible, print_summary, setup_logging, store_location
from t2s_data.ui import progress_bar


@interruptible
def encode(
    store: str = typer.Option(..., "--store", "-s", help="store with T-SDFs (t2s-data sdf)"),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="VQ-VAE step-*.ckpt file or run folder (its latest)"),
    batch_size: int = typer.Option(8, "--batch-size", help="T-SDFs per encoder call (and per task)"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    workers: Optional[int] = typer.Option(1, "--workers", "-j", help="local worker processes (1 = in-process)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="re-encode every object; accept another checkpoint"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Cache every object's VQ-VAE latent (`latent`) and code indices (`latent_codes`) in the store."""
    from t2s_data.runner import ExecConfig

    from .encode import EncodeConfig, run

    setup_logging(verbose)
    cfg = EncodeConfig(store=store_location(store), checkpoint=checkpoint.expanduser(),
                       batch_size=batch_size, device=device)
    result = run(cfg, ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True),
                 progress=functools.partial(progress_bar, "encode"))
    print_summary(result)
    raise typer.Exit(result.exit_code)


@interruptible
def charts(
    store: str = typer.Option(..., "--store", "-s", help="store with touches (t2s-data render-touch)"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="TouchCNN step-*.ckpt or run folder"),
    ground_truth: bool = typer.Option(False, "--ground-truth", help="charts fitted to the GT patches (charts_gt)"),
    points: bool = typer.Option(False, "--points", help="25 raw contact points per touch (charts_points)"),
    mode: choice(TOUCH_MODES) = typer.Option("grasp", "--mode", help="the touches charted"),
    batch_size: int = typer.Option(4, "--batch-size", help="objects per task (one batched model call)"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    fit_steps: int = typer.Option(40, "--fit-steps", help="--ground-truth: Adam steps of the chart fit"),
    threads: int = typer.Option(0, "--threads", help="torch threads per task (0 = cores / workers)"),
    workers: Optional[int] = typer.Option(1, "--workers", "-j", help="local worker processes (1 = in-process)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="recompute every object; accept another checkpoint/config"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Cache a touch chart (25 vertices + status, canonical frame) for every touch of every object."""
    from t2s_data.runner import ExecConfig

    from .charts import ChartsConfig, run

    setup_logging(verbose)
    if int(checkpoint is not None) + int(ground_truth) + int(points) != 1:
        raise typer.BadParameter("give exactly one of --checkpoint RUN, --ground-truth or --points")
    source = "checkpoint" if checkpoint is not None else "ground-truth" if ground_truth else "points"
    cfg = ChartsConfig(store=store_location(store), source=source,
                       checkpoint=checkpoint.expanduser() if checkpoint is not None else None, mode=mode,
                       batch_size=batch_size, device=device, fit_steps=fit_steps, threads=threads)
    result = run(cfg, ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True),
                 progress=functools.partial(progress_bar, cfg.stage))
    print_summary(result)
    raise typer.Exit(result.exit_code)
