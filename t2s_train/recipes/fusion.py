"""Training recipe of the touch-shape fusion decoder (paper Eq. 4): config, loop, checkpoints, resume.

Steps of one iteration (``t2s_train.models.fusion``):

1. a batch of train objects with an ok latent, T-SDF and touches (``StepBatchSampler``); per object
   a random 1…max_grasps grasps are kept and the touch points of their valid touches are voxelised
   onto the T-SDF grid. ``touch_points`` says which points (``t2s_train.data.TOUCH_POINTS``):
   "charts" (the default) samples them on the TouchCNN's predicted charts (`charts`, status 2), the
   input a robot has at test time; "oracle" takes the ground-truth contact patches
   (`touch/grasp/points` where `touch/grasp/status` = 2), an upper bound recorded as such;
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
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..data import TOUCH_POINTS, FusionDataset, check_touch_mode, check_touch_points, points_of
from ..errors import CheckpointError, ConfigError, StoreError
from ..models.latent_diffusion import TOUCH_MODES, condition_source
from ..runs import check_latent_compat, load_run, vqvae_for_latents
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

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
class FusionTrainConfig(TrainingOptions):
    store: Path = field(metadata={"help": "t2s store with latents, T-SDFs and grasps"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv"})
    vqvae: Path = field(metadata={"help": "the t2s-train vqvae run (or .ckpt) that encoded the latents"})
    preset: str = option("tiny", "preset of DEFAULTS")
    fusion: dict[str, Any] = field(default_factory=dict)  # FusionConfig
    steps: int = option(300, "total optimiser steps")
    batch_size: int = option(2, "objects per step")
    lr: float = option(1e-3, "Adam learning rate")
    lambda_lr: float | None = option(None, "Adam learning rate of the λ's (none = lr): λ starts at 0 and moves ~lr "
                                           "per step")
    seed: int = option(0, "seed of batch order and grasp subsets")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(100, "checkpoint every N steps (and at the end)")
    val_every: int = option(100, "validation L1 every N steps (and at the end)")
    val_objects: int = option(0, "validate on this many val objects spread evenly over the split (0 = every val "
                                 "object; one object costs ~3 decoder passes)")
    log_every: int = option(5, "a metrics.csv row every N steps")
    max_grasps: int = option(5, "a random min-grasps…N grasps' touches per object and step")
    min_grasps: int = option(1, "the fewest grasps drawn per object")
    latent_mix: float = option(0.0, "max weight α of another train object's latent mixed into each input latent, "
                                    "α ~ U(0, this); 0 = clean latents")
    touch_weight: float = option(0.0, "L1 weight 1 + this for voxels within touch-band voxels of a touch point")
    touch_band: int = option(2, "that band, in voxels")
    touch_mode: str = option("grasp", "touches voxelised: grasp (`charts` / `touch/grasp`) or poke (`charts_poke` / "
                                      "`touch/poke`, --max-grasps then counts pokes), for a diffusion of the same "
                                      "--touch-mode", TOUCH_MODES)
    touch_points: str = option("charts", "fusion input: charts (points on the TouchCNN's predicted charts, what a "
                                         "robot has at test time) or oracle (ground-truth contact patches)", TOUCH_POINTS)

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, **overrides) -> "FusionTrainConfig":
        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        d = dict(DEFAULTS[preset])
        fusion = {**d.pop("fusion"), **(overrides.pop("fusion", None) or {})}
        kw = {**d, **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), vqvae=Path(vqvae), preset=preset, fusion=fusion, **kw)

    def validate(self) -> None:
        self.validate_training()
        for name in ("steps", "batch_size", "ckpt_every", "val_every", "log_every", "max_grasps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if self.val_objects < 0:
            raise ConfigError(f"--val-objects must be ≥ 0, got {self.val_objects}")
        if not 0 <= self.min_grasps <= self.max_grasps:
            raise ConfigError(f"need 0 ≤ min_grasps ≤ max_grasps, got {self.min_grasps}, {self.max_grasps}")
        if not 0 <= self.latent_mix <= 1:
            raise ConfigError(f"--latent-mix must be in [0, 1], got {self.latent_mix}")
        if self.touch_weight < 0 or self.touch_band < 0:
            raise ConfigError(f"touch_weight and touch_band must be ≥ 0, got {self.touch_weight}, {self.touch_band}")
        check_touch_points(self.touch_points)
        check_touch_mode(self.touch_mode)
        from ..models.fusion import FusionConfig

        FusionConfig.from_dict(self.fusion).validate()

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
        """What a resumed run must share with the stored one (steps may grow; device, cadences and the
        retention may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("steps", "out", "store", "vqvae", "val_objects"))


@dataclass(frozen=True)
class FusionResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int


def occupancy_batch(touch: torch.Tensor, status: torch.Tensor, actions: list[Sequence[int]], resolution: int,
                    origin, voxel: float, source: str = "charts") -> torch.Tensor:
    """Per object the union of the touch points of its actions' valid touches, voxelised → (B, 1, R, R, R).

    touch, status: a ``FusionDataset`` batch's (charts (B, A, F, 25, 4) for "charts", contact points
    (B, A, F, K, 3) for "oracle"; status (B, A, F)); points as ``t2s_train.data.points_of``.
    """
    from ..models.fusion import voxelize_points

    occ = [voxelize_points(points_of(touch[b].numpy(), acts, source, status[b].numpy()), resolution, origin, voxel)
           for b, acts in enumerate(actions)]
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
        occ = occupancy_batch(it["touch"][None], it["status"][None], [range(max_grasps)], ds.resolution,
                              ds.origin, ds.voxel, ds.source).to(device)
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


def save_preview(model, vqvae, ds: FusionDataset, device, path: Path, grasps: int, n: int = 3,
                 title: str = "") -> Path | None:
    """PNG: for the first ``n`` objects of ``ds``, the stored T-SDF, the VQ-VAE's decoding of the latent and
    the fusion decoder's with the touches of the first ``grasps`` grasps (their touch points in black)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from t2s_data.preview import marching_cubes_mesh, render_mesh

    n = min(n, len(ds))
    if n == 0:
        return None
    was = model.training
    model.eval()
    fig = Figure(figsize=(9.6, 3.2 * n), dpi=80)
    FigureCanvasAgg(fig)
    acts = list(range(min(grasps, ds.actions)))
    for j in range(n):
        it = ds[j]
        occ = occupancy_batch(it["touch"][None], it["status"][None], [acts], ds.resolution, ds.origin, ds.voxel,
                              ds.source)
        with torch.no_grad():
            z = it["latent"][None].to(device)
            fused = model(z, occ.to(device))[0, 0].cpu().numpy()
            plain = vqvae.decode(z.to(next(vqvae.parameters()).device))[0, 0].float().cpu().numpy()
        pts = points_of(it["touch"].numpy(), acts, ds.source, it["status"].numpy())
        for col, (sdf, label) in enumerate(((it["sdf"].numpy(), "stored T-SDF"), (plain, "VQ-VAE decoder"),
                                            (fused, f"fusion, {len(acts)} grasps"
                                                    + (" (ORACLE contacts)" if ds.source == "oracle" else "")))):
            ax = fig.add_subplot(n, 3, 3 * j + col + 1, projection="3d")
            try:
                v, f = marching_cubes_mesh(sdf, ds.origin, ds.voxel)
                render_mesh(ax, v, f, color=(0.6, 0.7, 0.9) if col == 0 else (0.9, 0.65, 0.5))
            except ValueError:  # no zero crossing
                render_mesh(ax, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
            if col == 2 and len(pts):
                ax.scatter(*pts[::8].T, s=0.5, c="k")
            ax.set_title(f"object {int(it['index'])}: {label}", fontsize=8)
    model.train(was)
    if title:
        fig.suptitle(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


class FusionRecipe(Recipe):
    """The fusion decoder's part of a Trainer run: latents + voxelised touches → T-SDF, L1 (Eq. 4)."""

    name = MODEL_NAME
    columns = METRIC_COLUMNS
    best = ("val_l1", "min")

    def __init__(self, cfg: FusionTrainConfig):
        super().__init__(cfg)
        self.reads = ("encode", "sdf") + ((condition_source("touch", cfg.touch_mode).status,)
                                          if cfg.touch_points == "charts" else
                                          ("touch-grasp", "import-activevt") if cfg.touch_mode == "grasp"
                                          else (f"touch-{cfg.touch_mode}",))

    def prepare(self, t: Trainer) -> None:
        cfg = self.cfg
        ds = self.ds = FusionDataset(cfg.store, "train", cfg.touch_points, cfg.touch_mode)
        self.val = FusionDataset(cfg.store, "val", cfg.touch_points, cfg.touch_mode)
        if cfg.val_objects and len(self.val) > cfg.val_objects:
            self.val = self.val.spread(cfg.val_objects)
        if len(ds) == 0:
            what = (ds.charts_array if cfg.touch_points == "charts"
                    else "grasps" if cfg.touch_mode == "grasp" else "pokes")
            raise StoreError(f"store {cfg.store} has no train object with an ok latent, T-SDF and {what}; "
                             "see `t2s-data info`")
        if cfg.max_grasps > ds.actions:
            raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.actions} "
                              f"{'pokes' if cfg.touch_mode == 'poke' else 'actions'}")
        vq_run = load_run(vqvae_for_latents(cfg.vqvae, ds.latent_attrs), t.device, kind="vqvae")
        self.vqvae, self.vq_ckpt = vq_run.model, vq_run.path
        check_latent_compat(self.vqvae.config, ds.latent_shape, cfg.store)
        if self.vqvae.config.resolution != ds.resolution:
            raise CheckpointError(f"the VQ-VAE decodes {self.vqvae.config.resolution}³, the store's T-SDFs are "
                                  f"{ds.resolution}³")
        if len(ds) < t.dist.world_size:
            raise ConfigError(f"{len(ds)} training objects cannot be shared by {t.dist.world_size} data-parallel "
                              "ranks")

    def build(self, t: Trainer, ck) -> None:
        from .. import distributed as ddp
        from ..models.fusion import FusionConfig, FusionDecoder

        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        model = t.model = FusionDecoder.from_vqvae(self.vqvae, FusionConfig.from_dict(cfg.fusion)).to(t.device)
        lams = [f.lam for f in model.fuse]
        rest = [p for p in model.parameters() if all(p is not q for q in lams)]
        t.optimizer = torch.optim.Adam([{"params": rest}, {"params": lams, "lr": cfg.lambda_lr or cfg.lr}], lr=cfg.lr)
        self.net, self.model = ddp.wrap(model, t.dist, t.device), model

    def check_resume(self, t: Trainer, ck, path: Path) -> None:
        if ck.get("model_config") != t.model.model_config():
            raise CheckpointError(f"{path} holds another model config (another VQ-VAE?); choose a new --out")

    def payload(self, t: Trainer) -> dict[str, Any]:
        return {"vqvae_checkpoint": str(self.vq_ckpt), "latent_sha256": self.ds.latent_attrs.get("checkpoint_sha256"),
                "latent_shape": list(self.ds.latent_shape), "touch_mode": self.cfg.touch_mode,
                "touch_points": self.cfg.touch_points}

    def batches(self, t: Trainer, start_step: int):
        yield from t.loader(self.ds, t.batches_of(len(self.ds), start_step))

    def loss(self, t: Trainer, batch, step: int):
        from .. import distributed as ddp

        cfg, ds, device = self.cfg, self.ds, t.device
        gen = step_generator(ddp.rank_seed(cfg.seed, t.dist), step)
        B = batch["latent"].shape[0]
        counts = torch.randint(cfg.min_grasps, cfg.max_grasps + 1, (B,), generator=gen)
        acts = [torch.randperm(ds.actions, generator=gen)[: int(c)].tolist() for c in counts]
        occ = occupancy_batch(batch["touch"], batch["status"], acts, ds.resolution, ds.origin, ds.voxel, ds.source)
        z = mix_latents(ds, batch, cfg.latent_mix, gen) if cfg.latent_mix > 0 else batch["latent"]
        pred = self.net(z.to(device), occ.to(device))[:, 0]
        err = (pred - batch["sdf"].to(device)).abs()
        if cfg.touch_weight > 0:  # voxels near the touches: where the touch branch has something to say
            near = F.max_pool3d(occ.to(device), 2 * cfg.touch_band + 1, stride=1, padding=cfg.touch_band)[:, 0]
            err = err * (1 + cfg.touch_weight * near)
        loss = err.mean()
        return loss, {"loss": ddp.mean(float(loss.detach()), t.dist, device)}

    def after_update(self, t: Trainer, step: int, m: dict[str, Any]) -> dict[str, Any]:
        return {"step": step, "epoch": t.epoch(step), "lr": m.get("lr", self.cfg.lr), **m,
                "lambda": float(np.mean(t.model.lambdas))}

    def validate(self, t: Trainer, step: int) -> dict[str, Any]:
        if not t.dist.is_main:
            return {}
        return evaluate(t.model, self.vqvae, self.val, self.cfg.max_grasps, t.device, self.cfg.touch_band)

    def preview(self, t: Trainer, step: int) -> Path | None:
        return save_preview(t.model, self.vqvae, self.val if len(self.val) else self.ds, t.device,
                            t.out / f"preview-step-{step:09d}.png", self.cfg.max_grasps,
                            title=f"fusion ({self.cfg.preset}) step {step}"
                            + (", ORACLE contacts" if self.cfg.touch_points == "oracle" else ""))


def run(cfg: FusionTrainConfig, progress: Callable[[int], Any] | None = None) -> FusionResult:
    """Train (or resume) the fusion decoder of ``cfg``.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size objects, rank 0 validates and writes the run folder.
    """
    cfg.validate()
    recipe = FusionRecipe(cfg)
    res = Trainer(cfg, recipe, progress).fit()
    return FusionResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.seconds,
                        sum(p.numel() for p in recipe.model.parameters()))
