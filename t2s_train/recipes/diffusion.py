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
   (hybrid: ε_θ([z_t, grid(c)], t, c)); with the ``tiny`` preset's schedule the target is
   v = √ᾱ_t ε − √(1 − ᾱ_t) z_0 on a zero-terminal-SNR schedule (``DDIMScheduler.training_target``).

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
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from ..data import LatentDataset, check_touch_mode
from ..errors import CheckpointError, ConfigError, StoreError
from ..models.latent_diffusion import (CONDITIONING, MODES, TOKEN_PRESETS, TOUCH_MODES, LatentDiffusion,
                                       build_model, condition_source)
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md, Touch2Shape training: diffusion 1M iterations, lr 1e-5, batch 12
    "paper": {"lr": 1e-5, "batch_size": 12, "steps": 1_000_000, "max_grasps": 10},
    # CPU, minutes: a 20× larger learning rate, batch 4; v-prediction on a zero-terminal-SNR schedule
    # with trailing DDIM timesteps (docs/models.md, "Making the diffusion use its condition")
    "tiny": {"lr": 2e-4, "batch_size": 4, "steps": 400, "max_grasps": 5,
             "schedule": {"prediction": "v", "zero_terminal_snr": True, "timestep_spacing": "trailing"}},
}


# ---------------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiffusionTrainConfig(TrainingOptions):
    """Everything that determines a diffusion training run (written to config.json); precision, EMA,
    the learning-rate schedule, … are the Trainer's options (``TrainingOptions``)."""

    store: Path = field(metadata={"help": "t2s store with latents (t2s-data encode) and conditions"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv"})
    vqvae: Path = field(metadata={"help": "the t2s-train vqvae run (or .ckpt) that encoded the latents"})
    mode: str = option("T", "condition: T (touch charts), V (initial view), TV (both)", tuple(MODES))
    preset: str = option("tiny", "preset of DEFAULTS, the UNet (models/unet3d.py get_preset) and TOKEN_PRESETS")
    unet: dict[str, Any] = field(default_factory=dict)  # UNet3DConfig overrides of the preset
    touch: dict[str, Any] = field(default_factory=dict)  # TouchTokenConfig (dim = the UNet's context_dim)
    view: dict[str, Any] = field(default_factory=dict)  # ViewTokenConfig
    schedule: dict[str, Any] = field(default_factory=dict)  # ScheduleConfig over the preset's (paper: PROTOCOLS.md's)
    steps: int = option(400, "total optimiser steps")
    batch_size: int = option(4, "latents per step")
    lr: float = option(2e-4, "Adam learning rate")
    betas: tuple[float, float] = option((0.9, 0.999), "Adam betas")
    seed: int = option(0, "seed of initialisation, batch order, noise and dropout")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(200, "checkpoint every N steps (and at the end)")
    log_every: int = option(10, "a metrics.csv row every N steps")
    p_uncond: float = option(0.1, "condition dropout for classifier-free guidance")
    p_modality: float = option(0.5, "TV: one modality dropped with this probability (PROTOCOLS.md)")
    touch_mode: str = option("grasp", "touch condition: grasp (`charts`, ActiveVT's 4-finger grasps) or poke "
                                      "(`charts_poke`, TouchSDF's single-sensor pokes: one touch = one chart)",
                             TOUCH_MODES)
    max_grasps: int = option(5, "touch condition: at most this many grasps (pokes with --touch-mode poke) per "
                                   "object (reconstruction and the policy can use no more)")
    min_grasps: int = option(1, "touch condition: the fewest grasps drawn per object")
    deterministic: bool = option(True, "torch's deterministic algorithms (bit-identical reruns on CPU)")
    touch_encoder: Path | None = field(default=None, metadata={
        "help": "t2s-train contrastive run: initialise the touch tokens from it"})
    conditioning: str = option("crossattn", "touch condition: crossattn (tokens, the paper) or hybrid (LDM's: also a "
                                            "spatial touch grid concatenated to z_t)", CONDITIONING)
    view_encoder: Path | None = field(default=None, metadata={
        "help": "t2s-train contrastive --modality view run: initialise the view tokens from it (mode V or TV)"})
    preview_objects: int = option(2, "train objects sampled (DDIM from noise) and decoded into the preview PNG")
    finetune_encoder: bool = option(False, "train the touch / view tokens initialised from --touch-encoder / "
                                           "--view-encoder too (default: they stay fixed, the paper's Fig. 2)")

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, mode: str = "T",
                   **overrides) -> "DiffusionTrainConfig":
        from ..models.unet3d import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        unet = get_preset(preset, **(overrides.pop("unet", None) or {})).to_dict()
        touch = {**TOKEN_PRESETS[preset]["touch"], **(overrides.pop("touch", None) or {})}
        view = {**TOKEN_PRESETS[preset]["view"], **(overrides.pop("view", None) or {})}
        schedule = {**DEFAULTS[preset].get("schedule", {}), **(overrides.pop("schedule", None) or {})}
        kw = {**DEFAULTS[preset], **{k: v for k, v in overrides.items() if v is not None}, "schedule": schedule}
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
        check_touch_mode(self.touch_mode)
        if self.conditioning not in CONDITIONING:
            raise ConfigError(f"--conditioning must be one of {', '.join(CONDITIONING)}, got {self.conditioning!r}")
        if self.conditioning == "hybrid" and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--conditioning hybrid needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.touch_encoder is not None and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--touch-encoder needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.view_encoder is not None and "view" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--view-encoder needs a view condition (--mode V or TV), got --mode {self.mode}")
        from ..diffusion import ScheduleConfig, make_betas

        try:
            sched = ScheduleConfig.from_dict(self.schedule)
            sched.validate()
            make_betas(sched)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"schedule {self.schedule}: {exc}") from None
        self.validate_training()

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
        """What a resumed run must share with the stored one (steps may grow; device, cadences and the
        retention may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("steps", "out", "store", "vqvae"))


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


class DiffusionRecipe(Recipe):
    """The diffusion's part of a Trainer run: latent batches and the loss of Eq. 2 (steps 2–4)."""

    name = "diffusion"
    columns = METRIC_COLUMNS
    validates = False

    def __init__(self, cfg: DiffusionTrainConfig):
        super().__init__(cfg)
        self.reads = ("encode", *([condition_source("touch", cfg.touch_mode).status] if "touch" in MODES[cfg.mode]
                                  else []),
                      *(["view"] if "view" in MODES[cfg.mode] else []))

    def prepare(self, t: Trainer) -> None:
        from ..runs import vqvae_for_latents

        cfg = self.cfg
        ds = self.ds = LatentDataset(cfg.store, "train", MODES[cfg.mode], touch_mode=cfg.touch_mode)
        if len(ds) == 0:
            raise StoreError(f"store {cfg.store} has no object in the train split with an ok latent"
                             f"{' and ' + ', '.join(MODES[cfg.mode]) + ' condition' if MODES[cfg.mode] else ''}; "
                             "see `t2s-data info`")
        self.vq_ckpt = vqvae_for_latents(cfg.vqvae, ds.latent_attrs)
        if "touch" in MODES[cfg.mode] and cfg.max_grasps > ds.info["actions"]:
            raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.info['actions']} "
                              f"{'pokes' if cfg.touch_mode == 'poke' else 'actions'}")
        if len(ds) < t.dist.world_size:
            raise ConfigError(f"{len(ds)} training objects cannot be shared by {t.dist.world_size} data-parallel "
                              "ranks")

    def build(self, t: Trainer, ck) -> None:
        from .. import distributed as ddp
        from ..diffusion import DDIMScheduler, ScheduleConfig

        cfg, ds = self.cfg, self.ds
        torch.manual_seed(cfg.seed)
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        scale = float(ck["model"]["latent_scale"]) if ck else 1.0 / max(ds.latent_std(), 1e-8)
        t.model = build_model(cfg, ds.info, ds.latent_shape, scale).to(t.device)
        self.scheduler = DDIMScheduler(ScheduleConfig.from_dict(cfg.schedule))
        t.optimizer = torch.optim.Adam(t.model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
        if ck is None:  # a new run: touch / view tokens start from the contrastive encoders (Eq. 3)
            from ..encoders import init_touch_encoder, init_view_encoder

            if cfg.touch_encoder is not None:
                init_touch_encoder(t.model, cfg.touch_encoder, ds.latent_shape, ds.info["fingers"],
                                   ds.latent_attrs.get("checkpoint_sha256"))
            if cfg.view_encoder is not None:
                init_view_encoder(t.model, cfg.view_encoder, ds.latent_shape, ds.latent_attrs.get("checkpoint_sha256"))
        # pretrained condition encoders stay fixed while the diffusion trains (the paper's Fig. 2 caption),
        # on resume too; their parameters get no gradient, so Adam and the EMA leave them bit-identical
        for name, path in (("touch", cfg.touch_encoder), ("view", cfg.view_encoder)):
            if path is not None and not cfg.finetune_encoder:
                t.model.encoders[name].requires_grad_(False)
        self.model = t.model
        self.loss_fn = ddp.wrap(_LossModule(t.model, self.scheduler, cfg.p_uncond, cfg.p_modality, t.device), t.dist,
                                t.device)

    def check_resume(self, t: Trainer, ck, path: Path) -> None:
        if ck.get("model_config") != t.model.model_config():
            raise CheckpointError(f"{path} holds another model config than --out's config.json (e.g. another "
                                  "store's chart count); choose a new --out")

    def payload(self, t: Trainer) -> dict[str, Any]:
        d = self.cfg.to_dict()
        return {"schedule": self.scheduler.config.to_dict(), "vqvae_checkpoint": str(self.vq_ckpt),
                "latent_sha256": self.ds.latent_attrs.get("checkpoint_sha256"),
                "latent_shape": list(self.ds.latent_shape), "touch_encoder": d["touch_encoder"],
                "view_encoder": d["view_encoder"]}

    def batches(self, t: Trainer, start_step: int):
        yield from t.loader(self.ds, t.batches_of(len(self.ds), start_step))

    def loss(self, t: Trainer, batch, step: int):
        from .. import distributed as ddp

        loss = self.loss_fn(batch, step_generator(ddp.rank_seed(self.cfg.seed, t.dist), step))
        return loss, {"loss": ddp.mean(float(loss.detach()), t.dist, t.device)}

    def after_update(self, t: Trainer, step: int, m: dict[str, Any]) -> dict[str, Any]:
        return {"step": step, "epoch": t.epoch(step), "lr": m.get("lr", self.cfg.lr), **m}

    def preview(self, t: Trainer, step: int) -> Path | None:
        return save_preview(t, self.ds, self.vq_ckpt, self.cfg.preview_objects,
                            t.out / f"preview-step-{step:09d}.png",
                            title=f"diffusion ({self.cfg.preset}, mode {self.cfg.mode}) step {step}")


def save_preview(t: Trainer, ds: LatentDataset, vq_ckpt: Path, n: int, path: Path, title: str = "") -> Path | None:
    """PNG: for the first ``n`` train objects, the shape decoded from a DDIM sample (25 steps, from noise,
    under the object's own condition: its first 3 grasps / its view) above the one decoded from its
    stored latent (with the run's EMA weights when it keeps them)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from t2s_data.preview import marching_cubes_mesh, render_mesh

    from ..inference import Touch2ShapePipeline

    n = min(n, len(ds))
    if n <= 0:
        return None
    try:
        pipe = Touch2ShapePipeline.from_runs(t.out, vqvae=vq_ckpt, device=t.device)
    except CheckpointError as exc:  # a preview must not fail the run it illustrates
        log.warning("no preview for %s: %s", t.out, exc)
        return None
    fig = Figure(figsize=(3.2 * n, 6.4), dpi=90)
    FigureCanvasAgg(fig)
    grasps = list(range(min(3, pipe.max_grasps))) if "touch" in pipe.sources else None
    for j in range(n):
        item = ds[j]
        charts = item["touch"][None].numpy() if "touch" in pipe.sources else None
        view = item["view"][None].numpy() if "view" in pipe.sources else None
        sampled = pipe(charts=charts, view=view, actions=grasps, steps=25, seed=j).sdf[0]
        stored = pipe.decode(item["latent"][None])[0]
        for row, (sdf, label) in enumerate(((sampled, "sampled"), (stored, "stored latent"))):
            ax = fig.add_subplot(2, n, row * n + j + 1, projection="3d")
            try:
                v, f = marching_cubes_mesh(sdf, (-1.0, -1.0, -1.0), 2 / (sdf.shape[0] - 1))
                render_mesh(ax, v, f, color=(0.9, 0.65, 0.5) if row == 0 else (0.6, 0.7, 0.9))
            except ValueError:  # no zero crossing
                render_mesh(ax, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
            what = f", {len(grasps)} grasps" if grasps and row == 0 else ""
            ax.set_title(f"object {int(item['index'])}: {label}{what}", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def run(cfg: DiffusionTrainConfig, progress: Callable[[int], Any] | None = None) -> DiffusionResult:
    """Train (or resume) the diffusion model of ``cfg``; returns the last step's metrics.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size, gradients are averaged, rank 0 writes the run folder.
    """
    from ..models.unet3d import parameter_count

    cfg.validate()
    recipe = DiffusionRecipe(cfg)
    res = Trainer(cfg, recipe, progress).fit()
    return DiffusionResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.seconds,
                           parameter_count(recipe.model))
