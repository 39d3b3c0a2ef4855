"""`t2s-eval`: evaluation (Chamfer, EMD, policy comparisons) with the compared papers' conventions."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from ._cli_util import (
    SIMULATE_HELP,
    TOUCH_CNN_HELP,
    TOUCH_POINTS_HELP,
    guarded,
    simulate_config,
)
from t2s_data.cli_common import version_option

from .choices import (ACTION_CHOICES, CD_UNITS, GT_POINTS, INFERENCE_PRECISIONS, METRIC_FRAMES, METRICS, PRED_FRAMES,
                      STARTS, TOUCH_POINTS, choice)

app = typer.Typer(no_args_is_help=True, help="Evaluate reconstructions and policies.")


@app.callback(invoke_without_command=True)
def root(
    ctx: typer.Context,
    metric: Optional[choice(METRICS)] = typer.Option(None, "--metric", "-m",
                                                     help="cd (Chamfer) or emd (TouchSDF EMD) between --pred and --gt"),
    pred: Optional[Path] = typer.Option(None, "--pred", help="reconstruction store, t2s store, or folder of meshes / point clouds"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="t2s store with T-SDFs, or folder of meshes / point clouds"),
    points: Optional[int] = typer.Option(None, "--points", "-n", help="samples per shape and draw [cd 30000, emd 2048]"),
    frame: Optional[choice(METRIC_FRAMES)] = typer.Option(
        None, "--frame", help="frame of the comparison [sim for cd activevt, else canonical]"),
    pred_frame: Optional[choice(PRED_FRAMES)] = typer.Option(None, "--pred-frame",
                                             help="frame of --pred mesh / point-cloud files against a store --gt: "
                                                  "canonical, sim (simulator metres) or source (the input mesh "
                                                  "files' units), mapped with the GT store's norm_* / sim_* [canonical]"),
    units: Optional[choice(CD_UNITS)] = typer.Option(None, "--units",
                                                     help="cd: activevt (9000 × squared, sim metres) or l2 [activevt]"),
    draws: Optional[int] = typer.Option(None, "--draws", help="seeded sampling draws averaged [cd 3, emd 1]"),
    seed: int = typer.Option(0, "--seed", help="sampling seed"),
    fscore_threshold: Optional[float] = typer.Option(None, "--fscore-threshold", help="also F-score at this distance (frame units)"),
    approx: Optional[float] = typer.Option(None, "--approx", help="emd: APPROXIMATE auction, at most this much above the exact EMD"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N common objects only"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="folder: <metric>_per_object.csv, <metric>_summary.json, <metric>_hist.png"),
    gt_points: choice(GT_POINTS) = typer.Option(
        "auto", "--gt-points", help="ground-truth side: stored = the --gt store's own points (ActiveVT's 30,000 "
                                    "from import-activevt), mesh = samples of its T-SDF's marching-cubes mesh; auto = "
                                    "stored when the store has them"),
    version: bool = version_option(),
) -> None:
    """Evaluate reconstructions: `t2s-eval --metric cd|emd --pred P --gt G`, or a subcommand below."""
    if ctx.invoked_subcommand is not None:
        if metric is not None:
            from t2s_data.ui import console

            console.print(f"[bold red]error:[/] --metric goes alone, not with the subcommand {escape(repr(ctx.invoked_subcommand))}")
            raise typer.Exit(2)
        return
    _metric(metric, pred, gt, points, frame, units, draws, seed, fscore_threshold, approx, limit, out, pred_frame,
            gt_points)


@guarded
def _metric(metric, pred, gt, points, frame, units, draws, seed, fscore_threshold, approx, limit, out,
            pred_frame=None, gt_points="auto") -> None:
    from rich.table import Table

    from t2s_data.cli_common import setup_logging
    from t2s_data.ui import console, progress_bar

    from .errors import ConfigError
    from .metric_eval import MetricConfig, run, write

    if metric is None or pred is None or gt is None:
        raise ConfigError("give --metric cd|emd with --pred and --gt (e.g. t2s-eval --metric emd --pred recon.zarr "
                          "--gt demo.zarr), or a subcommand (t2s-eval --help)")
    cfg = MetricConfig(metric=metric, pred=pred.expanduser().absolute(), gt=gt.expanduser().absolute(), points=points,
                       frame=frame, units=units, draws=draws, seed=seed, fscore_threshold=fscore_threshold,
                       approx_eps=approx, limit=limit, pred_frame=pred_frame, gt_points=gt_points).resolved()
    setup_logging(False)  # the library's warnings (a prediction in another frame) on the console
    state: dict = {}

    def start(total: int) -> None:
        state["cm"] = progress_bar(f"{metric} per object", total, enabled=total > 1)
        state["advance"] = state["cm"].__enter__()

    try:
        res = run(cfg, progress=lambda n: state["advance"](n), on_start=start)
    finally:
        if "cm" in state:
            state["cm"].__exit__(None, None, None)
    s = res.summary
    t = Table(title=escape(f"{metric.upper()}: {cfg.pred.name} vs {cfg.gt.name}"))
    for col in ("category", "objects", "mean", "median"):
        t.add_column(col, justify="left" if col == "category" else "right")
    for c, st in s["per_category"].items():
        t.add_row(escape(str(c)), str(st["count"]), f"{st['mean']:.5g}" if st["count"] else "-", f"{st['median']:.5g}" if st["count"] else "-")
    a = s["all"]
    t.add_row("[bold]all[/]", f"[bold]{a['count']}[/]", f"[bold]{a['mean']:.5g}[/]" if a["count"] else "-",
              f"[bold]{a['median']:.5g}[/]" if a["count"] else "-")
    console.print(t)
    console.print(f"unit: [bold]{cfg.unit}[/]; {cfg.points} points per shape, {cfg.draws} draw(s), seed {cfg.seed}; "
                  f"predictions read in {escape(s['pred_frame'])}; ground truth: {escape(s['gt_samples'])}")
    if s["frame_warnings"]:
        console.print(f"[yellow]{len(s['frame_warnings'])} prediction(s) look to be in another frame[/] than the ground "
                      "truth (warnings above); check --pred-frame")
    if s["degenerate"]:
        o = s["ok_only"]
        console.print(f"[yellow]{len(s['degenerate'])} degenerate prediction(s)[/] scored with the penalty (a prediction "
                      f"at the frame's origin): {', '.join(s['degenerate'][:10])}"
                      + (f" …" if len(s["degenerate"]) > 10 else "")
                      + (f"; mean without them {o['mean']:.5g} over {o['count']}" if o["count"] else ""))
    for key, what in (("missing_in_pred", "ground-truth ids without a prediction"),
                      ("missing_in_gt", "predicted ids without a ground truth"),
                      ("gt_error", "ground truths that could not be used (not scored)")):
        if s[key]:
            console.print(f"[yellow]{len(s[key])} {what}[/]: {escape(', '.join(s[key][:10]))}" + (" …" if len(s[key]) > 10 else ""))
    if out is not None:
        for p in write(res, out):
            console.print(f"wrote [green]{escape(str(p))}[/]")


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
    t = Table(title=escape(f"VQ-VAE reconstruction, split {split}: {res.summary['checkpoint']}"))
    for col in ("object", "IoU (sdf ≤ 0)", "Chamfer", "L1 (canonical)"):
        t.add_column(col, justify="right" if col != "object" else "left")
    for r in res.rows:
        t.add_row(escape(str(r["id"])), f"{r['iou']:.3f}", f"{r['chamfer']:.3f}", f"{r['l1']:.4f}")
    s = res.summary
    t.add_row("[bold]mean[/]", f"[bold]{s['iou_mean']:.3f}[/]", f"[bold]{s['chamfer_mean']:.3f}[/]", f"{s['l1_mean']:.4f}")
    console.print(t)
    console.print(f"Chamfer unit: {CHAMFER_UNIT}; {points} points per mesh, mean of {draws} draws"
                  + (f"; {s['no_surface']} decoded shapes without a surface" if s["no_surface"] else ""))
    if out is not None:
        for p in write(res, out):
            console.print(f"wrote [green]{escape(str(p))}[/]")


@app.command()
@guarded
def condition(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents and grasp charts"),
    diffusion: Path = typer.Option(..., "--diffusion", help="t2s-train diffusion run (mode T or TV; its latest checkpoint)"),
    split: str = typer.Option("val,test", "--split", help="objects evaluated (comma list of train, val, test, all)"),
    grasps: str = typer.Option("0,1,5", "--grasps", help="comma list of grasp counts n in the condition"),
    actions: choice(ACTION_CHOICES) = typer.Option(
        "random", "--actions", help="which n grasps, as t2s-reconstruct --actions (random: seeded per object id)"),
    draws: int = typer.Option(16, "--draws", help="(t, ε) draws per object, t stratified over [0, T)"),
    seed: int = typer.Option(0, "--seed", help="seed of the draws and the random grasps"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N objects of the split only"),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o",
                                       help="folder: condition.csv, condition_summary.json, condition.png"),
) -> None:
    """Held-out diffusion loss under n grasps, the null condition and another object's grasps (same draws)."""
    import torch
    from rich.table import Table

    from t2s_data.errors import ConfigError
    from t2s_data.ui import console

    from .condition_eval import ConditionEvalConfig, run, write

    try:
        counts = tuple(int(x) for x in grasps.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--grasps must be a comma list of integers, got {grasps!r}") from None
    if threads > 0:
        torch.set_num_threads(threads)
    res = run(ConditionEvalConfig(store.expanduser().absolute(), diffusion.expanduser().absolute(), split, counts,
                                  actions, draws, seed, limit, device))
    s = res.summary
    t = Table(title=escape(f"held-out loss, mode {s['mode']}, split {split}: {s['objects']} objects"))
    for col in ("condition", "mean loss", "± s.e.", "/ null"):
        t.add_column(col, justify="right" if col != "condition" else "left")
    names = [(f"grasps_{n}", f"{n} own grasps ({actions})") for n in counts] + [
        ("null", "null condition"), ("other", f"another object's {max(counts)} grasps")]
    for k, label in names:
        t.add_row(escape(label), f"{s['mean'][k]:.5g}", f"{s['sem'][k]:.2g}", f"{s['ratio_to_null'][k]:.3f}")
    console.print(t)
    console.print(f"other / own ({max(counts)} grasps) = {s['other_over_own']:.3f}; other above own for "
                  f"{s['objects_other_above_own']} of {s['objects']} objects; own below null for "
                  f"{s['objects_own_below_null']}; {s['prediction']}-prediction, {draws} draws per object")
    if out is not None:
        for p in write(res, out):
            console.print(f"wrote [green]{escape(str(p))}[/]")


@app.command()
@guarded
def ablation(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with latents, charts, views and grasps"),
    vqvae: Path = typer.Option(..., "--vqvae", help="the t2s-train vqvae run that encoded the latents"),
    out: Path = typer.Option(..., "--out", "-o", help="folder: the runs, recon-*.zarr, ablation.csv / .json"),
    touches: int = typer.Option(5, "--touches", "-n", help="grasps given to every row (the paper's ablation: 5)"),
    actions: choice(ACTION_CHOICES) = typer.Option(
        "random", "--actions", help="random: distinct grasps drawn per object, seeded by --seed and its id, the same "
                                    "in every row (the paper's protocol); first / spread as in t2s-reconstruct"),
    seed: int = typer.Option(0, "--seed", help="seed of the training runs, the samples and the random grasps"),
    split: str = typer.Option("test", "--split", help="objects reconstructed and scored"),
    diffusion_steps: int = typer.Option(60, "--diffusion-steps", help="optimiser steps of each diffusion (tiny)"),
    cl_steps: int = typer.Option(200, "--cl-steps", help="optimiser steps of the contrastive encoder (tiny)"),
    fusion_steps: int = typer.Option(300, "--fusion-steps", help="optimiser steps of the fusion decoder (tiny)"),
    sample_steps: int = typer.Option(50, "--sample-steps", help="DDIM steps"),
    touch_points: choice(TOUCH_POINTS) = typer.Option("charts", "--touch-points", help=TOUCH_POINTS_HELP),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """The paper's ablation rows (T, +CL, +fusion, V, TV), each trained here at the tiny config, CD on --split."""
    import torch
    from rich.table import Table

    from t2s_data.ui import console

    from .ablation import AblationConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    rows = run(AblationConfig(store.expanduser().absolute(), vqvae.expanduser().absolute(),
                              out.expanduser().absolute(), touches, split, diffusion_steps, cl_steps, fusion_steps,
                              sample_steps, device, seed=seed, touch_points=touch_points, actions=actions),
               log=lambda s: console.print(f"[dim]{s}[/]"))
    oracle = " — fusion rows on ORACLE (ground-truth) contacts" if touch_points == "oracle" else ""
    t = Table(title=escape(f"ablation ({touches} {actions} grasps, {split}): {out}{oracle}"))
    for col in ("row", "objects", "empty", "CD mean", "CD median", "paper (ABC)", "note"):
        t.add_column(col, justify="right")
    f = lambda v: "—" if v in (None, "") else f"{v:.4g}"  # noqa: E731
    for r in rows:
        t.add_row(escape(str(r["row"])), str(r.get("objects", "—")), str(r.get("empty", "—")), f(r.get("cd_mean")),
                  f(r.get("cd_median")), f(r.get("paper_cd")), "" if r["status"] == "ok" else escape(str(r["status"])))
    console.print(t)
    console.print(f"table [green]{escape(str(out / 'ablation.csv'))}[/]")


@app.command()
@guarded
def policy(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with T-SDFs, latents and grasp charts"),
    diffusion: list[Path] = typer.Option(..., "--diffusion",
                                         help="t2s-train diffusion run; repeat it for a T and a TV column"),
    out: Path = typer.Option(..., "--out", "-o", help="report folder: index.md, table.csv, per_object.csv, PNGs"),
    policies: str = typer.Option("random,even,oracle,rl", "--policies",
                                 help="comma list of random, even, oracle, oracle-ldiff (greedy on the true latent's "
                                      "L_diff: Eq. 5's signal with the ground truth), rl"),
    budget: int = typer.Option(5, "--budget", help="grasps per object (PROTOCOLS.md: 5)"),
    policy_run: Optional[Path] = typer.Option(None, "--policy-run", help="t2s-train policy run (for rl)"),
    contrastive: Optional[Path] = typer.Option(None, "--contrastive",
                                               help="state encoder for rl if the policy run names none"),
    vqvae: Optional[Path] = typer.Option(None, "--vqvae", help="VQ-VAE run (default: the one the diffusion names)"),
    fusion: Optional[Path] = typer.Option(None, "--fusion",
                                          help="t2s-train fusion run: decode every reconstruction with its grasps' "
                                               "touches (Eq. 4; default: the VQ-VAE decoder)"),
    touch_points: choice(TOUCH_POINTS) = typer.Option("charts", "--touch-points", help=TOUCH_POINTS_HELP),
    split: str = typer.Option("val,test", "--split", help="objects evaluated (comma list of train, val, test, all)"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N objects of the split only"),
    sample_steps: int = typer.Option(10, "--sample-steps", help="DDIM steps per reconstruction"),
    precision: choice(INFERENCE_PRECISIONS) = typer.Option("fp32", "--precision",
                                                   help="sampling and decoding: fp32, or bf16 autocast (faster on "
                                                        "CPUs with bf16 support; the rewards' L_diff stays fp32)"),
    start: choice(STARTS) = typer.Option("noise", "--start",
                              help="where each reconstruction's denoising starts: noise (the target is unknown at test "
                                   "time) or target (its stored latent noised to --start-t, as the policy trains)"),
    start_t: int = typer.Option(600, "--start-t", help="with --start target: the timestep of the noised latent"),
    points: int = typer.Option(2000, "--points", help="surface samples per shape for the Chamfer"),
    draws: int = typer.Option(1, "--draws", help="Chamfer averaged over this many seeded draws"),
    seed: int = typer.Option(0, "--seed", help="seed of x_T, CD samples and the Random / Even draws"),
    gallery: int = typer.Option(2, "--gallery", help="objects shown in gallery.png (0: none)"),
    simulate_missing: bool = typer.Option(False, "--simulate-missing", help=SIMULATE_HELP),
    touch_cnn: Optional[Path] = typer.Option(None, "--touch-cnn", help=TOUCH_CNN_HELP),
    ground_truth_charts: bool = typer.Option(False, "--ground-truth-charts",
                                             help="on-the-fly charts fitted to the simulated contact points"),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
) -> None:
    """Random / Even / Oracle / RL grasp policies: CD after --budget grasps / CD with none (paper's table)."""
    import functools

    import torch
    from rich.markup import escape
    from rich.table import Table

    from t2s_data.ui import console, progress_bar

    from .policy.evaluate import PolicyEvalConfig, run

    if threads > 0:
        torch.set_num_threads(threads)
    cfg = PolicyEvalConfig(store.expanduser().absolute(), tuple(d.expanduser().absolute() for d in diffusion),
                           out.expanduser().absolute(), tuple(p.strip() for p in policies.split(",") if p.strip()),
                           budget, policy_run.expanduser().absolute() if policy_run else None,
                           contrastive.expanduser().absolute() if contrastive else None,
                           vqvae.expanduser().absolute() if vqvae else None, split, limit,
                           {"sample_steps": sample_steps, "points": points, "draws": draws, "seed": seed,
                            "touch_points": touch_points, "start": start, "start_t": start_t,
                            "precision": precision}, seed,
                           gallery, device, simulate_config(simulate_missing, touch_cnn, ground_truth_charts),
                           fusion.expanduser().absolute() if fusion else None)
    res = run(cfg, progress=functools.partial(progress_bar, "policy rollouts"))
    modes = res.summary["modes"]
    t = Table(title=escape(f"CD after {budget} grasps / CD with none × 100 %: {res.summary['objects']} objects ({split})"))
    t.add_column("policy")
    for m in modes:
        t.add_column(f"{m} ratio %", justify="right")
        t.add_column(f"{m} CD(0)", justify="right")
        t.add_column(f"{m} CD({budget})", justify="right")
    t.add_column("paper ABC T %", justify="right")
    for r in res.table:
        cells = []
        for m in modes:
            cells += [f"{r[f'{m}_ratio_pct']:.2f}", f"{r[f'{m}_cd_0']:.4g}", f"{r[f'{m}_cd_{budget}']:.4g}"]
        t.add_row(escape(str(r["policy"])), *cells, "—" if r["paper_T_abc"] is None else f"{r['paper_T_abc']:.2f}")
    console.print(t)
    console.print(f"unit: {escape(res.summary['unit'])}; " + ", ".join(
        f"{k}: {'yes' if v else 'no'}" for k, v in res.summary["checks"].items()))
    console.print(f"report [green]{escape(str(res.out / 'index.md'))}[/] ({res.seconds:.1f} s)")


def main() -> None:
    app()
