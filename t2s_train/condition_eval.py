"""`t2s-eval condition`: does a trained diffusion use its condition on held-out objects?

Per object i of the chosen split (t2s_train.diffusion_eval, the same fixed (t, ε) draws for every
condition of the object):

    L(i, n)      the loss under the touch condition of n grasps (n in ``grasps``; 0 = no chart, all-zero tokens)
    L(i, null)   the loss under the learned null condition (what classifier-free guidance contrasts with)
    L(i, other)  the loss under the condition of the largest n taken from another object (the next one
                 of the list), i.e. the touches of the wrong shape

The n actions of object i are those ``t2s-reconstruct --actions`` would give it (``first``, ``spread`` or
``random``, seeded per object id), so the losses and the reconstructions of a protocol use the same
grasps. A model that uses its touches has L(i, n) falling with n, below L(i, null), and L(i, other) above
L(i, n_max). In mode TV the grasp conditions carry the object's own view, and the other-object condition
that object's view as well (its whole condition).

Outputs in ``out``: ``condition.csv`` (one row per object), ``condition_summary.json`` (means, ratios to
the null condition, the config) and ``condition.png`` (mean loss ± s.e. against n).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .choices import ACTION_CHOICES
from .errors import ConfigError, StoreError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConditionEvalConfig:
    """Everything that determines a condition evaluation (written into condition_summary.json)."""

    store: Path
    diffusion: Path
    split: str = "val,test"
    grasps: tuple[int, ...] = (0, 1, 5)
    actions: str = "random"
    draws: int = 16
    seed: int = 0
    limit: int | None = None
    device: str = "auto"

    def validate(self) -> None:
        if not self.grasps or any(int(n) < 0 for n in self.grasps):
            raise ConfigError(f"--grasps needs counts ≥ 0, got {list(self.grasps)}")
        if self.actions not in ACTION_CHOICES:
            raise ConfigError(f"--actions must be one of {', '.join(ACTION_CHOICES)}, got {self.actions!r}")
        if self.draws < 1:
            raise ConfigError(f"--draws must be ≥ 1, got {self.draws}")
        if self.limit is not None and self.limit < 2:
            raise ConfigError(f"--limit must be ≥ 2 (the 'other object' condition needs two), got {self.limit}")

    def as_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["diffusion"], d["grasps"] = str(self.store), str(self.diffusion), [int(n) for n in self.grasps]
        return d


@dataclass
class ConditionEvalResult:
    rows: list[dict[str, Any]]
    summary: dict[str, Any]


def _sem(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def run(cfg: ConditionEvalConfig, progress: Callable[[int], Any] | None = None) -> ConditionEvalResult:
    import zarr

    from t2s_data.charts import stage_name
    from t2s_data.store import OK, open_store

    from .checkpoint import resolve_device
    from .data import split_mask
    from .diffusion_eval import condition_losses
    from .models.latent_diffusion import MODES
    from .reconstruct import chosen_actions
    from .runs import load_run

    cfg.validate()
    run_ = load_run(cfg.diffusion, resolve_device(cfg.device), kind="diffusion")
    model, sched = run_.model, run_.scheduler
    sources = MODES[model.mode]
    touch_mode = getattr(model, "touch_mode", "grasp")
    max_grasps = int(model.token_cfg["max_grasps"]) if "touch" in sources else 0
    if "touch" not in sources:
        raise ConfigError(f"the diffusion {cfg.diffusion} is of mode {model.mode}: it has no touch condition to test")
    if max(cfg.grasps) > max_grasps:
        raise ConfigError(f"--grasps {max(cfg.grasps)}: the diffusion was trained with at most {max_grasps}")
    open_store(cfg.store)  # a clear error for a missing / foreign store
    g = zarr.open_group(str(cfg.store), mode="r")
    if "latent" not in g:
        raise StoreError(f"store {cfg.store} has no latents; run `t2s-data encode --store {cfg.store} --checkpoint …`")
    from .models.latent_diffusion import condition_source

    charts = condition_source("touch", touch_mode).array
    if charts not in g:
        raise StoreError(f"store {cfg.store} has no `{charts}`; run `t2s-data charts` first")
    ids = [str(x) for x in g["ids"][:]]
    sel = split_mask(g["split"][:], cfg.split) & (g["status/sdf"][:] == OK)
    for st in ("encode", stage_name(touch_mode, "checkpoint")) + (("view",) if "view" in sources else ()):
        if f"status/{st}" in g:
            sel &= g[f"status/{st}"][:] == OK
    rows = [int(i) for i in np.flatnonzero(sel)[: cfg.limit]]
    if len(rows) < 2:
        raise StoreError(f"store {cfg.store} has {len(rows)} usable object(s) in split {cfg.split!r}; need ≥ 2")
    n_actions = int(g[charts].shape[1])
    other = rows[1:] + rows[:1]
    n_max = max(cfg.grasps)

    def acts(n: int, of: list[int]) -> list[list[int]]:
        return [chosen_actions(n, n_actions, cfg.actions, object_id=ids[j], seed=cfg.seed) for j in of]

    kw = dict(draws=cfg.draws, seed=cfg.seed)
    losses: dict[str, np.ndarray] = {}
    for n in cfg.grasps:
        losses[f"grasps_{n}"] = condition_losses(model, sched, g, rows, grasps=n, actions_of=acts(n, rows), **kw)
        if progress:
            progress(1)
    losses["null"] = condition_losses(model, sched, g, rows, grasps=None, **kw)
    losses["other"] = condition_losses(model, sched, g, rows, grasps=n_max, condition_of=other,
                                       actions_of=acts(n_max, other), **kw)
    if progress:
        progress(2)

    out_rows = [{"id": ids[i], "split": str(g["split"][i]), "other_id": ids[j],
                 **{k: float(v[r]) for k, v in losses.items()}} for r, (i, j) in enumerate(zip(rows, other))]
    null = losses["null"]
    own = losses[f"grasps_{n_max}"]
    summary = {
        "objects": len(rows), "mode": model.mode, "touch_mode": touch_mode,
        "prediction": sched.config.prediction, "checkpoint": str(Path(run_.path).absolute()),
        "mean": {k: float(v.mean()) for k, v in losses.items()},
        "sem": {k: _sem(v) for k, v in losses.items()},
        "ratio_to_null": {k: float(v.mean() / null.mean()) for k, v in losses.items()},
        "other_over_own": float(losses["other"].mean() / own.mean()),
        "objects_other_above_own": int((losses["other"] > own).sum()),
        "objects_own_below_null": int((own < null).sum()),
        "grasps": [int(n) for n in cfg.grasps],
        "config": cfg.as_json(),
    }
    return ConditionEvalResult(out_rows, summary)


def write(res: ConditionEvalResult, out: Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "condition.csv", out / "condition_summary.json", out / "condition.png"]
    cols = list(res.rows[0])
    with open(files[0], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(res.rows)
    files[1].write_text(json.dumps(res.summary, indent=2) + "\n")
    plot(files[2], res)
    return files


def plot(path: Path, res: ConditionEvalResult) -> None:
    """Mean held-out loss ± s.e. against the grasps given, the null and other-object conditions as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res.summary
    n = np.asarray(s["grasps"])
    m = np.asarray([s["mean"][f"grasps_{k}"] for k in n])
    e = np.nan_to_num(np.asarray([s["sem"][f"grasps_{k}"] for k in n]))
    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=100)
    ax.errorbar(n, m, yerr=e, marker="o", capsize=3, label="own grasps")
    ax.axhline(s["mean"]["null"], color="k", ls="--", lw=1, label="null condition")
    ax.plot([n.max()], [s["mean"]["other"]], "rx", ms=9, label=f"another object's {n.max()} grasps")
    ax.set_xlabel("grasps in the condition")
    ax.set_ylabel(f"held-out loss ({s['prediction']}-prediction)")
    ax.set_xticks(n)
    ax.set_title(f"mode {s['mode']}: {s['objects']} objects (mean ± s.e.)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
