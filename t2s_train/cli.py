"""`t2s-train`: training entry points (each reads the Zarr stores written by t2s-data)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from ._cli_util import SIMULATE_HELP, TOUCH_CNN_HELP, TOUCH_POINTS_HELP, CliExtras, guarded, recipe_options, simulate_config

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train Touch2Shape models on a t2s store.")


@app.command()
@guarded
@recipe_options
def vqvae(
    cli: CliExtras,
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
    surface_weight: Optional[float] = typer.Option(None, "--surface-weight",
                                                   help="extra L1 weight of voxels near the surface (default: the config's)"),
    surface_band: Optional[float] = typer.Option(None, "--surface-band",
                                                 help="half-width of that band in voxels (default: the config's)"),
    sign_weight: Optional[float] = typer.Option(None, "--sign-weight",
                                                help="weight of the occupancy (sign) BCE term (default: the config's)"),
    sign_scale: Optional[float] = typer.Option(None, "--sign-scale",
                                               help="its logit is −sdf / (SCALE voxels) (default: the config's)"),
    augment: Optional[bool] = typer.Option(None, "--augment/--no-augment",
                                           help="random axis permutations and flips (default: the config's)"),
    ch: Optional[int] = typer.Option(None, "--ch", help="base channels of the model (default: the config's)"),
    n_embed: Optional[int] = typer.Option(None, "--n-embed", help="codebook size (default: the config's)"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Train the 3D VQ-VAE on a store's T-SDFs (resumes from the latest checkpoint in --out)."""
    import torch
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.vqvae import TrainConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    model = {k: v for k, v in {"ch": ch, "n_embed": n_embed}.items() if v is not None}
    cfg = TrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(), steps=steps,
                                 batch_size=batch_size, lr=lr, seed=seed, device=device, ckpt_every=ckpt_every,
                                 val_every=val_every, surface_weight=surface_weight,
                                 surface_band=surface_band, sign_weight=sign_weight, sign_scale=sign_scale,
                                 augment=augment, model=model)
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"vqvae ({config})"))
    t = Table(title=escape(f"vqvae ({config}): {res.out}"))
    for col in ("step", "resumed from", "loss", "rec L1", "dead codes", "val L1", "val IoU", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), f("loss"), f("rec_loss"), f("dead_codes", "{:.0f}"),
              f("val_rec_loss"), f("val_iou", "{:.3f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]" + (f"  preview [green]{escape(str(res.preview))}[/]" if res.preview else ""))


@app.command()
@guarded
@recipe_options
def diffusion(
    cli: CliExtras,
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents (t2s-data encode) and conditions"),
    vqvae: Path = typer.Option(..., "--vqvae", help="the t2s-train vqvae run (or .ckpt) that encoded the latents"),
    mode: str = typer.Option("T", "--mode", "-m", help="condition: T (touch charts), V (initial view), TV (both)"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv"),
    config: str = typer.Option("tiny", "--config", "-c", help="model config: tiny or paper"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    steps: Optional[int] = typer.Option(None, "--steps", help="total optimiser steps (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="latents per step (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    seed: int = typer.Option(0, "--seed", help="seed of initialisation, batch order, noise and dropout"),
    ckpt_every: int = typer.Option(200, "--ckpt-every", help="checkpoint every N steps (and at the end)"),
    touch_encoder: Optional[Path] = typer.Option(None, "--touch-encoder",
                                                 help="t2s-train contrastive run: initialise the touch tokens from it"),
    view_encoder: Optional[Path] = typer.Option(None, "--view-encoder",
                                                help="t2s-train contrastive --modality view run: initialise the view "
                                                     "tokens from it (mode V or TV)"),
    max_grasps: Optional[int] = typer.Option(None, "--max-grasps",
                                             help="touch condition: at most this many grasps per object (default: the "
                                                  "config's; reconstruction and the policy can use no more)"),
    conditioning: Optional[str] = typer.Option(None, "--conditioning",
                                               help="touch condition: crossattn (tokens, the paper) or hybrid (LDM's: "
                                                    "also a spatial touch grid concatenated to z_t); default: the config's"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Train the conditional latent diffusion (resumes from the latest checkpoint in --out)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.diffusion import DiffusionTrainConfig, run

    cfg = DiffusionTrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(),
                                          vqvae.expanduser().absolute(), mode=mode, steps=steps,
                                          batch_size=batch_size, lr=lr, seed=seed, device=device,
                                          ckpt_every=ckpt_every, max_grasps=max_grasps, conditioning=conditioning,
                                          touch_encoder=touch_encoder.expanduser().absolute() if touch_encoder else None,
                                          view_encoder=view_encoder.expanduser().absolute() if view_encoder else None)
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"diffusion ({config}, {mode})"))
    t = Table(title=escape(f"diffusion ({config}, mode {mode}): {res.out}"))
    for col in ("step", "resumed from", "loss", "parameters", "time"):
        t.add_column(col, justify="right")
    loss = res.metrics.get("loss")
    t.add_row(str(res.step), str(res.resumed_from), "—" if loss is None else f"{loss:.4g}", f"{res.parameters:,}",
              f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command("touch-cnn")
@guarded
@recipe_options
def touch_cnn(
    cli: CliExtras,
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with touches (t2s-data render-touch)"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv, previews"),
    config: str = typer.Option("tiny", "--config", "-c", help="model config: tiny or paper"),
    mode: str = typer.Option("grasp", "--mode", help="touches to train on: grasp or poke"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    steps: Optional[int] = typer.Option(None, "--steps", help="total optimiser steps (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="touches per step (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    seed: int = typer.Option(0, "--seed", help="seed of initialisation, batch order and chart sampling"),
    ckpt_every: Optional[int] = typer.Option(None, "--ckpt-every", help="checkpoint every N steps (and at the end)"),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="validation Chamfer every N steps (and at the end)"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Train TouchCNN (tactile image -> touch chart) on a store's touches (resumes from --out's latest)."""
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.touchcnn import TouchTrainConfig, run

    cfg = TouchTrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(), mode=mode,
                                      steps=steps, batch_size=batch_size, lr=lr, seed=seed, device=device,
                                      ckpt_every=ckpt_every, val_every=val_every, threads=threads)
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"touch-cnn ({config})"))
    t = Table(title=escape(f"touch-cnn ({config}): {res.out}"))
    for col in ("step", "resumed from", "loss", "val CD mm²", "flat template CD mm²", "improvement", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), f("loss"), f("val_chamfer_mm2"), f("val_flat_chamfer_mm2"),
              f("val_improvement", "{:.1%}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]" + (f"  preview [green]{escape(str(res.preview))}[/]" if res.preview else ""))


@app.command()
@guarded
@recipe_options
def contrastive(
    cli: CliExtras,
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents (t2s-data encode) and charts "
                                                          "(--modality view: view/rgb, t2s-data render-view)"),
    vqvae: Path = typer.Option(..., "--vqvae", help="the t2s-train vqvae run (or .ckpt) that encoded the latents"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv"),
    config: str = typer.Option("tiny", "--config", "-c", help="model config: tiny or paper"),
    modality: str = typer.Option("touch", "--modality", help="query encoder: touch (charts) or view (the initial "
                                                             "RGB view; for diffusion --view-encoder)"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    steps: Optional[int] = typer.Option(None, "--steps", help="total optimiser steps (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="objects per step (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    queue: Optional[int] = typer.Option(None, "--queue", help="K, negatives in the queue (default: the config's)"),
    temperature: Optional[float] = typer.Option(None, "--temperature", help="τ of Eq. 3 (default: the config's)"),
    seed: int = typer.Option(0, "--seed", help="seed of initialisation, batch order and grasp subsets"),
    ckpt_every: int = typer.Option(100, "--ckpt-every", help="checkpoint every N steps (and at the end)"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Train the MoCo contrastive touch (or view) encoder (Eq. 3; resumes from the latest checkpoint in --out)."""
    import torch
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.contrastive import ContrastiveTrainConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    moco = {k: v for k, v in {"queue_size": queue, "temperature": temperature}.items() if v is not None}
    cfg = ContrastiveTrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(),
                                            vqvae.expanduser().absolute(), steps=steps, batch_size=batch_size,
                                            lr=lr, seed=seed, device=device, ckpt_every=ckpt_every, moco=moco,
                                            modality=modality)
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"contrastive {modality} ({config})"))
    t = Table(title=escape(f"contrastive {modality} ({config}): {res.out}"))
    for col in ("step", "resumed from", "loss", "train acc", "val top-1", "chance", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), f("loss"), f("acc", "{:.2f}"), f("val_top1", "{:.2f}"),
              f("val_chance", "{:.2f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command()
@guarded
@recipe_options
def fusion(
    cli: CliExtras,
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents, T-SDFs and grasps"),
    vqvae: Path = typer.Option(..., "--vqvae", help="the t2s-train vqvae run (or .ckpt) that encoded the latents"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv"),
    config: str = typer.Option("tiny", "--config", "-c", help="model config: tiny or paper"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    steps: Optional[int] = typer.Option(None, "--steps", help="total optimiser steps (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="objects per step (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    lambda_lr: Optional[float] = typer.Option(None, "--lambda-lr", help="Adam lr of the λ's (default: the config's)"),
    latent_mix: Optional[float] = typer.Option(None, "--latent-mix",
                                               help="max weight α of another train object's latent mixed into each "
                                                    "input latent, α ~ U(0, this); 0 = clean latents (default: the "
                                                    "config's)"),
    touch_points: str = typer.Option("charts", "--touch-points", help=TOUCH_POINTS_HELP),
    seed: int = typer.Option(0, "--seed", help="seed of batch order and grasp subsets"),
    ckpt_every: int = typer.Option(100, "--ckpt-every", help="checkpoint every N steps (and at the end)"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Fine-tune the VQ-VAE decoder with touch-shape fusion (Eq. 4; resumes from the latest checkpoint in --out)."""
    import torch
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.fusion import FusionTrainConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    cfg = FusionTrainConfig.for_preset(config, store.expanduser().absolute(), out.expanduser().absolute(),
                                       vqvae.expanduser().absolute(), steps=steps, batch_size=batch_size, lr=lr,
                                       lambda_lr=lambda_lr, latent_mix=latent_mix, seed=seed, device=device,
                                       ckpt_every=ckpt_every, touch_points=touch_points)
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"fusion ({config})"))
    t = Table(title=escape(f"fusion ({config}): {res.out}"))
    for col in ("step", "resumed from", "loss", "mean λ", "val L1", "val L1 VQ-VAE", "val L1 near touches "
                "(other latent): with / without them", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), f("loss"), f("lambda"), f("val_l1"), f("val_l1_vqvae"),
              f"{f('val_near_touch')} / {f('val_near_none')}", f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


@app.command()
@guarded
@recipe_options
def policy(
    cli: CliExtras,
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents and grasp charts (train split)"),
    diffusion: Path = typer.Option(..., "--diffusion", help="t2s-train diffusion run (mode T or TV) that reconstructs"),
    out: Path = typer.Option(..., "--out", "-o", help="run folder: config.json, step-*.ckpt, metrics.csv"),
    contrastive: Optional[Path] = typer.Option(None, "--contrastive",
                                               help="t2s-train contrastive run: its latent encoder gives the state "
                                                    "(default: the latent average-pooled to 2³)"),
    config: str = typer.Option("tiny", "--config", "-c", help="tiny or paper"),
    budget: int = typer.Option(5, "--budget", help="grasps per episode"),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="episodes per train object (default: the config's)"),
    envs: Optional[int] = typer.Option(None, "--envs", help="objects stepped together (default: the config's)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="replay batch (default: the config's)"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: the config's)"),
    gamma: Optional[float] = typer.Option(None, "--gamma", help="discount γ of Eq. 6 [0.9]"),
    reward: str = typer.Option("ldiff", "--reward",
                               help="ldiff: Eq. 5 (the diffusion loss does not increase; the paper); cd: the relative "
                                    "Chamfer drop of the reconstruction (ActiveVT's kind; uses the train objects' GT)"),
    fusion: Optional[Path] = typer.Option(None, "--fusion",
                                          help="--reward cd: decode the reconstructions with this t2s-train fusion run"),
    touch_points: str = typer.Option("charts", "--touch-points", help=TOUCH_POINTS_HELP),
    sample_steps: Optional[int] = typer.Option(None, "--sample-steps", help="DDIM steps of each state's latent"),
    split: str = typer.Option("train", "--split", help="objects trained on (train, val, test, all; comma list)"),
    simulate_missing: bool = typer.Option(False, "--simulate-missing", help=SIMULATE_HELP),
    touch_cnn: Optional[Path] = typer.Option(None, "--touch-cnn", help=TOUCH_CNN_HELP),
    ground_truth_charts: bool = typer.Option(False, "--ground-truth-charts",
                                             help="on-the-fly charts fitted to the simulated contact points"),
    seed: int = typer.Option(0, "--seed", help="seed of the Q network, ε-greedy, replay draws and x_T"),
    device: str = typer.Option("auto", "--device", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Train the DQN grasp policy (Eqs. 5-6; resumes from the latest checkpoint in --out)."""
    import torch
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .recipes.policy import PolicyTrainConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    recon = {"sample_steps": sample_steps} if sample_steps is not None else {}
    recon["touch_points"] = touch_points
    cfg = PolicyTrainConfig.for_preset(config, store.expanduser().absolute(), diffusion.expanduser().absolute(),
                                       out.expanduser().absolute(),
                                       contrastive=contrastive.expanduser().absolute() if contrastive else None,
                                       budget=budget, epochs=epochs, envs=envs, batch_size=batch_size, lr=lr,
                                       gamma=gamma, split=split, seed=seed, device=device, recon=recon, reward=reward,
                                       fusion=fusion.expanduser().absolute() if fusion else None,
                                       simulate=simulate_config(simulate_missing, touch_cnn, ground_truth_charts))
    cfg = cli.finish(cfg)
    res = run(cfg, progress=functools.partial(progress_bar, f"policy ({config}) rounds"))
    t = Table(title=escape(f"policy ({config}): {res.out}"))
    for col in ("round", "resumed from", "episodes", "ε", "DQN loss", "mean reward", "time"):
        t.add_column(col, justify="right")
    m = res.metrics
    f = lambda k, fmt="{:.4g}": fmt.format(m[k]) if k in m else "—"  # noqa: E731
    t.add_row(str(res.step), str(res.resumed_from), str(res.episodes), f("epsilon", "{:.2f}"), f("loss"),
              f("reward", "{:.2f}"), f"{res.seconds:.1f} s")
    console.print(t)
    console.print(f"checkpoint [green]{escape(str(res.checkpoint))}[/]")


def main() -> None:
    app()
