"""Grasps simulated on the fly, for objects whose touches the store does not hold (issue 7, Section 3.3).

The exploration environment reads an object's grasps from the store (`charts`, `touch/grasp/…`).
For an object without them — the store never ran `render-touch` / `charts` on it, or they failed —
``simulate_grasps`` runs the very same stages on that one object in an in-process ``memory://``
store: a one-object copy of the rows the stages read (ids, source, its SHA-256, the normalisation
and simulator transforms, the T-SDF status), then `t2s_data.stages.touch.run` (pybullet grasps of
the 50 actions, PROTOCOLS.md) and `t2s_train.stages.charts.run` (TouchCNN predictions, or the
ground-truth chart fit). The result is what `t2s-data render-touch` + `t2s-data charts` would have
written for the object (tested equal), and nothing is written to the user's store.

The touch config is the stage default; when the store records a `touch-grasp` config (its other
objects were rendered) it must be the same, so on-the-fly objects are comparable to the stored ones.
The chart source is a TouchCNN run (``touch_cnn``; the store's own `charts` checkpoint by default,
when it still exists) or, with ``ground_truth``, the chart fit to the simulated contact points.
"""

from __future__ import annotations

import logging
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, StoreError

log = logging.getLogger(__name__)

# rows of the object table and of the `sdf` stage that `render-touch` and `charts` read
ROW_ARRAYS = ("ids", "split", "category", "source", "source_sha256", "norm_center", "norm_scale", "sim_center",
              "sim_scale", "status/sdf", "errors/sdf")


@dataclass(frozen=True)
class SimulateConfig:
    """How grasps of objects the store has none for are made (``--simulate-missing``)."""

    touch_cnn: Path | None = None  # TouchCNN run or step-*.ckpt; None: the store's `charts` checkpoint
    ground_truth: bool = False  # charts fitted to the simulated contact points instead of TouchCNN predictions
    fit_steps: int = 40
    device: str = "cpu"

    def validate(self) -> None:
        if self.ground_truth and self.touch_cnn is not None:
            raise ConfigError("give a TouchCNN run or ground-truth charts for on-the-fly grasps, not both")
        if self.fit_steps < 0:
            raise ConfigError(f"fit_steps must be ≥ 0, got {self.fit_steps}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["touch_cnn"] = None if self.touch_cnn is None else str(self.touch_cnn)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "SimulateConfig | None":
        """None (no on-the-fly simulation) for None; unknown keys are ignored."""
        if d is None:
            return None
        kw = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if kw.get("touch_cnn") is not None:
            kw["touch_cnn"] = Path(kw["touch_cnn"])
        return cls(**kw)


@dataclass(frozen=True)
class SimulatedGrasps:
    """One object's grasps, as the store's arrays would hold them (leading (A, F))."""

    charts: np.ndarray  # (A, F, 25, 4) float32, canonical
    points: np.ndarray  # (A, F, K, 3) canonical contact points
    status: np.ndarray  # (A, F) uint8: 0 no intersection, 1 no touch, 2 touch
    seconds: float


def chart_checkpoint(g, cfg: SimulateConfig) -> Path | None:
    """The TouchCNN checkpoint of ``cfg``, else the one the store's `charts` were predicted with (None: ground truth)."""
    if cfg.ground_truth:
        return None
    if cfg.touch_cnn is not None:
        return Path(cfg.touch_cnn)
    stored = dict(g["charts"].attrs).get("checkpoint") if "charts" in g else None
    if stored and Path(stored).exists():
        return Path(stored)
    raise ConfigError("grasps of objects without stored charts are simulated on the fly, and their charts need a "
                      "TouchCNN run: give --touch-cnn RUN (or ground-truth charts)"
                      + (f"; the store's charts checkpoint {stored} no longer exists" if stored else ""))


def _copy_rows(src, dst, index: int) -> None:
    for name in ROW_ARRAYS:
        if name not in src:
            continue
        a = src[name]
        row = np.asarray(a[index:index + 1])
        if row.dtype.kind in "OUT":
            dst.create_array(name, shape=row.shape, dtype=str, chunks=row.shape, fill_value="")
            dst[name][:] = row.astype(object)
        else:
            dst.create_array(name, shape=row.shape, dtype=row.dtype, chunks=row.shape, fill_value=0)
            dst[name][:] = row


def simulate_grasps(g, index: int, cfg: SimulateConfig) -> SimulatedGrasps:
    """Simulate object ``index`` of store group ``g``'s 50 grasps and their charts, in memory (module docstring)."""
    import time

    import fsspec

    from t2s_data.runner import ExecConfig
    from ..stages import charts as charts_stage
    from t2s_data.stages import touch as touch_stage
    from t2s_data.store import OK, open_group

    cfg.validate()
    t0 = time.perf_counter()
    oid = str(g["ids"][index])
    if "status/sdf" not in g or int(g["status/sdf"][index]) != OK:
        raise StoreError(f"{oid}: no ok T-SDF, so its grasps cannot be simulated; run `t2s-data sdf` first")
    tcfg = touch_stage.TouchConfig(store="memory://unused", mode="grasp")
    stored = dict(g.attrs.get("stages", {})).get(touch_stage.stage_name("grasp"))
    if stored is not None and stored.get("config") != tcfg.identity():
        raise StoreError(f"the store's grasps were rendered with another touch config than the default the on-the-fly "
                         f"simulation uses; render {oid} with `t2s-data render-touch` instead")
    ckpt = chart_checkpoint(g, cfg)
    url = f"memory://t2s-onthefly-{uuid.uuid4().hex}"
    m = open_group(url, "w")
    try:
        stages = dict(g.attrs.get("stages", {}))
        m.attrs.update({k: v for k, v in dict(g.attrs).items() if k != "stages"})
        m.attrs.update({"objects": 1, "stages": {"sdf": stages["sdf"]} if "sdf" in stages else {}})
        _copy_rows(g, m, index)
        quiet = ExecConfig(workers=1, progress=False)
        touch_stage.run(touch_stage.TouchConfig(store=url, mode="grasp"), quiet)
        ccfg = charts_stage.ChartsConfig(store=url, mode="grasp", device=cfg.device, fit_steps=cfg.fit_steps,
                                         source="checkpoint" if ckpt is not None else "ground-truth", checkpoint=ckpt)
        charts_stage.run(ccfg, quiet)
        m = open_group(url, "r")
        for stage in (touch_stage.stage_name("grasp"), ccfg.stage):
            if int(m[f"status/{stage}"][0]) != OK:
                raise StoreError(f"{oid}: on-the-fly {stage} failed: {m[f'errors/{stage}'][0]}")
        out = SimulatedGrasps(np.asarray(m[ccfg.array][0], np.float32), np.asarray(m["touch/grasp/points"][0]),
                              np.asarray(m["touch/grasp/status"][0], np.uint8), time.perf_counter() - t0)
    finally:
        fs = fsspec.filesystem("memory")
        path = url[len("memory://"):]
        if fs.exists(path):
            fs.rm(path, recursive=True)
    log.info("%s: 50 grasps simulated on the fly in %.1f s", oid, out.seconds)
    return out
