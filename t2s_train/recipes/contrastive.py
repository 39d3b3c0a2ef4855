"""Training recipe of the contrastive touch (or view) encoder (issue 6, paper Eq. 3): config, loop, checkpoints, resume.

Steps of one iteration (``t2s_train.models.contrastive``):

1. a batch of train objects with an ok latent and charts (``StepBatchSampler``: the batch of a step
   depends only on (seed, step)); per object a random 1…max_grasps grasps' charts are kept
   (``select_grasps``, the other slots zeroed, as the diffusion's touch tokens see them);
2. momentum update of the key encoders, q = touch query, k+ = momentum latent key of the same
   object, negatives = the queue (same-object entries masked); L = InfoNCE (Eq. 3), plus the
   symmetric latent-query term; one Adam step; the batch's keys replace the oldest queue entries.

Validation every ``val_every`` steps: retrieval top-1 of each val object's touch query (first
``max_grasps`` grasps) among the momentum latent keys of all val objects (chance = 1 / #val).

``modality="view"`` (the ablation's "V + CL") trains the same MoCo with the diffusion's view
tokenizer as the query encoder on each object's `view/rgb` (the whole image, no grasp draw; the
validation queries are the val objects' views). ``init_view_encoder`` loads it into a diffusion
model's view tokens (``t2s_train.encoders``), as ``init_touch_encoder`` does for the touch tokens.

The run folder holds ``config.json`` (``ContrastiveTrainConfig``), ``step-*.ckpt``
(``model_name: "contrastive"``, the model config, weights incl. queues and ``latent_scale``,
optimiser, step, ``latent_shape``, ``fingers``, the latents' VQ-VAE SHA-256) and ``metrics.csv``.
``t2s_train.runs.load_run`` loads a run; ``t2s_train.encoders.init_touch_encoder`` loads its touch
encoder into a diffusion model (``--touch-encoder``), ``init_view_encoder`` a view run's encoder
(``--view-encoder``); ``encode_latent`` is the latent encoder's entry point for the policy.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, ClassVar

import torch

from ..data import QUERY_MODALITIES, ChartLatentDataset, check_touch_mode
from ..errors import CheckpointError, ConfigError, StoreError
from ..models.latent_diffusion import TOUCH_MODES, condition_source
from ..subs import Sub
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

MODEL_NAME = "contrastive"
METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "loss_touch", "loss_view", "loss_latent", "acc", "val_top1",
                  "val_chance", "seconds"]
MODALITIES = QUERY_MODALITIES  # the query encoder: touch charts or the initial RGB view (models.contrastive)
SOURCES = {"touch": "charts", "view": "view/rgb"}  # the store array each modality's queries read (touch:
# `charts_poke` with touch_mode poke)

DEFAULTS: dict[str, dict[str, Any]] = {
    # GPU scale (our choice; the paper gives no CL hyper-parameters): MoCo's K = 4096, τ = 0.07, m = 0.999
    "paper": {"lr": 1e-4, "batch_size": 32, "steps": 50_000, "max_grasps": 10, "val_every": 1000,
              "moco": {"proj_dim": 128, "queue_size": 4096, "temperature": 0.07, "momentum": 0.999}},
    # CPU, minutes, a demo store of ~20 objects: a small queue and a faster momentum
    "tiny": {"lr": 1e-3, "batch_size": 8, "steps": 200, "max_grasps": 5, "val_every": 50,
             "moco": {"proj_dim": 32, "queue_size": 32, "temperature": 0.1, "momentum": 0.9}},
}
# The touch (view) encoder must match the diffusion's touch (view) tokens of the same preset (TOKEN_PRESETS
# of models/latent_diffusion.py, dim = the UNet's context_dim) so that --touch-encoder (--view-encoder) can load it.
ENCODER_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"touch": {"width": 64, "dim": 768}, "latent": {"width": 64, "levels": 2, "dim": 256},
              "view": {"dim": 768}},
    "tiny": {"touch": {"width": 16, "dim": 64}, "latent": {"width": 16, "levels": 2, "dim": 64},
             "view": {"dim": 64}},
}


def view_preset(preset: str) -> dict[str, Any]:
    """The view encoder of ``preset``: the diffusion's view tokens of that preset (TOKEN_PRESETS), dim = its context."""
    from ..models.latent_diffusion import TOKEN_PRESETS

    return {**TOKEN_PRESETS[preset]["view"], **ENCODER_PRESETS[preset]["view"]}


@dataclass(frozen=True)
class ContrastiveTrainConfig(TrainingOptions):
    """Everything that determines a contrastive training run (written to config.json)."""

    SUBS: ClassVar[dict[str, Sub]] = {"queue": Sub("moco", "queue_size", int, "K, negatives in the queue"),
                                       "temperature": Sub("moco", "temperature", float, "τ of Eq. 3")}

    store: Path = field(metadata={"help": "t2s store with latents (t2s-data encode) and charts (--modality view: "
                                          "view/rgb, t2s-data render-view)"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv"})
    vqvae: Path = field(metadata={"help": "the t2s-train vqvae run (or .ckpt) that encoded the latents"})
    preset: str = option("tiny", "preset of DEFAULTS and ENCODER_PRESETS")
    touch: dict[str, Any] = field(default_factory=dict)  # TouchTokenConfig (modality touch; {} for view)
    latent: dict[str, Any] = field(default_factory=dict)  # LatentEncoderConfig (in_channels/latent_size from the store)
    moco: dict[str, Any] = field(default_factory=dict)  # MoCoConfig scalars: proj_dim, queue_size, temperature, …
    steps: int = option(200, "total optimiser steps")
    batch_size: int = option(8, "objects per step (≥ 2)")
    lr: float = option(1e-3, "Adam learning rate")
    seed: int = option(0, "seed of initialisation, batch order and grasp subsets")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(100, "checkpoint every N steps (and at the end)")
    val_every: int = option(50, "validation retrieval top-1 every N steps (and at the end)")
    log_every: int = option(10, "a metrics.csv row every N steps")
    max_grasps: int = option(5, "a random min-grasps…N grasps' charts per object and step")
    min_grasps: int = option(1, "the fewest grasps drawn per object")
    modality: str = option("touch", "query encoder: touch (charts) or view (the initial RGB view; for diffusion "
                                    "--view-encoder); a config.json without it is a touch run", QUERY_MODALITIES)
    view: dict[str, Any] = field(default_factory=dict)  # ViewTokenConfig (modality view; {} for touch)
    touch_mode: str = option("grasp", "touch queries: grasp (`charts`, 4-finger grasps) or poke (`charts_poke`, one "
                                      "chart per poke; --max-grasps then counts pokes); for a diffusion "
                                      "--touch-encoder of the same --touch-mode", TOUCH_MODES)

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, **overrides) -> "ContrastiveTrainConfig":
        """The preset's config with ``overrides``; only the chosen modality's query encoder config is filled
        (the other one stays {}, so a touch config equals the ones written before the view variant)."""
        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        d = dict(DEFAULTS[preset])
        modality = overrides.pop("modality", None) or "touch"
        if modality not in MODALITIES:
            raise ConfigError(f"--modality must be one of {', '.join(MODALITIES)}, got {modality!r}")
        moco = {**d.pop("moco"), **(overrides.pop("moco", None) or {})}
        touch, view = overrides.pop("touch", None) or {}, overrides.pop("view", None) or {}
        touch = {**ENCODER_PRESETS[preset]["touch"], **touch} if modality == "touch" else {}
        view = {**view_preset(preset), **view} if modality == "view" else {}
        latent = {**ENCODER_PRESETS[preset]["latent"], **(overrides.pop("latent", None) or {})}
        kw = {**d, **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), vqvae=Path(vqvae), preset=preset, touch=touch, latent=latent,
                   moco=moco, modality=modality, view=view, **kw)

    def validate(self) -> None:
        self.validate_training()
        if self.modality not in MODALITIES:
            raise ConfigError(f"--modality must be one of {', '.join(MODALITIES)}, got {self.modality!r}")
        for name in ("steps", "batch_size", "ckpt_every", "val_every", "log_every", "max_grasps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if self.batch_size < 2:
            raise ConfigError(f"--batch-size must be ≥ 2 (BatchNorm in the projection heads), got {self.batch_size}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if not 1 <= self.min_grasps <= self.max_grasps:
            raise ConfigError(f"need 1 ≤ min_grasps ≤ max_grasps, got {self.min_grasps}, {self.max_grasps}")
        check_touch_mode(self.touch_mode)
        if self.modality == "view" and self.touch_mode != "grasp":
            raise ConfigError("--touch-mode poke is for touch queries; a --modality view run reads no touches")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"], d["vqvae"] = str(self.store), str(self.out), str(self.vqvae)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ContrastiveTrainConfig":
        kw = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        for k in ("store", "out", "vqvae"):
            kw[k] = Path(kw[k])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "ContrastiveTrainConfig":
        p = Path(path)
        return cls.from_dict(json.loads((p / "config.json" if p.is_dir() else p).read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow; device, cadences and the
        retention may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("steps", "out", "store", "vqvae"))


@dataclass(frozen=True)
class ContrastiveResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step + 104_729)


def query_inputs(modality: str, raw: torch.Tensor, max_grasps: int, generator: torch.Generator | None = None,
                 counts: torch.Tensor | None = None, min_grasps: int = 1) -> torch.Tensor:
    """The query encoder's input of a raw batch: touch = a random grasp subset of the per-object charts
    (``select_grasps``: (B, A, F, 25, 4) → (B, max_grasps · F, 25, 4)); view = the views (B, H, W, 3) as stored."""
    if modality == "touch":
        from ..models.touch_tokens import select_grasps

        return select_grasps(raw, max_grasps, generator, counts=counts, min_grasps=min_grasps)
    return raw


def build_model(cfg: ContrastiveTrainConfig, latent_shape, latent_scale: float = 1.0):
    from ..models.contrastive import MoCoConfig, TouchShapeMoCo

    latent = {**cfg.latent, "in_channels": int(latent_shape[0]), "latent_size": int(latent_shape[1])}
    modality = getattr(cfg, "modality", "touch")
    m = TouchShapeMoCo(MoCoConfig.from_dict({**cfg.moco, "touch": dict(cfg.touch), "latent": latent,
                                             "modality": modality, "view": dict(getattr(cfg, "view", {}))}))
    m.latent_scale.fill_(float(latent_scale))
    return m


@torch.no_grad()
def precise_bn(model, ds: ChartLatentDataset, max_grasps: int, chunk: int = 64) -> None:
    """Recompute the BatchNorm running statistics of every head on ``ds`` (fixed grasps), as "precise BN".

    Training uses batch statistics; the running averages lag behind features that move fast in a
    short run, so before a checkpoint (and validation) they are replaced by the exact statistics of
    the current weights over the train set. Training itself never reads them.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or len(ds) < 2:
        return
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the chunks
    was = model.training
    model.train()
    idx = list(range(len(ds)))
    parts = [idx[i:i + chunk] for i in range(0, len(idx), chunk)]
    if len(parts) > 1 and len(parts[-1]) < 2:
        parts[-2] += parts.pop()
    gen = torch.Generator().manual_seed(54_321)
    for part in parts:
        items = [ds[i] for i in part]
        x = query_inputs(model.modality, torch.stack([it[model.modality] for it in items]), max_grasps, gen)
        z = torch.stack([it["latent"] for it in items]).to(model.latent_scale.device) * model.latent_scale
        model.query(x), model.query_latent(z)
        model.latent_key(z), model.query_key(x)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.train(was)


@torch.no_grad()
def retrieval_top1(model, ds: ChartLatentDataset, max_grasps: int, chunk: int = 64) -> tuple[float, float]:
    """(top-1 of query → momentum latent key among the set's objects, chance level).

    The query is the model's modality: touch = the first max_grasps grasps' charts (a fixed draw),
    view = the object's view. Encoded in chunks of ``chunk`` objects (eval mode: BatchNorm's running stats).
    """
    if len(ds) < 2:
        return float("nan"), float("nan")
    sim = similarity(model, ds, max_grasps, chunk)
    top = sim.argmax(1)
    return float((top == torch.arange(len(ds))).float().mean()), 1.0 / len(ds)


def similarity(model, ds: ChartLatentDataset, max_grasps: int, chunk: int = 64) -> torch.Tensor:
    """(n, n) CPU similarities of each object's query (row) with each object's latent key (column)."""
    gen = torch.Generator().manual_seed(12_345)
    was = model.training
    model.eval()
    qs, ks = [], []
    for s in range(0, len(ds), chunk):
        items = [ds[i] for i in range(s, min(s + chunk, len(ds)))]
        raw = torch.stack([it[model.modality] for it in items])
        qs.append(model.query(query_inputs(model.modality, raw, max_grasps, gen,
                                           counts=torch.full((len(items),), max_grasps))))
        z = torch.stack([it["latent"] for it in items]).to(model.latent_scale.device) * model.latent_scale
        ks.append(model.latent_key(z))
    with torch.no_grad():
        sim = (torch.cat(qs) @ torch.cat(ks).t()).cpu()
    model.train(was)
    return sim


def save_preview(model, ds: ChartLatentDataset, max_grasps: int, path: Path, title: str = "") -> Path | None:
    """PNG: the query × latent-key similarity matrix of ``ds``'s objects (a good encoder: a bright diagonal)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if len(ds) < 2:
        return None
    sim = similarity(model, ds, max_grasps).numpy()
    fig = Figure(figsize=(5.5, 5), dpi=90)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(sim, cmap="viridis")
    fig.colorbar(im, ax=ax)
    ax.set_xlabel("object (latent key)")
    ax.set_ylabel(f"object ({model.modality} query)")
    ax.set_title(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


class ContrastiveRecipe(Recipe):
    """The contrastive encoder's part of a Trainer run: (query, latent) batches and the MoCo loss (Eq. 3)."""

    name = MODEL_NAME
    columns = METRIC_COLUMNS

    def __init__(self, cfg: "ContrastiveTrainConfig"):
        super().__init__(cfg)
        touch = condition_source("touch", cfg.touch_mode)
        self.reads = ("encode", "view" if cfg.modality == "view" else touch.status)
        self.source = SOURCES["view"] if cfg.modality == "view" else touch.array  # what the queries read

    def prepare(self, t: Trainer) -> None:
        from ..runs import vqvae_for_latents

        cfg = self.cfg
        ds = self.ds = ChartLatentDataset(cfg.store, "train", cfg.modality, cfg.touch_mode)
        what = f"an ok latent and {self.source}"
        if len(ds) == 0:
            raise StoreError(f"store {cfg.store} has no object in the train split with {what}; see `t2s-data info`")
        if len(ds) < 2:
            raise StoreError(f"store {cfg.store} has {len(ds)} train object with {what}; contrastive "
                             "training needs at least 2 (negatives, BatchNorm)")
        self.val = ChartLatentDataset(cfg.store, "val", cfg.modality, cfg.touch_mode)
        self.vq_ckpt = vqvae_for_latents(cfg.vqvae, ds.latent_attrs)
        if cfg.modality == "touch" and cfg.max_grasps > ds.info["actions"]:
            raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.info['actions']} "
                              f"{'pokes' if cfg.touch_mode == 'poke' else 'actions'} (`{self.source}`)")

    def build(self, t: Trainer, ck) -> None:
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        t.model = build_model(cfg, self.ds.latent_shape, 1.0 / max(self.ds.latent_std(), 1e-8)).to(t.device)
        self.params = [p for p in t.model.parameters() if p.requires_grad]
        t.optimizer = torch.optim.Adam(self.params, lr=cfg.lr)

    def check_resume(self, t: Trainer, ck, path: Path) -> None:
        if ck.get("model_config") != t.model.model_config():
            raise CheckpointError(f"{path} holds another model config than --out's config.json (e.g. another "
                                  "store's latent size); choose a new --out")

    def before_save(self, t: Trainer) -> None:
        precise_bn(t.model, self.ds, self.cfg.max_grasps)

    def payload(self, t: Trainer) -> dict[str, Any]:
        ds, cfg = self.ds, self.cfg
        return {"vqvae_checkpoint": str(self.vq_ckpt), "latent_sha256": ds.latent_attrs.get("checkpoint_sha256"),
                "latent_shape": list(ds.latent_shape), "fingers": ds.info["fingers"], "actions": ds.info["actions"],
                "max_grasps": cfg.max_grasps, "modality": cfg.modality, "touch_mode": cfg.touch_mode}

    def batches(self, t: Trainer, start_step: int):
        yield from t.loader(self.ds, t.batches_of(len(self.ds), start_step))

    def loss(self, t: Trainer, batch, step: int):
        cfg = self.cfg
        gen = step_generator(cfg.seed, step)
        x = query_inputs(cfg.modality, batch[cfg.modality], cfg.max_grasps, gen, min_grasps=cfg.min_grasps)
        res = t.model.loss(x.to(t.device), batch["latent"].to(t.device), batch["index"].to(t.device))
        return res["loss"], {k: float(v.detach()) for k, v in res.items()}

    def after_update(self, t: Trainer, step: int, m: dict[str, Any]) -> dict[str, Any]:
        return {"step": step, "epoch": t.epoch(step), "lr": m.get("lr", self.cfg.lr), **m}

    def validate(self, t: Trainer, step: int) -> dict[str, Any]:
        precise_bn(t.model, self.ds, self.cfg.max_grasps)
        top1, chance = retrieval_top1(t.model, self.val, self.cfg.max_grasps)
        return {"val_top1": top1, "val_chance": chance}

    def preview(self, t: Trainer, step: int) -> Path | None:
        shown, which = (self.val, "val") if len(self.val) >= 2 else (self.ds, "train")
        return save_preview(t.model, shown, self.cfg.max_grasps, t.out / f"preview-step-{step:09d}.png",
                            f"contrastive ({self.cfg.preset}, {self.cfg.modality}) step {step}: similarity, {which} split")


def run(cfg: ContrastiveTrainConfig, progress: Callable[[int], Any] | None = None) -> ContrastiveResult:
    """Train (or resume) the contrastive touch / view encoder of ``cfg`` (one process: docs/distributed.md)."""
    cfg.validate()
    recipe = ContrastiveRecipe(cfg)
    res = Trainer(cfg, recipe, progress, single_process="MoCo's queue and momentum encoder would need keys "
                                                        "gathered from every rank").fit()
    return ContrastiveResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.seconds,
                             sum(p.numel() for p in recipe.params))


# ---------------------------------------------------------------------------------------------------
# The policy's latent encoder (loading: t2s_train.runs.load_run; into the diffusion: t2s_train.encoders)
# ---------------------------------------------------------------------------------------------------
def encode_latent(model, latent) -> torch.Tensor:
    """Shape latents (B, C, r, r, r) (store units) → (B, dim) features of the CL latent encoder (the policy's state).

    ``model`` is a TouchShapeMoCo or a checkpoint / run folder path.
    """
    if not isinstance(model, torch.nn.Module):
        from ..runs import load_run

        model = load_run(model, kind="contrastive").model
    return model.encode_latent(latent)
