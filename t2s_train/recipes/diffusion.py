"""Training recipe of the conditional latent diffusion (issue 6, Eq. 2): config, loop, checkpoints.

Steps of one iteration (PROTOCOLS.md "3D VQ-VAE and latent diffusion"):

1. a batch of latents z_0 (B, 3, 16, 16, 16) (the store's un-quantised `latent`, train split,
   multiplied by ``latent_scale`` = 1 / std of the train latents, as LDM's scale_factor) and their
   raw conditions (``StepBatchSampler``: the batch of a step depends only on (seed, step));
2. condition tokens c (B, L, d) from the mode's sources in ``CONDITIONS`` (T: touch charts → one
   token per chart, a random 1…max_grasps grasps per object; V: view tokens; TV: both, one
   modality zeroed with p = 0.5 per object, PROTOCOLS.md); for classifier-free guidance the whole
   sequence is replaced by the learned null sequence with p = ``p_uncond``; with ``conditioning``
   "hybrid" (LDM's concat + cross-attention) the same charts also give a spatial touch grid
   (models/touch_grid.py) concatenated to z_t, zeroed wherever the touch condition is dropped;
3. t ~ U{0, …, 999}, ε ~ N(0, I), z_t = √ᾱ_t z_0 + √(1 − ᾱ_t) ε (``DDIMScheduler.q_sample``);
4. L = ‖ε − ε_θ(z_t, t, c)‖² (eps-prediction, L2; paper Eq. 2), one Adam step
   (hybrid: ε_θ([z_t, grid(c)], t, c)).

All draws of steps 2–3 come from a generator seeded by (seed, step), so a resumed run repeats an
uninterrupted one exactly. The run folder holds ``config.json`` (``DiffusionTrainConfig``),
``step-000001000.ckpt`` (the model config, weights, optimiser, step) and ``metrics.csv``.

The model (``LatentDiffusion``, the condition sources, ``MODES``, ``build_model``) is
``t2s_train.models.latent_diffusion``, its dataset ``t2s_train.data.LatentDataset``; a run loads with
``t2s_train.runs.load_run`` and samples / decodes with ``t2s_train.inference.Touch2ShapePipeline``.
"""

from __future__ import annotations

import json
import logging
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from ..data import LatentDataset
from ..errors import CheckpointError, ConfigError, StoreError
from ..models.latent_diffusion import CONDITIONING, MODES, TOKEN_PRESETS, LatentDiffusion, build_model

log = logging.getLogger(__name__)

METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md, Touch2Shape training: diffusion 1M iterations, lr 1e-5, batch 12
    "paper": {"lr": 1e-5, "batch_size": 12, "steps": 1_000_000, "max_grasps": 10},
    # CPU, minutes: a 20× larger learning rate, batch 4
    "tiny": {"lr": 2e-4, "batch_size": 4, "steps": 400, "max_grasps": 5},
}


# ---------------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiffusionTrainConfig:
    """Everything that determines a diffusion training run (written to config.json)."""

    store: Path
    out: Path
    vqvae: Path
    mode: str = "T"
    preset: str = "tiny"
    unet: dict[str, Any] = field(default_factory=dict)  # UNet3DConfig overrides of the preset
    touch: dict[str, Any] = field(default_factory=dict)  # TouchTokenConfig (dim = the UNet's context_dim)
    view: dict[str, Any] = field(default_factory=dict)  # ViewTokenConfig
    schedule: dict[str, Any] = field(default_factory=dict)  # ScheduleConfig; {} = PROTOCOLS.md's
    steps: int = 400
    batch_size: int = 4
    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    seed: int = 0
    device: str = "auto"
    ckpt_every: int = 200
    log_every: int = 10
    p_uncond: float = 0.1  # condition dropout for classifier-free guidance
    p_modality: float = 0.5  # TV: one modality dropped with this probability (PROTOCOLS.md)
    max_grasps: int = 5
    min_grasps: int = 1
    deterministic: bool = True
    touch_encoder: Path | None = None  # `t2s-train contrastive` run whose touch encoder initialises the touch tokens
    conditioning: str = "crossattn"  # CONDITIONING: "hybrid" adds the spatial touch grid to the UNet input
    view_encoder: Path | None = None  # `t2s-train contrastive --modality view` run: initialises the view tokens

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, mode: str = "T",
                   **overrides) -> "DiffusionTrainConfig":
        from ..models.unet3d import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        unet = get_preset(preset, **(overrides.pop("unet", None) or {})).to_dict()
        touch = {**TOKEN_PRESETS[preset]["touch"], **(overrides.pop("touch", None) or {})}
        view = {**TOKEN_PRESETS[preset]["view"], **(overrides.pop("view", None) or {})}
        kw = {**DEFAULTS[preset], **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), vqvae=Path(vqvae), mode=mode, preset=preset, unet=unet,
                   touch=touch, view=view, **kw)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "max_grasps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.p_uncond < 1 or not 0 <= self.p_modality <= 1:
            raise ConfigError(f"p_uncond in [0, 1) and p_modality in [0, 1] expected, got {self.p_uncond}, "
                              f"{self.p_modality}")
        if not 0 <= self.min_grasps <= self.max_grasps:
            raise ConfigError(f"need 0 ≤ min_grasps ≤ max_grasps, got {self.min_grasps}, {self.max_grasps}")
        if self.conditioning not in CONDITIONING:
            raise ConfigError(f"--conditioning must be one of {', '.join(CONDITIONING)}, got {self.conditioning!r}")
        if self.conditioning == "hybrid" and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--conditioning hybrid needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.touch_encoder is not None and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--touch-encoder needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.view_encoder is not None and "view" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--view-encoder needs a view condition (--mode V or TV), got --mode {self.mode}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"], d["vqvae"], d["betas"] = str(self.store), str(self.out), str(self.vqvae), list(self.betas)
        d["touch_encoder"] = None if self.touch_encoder is None else str(self.touch_encoder)
        d["view_encoder"] = None if self.view_encoder is None else str(self.view_encoder)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DiffusionTrainConfig":
        kw = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        for k in ("store", "out", "vqvae"):
            kw[k] = Path(kw[k])
        if "betas" in kw:
            kw["betas"] = tuple(kw["betas"])
        for k in ("touch_encoder", "view_encoder"):
            if kw.get(k) is not None:
                kw[k] = Path(kw[k])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "DiffusionTrainConfig":
        p = Path(path)
        return cls.from_dict(json.loads((p / "config.json" if p.is_dir() else p).read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow, the device may change)."""
        d = self.to_dict()
        for k in ("steps", "device", "out", "store", "vqvae", "ckpt_every", "log_every"):
            d.pop(k)
        return d


# ---------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiffusionResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int


def step_generator(seed: int, step: int) -> torch.Generator:
    """The CPU generator of all random draws of optimiser step ``step`` (0-based)."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step + 7_919)


def diffusion_loss(model: LatentDiffusion, scheduler, batch: dict[str, Any], generator: torch.Generator,
                   p_uncond: float = 0.0, p_modality: float = 0.0, device="cpu") -> torch.Tensor:
    """Steps 2–4 of the module docstring on one batch; every draw from ``generator``."""
    z0 = batch["latent"].to(device) * model.latent_scale
    B = z0.shape[0]
    cond = {n: batch[n] for n in MODES[model.mode]}
    ctx = model.context(cond, train=True, generator=generator, p_modality=p_modality)
    drop = torch.rand(B, generator=generator) < p_uncond
    t = torch.randint(0, 1000 if scheduler is None else scheduler.T, (B,), generator=generator)
    eps = torch.randn(z0.shape, generator=generator).to(device=z0.device, dtype=z0.dtype)
    zt = scheduler.q_sample(z0, eps, t)
    pred = model(zt, t.to(device), ctx, drop.to(device))
    return torch.mean((pred - scheduler.training_target(z0, eps, t)) ** 2)


class _LossModule(nn.Module):
    """``diffusion_loss`` as a module, so that DistributedDataParallel can wrap one forward = one loss."""

    def __init__(self, model: LatentDiffusion, scheduler, p_uncond: float, p_modality: float, device):
        super().__init__()
        self.model, self.scheduler, self.p_uncond, self.p_modality, self.device = (model, scheduler, p_uncond,
                                                                                   p_modality, device)

    def forward(self, batch: dict[str, Any], generator: torch.Generator) -> torch.Tensor:
        return diffusion_loss(self.model, self.scheduler, batch, generator, self.p_uncond, self.p_modality, self.device)


def run(cfg: DiffusionTrainConfig, progress: Callable[[int], Any] | None = None) -> DiffusionResult:
    """Train (or resume) the diffusion model of ``cfg``; returns the last step's metrics.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size, gradients are averaged, rank 0 writes the run folder.
    """
    from .. import distributed as ddp
    from ..checkpoint import resolve_device

    cfg.validate()
    t_start = time.perf_counter()
    return ddp.launch(resolve_device(cfg.device), lambda dist_ctx, device: _train(cfg, progress, dist_ctx, device, t_start))


def _train(cfg: DiffusionTrainConfig, progress, dist_ctx, device: torch.device, t_start: float) -> DiffusionResult:
    from .. import distributed as ddp
    from ..checkpoint import (checkpoint_name, latest_checkpoint, load_checkpoint, metrics_io, open_run_folder,
                              save_checkpoint)
    from ..data import StepBatchSampler
    from ..diffusion import DDIMScheduler, ScheduleConfig
    from ..models.unet3d import parameter_count
    from ..runs import vqvae_for_latents

    ds = LatentDataset(cfg.store, "train", MODES[cfg.mode])
    if len(ds) == 0:
        raise StoreError(f"store {cfg.store} has no object in the train split with an ok latent"
                         f"{' and ' + ', '.join(MODES[cfg.mode]) + ' condition' if MODES[cfg.mode] else ''}; "
                         "see `t2s-data info`")
    vq_ckpt = vqvae_for_latents(cfg.vqvae, ds.latent_attrs)
    if "touch" in MODES[cfg.mode] and cfg.max_grasps > ds.info["actions"]:
        raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.info['actions']} actions")
    out = open_run_folder(cfg, write=dist_ctx.is_main)
    if len(ds) < dist_ctx.world_size:
        raise ConfigError(f"{len(ds)} training objects cannot be shared by {dist_ctx.world_size} data-parallel ranks")

    torch.manual_seed(cfg.seed)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    latest = latest_checkpoint(out)
    ck = load_checkpoint(latest) if latest is not None else None
    scale = float(ck["model"]["latent_scale"]) if ck else 1.0 / max(ds.latent_std(), 1e-8)
    model = build_model(cfg, ds.info, ds.latent_shape, scale).to(device)
    scheduler = DDIMScheduler(ScheduleConfig.from_dict(cfg.schedule))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
    step = 0
    if ck is not None:
        if ck.get("model_config") != model.model_config():
            raise CheckpointError(f"{latest} holds another model config than --out's config.json (e.g. another "
                                  "store's chart count); choose a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        log.info("resuming from %s (step %d)", latest, step)
    else:  # a new run: touch / view tokens start from the contrastive encoders (Eq. 3)
        from ..encoders import init_touch_encoder, init_view_encoder

        if cfg.touch_encoder is not None:
            init_touch_encoder(model, cfg.touch_encoder, ds.latent_shape, ds.info["fingers"],
                               ds.latent_attrs.get("checkpoint_sha256"))
        if cfg.view_encoder is not None:
            init_view_encoder(model, cfg.view_encoder, ds.latent_shape, ds.latent_attrs.get("checkpoint_sha256"))
    resumed_from = step
    rows: list[dict[str, Any]] = metrics_io(out / "metrics.csv", METRIC_COLUMNS, upto=step)
    sampler = StepBatchSampler(len(ds), cfg.batch_size * dist_ctx.world_size, cfg.seed, cfg.steps, start_step=step)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=ddp.ShardedBatches(sampler, dist_ctx), num_workers=0)
    loss_fn = ddp.wrap(_LossModule(model, scheduler, cfg.p_uncond, cfg.p_modality, device), dist_ctx, device)
    ck_path, last = latest, {}

    def checkpoint(s: int) -> Path:
        p = out / checkpoint_name(s)
        save_checkpoint(p, {"model_name": "diffusion", "model_config": model.model_config(),
                            "model": model.state_dict(), "optimizer": opt.state_dict(), "step": s,
                            "schedule": scheduler.config.to_dict(), "train_config": cfg.to_dict(),
                            "vqvae_checkpoint": str(vq_ckpt),
                            "latent_sha256": ds.latent_attrs.get("checkpoint_sha256"),
                            "latent_shape": list(ds.latent_shape), "touch_encoder": cfg.to_dict()["touch_encoder"],
                            "view_encoder": cfg.to_dict()["view_encoder"]})
        metrics_io(out / "metrics.csv", METRIC_COLUMNS, rows)
        return p

    model.train()
    with (progress(cfg.steps - step) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for batch in loader:
            gen = step_generator(ddp.rank_seed(cfg.seed, dist_ctx), step)
            loss = loss_fn(batch, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            last = {"step": step, "epoch": (step - 1) // sampler.per_epoch, "lr": cfg.lr,
                    "loss": ddp.mean(float(loss.detach()), dist_ctx, device)}
            if step % cfg.log_every == 0 or step == cfg.steps:
                rows.append({**{k: (repr(float(v)) if isinstance(v, float) else v) for k, v in last.items()},
                             "seconds": f"{time.perf_counter() - t_start:.2f}"})
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                if dist_ctx.is_main:
                    ck_path = checkpoint(step)
                ddp.barrier(dist_ctx)
                ck_path = out / checkpoint_name(step)
            advance(1)
    ddp.check_in_sync(model, dist_ctx, device)
    if ck_path is None:
        raise CheckpointError(f"no checkpoint was written to {out}")
    if step == resumed_from and rows:
        last = {k: float(v) for k, v in rows[-1].items() if v not in ("", None) and k != "seconds"}
    return DiffusionResult(out, step, resumed_from, ck_path, last, time.perf_counter() - t_start,
                           parameter_count(model))
