"""The data floor's pipeline step kinds: `sdf`, `render-touch`, `render-view`, `import-activevt`.

The model side's kinds (charts, encode, train-*, eval-*, reconstruct, report) are registered by
t2s_train through its entry points, as a plugin's would be (docs/extending.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .registry import register, register_data_stage
from .vocabulary import (Opt, Resource, StepKind, StepState, data_stage_state, options_from_dataclass, resolve,
                         store_attrs, store_loc)


def _sdf_options() -> dict[str, Opt]:
    from ..stages.sdf import SdfConfig

    opts = options_from_dataclass(SdfConfig)
    opts.update(root=Opt("path"), categories=Opt("list", ()), split_file=Opt("path"), limit=Opt("int"))
    return opts


def _sdf_build(opts: dict[str, Any]) -> Any:
    from ..datasets import DatasetConfig, get_reader
    from ..stages.sdf import SdfConfig

    data = DatasetConfig(root=opts.pop("root", None), categories=tuple(opts.pop("categories", ())),
                         split_file=opts.pop("split_file", None), limit=opts.pop("limit", None))
    get_reader(opts["dataset"])  # unknown data set: ConfigError naming the available ones
    cfg = SdfConfig(data=data, **opts)
    cfg.validate()
    return cfg


def _sdf_state(cfg: Any) -> StepState:
    attrs = store_attrs(store_loc(cfg.store))
    if attrs is not None:
        want = {"name": cfg.dataset, "root": str(cfg.data.root) if cfg.data.root else None,
                "categories": list(cfg.data.categories), "limit": cfg.data.limit,
                "split_file": str(cfg.data.split_file) if cfg.data.split_file else None}
        have = attrs.get("dataset", {})

        def same(k: str) -> bool:
            a, b = have.get(k), want[k]
            if k in ("root", "split_file") and a and b:  # the CLI stores absolute(), the pipeline normpath()
                return Path(a).resolve() == Path(b).resolve()
            return a == b

        diff = {k: (have.get(k), v) for k, v in want.items() if not same(k)}
        if diff:
            return StepState("conflict", detail=f"store {cfg.store} holds another object list {json.dumps(diff)} "
                                                "(stored, asked)")
    return data_stage_state(store_loc(cfg.store), "sdf", cfg.identity())


def _sdf_needs(cfg: Any) -> list[Resource]:
    return [Resource("dir", Path(cfg.data.root))] if cfg.data.root is not None else []


def _touch_stage(cfg: Any) -> str:
    return f"touch-{cfg.mode}"


def _activevt_needs(cfg: Any) -> list[Resource]:
    return [Resource("dir", Path(cfg.root))]


def register_builtins() -> None:
    """The data floor's own kinds: sdf, render-touch, render-view, import-activevt."""
    register(StepKind(
        "sdf", "meshes of a data set -> normalised 64³ T-SDFs (t2s-data sdf)", _sdf_options, _sdf_build,
        lambda cfg, ex, pr: resolve("t2s_data.stages.sdf:run")(cfg, ex, pr), _sdf_needs,
        lambda cfg: [Resource("stage", store_loc(cfg.store), "sdf")], _sdf_state, writes=("sdf",)))
    register_data_stage("render-touch", "t2s_data.stages.touch:TouchConfig", "t2s_data.stages.touch:run",
                        stage=_touch_stage, writes=("touch-grasp", "touch-poke"),
                        summary="simulated grasps or pokes (t2s-data render-touch)")
    register_data_stage("render-view", "t2s_data.stages.view:ViewConfig", "t2s_data.stages.view:run",
                        stage="view", summary="initial RGB view (t2s-data render-view)")
    register_data_stage("import-activevt", "t2s_data.stages.activevt:ImportConfig", "t2s_data.stages.activevt:run",
                        extra_needs=_activevt_needs, summary="ActiveVT's pre-rendered grasps (t2s-data import-activevt)")
