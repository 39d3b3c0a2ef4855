"""Training recipe of the touch-shape fusion decoder (issue 6, paper Eq. 4): config, loop, checkpoints, resume.

Steps of one iteration (``t2s_train.models.fusion``):

1. a batch of train objects with an ok latent, T-SDF and grasps (``StepBatchSampler``); per object
   a random 1…max_grasps grasps are kept and the contact points of their valid touches
   (`touch/grasp/points` where `touch/grasp/status` = 2, canonical) are voxelised onto the T-SDF grid;
2. the input latent: the object's encoded latent, or with ``latent_mix`` > 0 the mix
   (1 − α) z + α z_o with another train object's latent z_o, α ~ U(0, latent_mix) (``mix_latents``);
3. T-SDF = FusionDecoder(latent, occupancy) (the latent snapped to the codebook, as the VQ-VAE
   decodes); L = mean of w · |T-SDF − GT| (canonical units) with w = 1 + ``touch_weight`` within
   ``touch_band`` voxels of a touch point, else 1; one Adam step on the whole decoder, the voxel
   encoder and the λ's.

The decoder starts as a copy of the VQ-VAE's with λ = 0, i.e. exactly the VQ-VAE's output. At
reconstruction time it decodes *sampled* latents, wrong away from the touches; trained on the
objects' own latents it reproduces them without the touches and its touch branch stays unused
(docs/models.md), hence the mixing (default 1.0) and the weighting (default 20).
Validation: L1 of the fusion decoder and of the plain VQ-VAE decoder on the val split with the
first max_grasps grasps. The run folder holds ``config.json``, ``step-*.ckpt`` (``model_name:
"fusion"``) and ``metrics.csv``; ``t2s_train.runs.load_run`` loads it, ``FusionDataset`` and the touch
point readers are ``t2s_train.data``'s.
"""

from __future__ import annotations

import json
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..data import TOUCH_MODE, FusionDataset
from ..errors import CheckpointError, ConfigError, StoreError
from ..runs import check_latent_compat, load_run, vqvae_for_latents

MODEL_NAME = "fusion"
METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "lambda", "val_l1", "val_l1_vqvae", "val_near_touch",
                  "val_near_none", "seconds"]
DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md, Touch2Shape training: fusion 250k iterations, lr 1e-4, batch 8
    # (+ ours: inputs mixed with other objects' latents, L1 weighted near the touches; docs/models.md)
    "paper": {"lr": 1e-4, "batch_size": 8, "steps": 250_000, "max_grasps": 10, "val_every": 5000,
              "fusion": {"width": 16}, "latent_mix": 1.0, "touch_weight": 20.0},
    # CPU, minutes (300 steps: 150 did not yet use the touches, docs/models.md)
    "tiny": {"lr": 1e-3, "batch_size": 2, "steps": 300, "max_grasps": 5, "val_every": 100, "fusion": {"width": 8},
             "lambda_lr": 5e-2, "latent_mix": 1.0, "touch_weight": 20.0},
}


@dataclass(frozen=True)
class FusionTrainConfig:
    store: Path
    out: Path
    vqvae: Path
    preset: str = "tiny"
    fusion: dict[str, Any] = field(default_factory=dict)  # FusionConfig
    steps: int = 300
    batch_size: int = 2
    lr: float = 1e-3
    lambda_lr: float | None = None  # Adam learning rate of the λ's (None = lr): λ starts at 0 and moves ~lr per step
    seed: int = 0
    device: str = "auto"
    ckpt_every: int = 100
    val_every: int = 100
    log_every: int = 5
    max_grasps: int = 5
    min_grasps: int = 1
    latent_mix: float = 0.0  # max weight α of another train object's latent mixed into the input (0: clean latents)
    touch_weight: float = 0.0  # L1 weight 1 + this for voxels within touch_band voxels of a touch point
    touch_band: int = 2

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, **overrides) -> "FusionTrainConfig":
        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        d = dict(DEFAULTS[preset])
        fusion = {**d.pop("fusion"), **(overrides.pop("fusion", None) or {})}
        kw = {**d, **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), vqvae=Path(vqvae), preset=preset, fusion=fusion, **kw)

    def validate(self) -> None:
        for name in ("steps", "batch_size", "ckpt_every", "val_every", "log_every", "max_grasps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.min_grasps <= self.max_grasps:
            raise ConfigError(f"need 0 ≤ min_grasps ≤ max_grasps, got {self.min_grasps}, {self.max_grasps}")
        if not 0 <= self.latent_mix <= 1:
            raise ConfigError(f"--latent-mix must be in [0, 1], got {self.latent_mix}")
        if self.touch_weight < 0 or self.touch_band < 0:
            raise ConfigError(f"touch_weight and touch_band must be ≥ 0, got {self.touch_weight}, {self.touch_band}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"], d["vqvae"] = str(self.store), str(self.out), str(self.vqvae)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FusionTrainConfig":
        kw = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        for k in ("store", "out", "vqvae"):
            kw[k] = Path(kw[k])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "FusionTrainConfig":
        p = Path(path)
        return cls.from_dict(json.loads((p / "config.json" if p.is_dir() else p).read_text()))

    def identity(self) -> dict[str, Any]:
        d = self.to_dict()
        for k in ("steps", "device", "out", "store", "vqvae", "ckpt_every", "val_every", "log_every"):
            d.pop(k)
        return d


@dataclass(frozen=True)
class FusionResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int


def occupancy_batch(points: torch.Tensor, status: torch.Tensor, actions: list[Sequence[int]], resolution: int,
                    origin, voxel: float) -> torch.Tensor:
    """Per object the union of the valid touches' points of its actions, voxelised → (B, 1, R, R, R)."""
    from ..models.fusion import voxelize_points

    occ = []
    for b, acts in enumerate(actions):
        a = np.asarray(list(acts), np.int64)
        p = points[b].numpy()[a][status[b].numpy()[a] == 2].reshape(-1, 3) if len(a) else np.zeros((0, 3))
        occ.append(voxelize_points(p, resolution, origin, voxel))
    return torch.from_numpy(np.stack(occ))[:, None]


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step + 15_485_863)


def mix_latents(ds: FusionDataset, batch: dict[str, Any], mix: float, generator: torch.Generator) -> torch.Tensor:
    """Input latents (1 − α) z_b + α z_o: z_o another train object's latent, α ~ U(0, mix) per row.

    At reconstruction time the decoder gets a *sampled* latent, not the object's own: a shape that
    is wrong away from the touches (docs/models.md "Touch-shape fusion"). Trained on clean latents
    the decoder already outputs the target and has no reason to use the touch branch; with mixed
    inputs the touches are the only evidence of where the true surface is.
    """
    z = batch["latent"]
    B, n = z.shape[0], len(ds)
    alpha = torch.rand(B, generator=generator) * mix
    if n < 2:
        return z
    own = batch["index"].tolist()
    other = []
    for b in range(B):
        j = int(torch.randint(0, n - 1, (1,), generator=generator))  # any position but the object's own
        j += int(j >= int(np.searchsorted(ds.indices, int(own[b]))))
        other.append(torch.from_numpy(np.asarray(ds.group()["latent"][int(ds.indices[j])], np.float32)))
    zo = torch.stack(other).to(z.dtype)
    a = alpha.to(z.dtype)[:, None, None, None, None]
    return (1 - a) * z + a * zo


@torch.no_grad()
def evaluate(model, vqvae, ds: FusionDataset, max_grasps: int, device, band: int = 2) -> dict[str, float]:
    """Validation over ``ds`` with the first max_grasps grasps of each object.

    val_l1 / val_l1_vqvae: L1 of the fusion / the plain VQ-VAE decoder on the object's own latent.
    val_near_touch / val_near_none: L1 within ``band`` voxels of the touch points when the decoder is
    given *another* val object's latent (the next one), with the object's touches / with none — what
    a reconstruction from a wrong sample gains from the touch branch.
    """
    keys = ("val_l1", "val_l1_vqvae", "val_near_touch", "val_near_none")
    if len(ds) == 0:
        return {k: float("nan") for k in keys}
    model.eval()
    out: dict[str, list[float]] = {k: [] for k in keys}
    for i in range(len(ds)):
        it = ds[i]
        occ = occupancy_batch(it["points"][None], it["status"][None], [range(max_grasps)], ds.resolution,
                              ds.origin, ds.voxel).to(device)
        z = it["latent"][None].to(device)
        out["val_l1"].append(float((model(z, occ)[0, 0].cpu() - it["sdf"]).abs().mean()))
        out["val_l1_vqvae"].append(float((vqvae.decode(z)[0, 0].cpu() - it["sdf"]).abs().mean()))
        if len(ds) > 1:
            zo = ds[(i + 1) % len(ds)]["latent"][None].to(device)
            near = F.max_pool3d(occ, 2 * band + 1, stride=1, padding=band)[0, 0].cpu() > 0
            if near.any():
                for k, o in (("val_near_touch", occ), ("val_near_none", torch.zeros_like(occ))):
                    out[k].append(float((model(zo, o)[0, 0].cpu() - it["sdf"])[near].abs().mean()))
    model.train()
    return {k: float(np.mean(v)) if v else float("nan") for k, v in out.items()}


def run(cfg: FusionTrainConfig, progress: Callable[[int], Any] | None = None) -> FusionResult:
    """Train (or resume) the fusion decoder of ``cfg``.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size objects, rank 0 validates and writes the run folder.
    """
    from .. import distributed as ddp
    from ..checkpoint import resolve_device

    cfg.validate()
    t0 = time.perf_counter()
    return ddp.launch(resolve_device(cfg.device), lambda dist_ctx, device: _train(cfg, progress, dist_ctx, device, t0))


def _train(cfg: FusionTrainConfig, progress, dist_ctx, device, t0: float) -> FusionResult:
    from .. import distributed as ddp
    from ..checkpoint import (checkpoint_name, latest_checkpoint, load_checkpoint, metrics_io, open_run_folder,
                              save_checkpoint)
    from ..data import StepBatchSampler
    from ..models.fusion import FusionConfig, FusionDecoder

    ds, val = FusionDataset(cfg.store, "train"), FusionDataset(cfg.store, "val")
    if len(ds) == 0:
        raise StoreError(f"store {cfg.store} has no train object with an ok latent, T-SDF and grasps; see "
                         "`t2s-data info`")
    if cfg.max_grasps > ds.actions:
        raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.actions} actions")
    vq_run = load_run(vqvae_for_latents(cfg.vqvae, ds.latent_attrs), device, kind="vqvae")
    vqvae, vq_ckpt = vq_run.model, vq_run.path
    check_latent_compat(vqvae.config, ds.latent_shape, cfg.store)
    if vqvae.config.resolution != ds.resolution:
        raise CheckpointError(f"the VQ-VAE decodes {vqvae.config.resolution}³, the store's T-SDFs are "
                              f"{ds.resolution}³")
    out = open_run_folder(cfg, write=dist_ctx.is_main)
    if len(ds) < dist_ctx.world_size:
        raise ConfigError(f"{len(ds)} training objects cannot be shared by {dist_ctx.world_size} data-parallel ranks")

    torch.manual_seed(cfg.seed)
    model = FusionDecoder.from_vqvae(vqvae, FusionConfig.from_dict(cfg.fusion)).to(device)
    lams = [f.lam for f in model.fuse]
    rest = [p for p in model.parameters() if all(p is not q for q in lams)]
    opt = torch.optim.Adam([{"params": rest}, {"params": lams, "lr": cfg.lambda_lr or cfg.lr}], lr=cfg.lr)
    latest = latest_checkpoint(out)
    step = 0
    if latest is not None:
        ck = load_checkpoint(latest)
        if ck.get("model_config") != model.model_config():
            raise CheckpointError(f"{latest} holds another model config (another VQ-VAE?); choose a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
    resumed_from = step
    rows = metrics_io(out / "metrics.csv", METRIC_COLUMNS, upto=step)
    sampler = StepBatchSampler(len(ds), cfg.batch_size * dist_ctx.world_size, cfg.seed, cfg.steps, start_step=step)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=ddp.ShardedBatches(sampler, dist_ctx), num_workers=0)
    net = ddp.wrap(model, dist_ctx, device)
    ck_path, last = latest, {}

    def checkpoint(s: int) -> Path:
        p = out / checkpoint_name(s)
        save_checkpoint(p, {"model_name": MODEL_NAME, "model_config": model.model_config(),
                            "model": model.state_dict(), "optimizer": opt.state_dict(), "step": s,
                            "train_config": cfg.to_dict(), "vqvae_checkpoint": str(vq_ckpt),
                            "latent_sha256": ds.latent_attrs.get("checkpoint_sha256"),
                            "latent_shape": list(ds.latent_shape), "touch_mode": TOUCH_MODE})
        metrics_io(out / "metrics.csv", METRIC_COLUMNS, rows)
        return p

    model.train()
    with (progress(cfg.steps - step) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for batch in loader:
            gen = step_generator(ddp.rank_seed(cfg.seed, dist_ctx), step)
            B = batch["latent"].shape[0]
            counts = torch.randint(cfg.min_grasps, cfg.max_grasps + 1, (B,), generator=gen)
            acts = [torch.randperm(ds.actions, generator=gen)[: int(c)].tolist() for c in counts]
            occ = occupancy_batch(batch["points"], batch["status"], acts, ds.resolution, ds.origin, ds.voxel)
            z = mix_latents(ds, batch, cfg.latent_mix, gen) if cfg.latent_mix > 0 else batch["latent"]
            pred = net(z.to(device), occ.to(device))[:, 0]
            err = (pred - batch["sdf"].to(device)).abs()
            if cfg.touch_weight > 0:  # voxels near the touches: where the touch branch has something to say
                near = F.max_pool3d(occ.to(device), 2 * cfg.touch_band + 1, stride=1, padding=cfg.touch_band)[:, 0]
                err = err * (1 + cfg.touch_weight * near)
            loss = err.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            last = {"step": step, "epoch": (step - 1) // sampler.per_epoch, "lr": cfg.lr,
                    "loss": ddp.mean(float(loss.detach()), dist_ctx, device), "lambda": float(np.mean(model.lambdas))}
            if (step % cfg.val_every == 0 or step == cfg.steps) and dist_ctx.is_main:
                last.update(evaluate(model, vqvae, val, cfg.max_grasps, device, cfg.touch_band))
            if step % cfg.log_every == 0 or step == cfg.steps or "val_l1" in last:
                rows.append({**{k: (repr(float(v)) if isinstance(v, float) else v) for k, v in last.items()},
                             "seconds": f"{time.perf_counter() - t0:.2f}"})
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                if dist_ctx.is_main:
                    checkpoint(step)
                ddp.barrier(dist_ctx)
                ck_path = out / checkpoint_name(step)
            advance(1)
    ddp.check_in_sync(model, dist_ctx, device)
    if ck_path is None:
        raise CheckpointError(f"no checkpoint was written to {out}")
    if step == resumed_from and rows:
        last = {k: float(v) for k, v in rows[-1].items() if v not in ("", None) and k != "seconds"}
    return FusionResult(out, step, resumed_from, ck_path, last, time.perf_counter() - t0,
                        sum(p.numel() for p in model.parameters()))
