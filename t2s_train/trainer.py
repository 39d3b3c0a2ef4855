"""One training loop for every recipe: resume, checkpoints, metrics, validation, precision, EMA, DDP.

A recipe (``t2s_train.recipes.*``) supplies what is its own: the data, the model and optimiser, the
loss of a batch (or a whole step, for the policy's rounds), validation and previews, and the extra
state its checkpoints carry. The ``Trainer`` owns everything else, once:

- the run folder (``config.json``, ``run.json``, ``step-*.ckpt``, ``metrics.csv``, previews,
  TensorBoard events under ``tb/``) and resume from its latest checkpoint (a truncated latest one
  falls back to the one before, with a warning); a run resumed with another store, or a store whose
  content changed, is refused (``run.json`` records the store and a fingerprint of what it read);
- cadences: checkpoints (``ckpt_every``; ``keep_last`` newest kept, plus ``best.ckpt`` by the
  recipe's validation metric), validation (``val_every``), metrics rows (``log_every``);
- the optimiser step (``update``): autocast in ``precision`` (fp32 | bf16 | fp16, the latter with a
  gradient scaler), ``grad_accum`` micro-batches per step, global-norm clipping (``grad_clip``),
  the learning rate per step (``warmup_steps``, then ``lr_decay`` constant | cosine | linear: ``scheduled_lr``), an
  exponential moving average of the weights (``ema``), used by sampling and evaluation when present;
- data-parallel training under ``torchrun`` (``t2s_train.distributed``), device and threads, and the
  progress bar, which counts steps.

With the default options (fp32, no EMA, no clipping, one micro-batch, constant lr) a step performs
exactly the operations the recipes performed before the Trainer existed, so their results are the
same bit for bit (tests/test_layering.py compares weights and metrics with a recorded fingerprint).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import torch
from torch import nn

from t2s_data.runfolder import checkpoint_name, list_checkpoints, write_text_atomic

from .errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16", "fp16")
LR_DECAYS = ("constant", "cosine", "linear")
BEST = "best.ckpt"
# options that may change between a run and its resume (cadences, retention, loading): not in identity()
VOLATILE = ("ckpt_every", "val_every", "log_every", "keep_last", "loader_workers", "tensorboard", "device",
            "preview_objects", "preview_touches")


def _open_progress(progress: Callable[..., Any], total: int) -> Any:
    """``progress(total, unit="steps")`` where the factory takes a unit (``t2s_data.ui.progress_bar``), else
    ``progress(total)``: the bar counts optimiser steps."""
    import inspect

    try:
        params = inspect.signature(progress).parameters
    except (TypeError, ValueError):
        params = {}
    takes_unit = "unit" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return progress(total, unit="steps") if takes_unit else progress(total)


def option(default: Any, help: str, choices: Sequence[str] | None = None) -> Any:
    """A config dataclass field with a default and its help (``metadata["help"]``), from which
    ``t2s-train``'s options are derived (``t2s_train._cli_util.recipe_options``); ``choices``: the
    values an enumerated option takes (shown as ``[a|b|c]`` and checked by the command line). A field
    without a default (a required option) or with a ``default_factory`` gives its help as
    ``field(metadata={"help": …})``."""
    meta: dict[str, Any] = {"help": help}
    if choices is not None:
        meta["choices"] = tuple(choices)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True, kw_only=True)
class TrainingOptions:
    """The options of every recipe's config (``t2s-train <recipe> --precision bf16 --ema 0.999 …``)."""

    precision: str = option("fp32", "autocast of the forward pass (fp16 adds a gradient scaler)", PRECISIONS)
    ema: float = option(0.0, "decay of an exponential moving average of the weights (e.g. 0.999), used for sampling "
                              "and evaluation; 0 = none")
    ema_warmup: bool = option(False, "EMA decay min(ema, (1 + n) / (10 + n)) after n updates (as diffusers' EMAModel): "
                                     "a short run's average forgets the random initialisation")
    grad_clip: float = option(0.0, "clip the global gradient norm to this; 0 = no clipping")
    grad_accum: int = option(1, "micro-batches per optimiser step (each batch is split into this many)")
    warmup_steps: int = option(0, "linear learning-rate warm-up over the first N steps")
    lr_decay: str = option("constant", "learning rate after warm-up (to lr-min-ratio × lr)", LR_DECAYS)
    lr_min_ratio: float = option(0.0, "final learning rate of the decay, as a fraction of lr")
    keep_last: int = option(0, "step checkpoints kept (the newest N; 0 = all), besides best.ckpt")
    loader_workers: int = option(0, "DataLoader worker processes (pinned memory on CUDA)")
    tensorboard: bool = option(True, "TensorBoard event files under OUT/tb (scalars, previews)")

    def lr_at(self, step: int) -> float:
        """Learning rate of optimiser step ``step`` (0-based) of this config's ``lr`` and ``steps``."""
        return scheduled_lr(self.lr, step, self.steps, self.warmup_steps, self.lr_decay, self.lr_min_ratio)

    def validate_training(self) -> None:
        if self.precision not in PRECISIONS:
            raise ConfigError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.lr_decay not in LR_DECAYS:
            raise ConfigError(f"--lr-decay must be one of {', '.join(LR_DECAYS)}, got {self.lr_decay!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ConfigError(f"--ema must be in [0, 1) (0 = off, e.g. 0.999), got {self.ema}")
        if self.grad_clip < 0 or self.grad_accum < 1 or self.warmup_steps < 0 or self.keep_last < 0:
            raise ConfigError(f"--grad-clip ≥ 0, --grad-accum ≥ 1, --warmup-steps ≥ 0 and --keep-last ≥ 0 expected, "
                              f"got {self.grad_clip}, {self.grad_accum}, {self.warmup_steps}, {self.keep_last}")
        if self.loader_workers < 0 or not 0.0 <= self.lr_min_ratio <= 1.0:
            raise ConfigError(f"--loader-workers ≥ 0 and --lr-min-ratio in [0, 1] expected, got "
                              f"{self.loader_workers}, {self.lr_min_ratio}")


def training_fields() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(TrainingOptions))


def identity_of(cfg: Any, drop: Iterable[str] = ()) -> dict[str, Any]:
    """A recipe config's identity: ``to_dict()`` without the volatile options (``VOLATILE``) and ``drop``
    (the options a resumed run may change: steps, paths checked elsewhere)."""
    d = cfg.to_dict()
    for k in (*VOLATILE, *drop):
        d.pop(k, None)
    return d


def scheduled_lr(base: float, step: int, steps: int, warmup: int = 0, decay: str = "constant",
                 min_ratio: float = 0.0) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``steps``: linear warm-up over ``warmup``
    steps, then ``decay`` from ``base`` to ``min_ratio · base`` at the last step."""
    if step < warmup:
        return base * (step + 1) / warmup
    if decay == "constant":
        return base
    t = min(1.0, (step - warmup) / max(1, steps - warmup))
    if decay == "cosine":
        return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * t)))
    return base * (min_ratio + (1 - min_ratio) * (1 - t))


class EMA:
    """Exponential moving average of a model's floating-point parameters and buffers:
    ``shadow ← decay · shadow + (1 − decay) · weight`` after every optimiser step (the shadow starts
    at the initial weights). Integer buffers (counters) are copied."""

    def __init__(self, model: nn.Module, decay: float, warmup: bool = False):
        self.decay, self.warmup = float(decay), bool(warmup)
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay_at(self, updates: int) -> float:
        """The decay of update number ``updates`` (0-based): ``decay``, or with warm-up min(decay, (1 + n) / (10 + n))."""
        return min(self.decay, (1.0 + updates) / (10.0 + updates)) if self.warmup else self.decay

    @torch.no_grad()
    def update(self, model: nn.Module, updates: int = 0) -> None:
        d = self.decay_at(updates)
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if v.is_floating_point():
                s.mul_(d).add_(v.detach().to(s.dtype), alpha=1.0 - d)
            else:
                s.copy_(v)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for k, v in state.items():
            self.shadow[k].copy_(v)

    @contextlib.contextmanager
    def applied(self, model: nn.Module) -> Iterator[None]:
        """The model with the EMA weights inside the block (its own weights restored after)."""
        own = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.shadow)
        try:
            yield
        finally:
            model.load_state_dict(own)


def split_batch(batch: Any, parts: int) -> list[Any]:
    """A batch (tensor, array, or dict / tuple / list of them) cut into ``parts`` micro-batches along dim 0."""
    if parts == 1:
        return [batch]
    if isinstance(batch, dict):
        cut = {k: split_batch(v, parts) for k, v in batch.items()}
        return [{k: cut[k][i] for k in batch} for i in range(parts)]
    if isinstance(batch, (tuple, list)):
        cut = [split_batch(v, parts) for v in batch]
        return [type(batch)(c[i] for c in cut) for i in range(parts)]
    n = len(batch)
    if n < parts:
        raise ConfigError(f"--grad-accum {parts} exceeds the batch of {n}; lower it or raise --batch-size")
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [batch[bounds[i]:bounds[i + 1]] for i in range(parts)]


def batch_size_of(batch: Any) -> int:
    if isinstance(batch, dict):
        return batch_size_of(next(iter(batch.values())))
    if isinstance(batch, (tuple, list)):
        return batch_size_of(batch[0])
    return len(batch)


def store_fingerprint(store: Any, stages: Iterable[str]) -> dict[str, Any]:
    """What a run read from its store: the configs of the stages it reads and a digest of the ids."""
    from t2s_data.pipeline import store_attrs
    from t2s_data.store import open_store

    attrs = store_attrs(store) or {}
    recorded = attrs.get("stages", {})
    g = open_store(store, "r")
    n = int(g.attrs.get("objects", 0))
    ids = "\x00".join(str(x) for x in g["ids"][:]) if n and "ids" in g else ""
    return {"objects": n, "ids_sha256": hashlib.sha256(ids.encode()).hexdigest(),
            "stages": {s: recorded.get(s, {}).get("config") for s in sorted(stages) if s in recorded}}


class Recipe:
    """What a recipe gives the Trainer. Subclasses set ``name`` (the checkpoint's ``model_name``) and
    ``columns`` (metrics.csv), and implement ``build`` and either ``loss`` (with ``batches``) or
    ``train_step``; the rest has defaults."""

    name: str = ""
    columns: list[str] = []
    reads: tuple[str, ...] = ()  # the store stages it reads (their configs fingerprint the run's data)
    best: tuple[str, str] | None = None  # (metric, "min" | "max") choosing best.ckpt among validations
    validates: bool = True  # False: no validation cadence (rows at log_every and the last step)

    def __init__(self, cfg: Any):
        self.cfg = cfg

    # --- required ---
    def build(self, t: "Trainer", ck: dict[str, Any] | None) -> None:
        """Load data, seed, build ``t.model`` and ``t.optimizer`` (``ck``: the checkpoint resumed from)."""
        raise NotImplementedError

    def batches(self, t: "Trainer", start_step: int) -> Iterable[Any]:
        """One item per remaining step (a batch, or what ``train_step`` takes)."""
        raise NotImplementedError

    def loss(self, t: "Trainer", batch: Any, step: int) -> tuple[torch.Tensor, dict[str, Any]]:
        """The loss of a (micro-)batch at 0-based ``step`` and the metrics it reports."""
        raise NotImplementedError

    # --- optional ---
    def prepare(self, t: "Trainer") -> None:
        """Checks of the inputs before the run folder is created (raise ConfigError / StoreError)."""

    def train_mode(self, t: "Trainer") -> None:
        t.model.train()

    def total_steps(self, t: "Trainer") -> int:
        return int(self.cfg.steps)

    def train_step(self, t: "Trainer", item: Any, step: int) -> dict[str, Any]:
        """One step: by default one optimiser update on ``item`` (``Trainer.update``); the policy's
        round overrides it and calls ``t.update`` for each of its updates."""
        return t.update(lambda b: self.loss(t, b, step), item, step)

    def check_resume(self, t: "Trainer", ck: dict[str, Any], path: Path) -> None:
        if ck.get("model_config") != self.model_config(t):
            raise CheckpointError(f"{path} holds another model config than --out's config.json; choose a new --out")

    def model_config(self, t: "Trainer") -> dict[str, Any]:
        return t.model.model_config()

    def restore(self, t: "Trainer", ck: dict[str, Any]) -> None:
        """Extra state of a checkpoint (generators, counters, buffers)."""

    def payload(self, t: "Trainer") -> dict[str, Any]:
        """Extra checkpoint fields (model weights, optimiser, step and train_config are the Trainer's)."""
        return {}

    def before_save(self, t: "Trainer") -> None:
        """Called before each step checkpoint is written (e.g. to refresh BatchNorm statistics)."""

    def after_update(self, t: "Trainer", step: int, metrics: dict[str, Any]) -> dict[str, Any]:
        """Metrics of a finished step (1-based ``step``) beyond the loss; ``"_log": True`` forces a row."""
        return metrics

    def validate(self, t: "Trainer", step: int) -> dict[str, Any]:
        return {}

    def format(self, value: float) -> str:
        return repr(float(value))

    def preview(self, t: "Trainer", step: int) -> Path | None:
        return None


@dataclass
class TrainOutcome:
    """What ``Trainer.fit`` leaves: the run folder, steps, the last checkpoint and metrics."""

    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, Any]
    preview: Path | None
    seconds: float


class Trainer:
    """Runs a ``Recipe`` for ``cfg`` (a recipe config with ``TrainingOptions``' fields, ``steps`` or
    the recipe's own count, ``seed``, ``device``, ``out``, cadences). ``progress(total)`` returns a
    context manager yielding ``advance(n)``."""

    def __init__(self, cfg: Any, recipe: Recipe, progress: Callable[[int], Any] | None = None,
                 single_process: str | None = None):
        self.cfg, self.recipe, self.progress = cfg, recipe, progress
        self.single_process = single_process  # why the recipe is not data-parallel (None: it is)
        self.model: nn.Module | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.ema: EMA | None = None
        self.scaler = None
        self.rows: list[dict[str, Any]] = []
        self.best_value: float | None = None
        self.tb = None
        self.t_start = time.perf_counter()

    # --- options ---------------------------------------------------------------------------------------
    def opt(self, name: str, default: Any = None) -> Any:
        return getattr(self.cfg, name, default)

    def autocast(self):
        p = self.opt("precision", "fp32")
        if p == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16 if p == "bf16" else torch.float16)

    def batches_of(self, n: int, start_step: int):
        """The step-seeded batches (``StepBatchSampler``: a step's batch depends only on seed and step) of
        ``n`` items from ``start_step``, global batch ``batch_size × world_size``, each cut to this
        rank's rows; ``self.sampler`` keeps the sampler (its ``per_epoch``)."""
        from . import distributed as ddp
        from .data import StepBatchSampler

        cfg = self.cfg
        self.sampler = StepBatchSampler(n, cfg.batch_size * self.dist.world_size, cfg.seed, cfg.steps,
                                        start_step=start_step)
        return ddp.ShardedBatches(self.sampler, self.dist)

    def epoch(self, step: int) -> int:
        """The 0-based epoch of 1-based ``step``."""
        return (step - 1) // self.sampler.per_epoch

    def loader(self, dataset, batch_sampler) -> torch.utils.data.DataLoader:
        """A DataLoader over ``dataset`` with ``loader_workers`` processes (pinned memory on CUDA)."""
        workers = int(self.opt("loader_workers", 0) or 0)
        return torch.utils.data.DataLoader(dataset, batch_sampler=batch_sampler, num_workers=workers,
                                           pin_memory=self.device.type == "cuda" and workers > 0,
                                           persistent_workers=False)

    # --- the optimiser step ----------------------------------------------------------------------------
    def update(self, loss_fn: Callable[[Any], tuple[torch.Tensor, dict[str, Any]]], batch: Any, step: int,
               params: Iterable[nn.Parameter] | None = None) -> dict[str, Any]:
        """One optimiser step at 0-based ``step``: lr of the step, ``grad_accum`` micro-batches of
        ``batch`` under autocast, backward (scaled for fp16), clipping, step, EMA. Returns the metrics
        of ``loss_fn`` (the loss averaged over micro-batches as ``loss``)."""
        opt = self.optimizer
        lr = self.lr(step)
        if lr is not None:  # every group follows the schedule relative to its own initial rate
            base = float(self.cfg.lr)
            for group in opt.param_groups:
                start = group.setdefault("initial_lr", group["lr"])
                group["lr"] = lr if start == base else start * (lr / base)
        parts = int(self.opt("grad_accum", 1) or 1)
        micro = split_batch(batch, parts)
        metrics: dict[str, Any] = {}
        total = None
        for k, mb in enumerate(micro):
            with self.autocast():
                loss, m = loss_fn(mb)
            if k == 0:
                opt.zero_grad(set_to_none=True)
            scaled = loss / parts if parts > 1 else loss
            (self.scaler.scale(scaled) if self.scaler is not None else scaled).backward()
            total = loss.detach() if total is None else total + loss.detach()
            metrics = m if k == 0 else {key: (metrics[key] + v if isinstance(v, (int, float)) else v)
                                        for key, v in m.items()}
        if parts > 1:
            metrics = {k: (v / parts if isinstance(v, float) else v) for k, v in metrics.items()}
        clip = float(self.opt("grad_clip", 0.0) or 0.0)
        if clip > 0:
            if self.scaler is not None:
                self.scaler.unscale_(opt)
            ps = list(params) if params is not None else [p for g in opt.param_groups for p in g["params"]]
            metrics["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(ps, clip))
        if self.scaler is not None:
            self.scaler.step(opt)
            self.scaler.update()
        else:
            opt.step()
        if self.ema is not None:
            self.ema.update(self.model, step)
        metrics.setdefault("loss", float(total / parts))
        if lr is not None:
            metrics.setdefault("lr", lr)
        return metrics

    def lr(self, step: int) -> float | None:
        """The learning rate of ``step`` (``lr_at``), or None (the optimiser's own, untouched) for a
        constant rate without warm-up."""
        cfg = self.cfg
        if not hasattr(cfg, "lr"):
            return None
        warm, decay = int(self.opt("warmup_steps", 0) or 0), self.opt("lr_decay", "constant")
        if warm == 0 and decay == "constant":
            return None  # the optimiser's own lr, untouched
        return scheduled_lr(float(cfg.lr), step, self.total, warm, decay, float(self.opt("lr_min_ratio", 0.0)))

    # --- checkpoints -----------------------------------------------------------------------------------
    def _payload(self, step: int) -> dict[str, Any]:
        p = {"model_name": self.recipe.name, "model_config": self.recipe.model_config(self),
             "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": step,
             "train_config": self.cfg.to_dict()}
        p.update(self.recipe.payload(self))
        if self.ema is not None:
            p["ema"] = {k: v.clone() for k, v in self.ema.state_dict().items()}
        if self.scaler is not None:
            p["grad_scaler"] = self.scaler.state_dict()
        if self.best_value is not None:
            p["best"] = {"metric": self.recipe.best[0], "value": self.best_value}
        return p

    def save(self, step: int) -> Path:
        from .checkpoint import metrics_io, save_checkpoint

        self.recipe.before_save(self)
        path = self.out / checkpoint_name(step)
        save_checkpoint(path, self._payload(step))
        metrics_io(self.out / "metrics.csv", self.recipe.columns, self.rows)
        keep = int(self.opt("keep_last", 0) or 0)
        if keep:
            for _, old in list_checkpoints(self.out)[:-keep]:
                old.unlink(missing_ok=True)
        return path

    def _save_best(self, step: int, value: float) -> None:
        from .checkpoint import save_checkpoint

        self.best_value = value
        save_checkpoint(self.out / BEST, self._payload(step))

    def _latest_readable(self) -> tuple[Path | None, dict[str, Any] | None]:
        """The newest checkpoint that loads; a damaged newer one is skipped with a warning."""
        from .checkpoint import load_checkpoint

        for _, path in reversed(list_checkpoints(self.out)):
            try:
                return path, load_checkpoint(path)
            except CheckpointError as exc:
                log.warning("%s cannot be read (%s); resuming from the checkpoint before it", path, exc)
        return None, None

    # --- the run -----------------------------------------------------------------------------------------
    def fit(self) -> TrainOutcome:
        from . import distributed as ddp
        from .checkpoint import resolve_device

        if self.single_process:
            ddp.require_single_process(f"t2s-train {self.recipe.name}", self.single_process)
            return self._fit(ddp.DistContext(), resolve_device(self.cfg.device))
        return ddp.launch(resolve_device(self.cfg.device), self._fit)

    def _fit(self, dist_ctx, device: torch.device) -> TrainOutcome:
        from . import distributed as ddp
        from .checkpoint import metrics_io, open_run_folder

        self.dist, self.device = dist_ctx, device
        r, cfg = self.recipe, self.cfg
        r.prepare(self)
        self.out = open_run_folder(cfg, write=dist_ctx.is_main)
        self._check_store(write=dist_ctx.is_main)
        latest, ck = self._latest_readable()
        r.build(self, ck)
        if self.opt("precision", "fp32") == "fp16":
            self.scaler = torch.amp.GradScaler(device.type)
        if float(self.opt("ema", 0.0) or 0.0) > 0:
            self.ema = EMA(self.model, float(cfg.ema), bool(self.opt("ema_warmup", False)))
        step = 0
        for group in self.optimizer.param_groups:  # the schedule's reference (saved with the optimiser)
            group.setdefault("initial_lr", group["lr"])
        if ck is not None:
            r.check_resume(self, ck, latest)
            self.model.load_state_dict(ck["model"])
            self.optimizer.load_state_dict(ck["optimizer"])
            if self.ema is not None:  # a run that turns the EMA on when resumed starts it at the loaded weights
                self.ema.load_state_dict(ck["ema"] if "ema" in ck else self.model.state_dict())
            if self.scaler is not None and "grad_scaler" in ck:
                self.scaler.load_state_dict(ck["grad_scaler"])
            if ck.get("best"):
                self.best_value = float(ck["best"]["value"])
            r.restore(self, ck)
            step = int(ck["step"])
            log.info("resuming from %s (step %d)", latest, step)
        self.total = r.total_steps(self)
        resumed_from = step
        self.rows = metrics_io(self.out / "metrics.csv", r.columns, upto=step)
        ck_path, last = latest, {}
        val_every = int(self.opt("val_every", 0) or 0)
        log_every = int(self.opt("log_every", 1) or 1)
        ckpt_every = int(self.opt("ckpt_every", self.total) or self.total)
        if dist_ctx.is_main and self.opt("tensorboard", False) and step < self.total:
            self.tb = _tensorboard(self.out / "tb")
        r.train_mode(self)
        progress = _open_progress(self.progress, self.total - step) if self.progress is not None else None
        try:
            with (progress if progress is not None else contextlib.nullcontext(lambda n=1: None)) as advance:
                for item in r.batches(self, step):
                    m = r.train_step(self, item, step)
                    step += 1
                    last = r.after_update(self, step, {"step": step, **m})
                    force = bool(last.pop("_log", False))
                    is_val = r.validates and (step == self.total or (val_every and step % val_every == 0))
                    if is_val:
                        last.update(r.validate(self, step))
                        self._maybe_best(step, last)
                    if step % log_every == 0 or is_val or step == self.total or force:
                        row = {k: (r.format(v) if isinstance(v, float) else v) for k, v in last.items()}
                        row["seconds"] = f"{time.perf_counter() - self.t_start:.2f}"
                        self.rows.append(row)
                        self._tb_scalars(step, last)
                    if step % ckpt_every == 0 or step == self.total:
                        if dist_ctx.is_main:
                            self.save(step)
                        ddp.barrier(dist_ctx)
                        ck_path = self.out / checkpoint_name(step)
                    advance(1)
                    if step >= self.total:
                        break
            ddp.check_in_sync(self.model, dist_ctx, device)
            if ck_path is None:
                raise CheckpointError(f"no checkpoint was written to {self.out}")
            if step == resumed_from and self.rows:  # already finished: report the stored metrics
                last = {k: float(v) for k, v in self.rows[-1].items() if v not in ("", None) and k != "seconds"}
            preview = None
            if step > resumed_from and dist_ctx.is_main:
                preview = r.preview(self, step)
                if preview is not None and self.tb is not None:
                    self._tb_image(step, preview)
        finally:
            if self.tb is not None:
                self.tb.close()
        metrics = {k: v for k, v in last.items() if isinstance(v, (int, float))}
        return TrainOutcome(self.out, step, resumed_from, ck_path, metrics, preview,
                            time.perf_counter() - self.t_start)

    def _maybe_best(self, step: int, last: dict[str, Any]) -> None:
        if self.recipe.best is None or not self.dist.is_main:
            return
        metric, mode = self.recipe.best
        v = last.get(metric)
        if v is None or not isinstance(v, (int, float)) or math.isnan(float(v)):
            return
        v = float(v)
        if self.best_value is None or (v < self.best_value if mode == "min" else v > self.best_value):
            self._save_best(step, v)

    def _check_store(self, write: bool) -> None:
        """Refuse resuming with another store (or a store whose content it reads changed)."""
        store = getattr(self.cfg, "store", None)
        if store is None:
            return
        now = {"store": str(store), "fingerprint": store_fingerprint(store, self.recipe.reads)}
        path = self.out / "run.json"
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("store") != now["store"]:
                raise ConfigError(f"--out {self.out} holds a run trained on store {old.get('store')}, not {store}; "
                                  "resume with the same --store or choose a new --out")
            if old.get("fingerprint") != now["fingerprint"]:
                diff = {k: (old.get("fingerprint", {}).get(k), v) for k, v in now["fingerprint"].items()
                        if old.get("fingerprint", {}).get(k) != v}
                raise ConfigError(f"store {store} changed since the run in {self.out} started "
                                  f"({json.dumps(diff, default=str)[:300]} (then, now)); its resumed training would mix "
                                  "two data sets: choose a new --out")
        elif write:
            write_text_atomic(path, json.dumps(now, indent=2, default=str) + "\n")

    def _tb_scalars(self, step: int, metrics: dict[str, Any]) -> None:
        if self.tb is None:
            return
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and k not in ("step", "epoch") and math.isfinite(float(v)):
                self.tb.add_scalar(f"{self.recipe.name}/{k}", float(v), step)

    def _tb_image(self, step: int, png: Path) -> None:
        import numpy as np
        from matplotlib.image import imread

        img = imread(str(png))
        img = (img[..., :3] * (255 if img.dtype.kind == "f" else 1)).astype(np.uint8)
        self.tb.add_image(f"{self.recipe.name}/preview", img, step, dataformats="HWC")


def _tensorboard(path: Path):
    """A TensorBoard SummaryWriter, or None (with a warning) when the tensorboard package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:  # tensorboard is a dependency; a broken install must not stop training
        log.warning("no TensorBoard events (%s); `pip install tensorboard`", exc)
        return None
    return SummaryWriter(str(path))


def ema_weights(payload: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The weights to sample and evaluate with: the EMA weights of a checkpoint when it has them."""
    return payload.get("ema") or payload["model"]
