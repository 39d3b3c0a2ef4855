"""`t2s-reconstruct`: touches (and view) of a store's objects → sampled latent → T-SDF, in a reconstruction store.

Per object of ``split`` (issue 6, "Reconstruction"):

1. the condition of the diffusion's mode from the first ``touches`` grasps (actions 0…n−1, or
   spread over the 50 actions with ``actions="spread"``): touch charts (`charts`), view (`view/rgb`);
2. a latent sampled by DDIM (``steps``, η = 0) with classifier-free guidance ``guidance``
   (``t2s_train.recipes.diffusion.sample``), seeded per object;
3. decoded by the VQ-VAE the diffusion was trained with, or by the fusion decoder (Eq. 4) with the
   union of the same grasps' valid touch points voxelised;
4. written to the reconstruction store of docs/stores.md (`ids`, `sdf`, `status/reconstruct`,
   `errors/reconstruct`, `actions`); a T-SDF without a zero crossing (empty mesh) is kept with
   status 2 and its reason, not dropped. PNG previews of the first objects go next to the store.

`t2s-eval --metric cd --pred OUT --gt STORE` scores the result.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch
import typer

from ._cli_util import guarded
from .errors import CheckpointError, ConfigError, StoreError

ACTION_CHOICES = ("first", "spread")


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

    def validate(self) -> None:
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
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class ReconstructResult:
    out: Path
    objects: int
    failed: int
    seconds: float
    previews: list[Path]


def chosen_actions(n: int, total: int, how: str = "first") -> list[int]:
    """The n actions used: 0…n−1 ("first") or round(i · total / n) ("spread", the Even policy without offset)."""
    if n > total:
        raise ConfigError(f"--touches {n} exceeds the store's {total} actions")
    if how == "first":
        return list(range(n))
    return sorted({int(round(i * total / n)) % total for i in range(n)}) if n else []


def sample_sdf(sdf: torch.Tensor, points: torch.Tensor, grid_origin, voxel_size: float) -> torch.Tensor:
    """Trilinear T-SDF values (B, P) at canonical points (B, P, 3) of grids sdf (B, R, R, R) (index order xyz).

    Node (i, j, k) sits at origin + (i, j, k) · voxel_size; points outside the grid take the border value.
    Differentiable in ``sdf`` (``F.grid_sample``, align_corners=True).
    """
    import torch.nn.functional as F

    R = sdf.shape[-1]
    o = torch.as_tensor(np.asarray(grid_origin, np.float32), device=points.device, dtype=points.dtype)
    u = (points - o) / (float(voxel_size) * (R - 1)) * 2 - 1  # [-1, 1] per axis (x, y, z)
    grid = u.flip(-1)[:, :, None, None, :]  # grid_sample's last dim is (W, H, D) = (z, y, x)
    return F.grid_sample(sdf[:, None], grid.to(sdf.dtype), mode="bilinear", padding_mode="border",
                         align_corners=True)[:, 0, :, 0, 0]


def decode_with(decoder, z: torch.Tensor, occupancy: torch.Tensor | None = None, quantize: bool = True
                ) -> torch.Tensor:
    """T-SDF (B, R, R, R) of latents z through a VQ-VAE (``decode``) or a FusionDecoder (with ``occupancy``)."""
    from .models.fusion import FusionDecoder

    if isinstance(decoder, FusionDecoder):
        if occupancy is None:
            R = decoder.vq_config.resolution
            occupancy = torch.zeros((z.shape[0], 1, R, R, R), dtype=z.dtype, device=z.device)
        return decoder(z, occupancy, quantize=quantize)[:, 0]
    return decoder.decode(z, quantize=quantize)[:, 0]


def load_matching_fusion(fusion: Path, vqvae, vq_path, diffusion: Path, diffusion_payload: dict[str, Any],
                         device):
    """A `t2s-train fusion` decoder that can decode the diffusion's samples (same VQ-VAE, same latents), eval mode."""
    from .recipes.fusion import load_fusion

    model, fpay = load_fusion(fusion, device)
    if model.vq_config != vqvae.config:
        raise CheckpointError(f"--fusion {fusion} was fine-tuned from another VQ-VAE (config differs from {vq_path}'s)")
    want = diffusion_payload.get("latent_sha256")
    if fpay.get("latent_sha256") and want and fpay["latent_sha256"] != want:
        raise CheckpointError(f"--fusion {fusion} and --diffusion {diffusion} were trained on latents of different "
                              "VQ-VAE checkpoints")
    return model


def refine_latent(decoder, z: torch.Tensor, points: Sequence[Any], grid_origin=(-1.0, -1.0, -1.0),
                  voxel_size: float | None = None, steps: int = 20, lr: float = 0.05, prior: float = 1.0,
                  occupancy: torch.Tensor | None = None, max_points: int = 4096, seed: int = 0) -> torch.Tensor:
    """Touch-consistency refinement of sampled latents (our extension beyond the paper; docs/models.md).

    z (B, C, r, r, r) in the VQ-VAE's latent units; points: per row the observed touch points (P_b, 3),
    canonical frame (rows with none are returned unchanged). ``steps`` Adam steps (lr ``lr``) on z minimise

        z = z_s + σ_s u,   L(u) = mean_p |SDF_z(p)| / τ  +  prior · mean(u²)

    over u (starting at 0), with SDF_z the decoded T-SDF (trilinear at p), τ = one voxel, z_s the sampled
    latent and σ_s its standard deviation (so ``lr`` is a step in units of σ_s): the touched
    points are on the surface (DeepSDF / TouchSDF-style latent optimisation, here with the sample as
    the prior instead of a zero-mean code). The codebook snap is a straight-through estimator
    (z + (q(z) − z) detached), so the refined latent still decodes through the quantiser. ``decoder``
    is a VQ-VAE or a FusionDecoder (then ``occupancy`` (B, 1, R, R, R) is its touch voxels). Each row
    uses at most ``max_points`` points (a seeded random subset). Returns the refined z (detached).
    """
    from .models.fusion import FusionDecoder

    if steps <= 0 or not any(len(p) for p in points):
        return z.detach()
    p0 = next(decoder.parameters())
    dev, dt = p0.device, p0.dtype
    quant = decoder.quantize
    R = decoder.vq_config.resolution if isinstance(decoder, FusionDecoder) else decoder.config.resolution
    h = 2.0 / (R - 1) if voxel_size is None else float(voxel_size)
    rng = np.random.default_rng(seed)
    rows = [b for b, p in enumerate(points) if len(p)]  # only rows with touches are optimised
    n = max(1, min(max_points, max(len(points[b]) for b in rows)))
    pts = np.zeros((len(rows), n, 3), np.float32)
    w = np.zeros((len(rows), n), np.float32)
    for k, b in enumerate(rows):
        p = np.asarray(points[b], np.float32).reshape(-1, 3)
        if len(p) > n:
            p = p[rng.choice(len(p), n, replace=False)]
        pts[k, : len(p)], w[k, : len(p)] = p, 1.0 / len(p)
    pts_t, w_t = torch.from_numpy(pts).to(dev, dt), torch.from_numpy(w).to(dev, dt)
    sel = torch.as_tensor(rows, device=z.device)
    z0 = z.detach()[sel].to(dev, dt)
    sigma = z0.flatten(1).std(1).clamp(min=1e-6)[:, None, None, None, None]
    u = torch.zeros_like(z0, requires_grad=True)  # z = z_s + σ u: lr and the prior are in units of the sample's std
    opt = torch.optim.Adam([u], lr=lr)
    occ = None if occupancy is None else occupancy[sel.to(occupancy.device)].to(dev, dt)
    req = [q.requires_grad for q in decoder.parameters()]
    for q in decoder.parameters():
        q.requires_grad_(False)
    try:
        with torch.enable_grad():
            for _ in range(int(steps)):
                zr = z0 + sigma * u
                zq = zr + (quant.lookup(quant.codes(zr)) - zr).detach()
                sdf = decode_with(decoder, zq, occ, quantize=False)
                surf = (sample_sdf(sdf, pts_t, grid_origin, h).abs() * w_t).sum(1) / h
                prox = (u ** 2).flatten(1).mean(1)
                loss = (surf + prior * prox).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
    finally:
        for q, r_ in zip(decoder.parameters(), req):
            q.requires_grad_(r_)
    out = z.detach().clone()
    out[sel] = (z0 + sigma * u).detach().to(out.device, out.dtype)
    return out


def _touch_fingers(model_config: dict[str, Any]) -> int | None:
    """Charts per grasp the diffusion's touch tokens were sized for (its null sequence length)."""
    from .models.view_tokens import ViewTokenConfig

    if "touch" not in model_config["encoders"]:
        return None
    L = int(model_config["unet"]["null_tokens"])
    if "view" in model_config["encoders"]:
        L -= ViewTokenConfig.from_dict(model_config["encoders"]["view"]).tokens
    return L // int(model_config["token_cfg"]["max_grasps"])


def run(cfg: ReconstructConfig, progress: Callable[[int], Any] | None = None) -> ReconstructResult:
    from contextlib import nullcontext

    from t2s_data.store import OK, open_store

    from .checkpoint import load_vqvae, resolve_device
    from .data import split_mask
    from .recipes.diffusion import MODES, load_diffusion, sample, touch_condition
    from .recipes.fusion import check_latent_compat, grid_of, require_touch_points, touch_points

    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)
    if out.exists() and not cfg.force:
        raise ConfigError(f"--out {out} exists; choose another path or pass --force to overwrite it")
    device = resolve_device(cfg.device)
    g = open_store(cfg.store, "r")
    if "sdf" not in g or "status/sdf" not in g:
        raise StoreError(f"store {cfg.store} has no T-SDFs; run `t2s-data sdf --store {cfg.store}` first")
    model, sched, dpay = load_diffusion(cfg.diffusion, device)
    mode, mcfg = model.mode, dpay["model_config"]
    sources = MODES[mode]
    max_grasps = int(mcfg["token_cfg"]["max_grasps"])
    vq_path = cfg.vqvae or Path(dpay.get("vqvae_checkpoint", ""))
    if not vq_path or not Path(vq_path).exists():
        raise CheckpointError(f"the diffusion's VQ-VAE checkpoint {vq_path or '?'} does not exist; give the run "
                              "that encoded its latents with --vqvae")
    vqvae, _, vq_path = load_vqvae(vq_path, device)
    ucfg = model.unet.config
    lat_shape = tuple(dpay.get("latent_shape") or (ucfg.out_channels,) + (ucfg.latent_size,) * 3)
    check_latent_compat(vqvae.config, lat_shape, cfg.store)
    origin, voxel, R = grid_of(g)
    if vqvae.config.resolution != R:
        raise CheckpointError(f"the VQ-VAE decodes {vqvae.config.resolution}³, store {cfg.store} holds {R}³ T-SDFs")
    fusion = None
    if cfg.fusion is not None:
        fusion = load_matching_fusion(cfg.fusion, vqvae, vq_path, cfg.diffusion, dpay, device)
        require_touch_points(g, cfg.store)
    if cfg.refine_steps > 0:
        require_touch_points(g, cfg.store)
    if "touch" in sources:
        if "charts" not in g:
            raise StoreError(f"mode {mode} needs `charts` but store {cfg.store} has none; run "
                             f"`t2s-data charts --store {cfg.store} --checkpoint RUN` first")
        if cfg.touches > max_grasps:
            raise ConfigError(f"--touches {cfg.touches}: the diffusion was trained with at most {max_grasps} grasps")
        want_f, have_f = _touch_fingers(mcfg), int(g["charts"].shape[2])
        if want_f != have_f:
            raise CheckpointError(f"the diffusion's touch tokens expect {want_f} charts per grasp, store "
                                  f"{cfg.store} has {have_f}")
    if "view" in sources and "view/rgb" not in g:
        raise StoreError(f"mode {mode} needs `view/rgb` but store {cfg.store} has none; run "
                         f"`t2s-data render-view --store {cfg.store}` first")
    n_actions = int(g["charts"].shape[1]) if "charts" in g else int(g["touch/grasp/status"].shape[1]) \
        if "touch/grasp/status" in g else 0
    acts = chosen_actions(cfg.touches, n_actions, cfg.actions)

    ids_all = [str(x) for x in g["ids"][:]]
    sel = split_mask(g["split"][:], cfg.split)
    sel &= g["status/sdf"][:] == OK
    for s, st in (("touch", "charts"), ("view", "view")):
        if s in sources and f"status/{st}" in g:
            sel &= g[f"status/{st}"][:] == OK
    idx = np.flatnonzero(sel)[: cfg.limit]
    if not len(idx):
        raise StoreError(f"store {cfg.store} has no ok object in split {cfg.split!r} with the mode's conditions")

    import zarr

    M = len(idx)
    root = zarr.open_group(str(out), mode="w")
    root.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "gt_store": str(cfg.store),
                       "method": f"touch2shape-{mode}" + ("+fusion" if fusion is not None else "")
                       + (f"+refine{cfg.refine_steps}" if cfg.refine_steps > 0 else ""),
                       "settings": {**cfg.to_dict(), "mode": mode, "actions_used": acts,
                                    "vqvae": str(vq_path)}})
    ids_arr = root.create_array("ids", shape=(M,), dtype=str, chunks=(M,), dimension_names=["object"], fill_value="")
    ids_arr[:] = np.asarray([ids_all[i] for i in idx], dtype=object)
    sdf_arr = root.create_array("sdf", shape=(M, R, R, R), dtype="float32", chunks=(1, R, R, R),
                                dimension_names=["object", "x", "y", "z"])
    sdf_arr.attrs.update({"grid_origin": [float(x) for x in origin], "voxel_size": voxel, "units": "canonical",
                          "sign": "negative_inside", "index_order": "xyz"})
    act_arr = root.create_array("actions", shape=(M, max(len(acts), 1)), dtype="int32", chunks=(M, max(len(acts), 1)),
                                fill_value=-1)
    if acts:
        act_arr[:] = np.tile(np.asarray(acts, np.int32), (M, 1))
    status = np.zeros(M, np.uint8)
    errors = [""] * M
    previews: list[Path] = []
    with (progress(M) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for b0 in range(0, M, cfg.batch_size):
            rows = list(range(b0, min(M, b0 + cfg.batch_size)))
            cond: dict[str, Any] = {}
            if "touch" in sources:
                cond["touch"] = np.stack([touch_condition(g["charts"][int(idx[r])], acts, max_grasps) for r in rows])
            if "view" in sources:
                cond["view"] = np.stack([np.asarray(g["view/rgb"][int(idx[r])]) for r in rows])
            z = sample(model, sched, cond, steps=cfg.steps, guidance=cfg.guidance,
                       seed=cfg.seed * 1_000_003 + int(idx[rows[0]]))
            need_pts = fusion is not None or (cfg.refine_steps > 0 and acts)
            pts = [touch_points(g, int(idx[r]), acts) for r in rows] if need_pts else None
            occ = None
            if fusion is not None:
                from .models.fusion import voxelize_points

                occ = torch.from_numpy(np.stack([voxelize_points(p, R, origin, voxel) for p in pts]))[:, None]
                occ = occ.to(device)
            dec = fusion if fusion is not None else vqvae
            if cfg.refine_steps > 0 and acts:
                z = refine_latent(dec, z.to(device), pts, origin, voxel, steps=cfg.refine_steps, lr=cfg.refine_lr,
                                  prior=cfg.refine_prior, occupancy=occ, seed=cfg.seed + int(idx[rows[0]]))
            with torch.no_grad():
                sdf = decode_with(dec, z.to(device), occ).float().cpu().numpy()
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
                                             f"{ids_all[idx[r]]}: {mode}, {len(acts)} grasps"
                                             + (" + fusion" if fusion is not None else "")
                                             + (" + refined" if cfg.refine_steps > 0 and acts else "")))
                advance(1)
    root.create_array("status/reconstruct", shape=(M,), dtype="uint8", chunks=(M,), dimension_names=["object"],
                      attributes={"codes": {"1": "ok", "2": "failed"}})[:] = status
    root.create_array("errors/reconstruct", shape=(M,), dtype=str, chunks=(M,), dimension_names=["object"],
                      fill_value="")[:] = np.asarray(errors, dtype=object)
    return ReconstructResult(out, M, int((status != 1).sum()), time.perf_counter() - t0, previews)


def _preview(sdf: np.ndarray, gt: np.ndarray, origin, voxel: float, path: Path, title: str) -> Path:
    """T-SDF slices + mesh of the reconstruction, the ground truth's marching-cubes mesh as the fourth panel."""
    from t2s_data.preview import marching_cubes_mesh, render_sdf_preview

    try:
        mesh = marching_cubes_mesh(gt, origin, voxel)
    except ValueError:
        mesh = None
    return render_sdf_preview(sdf, origin, voxel, 0.2, path, title=title + " (4th panel: ground truth)", mesh=mesh)


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
@guarded
def reconstruct(
    store: Path = typer.Option(..., "--store", "-s", help="t2s store with T-SDFs and the mode's conditions"),
    diffusion: Path = typer.Option(..., "--diffusion", help="t2s-train diffusion run (or .ckpt)"),
    out: Path = typer.Option(..., "--out", "-o", help="reconstruction store to write (docs/stores.md); PNGs beside it"),
    fusion: Optional[Path] = typer.Option(None, "--fusion", help="t2s-train fusion run: decode with touch fusion"),
    vqvae: Optional[Path] = typer.Option(None, "--vqvae", help="VQ-VAE run (default: the one the diffusion names)"),
    touches: int = typer.Option(5, "--touches", "-n", help="grasps given per object"),
    actions: str = typer.Option("first", "--actions", help="first (actions 0…n−1) or spread (round(i·50/n))"),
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
) -> None:
    """Reconstruct shapes from touches (and the view): DDIM latent sampling, VQ-VAE or fusion decoding."""
    from t2s_data.ui import console, progress_bar

    if threads > 0:
        torch.set_num_threads(threads)
    cfg = ReconstructConfig(store.expanduser().absolute(), diffusion.expanduser().absolute(),
                            out.expanduser().absolute(), fusion.expanduser().absolute() if fusion else None,
                            vqvae.expanduser().absolute() if vqvae else None, touches, actions, split, steps,
                            guidance, seed, batch_size, previews, limit, device, force, refine_steps, refine_lr,
                            refine_prior)
    import functools

    res = run(cfg, progress=functools.partial(progress_bar, "reconstruct"))
    console.print(f"{res.objects} objects reconstructed into [green]{res.out}[/] in {res.seconds:.1f} s; "
                  f"{res.failed} empty/failed" + (f"; previews {', '.join(str(p) for p in res.previews)}"
                                                  if res.previews else ""))
    console.print(f"score with: t2s-eval --metric cd --pred {res.out} --gt {cfg.store}")
    if res.failed:
        raise typer.Exit(1)


def main() -> None:
    app()
