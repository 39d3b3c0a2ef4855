"""Training recipe of the 3D VQ-VAE on a store's T-SDFs: config, loop, checkpoints, resume, logs.

Steps of one iteration (SDFusion's recipe, PROTOCOLS.md):

1. a batch of T-SDFs x (B, 1, R, R, R) from the train split (``StepBatchSampler``: the batch of a
   step depends only on (seed, step), so a resumed run sees the same batches);
2. z_e = E(x), z_q = nearest codebook vectors, x̂ = D(z_e + sg[z_q − z_e]) (straight-through);
3. L = ‖x̂ − x‖₁ + ‖sg[z_e] − z_q‖² + β ‖z_e − sg[z_q]‖² (β = 1, PROTOCOLS.md), one Adam step (the tiny
   recipe weights the L1 near the surface and adds an occupancy BCE, ``reconstruction_loss``);
4. code usage is counted; every ``dead_window`` steps the codes unused in that window are reported
   as dead (and, with ``restart_dead``, re-initialised from random encoder outputs of the batch).

The run folder holds ``config.json`` (this TrainConfig, reloadable with ``TrainConfig.load``),
``step-000001000.ckpt`` checkpoints, ``metrics.csv`` and ``preview-step-*.png``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from ..errors import ConfigError
from ..subs import Sub
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "rec_loss", "codebook_loss", "commitment_loss", "perplexity",
                  "dead_codes", "restarted_codes", "val_rec_loss", "val_iou", "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md: Adam lr 1e-4, betas (0.5, 0.9).
    "sdfusion": {"lr": 1e-4, "betas": (0.5, 0.9), "batch_size": 4, "steps": 100_000, "restart_dead": False},
    # tiny: a 20× larger learning rate so the 4-channel model converges in minutes on 2 CPU cores
    # (measured on the demo set, docs/benchmarks.md); dead codes are restarted, since a 512-code
    # book trained this briefly otherwise leaves most codes unused; an occupancy (sign) term, since
    # the L1 of the truncated field is flat far from the surface.
    "tiny": {"lr": 2e-3, "betas": (0.5, 0.9), "batch_size": 2, "steps": 250, "restart_dead": True,
             "dead_window": 10, "warmup_steps": 20, "lr_decay": "cosine", "lr_min_ratio": 0.05,
             "surface_weight": 4.0, "surface_band": 2.0,
             "augment": True, "sign_weight": 0.1, "sign_scale": 1.0},
}


@dataclass(frozen=True)
class TrainConfig(TrainingOptions):
    """Everything that determines a training run (written to config.json); the learning-rate
    schedule, precision, EMA, … are the Trainer's options (``TrainingOptions``)."""

    SUBS: ClassVar[dict[str, Sub]] = {"ch": Sub("model", "ch", int, "base channels of the model"),
                                       "n_embed": Sub("model", "n_embed", int, "codebook size")}

    store: Path = field(metadata={"help": "t2s store with T-SDFs (t2s-data sdf)"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv, previews"})
    preset: str = option("tiny", "preset of DEFAULTS and the model (models/vqvae.py get_preset)")
    model: dict[str, Any] = field(default_factory=dict, metadata={"help": "VQVAEConfig.to_dict(); {} = the preset's"})
    steps: int = option(600, "total optimiser steps")
    batch_size: int = option(4, "T-SDFs per step")
    lr: float = option(1e-3, "Adam learning rate")
    betas: tuple[float, float] = option((0.5, 0.9), "Adam betas")
    seed: int = option(0, "seed of initialisation, batch order and code restarts")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(200, "checkpoint every N steps (and at the end)")
    log_every: int = option(10, "a metrics.csv row every N steps")
    val_every: int = option(200, "validation L1 and IoU every N steps (and at the end)")
    dead_window: int = option(50, "codes unused in a window of N steps are dead (reported; restarted with "
                                  "--restart-dead)")
    restart_dead: bool = option(True, "re-initialise dead codes from random encoder outputs of the batch")
    preview_objects: int = option(4, "validation shapes in the preview PNG")
    deterministic: bool = option(True, "torch's deterministic algorithms (bit-identical reruns on CPU)")
    # reconstruction loss: L1 with voxels where |sdf| < surface_band voxels weighted (1 + surface_weight)
    surface_weight: float = option(0.0, "extra L1 weight of voxels near the surface")
    surface_band: float = option(2.0, "half-width of that band in voxels")
    # occupancy (sign) term: sign_weight × BCE(sigmoid(−x̂ / (sign_scale voxels)), [x ≤ 0]), mean over voxels
    # (the L1 of a truncated field is flat far from the surface and says little about its sign there)
    sign_weight: float = option(0.0, "weight of the occupancy (sign) BCE term")
    sign_scale: float = option(1.0, "its logit is −sdf / (SCALE voxels)")
    # training batches: random axis permutations and flips of each T-SDF, and random crops of crop³
    # voxels (0 = the whole grid) centred near the surface (the model is convolutional)
    augment: bool = option(False, "random axis permutations and flips of the training T-SDFs")
    crop: int = option(0, "train on random crops of N³ voxels (0 = the whole grid)")
    crop_surface: float = option(1.0, "fraction of crops centred near the surface; the others anywhere")

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, **overrides) -> "TrainConfig":
        from ..models.vqvae import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        model_over = overrides.pop("model", None) or {}
        kw = {**DEFAULTS[preset], **{_RENAMED.get(k, k): v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), preset=preset, model=get_preset(preset, **model_over).to_dict(), **kw)

    def model_config(self):
        from ..models.vqvae import VQVAEConfig, get_preset

        return VQVAEConfig.from_dict(self.model) if self.model else get_preset(self.preset)

    def validate(self) -> None:
        self.model_config().validate()
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "val_every", "dead_window"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"lr must be in (0, 1), got {self.lr}")
        self.validate_training()
        if self.sign_weight < 0 or self.sign_scale <= 0:
            raise ConfigError(f"sign_weight ≥ 0 and sign_scale > 0 expected, got {self.sign_weight}, {self.sign_scale}")
        if self.surface_weight < 0 or self.surface_band <= 0:
            raise ConfigError(f"surface_weight ≥ 0, surface_band > 0 expected, got "
                              f"{self.surface_weight}, {self.surface_band}")
        mc = self.model_config()
        if self.crop and (self.crop % mc.downsample or not mc.downsample <= self.crop <= mc.resolution):
            raise ConfigError(f"crop must be 0 or a multiple of {mc.downsample} in [{mc.downsample}, {mc.resolution}], "
                              f"got {self.crop}")
        if self.crop and mc.mid_attention:
            raise ConfigError("crop training needs a model without mid attention (attention sees the whole grid)")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"], d["betas"] = str(self.store), str(self.out), list(self.betas)
        d["model"] = self.model_config().to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        d = {_RENAMED.get(k, k): v for k, v in d.items()}  # config.json of runs before the Trainer
        kw = {k: v for k, v in d.items() if k in known}
        kw["store"], kw["out"] = Path(kw["store"]), Path(kw["out"])
        if "betas" in kw:
            kw["betas"] = tuple(kw["betas"])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "TrainConfig":
        """TrainConfig of a run folder's (or a file's) config.json."""
        p = Path(path)
        p = p / "config.json" if p.is_dir() else p
        return cls.from_dict(json.loads(p.read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow, the device, cadences and the
        retention may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("steps", "out", "store"))


_RENAMED = {"warmup": "warmup_steps", "schedule": "lr_decay", "lr_final": "lr_min_ratio"}


@dataclass(frozen=True)
class TrainResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    preview: Path | None
    seconds: float


def _set_determinism(seed: int, deterministic: bool) -> None:
    import torch

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def _check_store(cfg: TrainConfig, mcfg) -> tuple[Any, Any]:
    from ..data import SdfDataset

    train = SdfDataset(cfg.store, "train")
    val = SdfDataset(cfg.store, "val")
    if train.resolution != mcfg.resolution:
        raise ConfigError(f"store {cfg.store} holds {train.resolution}³ T-SDFs, the {cfg.preset!r} model expects "
                          f"{mcfg.resolution}³; use a store made with `--resolution {mcfg.resolution}`")
    if len(train) == 0:
        raise ConfigError(f"store {cfg.store} has no ok T-SDF in the train split (train / recon_train); "
                          "see `t2s-data info`")
    return train, val


def _fmt(x: float) -> str:
    return repr(float(x))


def train_batch(x, cfg: TrainConfig, step: int, voxel: float, downsample: int):
    """The training input of optimiser step ``step`` (0-based) from the stored T-SDFs x (B, 1, R, R, R).

    With ``cfg.augment`` each T-SDF gets a random axis permutation and random flips (the grid
    [−1, 1]³ maps onto itself, so these are exact T-SDFs of the rotated/mirrored shape); with
    ``cfg.crop`` a crop³ window whose corner is a multiple of ``downsample`` (so the latent grid stays
    aligned), around a random voxel with |sdf| < 1.5 voxels for a fraction ``cfg.crop_surface`` of
    the crops and around a uniformly drawn voxel for the others (and when there is no surface). The draws
    depend only on (seed, step), so a resumed run sees the same batches.
    """
    import torch

    if not cfg.augment and not cfg.crop:
        return x
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step + 12_345)
    R = x.shape[-1]
    out = []
    for v in x:
        if cfg.augment:
            perm = torch.randperm(3, generator=gen)
            v = v.permute(0, *(int(a) + 1 for a in perm))
            flips = [d + 1 for d in range(3) if float(torch.rand((), generator=gen)) < 0.5]
            v = v.flip(flips) if flips else v
        if cfg.crop and cfg.crop < R:
            near = torch.nonzero(v[0].abs() < 1.5 * voxel)
            if len(near) and float(torch.rand((), generator=gen)) < cfg.crop_surface:
                c = near[int(torch.randint(len(near), (), generator=gen))]
            else:
                c = torch.randint(R, (3,), generator=gen)
            lo = [min(max(int(ci) - cfg.crop // 2, 0), R - cfg.crop) // downsample * downsample for ci in c]
            v = v[:, lo[0]:lo[0] + cfg.crop, lo[1]:lo[1] + cfg.crop, lo[2]:lo[2] + cfg.crop]
        out.append(v)
    return torch.stack(out)


def reconstruction_loss(rec, x, cfg: TrainConfig, voxel: float):
    """L1 in canonical units; voxels with |sdf| < surface_band voxels count (1 + surface_weight) times;
    plus, with ``sign_weight``, the occupancy term of ``sign_loss``."""
    if cfg.surface_weight <= 0:
        loss = (rec - x).abs().mean()
    else:
        w = 1.0 + cfg.surface_weight * (x.abs() < cfg.surface_band * voxel).to(rec.dtype)
        loss = (w * (rec - x).abs()).sum() / w.sum()
    if cfg.sign_weight > 0:
        loss = loss + cfg.sign_weight * sign_loss(rec, x, cfg.sign_scale * voxel)
    return loss


def sign_loss(rec, x, scale: float):
    """Mean binary cross-entropy of the occupancy sigmoid(−x̂ / scale) against [x ≤ 0] (scale in canonical units)."""
    import torch.nn.functional as F

    return F.binary_cross_entropy_with_logits(-rec / scale, (x <= 0).to(rec.dtype))


def validate_model(model, dataset, device, batch_size: int = 4) -> dict[str, float]:
    """Mean L1 (canonical units) and mean occupancy IoU over a data set (no gradients)."""
    import torch

    from ..metrics import occupancy_iou

    if len(dataset) == 0:
        return {"val_rec_loss": float("nan"), "val_iou": float("nan")}
    was = model.training
    model.eval()
    l1, ious = [], []
    with torch.no_grad():
        for s in range(0, len(dataset), batch_size):
            x = torch.stack([dataset[i][0] for i in range(s, min(len(dataset), s + batch_size))]).to(device)
            rec = model(x)["rec"]
            l1 += (rec - x).abs().flatten(1).mean(1).tolist()
            for a, b in zip(rec[:, 0].cpu().numpy(), x[:, 0].cpu().numpy()):
                ious.append(occupancy_iou(a, b))
    model.train(was)
    return {"val_rec_loss": float(np.mean(l1)), "val_iou": float(np.mean(ious))}


def save_preview(model, dataset, device, path: Path, n: int, title: str = "") -> Path | None:
    """PNG: per validation shape, the stored T-SDF's marching-cubes mesh above the decoded one."""
    import torch
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from t2s_data.preview import marching_cubes_mesh, render_mesh

    from ..metrics import occupancy_iou

    n = min(n, len(dataset))
    if n == 0:
        return None
    attrs = dataset.attrs
    origin, h = attrs.get("grid_origin", [-1, -1, -1]), float(attrs.get("voxel_size", 2 / (dataset.resolution - 1)))
    g = dataset.group()
    ids = g["ids"]
    fig = Figure(figsize=(3.2 * n, 6.4), dpi=90)
    FigureCanvasAgg(fig)
    was = model.training
    model.eval()
    with torch.no_grad():
        for j in range(n):
            x, index = dataset[j]
            rec = model(x[None].to(device))["rec"][0, 0].cpu().numpy()
            gt = x[0].numpy()
            for row, (sdf, label) in enumerate(((gt, "stored"), (rec, "decoded"))):
                ax = fig.add_subplot(2, n, row * n + j + 1, projection="3d")
                try:
                    v, f = marching_cubes_mesh(sdf, origin, h)
                    render_mesh(ax, v, f, color=(0.6, 0.7, 0.9) if row == 0 else (0.9, 0.65, 0.5))
                except ValueError:
                    render_mesh(ax, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
                sub = f"IoU {occupancy_iou(rec, gt):.3f}" if row else str(ids[index])
                ax.set_title(f"{label}: {sub}", fontsize=9)
    model.train(was)
    if title:
        fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


class VQVAERecipe(Recipe):
    """The VQ-VAE's part of a Trainer run: T-SDF batches, the loss of step 3, code usage and restarts."""

    name = "vqvae"
    columns = METRIC_COLUMNS
    reads = ("sdf",)
    best = ("val_rec_loss", "min")

    def prepare(self, t: Trainer) -> None:
        self.mcfg = self.cfg.model_config()
        self.train_ds, self.val_ds = _check_store(self.cfg, self.mcfg)

    def build(self, t: Trainer, ck) -> None:
        import torch

        from ..models.vqvae import VQVAE

        cfg, mcfg = self.cfg, self.mcfg
        _set_determinism(cfg.seed, cfg.deterministic)
        self.fmt = torch.channels_last_3d  # 2-3× faster conv backward on CPU (oneDNN); also fine on GPU
        t.model = VQVAE(mcfg).to(t.device).to(memory_format=self.fmt)
        t.optimizer = torch.optim.Adam(t.model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)  # dead-code restarts
        self.usage = torch.zeros(mcfg.n_embed, dtype=torch.int64)
        self.last_dead = 0
        self.voxel = float(self.train_ds.attrs.get("voxel_size", 2 / (self.train_ds.resolution - 1)))

    def model_config(self, t: Trainer) -> dict[str, Any]:
        return self.mcfg.to_dict()

    def restore(self, t: Trainer, ck) -> None:
        import torch

        self.gen.set_state(ck["generator"])
        self.usage = ck["usage"].clone()
        torch.set_rng_state(ck["torch_rng"])

    def payload(self, t: Trainer) -> dict[str, Any]:
        import torch

        return {"generator": self.gen.get_state(), "usage": self.usage.clone(), "torch_rng": torch.get_rng_state()}

    def batches(self, t: Trainer, start_step: int):
        for x, _idx in t.loader(self.train_ds, t.batches_of(len(self.train_ds), start_step)):
            yield x

    def loss(self, t: Trainer, x, step: int):
        cfg = self.cfg
        x = train_batch(x, cfg, step, self.voxel, self.mcfg.downsample).to(t.device).contiguous(memory_format=self.fmt)
        o = self.out = t.model(x)
        rec_loss = reconstruction_loss(o["rec"], x, cfg, self.voxel)
        return rec_loss + o["codebook_loss"] + self.mcfg.beta * o["commitment_loss"], {}

    def after_update(self, t: Trainer, step: int, m: dict[str, Any]) -> dict[str, Any]:
        import torch

        o, mcfg, cfg = self.out, self.mcfg, self.cfg
        codes = o["codes"].detach().flatten().cpu()
        self.usage += torch.bincount(codes, minlength=mcfg.n_embed)
        counts = torch.bincount(codes, minlength=mcfg.n_embed).double()
        p = counts / counts.sum()
        perplexity = float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))
        restarted = 0
        if step % cfg.dead_window == 0:
            dead = self.usage == 0
            self.last_dead = int(dead.sum())
            if cfg.restart_dead and self.last_dead:
                restarted = t.model.quantize.restart(dead, o["z"], self.gen)
            self.usage.zero_()
        return {"step": step, "epoch": t.epoch(step), "lr": m.get("lr", cfg.lr),
                "loss": m["loss"], "rec_loss": float(o["rec_loss"].detach()),
                "codebook_loss": float(o["codebook_loss"].detach()),
                "commitment_loss": float(o["commitment_loss"].detach()), "perplexity": perplexity,
                "dead_codes": self.last_dead, "restarted_codes": restarted, **m, "_log": bool(restarted)}

    def validate(self, t: Trainer, step: int) -> dict[str, Any]:
        return validate_model(t.model, self.val_ds, t.device)

    def preview(self, t: Trainer, step: int) -> Path | None:
        return save_preview(t.model, self.val_ds, t.device, t.out / f"preview-step-{step:09d}.png",
                            self.cfg.preview_objects, title=f"VQ-VAE ({self.cfg.preset}) step {step}: stored (top) "
                                                            "vs decoded (bottom), val split")


def run(cfg: TrainConfig, progress: Callable[[int], Any] | None = None) -> TrainResult:
    """Train (or resume) the VQ-VAE described by ``cfg``; returns the final step's metrics.

    ``progress(total)``, if given, returns a context manager yielding ``advance(n)`` (as for stages).
    """
    cfg.validate()
    res = Trainer(cfg, VQVAERecipe(cfg), progress,
                  single_process="its dead-code restarts draw from each rank's batch").fit()
    return TrainResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.preview, res.seconds)


def with_steps(cfg: TrainConfig, steps: int) -> TrainConfig:
    return replace(cfg, steps=steps)
