"""Training recipe of TouchCNN on a store's simulated touches: data, loop, checkpoints, resume, logs.

Steps of one iteration (PROTOCOLS.md, "Touch charts and TouchCNN"):

1. a batch of valid touches (status 2) of the train split (``StepBatchSampler``: the batch of a step
   depends only on (seed, step), so a resumed run sees the same batches): tactile images
   (B, 3, 121, 121) in [0, 1] and GT patches (B, K, 3) in the **sensor frame, sim metres**;
2. offsets = TouchCNN(image); chart = template + offsets (sensor frame, metres);
3. ``chart_samples`` points drawn by area on the chart's triangles (generator seeded by (seed, step));
4. L = 9000 × squared Chamfer (both directions summed, metres²) against the GT patch, one Adam step
   (learning rate decayed cosine-wise from ``lr`` to ``lr × lr_final`` over ``steps``).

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
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from t2s_data.tactile import object_scale, require_touches, tactile_images

from ..errors import CheckpointError, ConfigError, StoreError
from ..models.touchcnn import MODEL_NAME, chart_info

log = logging.getLogger(__name__)

CD_SCALE = 9000.0  # PROTOCOLS.md: loss = 9000 × Chamfer (metres²)
METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "chamfer_mm2", "val_chamfer_mm2", "val_flat_chamfer_mm2",
                  "val_improvement", "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md: Adam lr 1e-4, 4,000 points sampled on the chart.
    "paper": {"lr": 1e-4, "batch_size": 32, "steps": 20_000, "chart_samples": 4000},
    # tiny: 10× the learning rate and 1,000 samples so a few minutes of 2 CPU cores beat the template
    "tiny": {"lr": 3e-3, "batch_size": 16, "steps": 150, "chart_samples": 1000, "val_every": 50, "ckpt_every": 50},
}


@dataclass(frozen=True)
class TouchTrainConfig:
    """Everything that determines a TouchCNN training run (written to config.json)."""

    store: Path
    out: Path
    preset: str = "tiny"
    mode: str = "grasp"
    model: dict[str, Any] = field(default_factory=dict)  # TouchCNNConfig.to_dict(); {} = the preset's
    steps: int = 300
    batch_size: int = 32
    lr: float = 1e-3
    chart_samples: int = 1000
    seed: int = 0
    device: str = "auto"
    ckpt_every: int = 50
    log_every: int = 10
    val_every: int = 50
    preview_touches: int = 6
    deterministic: bool = True
    lr_final: float = 0.1
    threads: int = 0  # torch CPU threads (0 = torch's default); 1 is 3× faster on a shared, busy machine

    def lr_at(self, step: int) -> float:
        """Learning rate of optimiser step ``step`` (0-based): cosine from lr to lr × lr_final."""
        import math

        t = min(1.0, step / max(1, self.steps))
        return self.lr * (self.lr_final + (1 - self.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, **overrides) -> "TouchTrainConfig":
        from ..models.touchcnn import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        model_over = overrides.pop("model", None) or {}
        kw = {**DEFAULTS[preset], **{k: v for k, v in overrides.items() if v is not None}}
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
        if not 0 < self.lr < 1 or not 0 < self.lr_final <= 1:
            raise ConfigError(f"lr in (0, 1) and lr_final in (0, 1] expected, got {self.lr}, {self.lr_final}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"] = str(self.store), str(self.out)
        d["model"] = self.model_config().to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TouchTrainConfig":
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        kw["store"], kw["out"] = Path(kw["store"]), Path(kw["out"])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "TouchTrainConfig":
        p = Path(path)
        p = p / "config.json" if p.is_dir() else p
        return cls.from_dict(json.loads(p.read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow, the device may change)."""
        d = self.to_dict()
        for k in ("steps", "device", "out", "store", "preview_touches", "threads"):
            d.pop(k)
        return d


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

@dataclass
class TouchSet:
    """Valid touches (status 2) of some objects, in memory.

    images (n, 3, S, S) uint8; points (n, K, 3) float32 GT patch, sensor frame, sim metres;
    where (n, 3) int64 (object, action, finger).
    """

    images: np.ndarray
    points: np.ndarray
    where: np.ndarray

    def __len__(self) -> int:
        return len(self.images)


def load_touches(store: Path, split: str, mode: str = "grasp") -> TouchSet:
    """Every valid touch of the objects of ``split`` (train / val / test / all) with an ok touch stage."""
    from t2s_data.store import OK, open_store

    from ..charts import world_to_sensor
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
    images, points, where = [], [], []
    grp = g[f"touch/{mode}"]
    for i in np.flatnonzero(ok):
        i = int(i)
        m = np.asarray(grp["status"][i]) == 2
        if not m.any():
            continue
        images.append(tactile_images(g, mode, i, m))
        pts = np.asarray(grp["points"][i])[m]
        loc = world_to_sensor(pts, np.asarray(grp["sensor_pos"][i])[m], np.asarray(grp["sensor_rot"][i])[m],
                              object_scale(g, i))
        points.append(loc.astype(np.float32))
        a, f = np.nonzero(m)
        where.append(np.stack([np.full(len(a), i), a, f], 1))
    if not images:
        return TouchSet(np.zeros((0, 3, 121, 121), np.uint8), np.zeros((0, 1, 3), np.float32), np.zeros((0, 3), np.int64))
    return TouchSet(np.concatenate(images), np.concatenate(points), np.concatenate(where).astype(np.int64))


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
    pick = np.linspace(0, len(touches) - 1, n).round().astype(int)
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

def run(cfg: TouchTrainConfig, progress: Callable[[int], Any] | None = None) -> TouchTrainResult:
    """Train (or resume) TouchCNN as described by ``cfg``; returns the final step's metrics.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size touches, rank 0 validates and writes the run folder.
    """
    from .. import distributed as ddp
    from ..checkpoint import resolve_device

    cfg.validate()
    t_start = time.perf_counter()
    return ddp.launch(resolve_device(cfg.device), lambda dist_ctx, device: _train(cfg, progress, dist_ctx, device, t_start))


def _train(cfg: TouchTrainConfig, progress, dist_ctx, device, t_start: float) -> TouchTrainResult:
    import torch

    from .. import distributed as ddp
    from ..checkpoint import (checkpoint_name, latest_checkpoint, load_checkpoint, metrics_io, open_run_folder,
                              save_checkpoint)
    from ..data import StepBatchSampler
    from ..models.touchcnn import TouchCNN

    mcfg = cfg.model_config()
    train = load_touches(cfg.store, "train", cfg.mode)
    val = load_touches(cfg.store, "val", cfg.mode)
    if len(train) == 0:
        raise ConfigError(f"store {cfg.store} has no valid touch (status 2) in the train split; "
                          "see `t2s-data info` and `t2s-data render-touch`")
    if train.images.shape[-1] != mcfg.image_size:
        raise ConfigError(f"store {cfg.store} holds {train.images.shape[-1]}² tactile images, the model expects "
                          f"{mcfg.image_size}²")
    out = open_run_folder(cfg, write=dist_ctx.is_main)

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    model = TouchCNN(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step = 0
    latest = latest_checkpoint(out)
    if latest is not None:
        ck = load_checkpoint(latest)
        if ck.get("model_name") != MODEL_NAME or ck.get("model_config") != mcfg.to_dict():
            raise CheckpointError(f"{latest} holds another model than --out's config.json; choose a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["torch_rng"])
        step = int(ck["step"])
        log.info("resuming from %s (step %d)", latest, step)
    resumed_from = step
    rows: list[dict[str, Any]] = metrics_io(out / "metrics.csv", METRIC_COLUMNS, upto=step)
    sampler = StepBatchSampler(len(train), cfg.batch_size * dist_ctx.world_size, cfg.seed, cfg.steps, start_step=step)
    net = ddp.wrap(model, dist_ctx, device)
    ck_path = latest
    last: dict[str, float] = {}

    def checkpoint(s: int) -> Path:
        p = out / checkpoint_name(s)
        save_checkpoint(p, {"model_name": MODEL_NAME, "model_config": mcfg.to_dict(), "chart": chart_info(),
                            "model": model.state_dict(), "optimizer": opt.state_dict(),
                            "torch_rng": torch.get_rng_state(), "step": s, "train_config": cfg.to_dict()})
        metrics_io(out / "metrics.csv", METRIC_COLUMNS, rows)
        return p

    model.train()
    with (progress(cfg.steps - step) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for idx in ddp.ShardedBatches(sampler, dist_ctx):
            idx = np.asarray(idx, np.int64)
            img = to_input(train.images[idx], device)
            gt = torch.as_tensor(train.points[idx], device=device)
            lr = cfg.lr_at(step)
            for group in opt.param_groups:
                group["lr"] = lr
            gen = torch.Generator().manual_seed(ddp.rank_seed(cfg.seed, dist_ctx) * 1_000_003 + step + 7)
            cd = chart_chamfer_mm2(net(img), gt, cfg.chart_samples, gen)
            loss = CD_SCALE * 1e-6 * cd.mean()  # 9000 × Chamfer in metres²
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            last = {"step": step, "epoch": (step - 1) // sampler.per_epoch, "lr": lr,
                    "loss": ddp.mean(float(loss.detach()), dist_ctx, device),
                    "chamfer_mm2": ddp.mean(float(cd.detach().mean()), dist_ctx, device)}
            is_val = step % cfg.val_every == 0 or step == cfg.steps
            if is_val and dist_ctx.is_main:
                last.update(evaluate(model, val, device, cfg.chart_samples))
            if step % cfg.log_every == 0 or is_val:
                row = {k: (repr(float(v)) if isinstance(v, float) else v) for k, v in last.items()}
                row["seconds"] = f"{time.perf_counter() - t_start:.2f}"
                rows.append(row)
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
    preview = None
    if step > resumed_from and dist_ctx.is_main:  # validation touches (train ones when the val split has none)
        shown, which = (val, "val") if len(val) else (train, "train (no val touches)")
        preview = save_preview(model, shown, device, out / f"preview-step-{step:09d}.png", cfg.preview_touches,
                               title=f"TouchCNN ({cfg.preset}) step {step}: GT patch (black), predicted chart "
                                     f"(orange), flat template (grey); {which} split, sensor frame (mm)")
    return TouchTrainResult(out, step, resumed_from, ck_path,
                            {k: v for k, v in last.items() if isinstance(v, (int, float))}, preview,
                            time.perf_counter() - t_start)
