"""`t2s-reconstruct`: touches (and view) of a store's objects → sampled latent → T-SDF, in a reconstruction store.

Per object of ``split`` (issue 6, "Reconstruction"):

1. the condition of the diffusion's mode from the first ``touches`` grasps (actions 0…n−1, or
   spread over the 50 actions with ``actions="spread"``): touch charts (`charts`), view (`view/rgb`);
   a diffusion trained with ``--touch-mode poke`` reads the first ``touches`` pokes' charts
   (`charts_poke`, one chart per poke) instead (``touch_mode``: None = the diffusion's);
2. a latent sampled by DDIM (``steps``, η = 0) with classifier-free guidance ``guidance``
   (``t2s_train.inference.Touch2ShapePipeline``), seeded per batch by its first object;
3. decoded by the VQ-VAE the diffusion was trained with, or by the fusion decoder (Eq. 4) with the
   union of the same grasps' valid touch points voxelised. ``touch_points`` (``TOUCH_POINTS``) says
   which points the fusion decoder and the refinement get: "charts" (the default) samples them on the
   TouchCNN's predicted charts, what a robot has; "oracle" takes the ground-truth contact patches, and
   the store's ``method`` attribute and previews then say "oracle";
4. written to the reconstruction store of docs/stores.md (`ids`, `sdf`, `status/reconstruct`,
   `errors/reconstruct`, `actions`); a T-SDF without a zero crossing (empty mesh) is kept with
   status 2 and its reason, not dropped. PNG previews of the first objects go next to the store.

`t2s-eval --metric cd --pred OUT --gt STORE` scores the result.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import numpy as np
import torch
import typer

from ._cli_util import TOUCH_POINTS_HELP, guarded
from t2s_data.choices import FRAMES, MESH_FORMATS
from t2s_data.cli_common import version_option

from t2s_data.choices import TOUCH_MODES

from .choices import ACTION_CHOICES, INFERENCE_PRECISIONS, TOUCH_POINTS, choice
from .errors import ConfigError, StoreError

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class ReconstructConfig:
    store: Path
    diffusion: Path
    out: Path
    fusion: Path | None = None
    vqvae: Path | None = None  # default: the diffusion checkpoint's VQ-VAE
    touches: int = 5
    actions: str = "first"
    split: str = "test"
    steps: int = 50
    guidance: float = 1.0
    seed: int = 0
    batch_size: int = 4
    previews: int = 4
    limit: int | None = None
    device: str = "auto"
    force: bool = False
    refine_steps: int = 0  # touch-consistency refinement of the sampled latent (``refine_latent``); 0 = off
    refine_lr: float = 0.05
    refine_prior: float = 1.0
    touch_points: str = "charts"  # data.TOUCH_POINTS: fusion / refinement input; "oracle" = GT contact patches
    touch_mode: str | None = None  # TOUCH_MODES: grasps (`charts`) or pokes (`charts_poke`); None = the diffusion's
    precision: str = "fp32"  # INFERENCE_PRECISIONS: the UNet's and the decoder's forward passes (bf16: autocast)

    def validate(self) -> None:
        from .data import check_touch_mode, check_touch_points
        from .inference import check_inference_precision

        check_touch_points(self.touch_points)
        check_inference_precision(self.precision)
        if self.touch_mode is not None:
            check_touch_mode(self.touch_mode)
        if self.refine_steps < 0 or self.refine_lr <= 0 or self.refine_prior < 0:
            raise ConfigError(f"--refine-steps ≥ 0, --refine-lr > 0 and --refine-prior ≥ 0 expected, got "
                              f"{self.refine_steps}, {self.refine_lr}, {self.refine_prior}")
        if self.touches < 0:
            raise ConfigError(f"--touches must be ≥ 0, got {self.touches}")
        if self.actions not in ACTION_CHOICES:
            raise ConfigError(f"--actions must be one of {', '.join(ACTION_CHOICES)}, got {self.actions!r}")
        if self.steps < 1 or self.batch_size < 1 or self.previews < 0:
            raise ConfigError(f"--steps, --batch-size ≥ 1 and --previews ≥ 0 expected, got {self.steps}, "
                              f"{self.batch_size}, {self.previews}")

    def to_dict(self) -> dict[str, Any]:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        if d["precision"] == "fp32":  # absent = fp32: the stores written before the option keep their identity
            del d["precision"]
        return d


@dataclass(frozen=True)
class ReconstructResult:
    out: Path
    objects: int
    failed: int
    seconds: float
    previews: list[Path]


def chosen_actions(n: int, total: int, how: str = "first", object_id: str | None = None, seed: int = 0) -> list[int]:
    """The n actions used: 0…n−1 ("first"), round(i · total / n) ("spread", the Even policy without
    offset), or n distinct actions drawn uniformly for each object ("random": the paper's ablation
    protocol; seeded by (seed, crc32 of ``object_id``), so an object gets the same grasps in every run
    and row, whatever else the store holds), in the order drawn."""
    if n > total:
        raise ConfigError(f"--touches {n} exceeds the store's {total} actions")
    if how == "first":
        return list(range(n))
    if how == "random":
        if object_id is None:
            raise ValueError("actions='random' draws per object: give object_id")
        import zlib

        rng = np.random.default_rng([seed, zlib.crc32(object_id.encode())])
        return [int(a) for a in rng.choice(total, size=n, replace=False)]
    return sorted({int(round(i * total / n)) % total for i in range(n)}) if n else []


def input_checkpoints(cfg: "ReconstructConfig") -> dict[str, str | None]:
    """The checkpoint files a reconstruction samples and decodes with (a run folder: its latest one). Recorded in
    the output's attrs, so that a pipeline redoes a reconstruction once a run it read has moved on."""
    from t2s_data.runfolder import checkpoint_files

    return checkpoint_files({"diffusion": cfg.diffusion, "fusion": cfg.fusion, "vqvae": cfg.vqvae})


def run(cfg: ReconstructConfig, progress: Callable[[int], Any] | None = None) -> ReconstructResult:
    from contextlib import nullcontext

    from t2s_data.charts import array_name, stage_name
    from t2s_data.store import OK, open_store

    from .checkpoint import resolve_device
    from .data import (
        grid_of,
        require_touch_points,
        split_mask,
        touch_points,
        touch_points_label,
    )
    from .inference import RefineSettings, Touch2ShapePipeline

    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)
    if out.exists() and not cfg.force:
        raise ConfigError(f"--out {out} exists; choose another path or pass --force to overwrite it")
    device = resolve_device(cfg.device)
    g = open_store(cfg.store, "r")
    if "sdf" not in g or "status/sdf" not in g:
        raise StoreError(f"store {cfg.store} has no T-SDFs; run `t2s-data sdf --store {cfg.store}` first")
    from .runs import load_run

    d_run = load_run(cfg.diffusion, device, kind="diffusion")
    pipe = Touch2ShapePipeline.from_runs(d_run, cfg.fusion, cfg.vqvae, device)
    pipe.precision = cfg.precision
    mode, sources, max_grasps, fusion, vq_path = pipe.mode, pipe.sources, pipe.max_grasps, pipe.fusion, pipe.vqvae_path
    origin, voxel, R = grid_of(g)
    touch_mode = pipe.touch_mode
    if cfg.touch_mode is not None and "touch" in sources and cfg.touch_mode != touch_mode:
        raise ConfigError(f"--touch-mode {cfg.touch_mode}: the diffusion {cfg.diffusion} was trained on "
                          f"{touch_mode} touches (t2s-train diffusion --touch-mode)")
    if cfg.touch_mode is not None and "touch" not in sources:
        touch_mode = cfg.touch_mode  # mode V: the touches only feed the refinement
    charts_arr = array_name(touch_mode, "checkpoint")
    if fusion is not None and pipe.fusion_touch_mode != touch_mode:
        raise ConfigError(f"--fusion: the fusion decoder {cfg.fusion} is trained on {pipe.fusion_touch_mode} "
                          f"touches; this reconstruction reads {touch_mode} touches (train one with `t2s-train "
                          f"fusion --touch-mode {touch_mode}`, or leave --fusion out)")
    pipe.check_store(g, cfg.store)
    uses_points = fusion is not None or cfg.refine_steps > 0
    if uses_points:
        require_touch_points(g, cfg.store, cfg.touch_points, touch_mode)
    trained_on = pipe.fusion_touch_points
    if fusion is not None and trained_on != cfg.touch_points:
        log.warning("the fusion decoder %s was trained on %s; this reconstruction gives it %s", cfg.fusion,
                    touch_points_label(trained_on), touch_points_label(cfg.touch_points))
    touch_word = "pokes" if touch_mode == "poke" else "grasps"
    if "touch" in sources and cfg.touches > max_grasps:
        raise ConfigError(f"--touches {cfg.touches}: the diffusion was trained with at most {max_grasps} {touch_word}")
    n_actions = int(g[charts_arr].shape[1]) if charts_arr in g else int(g[f"touch/{touch_mode}/status"].shape[1]) \
        if f"touch/{touch_mode}/status" in g else 0
    acts = chosen_actions(cfg.touches, n_actions, cfg.actions, object_id="", seed=cfg.seed)  # checks n (random:
    # one draw; each object's own draw is in per_object below)

    ids_all = [str(x) for x in g["ids"][:]]
    sel = split_mask(g["split"][:], cfg.split)
    sel &= g["status/sdf"][:] == OK
    for s, st in (("touch", stage_name(touch_mode, "checkpoint")), ("view", "view")):
        if s in sources and f"status/{st}" in g:
            sel &= g[f"status/{st}"][:] == OK
    if uses_points and acts:  # the objects whose touch points are read
        st = stage_name(touch_mode, "checkpoint") if cfg.touch_points == "charts" else f"touch-{touch_mode}"
        if f"status/{st}" in g:
            sel &= g[f"status/{st}"][:] == OK
    idx = np.flatnonzero(sel)[: cfg.limit]
    if not len(idx):
        raise StoreError(f"store {cfg.store} has no ok object in split {cfg.split!r} with the mode's conditions")

    import zarr

    M = len(idx)
    per_object = [chosen_actions(cfg.touches, n_actions, cfg.actions, object_id=ids_all[i], seed=cfg.seed)
                  for i in idx]  # the actions of each reconstructed object (one list for first / spread)
    root = zarr.open_group(str(out), mode="w")
    root.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "gt_store": str(cfg.store),
                       "method": f"touch2shape-{mode}" + ("-poke" if touch_mode == "poke" else "")
                       + ("+fusion" if fusion is not None else "")
                       + (f"+refine{cfg.refine_steps}" if cfg.refine_steps > 0 else "")
                       + ("+oracle-contacts" if uses_points and cfg.touch_points == "oracle" else ""),
                       "touch_points": cfg.touch_points if uses_points else None,
                       "touch_mode": touch_mode,
                       "settings": {**cfg.to_dict(), "mode": mode,
                                    "actions_used": "per object (the actions array)" if cfg.actions == "random"
                                    else acts,
                                    "vqvae_used": str(vq_path)},  # "vqvae" stays as asked (None: the diffusion's)
                       "checkpoints": input_checkpoints(cfg)})
    ids_arr = root.create_array("ids", shape=(M,), dtype=str, chunks=(M,), dimension_names=["object"], fill_value="")
    ids_arr[:] = np.asarray([ids_all[i] for i in idx], dtype=object)
    sdf_arr = root.create_array("sdf", shape=(M, R, R, R), dtype="float32", chunks=(1, R, R, R),
                                dimension_names=["object", "x", "y", "z"])
    sdf_arr.attrs.update({"grid_origin": [float(x) for x in origin], "voxel_size": voxel, "units": "canonical",
                          "sign": "negative_inside", "index_order": "xyz"})
    act_arr = root.create_array("actions", shape=(M, max(len(acts), 1)), dtype="int32", chunks=(M, max(len(acts), 1)),
                                fill_value=-1, dimension_names=["object", "grasp"])
    if acts:
        act_arr[:] = np.asarray(per_object, np.int32)
    status = np.zeros(M, np.uint8)
    errors = [""] * M
    previews: list[Path] = []
    refine = RefineSettings(cfg.refine_steps, cfg.refine_lr, cfg.refine_prior) if acts else None
    with (progress(M) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for b0 in range(0, M, cfg.batch_size):
            rows = list(range(b0, min(M, b0 + cfg.batch_size)))
            charts = [g[charts_arr][int(idx[r])] for r in rows] if "touch" in sources else None
            view = np.stack([np.asarray(g["view/rgb"][int(idx[r])]) for r in rows]) if "view" in sources else None
            need_pts = fusion is not None or (cfg.refine_steps > 0 and acts)
            pts = [touch_points(g, int(idx[r]), per_object[r], cfg.touch_points, touch_mode=touch_mode) for r in rows] \
                if need_pts else None
            sdf = pipe(charts=charts, view=view, actions=[per_object[r] for r in rows], steps=cfg.steps,
                       guidance=cfg.guidance,
                       seed=cfg.seed * 1_000_003 + int(idx[rows[0]]), touch_points=pts, grid=(origin, voxel),
                       refine=refine, refine_seed=cfg.seed + int(idx[rows[0]])).sdf
            for k, r in enumerate(rows):
                s = sdf[k]
                sdf_arr[r] = s
                if not np.isfinite(s).all():
                    status[r], errors[r] = 2, "non-finite T-SDF"
                elif not (s.min() < 0 < s.max()):
                    status[r], errors[r] = 2, f"empty mesh: the T-SDF has no zero crossing (min {s.min():.3g}, " \
                                              f"max {s.max():.3g})"
                else:
                    status[r] = 1
                if r < cfg.previews:
                    previews.append(_preview(s, np.asarray(g["sdf"][int(idx[r])]), origin, voxel,
                                             out.with_name(f"{out.stem}-{ids_all[idx[r]].replace('/', '_')}.png"),
                                             f"{ids_all[idx[r]]}: {mode}, {len(acts)} {touch_word}"
                                             + (" + fusion" if fusion is not None else "")
                                             + (" + refined" if cfg.refine_steps > 0 and acts else "")
                                             + (" (ORACLE contacts)" if need_pts and cfg.touch_points == "oracle"
                                                else "")))
                advance(1)
    root.create_array("status/reconstruct", shape=(M,), dtype="uint8", chunks=(M,), dimension_names=["object"],
                      attributes={"codes": {"1": "ok", "2": "failed"}})[:] = status
    root.create_array("errors/reconstruct", shape=(M,), dtype=str, chunks=(M,), dimension_names=["object"],
                      fill_value="")[:] = np.asarray(errors, dtype=object)
    from t2s_data.layout import finish_store

    finish_store(root)  # object / x / y / z coordinates, units, consolidated metadata (docs/stores.md)
    return ReconstructResult(out, M, int((status != 1).sum()), time.perf_counter() - t0, previews)


def _preview(sdf: np.ndarray, gt: np.ndarray, origin, voxel: float, path: Path, title: str) -> Path:
    """T-SDF slices + mesh of the reconstruction, the ground truth's marching-cubes mesh as the fourth panel."""
    from t2s_data.preview import marching_cubes_mesh, render_sdf_preview

    try:
        mesh = marching_cubes_mesh(gt, origin, voxel)
    except ValueError:
        mesh = None
    return render_sdf_preview(sdf, origin, voxel, 0.2, path, title=title + " (4th panel: ground truth)", mesh=mesh)


app = typer.Typer(help=__doc__.splitlines()[0])


@app.command()
@guarded
def reconstruct(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with T-SDFs and the mode's conditions"),
    diffusion: Path = typer.Option(..., "--diffusion", help="t2s-train diffusion run (or .ckpt)"),
    out: Path = typer.Option(..., "--out", "-o", help="reconstruction store to write (docs/stores.md); PNGs beside it"),
    fusion: Optional[Path] = typer.Option(None, "--fusion", help="t2s-train fusion run: decode with touch fusion"),
    vqvae: Optional[Path] = typer.Option(None, "--vqvae", help="VQ-VAE run (default: the one the diffusion names)"),
    touches: int = typer.Option(5, "--touches", "-n", help="grasps (pokes with --touch-mode poke) given per object"),
    actions: choice(ACTION_CHOICES) = typer.Option("first", "--actions",
                                                   help="first (actions 0…n−1), spread (round(i·50/n)) or random (n "
                                                        "distinct actions drawn per object, seeded by --seed and the id)"),
    split: str = typer.Option("test", "--split", help="train, val, test, all, or a comma list"),
    steps: int = typer.Option(50, "--steps", help="DDIM steps (PROTOCOLS.md: 100–200)"),
    guidance: float = typer.Option(1.0, "--guidance", help="classifier-free guidance scale s (1 = conditional only)"),
    seed: int = typer.Option(0, "--seed", help="sampling seed"),
    batch_size: int = typer.Option(4, "--batch-size", help="objects sampled together"),
    previews: int = typer.Option(4, "--previews", help="PNG previews of the first N objects"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N objects of the split only"),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:N"),
    threads: int = typer.Option(0, "--threads", help="torch CPU threads (0 = torch's default; 1 on a busy machine)"),
    force: bool = typer.Option(False, "--force", help="overwrite --out"),
    refine_steps: int = typer.Option(0, "--refine-steps", help="Adam steps of touch-consistency refinement of the "
                                     "sampled latent (our extension; 0 = off, the paper's pipeline)"),
    refine_lr: float = typer.Option(0.05, "--refine-lr", help="refinement Adam learning rate (latent units)"),
    refine_prior: float = typer.Option(1.0, "--refine-prior", help="weight of the stay-near-the-sample term"),
    touch_points: choice(TOUCH_POINTS) = typer.Option("charts", "--touch-points", help=TOUCH_POINTS_HELP),
    touch_mode: Optional[choice(TOUCH_MODES)] = typer.Option(
        None, "--touch-mode", help="grasp (`charts`) or poke (`charts_poke`, one chart per poke); default: the "
                                   "touches the diffusion was trained on (another one is refused)"),
    precision: choice(INFERENCE_PRECISIONS) = typer.Option(
        "fp32", "--precision", help="the networks' forward passes: fp32, or bf16 autocast (faster on CPUs with bf16 "
                                    "support; the DDIM update stays fp32)"),
    export_meshes: Annotated[Path | None, typer.Option(
        "--export-meshes", help="also write the reconstructions as meshes (and the given grasps' contact points / "
                                "charts) to this folder, as `t2s-data export` does")] = None,
    export_format: choice(MESH_FORMATS) = typer.Option("obj", "--export-format", help="with --export-meshes"),
    export_frame: choice(FRAMES) = typer.Option("canonical", "--export-frame", help="with --export-meshes"),
    version: bool = version_option(),
) -> None:
    """Reconstruct shapes from touches (and the view): DDIM latent sampling, VQ-VAE or fusion decoding."""
    from rich.markup import escape

    from t2s_data.export import ExportConfig, export
    from t2s_data.ui import console, progress_bar

    if export_meshes is not None:  # bad export options stop before the reconstruction, not after it
        ExportConfig(store="", out=export_meshes, format=export_format, frame=export_frame).validate()

    if threads > 0:
        torch.set_num_threads(threads)
    cfg = ReconstructConfig(store.expanduser().absolute(), diffusion.expanduser().absolute(),
                            out.expanduser().absolute(), fusion.expanduser().absolute() if fusion else None,
                            vqvae.expanduser().absolute() if vqvae else None, touches, actions, split, steps,
                            guidance, seed, batch_size, previews, limit, device, force, refine_steps, refine_lr,
                            refine_prior, touch_points, touch_mode, precision)
    import functools

    res = run(cfg, progress=functools.partial(progress_bar, "reconstruct"))
    console.print(f"{res.objects} objects reconstructed into [green]{res.out}[/] in {res.seconds:.1f} s; "
                  f"{res.failed} empty/failed" + (f"; previews {', '.join(str(p) for p in res.previews)}"
                                                  if res.previews else ""))
    console.print(f"score with: t2s-eval --metric cd --pred {res.out} --gt {cfg.store}")
    if export_meshes is not None:
        ex = export(ExportConfig(store=str(res.out), out=export_meshes.expanduser().absolute(), format=export_format,
                                 frame=export_frame))
        console.print(f"{len(ex.meshes)} meshes, {len(ex.clouds)} point clouds in [green]{escape(str(ex.out))}[/] "
                      f"({escape(export_frame)} frame); {len(ex.skipped)} skipped (empty/failed)")
    if res.failed:
        raise typer.Exit(1)


def main() -> None:
    app()
