"""Training recipe of TouchCNN on a store's simulated touches: data, loop, checkpoints, resume, logs.

Steps of one iteration (PROTOCOLS.md, "Touch charts and TouchCNN"):

1. a batch of valid touches (status 2) of the train split (``StepBatchSampler``: the batch of a step
   depends only on (seed, step), so a resumed run sees the same batches): tactile images
   (B, 3, 121, 121) in [0, 1] and GT patches (B, K, 3) in the **sensor frame, sim metres**;
2. offsets = TouchCNN(image); chart = template + offsets (sensor frame, metres);
3. ``chart_samples`` points drawn by area on the chart's triangles (generator seeded by (seed, step));
4. L = 9000 × squared Chamfer (both directions summed, metres²) against the GT patch, one Adam step
   (learning rate decayed cosine-wise from ``lr`` to ``lr × lr_min_ratio`` over ``steps``).

Validation: the same Chamfer (reported in mm², sensor frame) on every valid touch of the val split,
with samples drawn from a fixed generator, next to the flat template placed at the sensor pose
(offsets 0; the baseline of the issue's quality bar).

The run folder holds ``config.json`` (``TouchTrainConfig.load``), ``step-*.ckpt`` checkpoints
(``model_name: "touchcnn"``, ``model_config``, ``chart``: the template's vertices / spacing),
``metrics.csv`` and ``preview-step-*.png`` (predicted vs GT charts on validation touches).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from t2s_data.stages.touch import MODES as TOUCH_MODES
from t2s_data.tactile import object_scale, render_touches, require_touches, stored_touches

from ..data import even_picks
from ..errors import CheckpointError, ConfigError, StoreError
from ..models.touchcnn import MODEL_NAME, chart_info
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

CD_SCALE = 9000.0  # PROTOCOLS.md: loss = 9000 × Chamfer (metres²)
METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "chamfer_mm2", "val_chamfer_mm2", "val_flat_chamfer_mm2",
                  "val_improvement", "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md: Adam lr 1e-4, 4,000 points sampled on the chart.
    "paper": {"lr": 1e-4, "batch_size": 32, "steps": 20_000, "chart_samples": 4000, "lr_decay": "cosine",
              "lr_min_ratio": 0.1},
    # tiny: 10× the learning rate and 1,000 samples so a few minutes of 2 CPU cores beat the template
    "tiny": {"lr": 3e-3, "batch_size": 16, "steps": 150, "chart_samples": 1000, "val_every": 50, "ckpt_every": 50,
             "lr_decay": "cosine", "lr_min_ratio": 0.1},
}


@dataclass(frozen=True)
class TouchTrainConfig(TrainingOptions):
    """Everything that determines a TouchCNN training run (written to config.json); the learning-rate
    schedule (the presets: cosine to 0.1 × lr), precision, EMA … are the Trainer's (``TrainingOptions``)."""

    store: Path = field(metadata={"help": "t2s store with touches (t2s-data render-touch)"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv, previews"})
    preset: str = option("tiny", "preset of DEFAULTS and the model (models/touchcnn.py get_preset)")
    mode: str = option("grasp", "touches to train on", TOUCH_MODES)
    model: dict[str, Any] = field(default_factory=dict,
                                  metadata={"help": "TouchCNNConfig.to_dict(); {} = the preset's"})
    steps: int = option(300, "total optimiser steps")
    batch_size: int = option(32, "touches per step")
    lr: float = option(1e-3, "Adam learning rate")
    chart_samples: int = option(1000, "points sampled on each predicted chart for the Chamfer loss")
    seed: int = option(0, "seed of initialisation, batch order and chart sampling")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(50, "checkpoint every N steps (and at the end)")
    log_every: int = option(10, "a metrics.csv row every N steps")
    val_every: int = option(50, "validation Chamfer every N steps (and at the end)")
    bn_batches: int = option(16, "train batches that re-estimate BatchNorm's statistics (a plain average, the "
                                 "weights fixed) before each validation and so in every validated checkpoint; "
                                 "0 = keep the running averages")
    val_touches: int = option(0, "validate on about this many val touches, from objects spread over the split "
                                 "(0 = every val touch)")
    preview_touches: int = option(6, "validation touches in the preview PNG")
    deterministic: bool = option(True, "torch's deterministic algorithms (bit-identical reruns on CPU)")
    threads: int = option(0, "torch CPU threads (0 = torch's default; 1 is 3× faster on a shared, busy machine)")
    cache_objects: int = option(64, "objects' touches held in memory at once (the data streams from the store)")

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, **overrides) -> "TouchTrainConfig":
        from ..models.touchcnn import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        model_over = overrides.pop("model", None) or {}
        kw = {**DEFAULTS[preset], **{_RENAMED.get(k, k): v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), preset=preset, model=get_preset(preset, **model_over).to_dict(), **kw)

    def model_config(self):
        from ..models.touchcnn import TouchCNNConfig, get_preset

        return TouchCNNConfig.from_dict(self.model) if self.model else get_preset(self.preset)

    def validate(self) -> None:
        self.model_config().validate()
        if self.mode not in ("grasp", "poke"):
            raise ConfigError(f"--mode must be grasp or poke, got {self.mode!r}")
        for name in ("steps", "batch_size", "chart_samples", "ckpt_every", "log_every", "val_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"lr in (0, 1) expected, got {self.lr}")
        if self.cache_objects < 1:
            raise ConfigError(f"cache_objects ≥ 1 expected, got {self.cache_objects}")
        if self.bn_batches < 0:
            raise ConfigError(f"--bn-batches must be ≥ 0, got {self.bn_batches}")
        if self.val_touches < 0:
            raise ConfigError(f"--val-touches must be ≥ 0, got {self.val_touches}")
        self.validate_training()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"] = str(self.store), str(self.out)
        d["model"] = self.model_config().to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TouchTrainConfig":
        known = {f.name for f in fields(cls)}
        if "lr_final" in d and "lr_decay" not in d:  # a run from before the Trainer: cosine to lr_final
            d = {**d, "lr_decay": "cosine"}
        kw = {_RENAMED.get(k, k): v for k, v in d.items() if _RENAMED.get(k, k) in known}
        kw["store"], kw["out"] = Path(kw["store"]), Path(kw["out"])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "TouchTrainConfig":
        p = Path(path)
        p = p / "config.json" if p.is_dir() else p
        return cls.from_dict(json.loads(p.read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow; device, threads, cadences,
        retention and the cache may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("steps", "out", "store", "threads", "cache_objects", "val_touches"))


_RENAMED = {"lr_final": "lr_min_ratio"}


@dataclass(frozen=True)
class TouchTrainResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    preview: Path | None
    seconds: float


# --- data ------------------------------------------------------------------------------------------

class TouchSet:
    """The valid touches (status 2) of some objects, streamed from the store.

    ``images[k]`` (…, 3, S, S) uint8 and ``points[k]`` (…, K, 3) float32 (GT patch, sensor frame, sim
    metres) take an int, a slice or an index array; ``where`` (n, 3) int64 is (object, action,
    finger) of each touch, in object then (action, finger) order. Only the index is held in memory;
    the stored touches (uint16 depth) of the ``cache_objects`` objects used last are kept (memory does not
    grow with the store), and only the rows asked for are rendered into tactile images: a batch of 16
    touches from 16 objects renders 16 images, not every touch of those objects.
    """

    def __init__(self, g, mode: str, where: np.ndarray, cache_objects: int = 64):
        self.g, self.mode, self.where, self.cache_objects = g, mode, where, max(1, int(cache_objects))
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._first: dict[int, int] = {}  # object → its first row in ``where``
        for k, o in enumerate(where[:, 0].tolist()):
            self._first.setdefault(o, k)
        self.images, self.points = _Rows(self, 0), _Rows(self, 1)

    def __len__(self) -> int:
        return len(self.where)

    def _object(self, i: int) -> tuple[tuple[str, np.ndarray], np.ndarray]:
        """((kind, stored touches), points) of object i's valid touches (read once while it stays in the cache)."""
        from ..charts import world_to_sensor

        if i in self._cache:
            self._cache[i] = self._cache.pop(i)  # most recently used last
            return self._cache[i]
        g, grp = self.g, self.g[f"touch/{self.mode}"]
        m = np.asarray(grp["status"][i]) == 2
        raw = stored_touches(g, self.mode, i, m)
        pts = np.asarray(grp["points"][i])[m]
        loc = world_to_sensor(pts, np.asarray(grp["sensor_pos"][i])[m], np.asarray(grp["sensor_rot"][i])[m],
                              object_scale(g, i)).astype(np.float32)
        while len(self._cache) >= self.cache_objects:
            self._cache.pop(next(iter(self._cache)))
        self._cache[i] = (raw, loc)
        return raw, loc

    def rows(self, which: int, idx) -> np.ndarray:
        ks = np.arange(len(self))[idx]
        single = np.ndim(ks) == 0
        ks = np.atleast_1d(ks)
        if not len(ks):
            shape = (0, 3, 121, 121) if which == 0 else (0, 1, 3)
            return np.zeros(shape, np.uint8 if which == 0 else np.float32)
        objs = self.where[ks, 0]
        rs = ks - np.asarray([self._first[int(o)] for o in objs])
        parts = [None] * len(ks)
        for o in dict.fromkeys(objs.tolist()):  # each object's rows in one read and one render call
            sel = np.flatnonzero(objs == o)
            data = self._object(o)[which]
            got = render_touches(data[0], data[1][rs[sel]]) if which == 0 else data[rs[sel]]
            for q, row in zip(sel, got):
                parts[q] = row
        out = np.stack(parts)
        return out[0] if single else out


class _Rows:
    """``TouchSet.images`` / ``.points``: rows fetched on indexing."""

    def __init__(self, ts: TouchSet, which: int):
        self.ts, self.which = ts, which

    def __getitem__(self, idx) -> np.ndarray:
        return self.ts.rows(self.which, idx)

    def __len__(self) -> int:
        return len(self.ts)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.ts), *np.shape(self.ts.rows(self.which, 0))) if len(self.ts) else (0,)


def load_touches(store: Path, split: str, mode: str = "grasp", cache_objects: int = 64) -> TouchSet:
    """Every valid touch of the objects of ``split`` (train / val / test / all) with an ok touch stage,
    streamed (``TouchSet``): only the statuses are read here."""
    from t2s_data.store import OK, open_store

    from ..data import SPLITS

    g = open_store(Path(store), "r")
    require_touches(g, store, mode)
    n = int(g.attrs["objects"])
    st_name = f"status/touch-{mode}"
    ok = (g[st_name][:] == OK) if st_name in g else np.ones(n, bool)
    if "status/import-activevt" in g and mode == "grasp":
        ok |= g["status/import-activevt"][:] == OK
    if split != "all":
        if split not in SPLITS:
            raise StoreError(f"unknown split {split!r}; available: {', '.join([*SPLITS, 'all'])}")
        ok &= np.isin(np.asarray([str(s) for s in g["split"][:]]), SPLITS[split])
    where = []
    status = g[f"touch/{mode}/status"]
    for i in np.flatnonzero(ok):
        m = np.asarray(status[int(i)]) == 2
        a, f = np.nonzero(m)
        if len(a):
            where.append(np.stack([np.full(len(a), int(i)), a, f], 1))
    where = np.concatenate(where).astype(np.int64) if where else np.zeros((0, 3), np.int64)
    return TouchSet(g, mode, where, cache_objects)


def recalibrate_batchnorm(model, touches: TouchSet, device, batches: int, batch_size: int, seed: int) -> None:
    """Re-estimate every BatchNorm layer's running mean and variance as the plain average over ``batches``
    random batches of ``touches`` (weights unchanged; "precise BN").

    Why: the momentum averages that BatchNorm keeps while training lag behind the weights; on the CPU
    protocol's 1,200-object store the step-400 TouchCNN's val charts were no better than the flat
    template in eval mode (median Chamfer 59 mm² against 63), and 12× better (5.1) with batch statistics.
    Training itself is unaffected (train mode normalises by the batch), so resumed runs stay exact."""
    import torch

    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or batches < 1 or len(touches) == 0:
        return
    was, momenta = model.training, [m.momentum for m in bns]
    rng = np.random.default_rng(seed)
    try:
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the batches below
        model.train()
        with torch.no_grad():
            for _ in range(batches):
                idx = np.sort(rng.choice(len(touches), size=min(batch_size, len(touches)), replace=False))
                model(to_input(touches.images[idx], device))
    finally:
        for m, mom in zip(bns, momenta):
            m.momentum = mom
        model.train(was)


def subset_objects(touches: TouchSet, n: int) -> TouchSet:
    """The touches of objects spread evenly over ``touches``' objects, about ``n`` touches in all (whole
    objects, so a validation reads few objects from the store), in the original order."""
    objs = np.unique(touches.where[:, 0])
    per = len(touches) / len(objs)
    k = max(1, min(len(objs), int(np.ceil(n / per))))
    chosen = objs[even_picks(len(objs), k)]
    return TouchSet(touches.g, touches.mode, touches.where[np.isin(touches.where[:, 0], chosen)],
                    touches.cache_objects)


# --- loss and validation ---------------------------------------------------------------------------

def chart_chamfer_mm2(offsets, gt_points, n_samples: int, generator):
    """(torch) squared Chamfer (B,) in mm² between area samples on template+offsets and the GT patch.

    offsets (B, 25, 3) and gt_points (B, K, 3) in the sensor frame, metres.
    """
    import torch

    from ..charts import chamfer, sample_chart_points, template

    verts = (torch.as_tensor(template(), dtype=offsets.dtype, device=offsets.device) + offsets) * 1e3
    samples = sample_chart_points(verts, n_samples, generator)
    return chamfer(samples, gt_points * 1e3)


def to_input(images_u8, device):
    import torch

    return torch.as_tensor(images_u8, device=device).float() / 255.0


def evaluate(model, touches: TouchSet, device, n_samples: int, seed: int = 12_345,
             batch_size: int = 64) -> dict[str, float]:
    """Mean val Chamfer (mm², sensor frame) of the model's charts and of the flat template."""
    import torch

    if len(touches) == 0:
        return {"val_chamfer_mm2": float("nan"), "val_flat_chamfer_mm2": float("nan"), "val_improvement": float("nan")}
    was = model.training
    model.eval()
    gen_m, gen_f = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
    cd_m, cd_f = [], []
    with torch.no_grad():
        for s in range(0, len(touches), batch_size):
            img = to_input(touches.images[s:s + batch_size], device)
            gt = torch.as_tensor(touches.points[s:s + batch_size], device=device)
            off = model(img)
            cd_m += chart_chamfer_mm2(off, gt, n_samples, gen_m).tolist()
            cd_f += chart_chamfer_mm2(torch.zeros_like(off), gt, n_samples, gen_f).tolist()
    model.train(was)
    m, f = float(np.mean(cd_m)), float(np.mean(cd_f))
    return {"val_chamfer_mm2": m, "val_flat_chamfer_mm2": f, "val_improvement": 1.0 - m / f}


def save_preview(model, touches: TouchSet, device, path: Path, n: int, title: str = "") -> Path | None:
    """PNG: per validation touch, its tactile image above the GT patch (black) and the predicted chart
    (orange) and flat template (grey wireframe) in the sensor frame (mm)."""
    import torch
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..charts import chamfer_np, faces, template

    n = min(n, len(touches))
    if n == 0:
        return None
    pick = even_picks(len(touches), n)
    was = model.training
    model.eval()
    with torch.no_grad():
        off = model(to_input(touches.images[pick], device)).cpu().numpy().astype(np.float64)
    model.train(was)
    fig = Figure(figsize=(3.0 * n, 6.2), dpi=90)
    FigureCanvasAgg(fig)
    F, T = faces(), template() * 1e3
    for j, k in enumerate(pick):
        ax = fig.add_subplot(2, n, j + 1)
        ax.imshow(np.moveaxis(touches.images[k], 0, -1))
        o, a, f = touches.where[k]
        ax.set_title(f"obj {o} action {a} finger {f}", fontsize=8)
        ax.axis("off")
        ax = fig.add_subplot(2, n, n + j + 1, projection="3d")
        gt = touches.points[k] * 1e3
        v = T + off[j] * 1e3
        ax.scatter(gt[:, 0], gt[:, 1], gt[:, 2], s=1, c="k")
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=F, color=(0.95, 0.6, 0.3), alpha=0.6, edgecolor="C1")
        ax.plot_wireframe(T[:, 0].reshape(5, 5), T[:, 1].reshape(5, 5), T[:, 2].reshape(5, 5), color="0.6", lw=0.5)
        ax.set_zlim(-5, 5)
        ax.set_title(f"CD {chamfer_np(v, gt):.2f} mm² (vertices)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


# --- the loop --------------------------------------------------------------------------------------

class TouchCNNRecipe(Recipe):
    """TouchCNN's part of a Trainer run: batches of valid touches, the Chamfer loss of step 4."""

    name = MODEL_NAME
    columns = METRIC_COLUMNS
    reads = ("touch-grasp", "touch-poke", "import-activevt", "sdf")
    best = ("val_chamfer_mm2", "min")

    def prepare(self, t: Trainer) -> None:
        cfg = self.cfg
        self.mcfg = cfg.model_config()
        self.train = load_touches(cfg.store, "train", cfg.mode, cfg.cache_objects)
        self.val = load_touches(cfg.store, "val", cfg.mode, cfg.cache_objects)
        if cfg.val_touches and len(self.val) > cfg.val_touches:
            self.val = subset_objects(self.val, cfg.val_touches)
        if len(self.train) == 0:
            raise ConfigError(f"store {cfg.store} has no valid touch (status 2) in the train split; "
                              "see `t2s-data info` and `t2s-data render-touch`")
        if self.train.images.shape[-1] != self.mcfg.image_size:
            raise ConfigError(f"store {cfg.store} holds {self.train.images.shape[-1]}² tactile images, the model "
                              f"expects {self.mcfg.image_size}²")

    def build(self, t: Trainer, ck) -> None:
        import torch

        from .. import distributed as ddp
        from ..models.touchcnn import TouchCNN

        cfg = self.cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        t.model = TouchCNN(self.mcfg).to(t.device)
        t.optimizer = torch.optim.Adam(t.model.parameters(), lr=cfg.lr)
        self.net = ddp.wrap(t.model, t.dist, t.device)

    def model_config(self, t: Trainer) -> dict[str, Any]:
        return self.mcfg.to_dict()

    def check_resume(self, t: Trainer, ck, path: Path) -> None:
        if ck.get("model_name") != MODEL_NAME or ck.get("model_config") != self.mcfg.to_dict():
            raise CheckpointError(f"{path} holds another model than --out's config.json; choose a new --out")

    def restore(self, t: Trainer, ck) -> None:
        import torch

        torch.set_rng_state(ck["torch_rng"])

    def payload(self, t: Trainer) -> dict[str, Any]:
        import torch

        return {"chart": chart_info(), "torch_rng": torch.get_rng_state()}

    def batches(self, t: Trainer, start_step: int):
        for idx in t.batches_of(len(self.train), start_step):
            yield np.asarray(idx, np.int64)

    def loss(self, t: Trainer, idx, step: int):
        import torch

        from .. import distributed as ddp

        img = to_input(self.train.images[idx], t.device)
        gt = torch.as_tensor(self.train.points[idx], device=t.device)
        gen = torch.Generator().manual_seed(ddp.rank_seed(self.cfg.seed, t.dist) * 1_000_003 + step + 7)
        cd = chart_chamfer_mm2(self.net(img), gt, self.cfg.chart_samples, gen)
        loss = CD_SCALE * 1e-6 * cd.mean()  # 9000 × Chamfer in metres²
        return loss, {"loss": ddp.mean(float(loss.detach()), t.dist, t.device),
                      "chamfer_mm2": ddp.mean(float(cd.detach().mean()), t.dist, t.device)}

    def after_update(self, t: Trainer, step: int, m: dict[str, Any]) -> dict[str, Any]:
        return {"step": step, "epoch": t.epoch(step), "lr": m.get("lr", self.cfg.lr), **m}

    def validate(self, t: Trainer, step: int) -> dict[str, Any]:
        # every rank re-estimates (the same draws), so the replicas stay equal
        recalibrate_batchnorm(t.model, self.train, t.device, self.cfg.bn_batches, self.cfg.batch_size,
                              seed=self.cfg.seed * 1_000_003 + step)
        return evaluate(t.model, self.val, t.device, self.cfg.chart_samples) if t.dist.is_main else {}

    def preview(self, t: Trainer, step: int) -> Path | None:
        shown, which = (self.val, "val") if len(self.val) else (self.train, "train (no val touches)")
        return save_preview(t.model, shown, t.device, t.out / f"preview-step-{step:09d}.png", self.cfg.preview_touches,
                            title=f"TouchCNN ({self.cfg.preset}) step {step}: GT patch (black), predicted chart "
                                  f"(orange), flat template (grey); {which} split, sensor frame (mm)")


def run(cfg: TouchTrainConfig, progress: Callable[[int], Any] | None = None) -> TouchTrainResult:
    """Train (or resume) TouchCNN as described by ``cfg``; returns the final step's metrics.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size touches, rank 0 validates and writes the run folder.
    """
    cfg.validate()
    res = Trainer(cfg, TouchCNNRecipe(cfg), progress).fit()
    return TouchTrainResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.preview,
                            res.seconds)
