"""Pipeline step kinds of the model side: chart caching, encoding, training runs, evaluation,
reconstruction, metrics, report.

Each kind is a module-level ``StepKind`` that pyproject.toml declares as an entry point of the
``t2s.steps`` group, exactly as a user's plugin would (docs/extending.md); t2s_data's runner loads
one when a pipeline file uses it. Importing this module imports no torch. Every training recipe of
``t2s_train.recipes`` has the same shape (a frozen config with ``for_preset``, ``validate``,
``identity`` and ``load``; ``run(cfg, progress)``; a run folder with ``config.json`` and
``step-*.ckpt``), so one factory, ``training_kind``, makes a step kind of each.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from t2s_data.pipeline import (Opt, Resource, StepKind, StepState, data_stage_kind, data_stage_state, opt_type,
                               options_from_dataclass, resolve, store_attrs, store_loc)
from t2s_data.runfolder import CKPT_RE, latest_checkpoint, list_checkpoints, sha256_file

from .subs import apply_subs, subs_of

# ---------------------------------------------------------------------------------------------------
# Training runs


@dataclass(frozen=True)
class TrainStep:
    """A training step: the recipe's frozen config and the torch CPU threads to run it with (0 = default)."""

    config: Any
    threads: int = 0

    def __getattr__(self, name: str) -> Any:  # store / out / ... of the recipe config
        if name in ("config", "threads"):
            raise AttributeError(name)
        return getattr(self.config, name)


def _steps(cfg: Any) -> int | None:
    return cfg.steps


def _train_state_of(config_cls: str, final_step: Callable[[Any], int | None] = _steps) -> Callable[[TrainStep], StepState]:
    def state(step: TrainStep) -> StepState:
        cfg = step.config
        cls = resolve(config_cls)
        out = Path(cfg.out)
        if (out / "config.json").is_file():
            try:
                old = cls.load(out).identity()
            except (ValueError, TypeError, KeyError) as exc:
                return StepState("conflict", detail=f"{out}/config.json is unreadable ({exc}); choose another out")
            new = cfg.identity()
            if old != new:
                diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
                diff.update({k: (v, None) for k, v in old.items() if k not in new})
                return StepState("conflict", detail=f"{out} holds a run with another config "
                                                    f"{json.dumps(diff, default=str)} (stored, asked)")
        cks = list_checkpoints(out)
        last = cks[-1][0] if cks else 0
        final = final_step(cfg)
        detail = f"step {last}/{'?' if final is None else final}"
        if cks and final is not None and last >= final:
            return StepState("done", detail=detail)
        return StepState("partial" if cks else "pending", detail=detail)

    return state


def training_kind(name: str, summary: str, config: str, run: str, *, positional: tuple[str, ...],
                  needs: Callable[[Any], list[Resource]], preset: str = "tiny",
                  final_step: Callable[[Any], int | None] = _steps) -> StepKind:
    """A step kind for a ``t2s-train`` recipe: options are the config's flat fields (unset ones take
    the preset's defaults), ``config`` (the preset), ``threads`` and the config's ``SUBS``
    (``t2s_train.subs``: the same options as the command line's, e.g. the policy's ``sample_steps``
    set in ``recon``, merged over the preset's dict); done when a checkpoint of the
    final step (``final_step(cfg)``, default ``cfg.steps``; None: not known yet) exists in ``out``; a
    run folder holding another config is a conflict."""

    def options() -> dict[str, Opt]:
        cls = resolve(config)
        opts = {}
        for k, o in options_from_dataclass(cls, exclude=("preset",)).items():
            opts[k] = Opt(o.type, None, required=k in positional)
        opts.update(config=Opt("str", preset), threads=Opt("int", 0))
        for k, sub in subs_of(cls).items():
            opts[k] = Opt(opt_type(sub.type), None)
        return opts

    def build(opts: dict[str, Any]) -> TrainStep:
        cls = resolve(config)
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}
        chosen = kw.pop("config", preset)
        threads = int(kw.pop("threads", 0) or 0)
        if threads < 0:
            from t2s_data.errors import ConfigError

            raise ConfigError(f"threads must be ≥ 0, got {threads}")
        pos = [kw.pop(k) for k in positional]
        cfg = cls.for_preset(chosen, *pos, **apply_subs(subs_of(cls), kw))
        cfg.validate()
        return TrainStep(cfg, threads)

    def run_step(step: TrainStep, execution: Any, progress: Any) -> Any:
        import torch

        before = torch.get_num_threads()
        if step.threads:
            torch.set_num_threads(step.threads)
        try:
            return resolve(run)(step.config, progress=progress)
        finally:
            torch.set_num_threads(before)

    return StepKind(name, summary, options, build, run_step, lambda s: needs(s.config),
                    lambda s: [Resource("run", Path(s.config.out))], _train_state_of(config, final_step), data=False)


def _store(cfg: Any, *stages: str) -> list[Resource]:
    return [Resource("stage", store_loc(cfg.store), s) for s in stages]


def _run(path: Any) -> list[Resource]:
    """A run folder, or one checkpoint of it (``runs/x/step-000001000.ckpt``: the run ``runs/x`` an earlier
    training step produces, so that a file of a run not trained yet orders the steps as its folder does)."""
    if path is None:
        return []
    p = Path(path)
    return [Resource("run", p.parent if CKPT_RE.match(p.name) else p)]


def _touch(cfg: Any, mode: str = "grasp") -> list[Resource]:
    """Simulated touches of ``mode``; grasps may also be ActiveVT's imported ones (same arrays)."""
    return _store(cfg, "touch-grasp|import-activevt" if mode == "grasp" else f"touch-{mode}")


def _fusion_touch(cfg: Any) -> list[Resource]:
    """The fusion decoder's (or refinement's) touch input: the predicted `charts` (`charts_poke` for a
    poke reconstruction), or the touches themselves for the oracle."""
    if getattr(cfg, "touch_points", "charts") == "charts":
        return _store(cfg, _charts_stage(cfg))
    return _touch(cfg, getattr(cfg, "touch_mode", None) or "grasp")


def _charts_stage(cfg: Any) -> str:
    """The charts stage of a config's ``touch_mode`` (grasp: charts, poke: charts-poke)."""
    from t2s_data.charts import stage_name

    return stage_name(getattr(cfg, "touch_mode", None) or "grasp", "checkpoint")


def _diffusion_needs(cfg: Any) -> list[Resource]:
    from .recipes.diffusion import MODES

    sources = MODES.get(cfg.mode, ())
    stages = ["encode"] + ([_charts_stage(cfg)] if "touch" in sources else []) + (["view"] if "view" in sources else [])
    return _store(cfg, *stages) + _run(cfg.vqvae) + _run(cfg.touch_encoder) + _run(getattr(cfg, "view_encoder", None))


# ---------------------------------------------------------------------------------------------------
# Reconstruction


def _reconstruct_build(opts: dict[str, Any]) -> Any:
    from .reconstruct import ReconstructConfig

    cfg = ReconstructConfig(**opts)
    cfg.validate()
    return cfg


_RECON_VOLATILE = ("device", "force", "batch_size", "previews")


def _reconstruct_state(cfg: Any) -> StepState:
    import numpy as np

    out = Path(cfg.out)
    attrs = store_attrs(out)
    if attrs is None or "status/reconstruct" not in _arrays(out):
        return StepState("pending")
    stored = attrs.get("settings", {})
    asked = cfg.to_dict()
    diff = {k: (stored.get(k), v) for k, v in asked.items() if k not in _RECON_VOLATILE and stored.get(k) != v}
    if diff:  # a reconstruction is a cache of its settings: redo it rather than refuse
        return StepState("pending", detail=f"{out} holds other settings {json.dumps(diff, default=str)}")
    from .reconstruct import input_checkpoints

    if attrs.get("checkpoints") != input_checkpoints(cfg):  # a run it read has moved on (e.g. resumed to more steps)
        return StepState("pending", detail=f"{out} was sampled with other checkpoints than the runs' latest")
    import zarr

    st = np.asarray(zarr.open_group(str(out), mode="r")["status/reconstruct"][:])
    return StepState("done", int((st == 1).sum()), int((st == 2).sum()), 0,
                     detail=f"{int((st == 1).sum())} ok, {int((st == 2).sum())} empty")


def _arrays(path: Path) -> set[str]:
    import zarr

    try:
        g = zarr.open_group(str(path), mode="r")
    except (FileNotFoundError, ValueError, OSError):
        return set()
    return {p for p, _ in g.arrays()} | {f"{n}/{p}" for n, sub in g.groups() for p, _ in sub.arrays()}


def _reconstruct_needs(cfg: Any) -> list[Resource]:
    points = _fusion_touch(cfg) if cfg.fusion is not None or cfg.refine_steps > 0 else []
    return _store(cfg, "sdf") + points + _run(cfg.diffusion) + _run(cfg.fusion) + _run(cfg.vqvae)


def _reconstruct_run(cfg: Any, execution: Any, progress: Any) -> Any:
    from dataclasses import replace

    from .reconstruct import run

    # the step owns its output: settings changed (or the step reruns after its input changed) → rewrite
    return run(replace(cfg, force=True), progress=progress)


# ---------------------------------------------------------------------------------------------------
# Metrics (t2s-eval --metric cd|emd --out OUT)


@dataclass(frozen=True)
class MetricStep:
    metric: Any  # t2s_train.metric_eval.MetricConfig
    out: Path

    @property
    def summary(self) -> Path:
        return self.out / f"{self.metric.metric}_summary.json"


def _metric_build(opts: dict[str, Any]) -> MetricStep:
    from .metric_eval import MetricConfig

    out = Path(opts.pop("out"))
    cfg = MetricConfig(**opts).resolved()
    return MetricStep(cfg, out)


def _metric_state(step: MetricStep) -> StepState:
    from dataclasses import asdict

    try:
        doc = json.loads(step.summary.read_text())
    except (OSError, ValueError):
        return StepState("pending")
    asked = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(step.metric).items()}
    if doc.get("config") != asked:
        return StepState("pending", detail=f"{step.summary} is of other options")
    s = doc["summary"]
    return StepState("done", detail=f"{s['objects']} objects, mean {s['all']['mean']:.4g} {s['unit']}")


def _metric_run(step: MetricStep, execution: Any, progress: Any) -> Any:
    from .metric_eval import run, write

    holder: dict[str, Any] = {}

    def on_start(n: int) -> None:
        if progress is not None:
            holder["cm"] = progress(n)
            holder["advance"] = holder["cm"].__enter__()

    try:
        res = run(step.metric, progress=lambda n=1: holder.get("advance", lambda k=1: None)(n), on_start=on_start)
    finally:
        if "cm" in holder:
            holder["cm"].__exit__(None, None, None)
    write(res, step.out)
    return res


def _metric_needs(step: MetricStep) -> list[Resource]:
    return [_pred_or_gt(step.metric.pred, "reconstruct"), _pred_or_gt(step.metric.gt, "sdf")]


def _pred_or_gt(path: Path, stage: str) -> Resource:
    p = Path(path)
    if p.suffix == ".zarr" or (p / "zarr.json").exists():
        return Resource("file", p) if stage == "reconstruct" else Resource("stage", p, stage)
    return Resource("dir", p)


# ---------------------------------------------------------------------------------------------------
# Report (report/index.md)


def _report_build(opts: dict[str, Any]) -> Any:
    from .report import ReportConfig

    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}
    for key in ("curve", "curve_paper", "emd", "condition"):
        if key in kw:
            kw[key] = tuple(Path(p) for p in kw[key])
    cfg = ReportConfig(**kw)
    cfg.validate()
    return cfg


def _report_state(cfg: Any) -> StepState:
    from .report import inputs_fingerprint

    try:
        stored = json.loads((Path(cfg.out) / "report.json").read_text())
    except (OSError, ValueError):
        return StepState("pending")
    if stored.get("inputs") != inputs_fingerprint(cfg):
        return StepState("pending", detail="its inputs changed since the report was written")
    return StepState("done", detail=str(Path(cfg.out) / "index.md"))


def _report_needs(cfg: Any) -> list[Resource]:
    out = _store(cfg, "sdf")
    if cfg.vqvae_eval is not None:
        out.append(Resource("file", Path(cfg.vqvae_eval)))
    out += [Resource("file", Path(p) / "cd_summary.json") for p in (*cfg.curve, *cfg.curve_paper)]
    out += [Resource("file", Path(p) / "emd_summary.json") for p in cfg.emd]
    out += [Resource("file", Path(p) / "condition_summary.json") for p in cfg.condition]
    if cfg.ablation is not None:
        from .report import ablation_json

        out.append(Resource("file", ablation_json(cfg.ablation)))
    if cfg.policy is not None:  # a `t2s-eval policy` folder (its index.md) or the Markdown file itself
        p = Path(cfg.policy)
        out.append(Resource("file", p if p.suffix == ".md" else p / "index.md"))
    return out


def _report_run(cfg: Any, execution: Any, progress: Any) -> Any:
    from .report import write_report

    return write_report(cfg)


# ---------------------------------------------------------------------------------------------------


def _charts_needs(cfg: Any) -> list[Resource]:
    return _run(cfg.checkpoint)


def _charts_state(cfg: Any) -> StepState:
    st = data_stage_state(store_loc(cfg.store), cfg.stage, None)
    if st.state == "pending" or cfg.checkpoint is None:
        return st
    ckpt = latest_checkpoint(Path(cfg.checkpoint)) if Path(cfg.checkpoint).is_dir() else Path(cfg.checkpoint)
    if ckpt is None:
        return StepState("pending", detail="waits for a checkpoint")
    stored = (store_attrs(store_loc(cfg.store)) or {}).get("stages", {}).get(cfg.stage, {}).get("config", {})
    if stored.get("checkpoint_sha256") not in (None, sha256_file(ckpt)):
        return StepState("conflict", st.ok, st.failed, st.pending,
                         f"the charts of {cfg.store} were predicted by another checkpoint than {ckpt}; "
                         f"recompute with `t2s-data charts --store {cfg.store} --checkpoint {ckpt} --force`")
    return st


# ---------------------------------------------------------------------------------------------------
# Exploration policies


def _policy_rounds(cfg: Any) -> int | None:
    """Rounds of a policy run: written by the run into ``plan.json`` (they depend on the store's objects)."""
    try:
        return int(json.loads((Path(cfg.out) / "plan.json").read_text())["rounds"])
    except (OSError, ValueError, KeyError):
        return None


_RECON_OPTS = ("sample_steps", "guidance", "loss_draws", "points", "draws", "batch_size", "precision")


def _policy_eval_options() -> dict[str, Opt]:
    opts = options_from_dataclass(resolve("t2s_train.policy.evaluate:PolicyEvalConfig"))
    opts["diffusion"] = Opt("paths", required=True)
    for k, o in options_from_dataclass(resolve("t2s_train.policy.env:ReconSettings"), exclude=("seed",)).items():
        opts[k] = Opt(o.type, o.default)
    return opts


def _policy_eval_build(opts: dict[str, Any]) -> Any:
    from .policy.evaluate import PolicyEvalConfig

    kw = dict(opts)
    recon = {k: kw.pop(k) for k in _RECON_OPTS if k in kw}
    if "seed" in kw:
        recon["seed"] = kw["seed"]
    kw["diffusion"] = tuple(Path(p) for p in kw["diffusion"])
    if "policies" in kw:
        kw["policies"] = tuple(kw["policies"])
    cfg = PolicyEvalConfig(recon=recon, **kw)
    cfg.validate()
    return cfg


def _policy_eval_state(cfg: Any) -> StepState:
    try:
        stored = json.loads((Path(cfg.out) / "report.json").read_text())
    except (OSError, ValueError):
        return StepState("pending")
    asked = json.loads(json.dumps(cfg.to_dict(), default=str))
    have = stored.get("summary", {}).get("config", {})
    diff = {k: (have.get(k), v) for k, v in asked.items() if k != "device" and have.get(k) != v}
    if diff:
        return StepState("pending", detail=f"{cfg.out} holds a report of other options {json.dumps(diff, default=str)}")
    from .policy.evaluate import input_checkpoints

    if stored.get("summary", {}).get("checkpoints") != input_checkpoints(cfg):  # a run it read has moved on
        return StepState("pending", detail=f"{cfg.out} was scored with other checkpoints than the runs' latest")
    return StepState("done", detail=str(Path(cfg.out) / "index.md"))


def _policy_eval_needs(cfg: Any) -> list[Resource]:
    out = _store(cfg, "encode", "charts") + [r for d in cfg.diffusion for r in _run(d)]
    return out + _run(cfg.policy_run) + _run(cfg.contrastive)


# ---------------------------------------------------------------------------------------------------
# Encoding and the VQ-VAE's evaluation


def _encode_state(cfg: Any) -> StepState:
    ckpt = latest_checkpoint(Path(cfg.checkpoint))
    if ckpt is None:
        return StepState("pending", detail="waits for a checkpoint")
    st = data_stage_state(store_loc(cfg.store), "encode", None)
    if st.state == "pending":
        return st
    stored = (store_attrs(store_loc(cfg.store)) or {}).get("stages", {}).get("encode", {}).get("config", {})
    if stored.get("checkpoint_sha256") != sha256_file(ckpt):
        return StepState("conflict", st.ok, st.failed, st.pending,
                         f"the latents of {cfg.store} were written by another checkpoint than {ckpt}; "
                         f"re-encode with `t2s-data encode --store {cfg.store} --checkpoint {ckpt} --force`")
    return st


def _eval_build(opts: dict[str, Any]) -> Any:
    from .evaluate import EvalConfig

    out = opts.pop("out")
    cfg = EvalConfig(**opts)
    cfg.validate()
    return _EvalStep(cfg, Path(out))


@dataclass(frozen=True)
class _EvalStep:
    eval: Any  # t2s_train.evaluate.EvalConfig
    out: Path  # OUT.csv / OUT.json

    @property
    def json(self) -> Path:
        stem = self.out.with_suffix("") if self.out.suffix in (".csv", ".json") else self.out
        return stem.with_suffix(".json")


def _eval_state(step: _EvalStep) -> StepState:
    ckpt = latest_checkpoint(Path(step.eval.checkpoint))
    try:
        summary = json.loads(step.json.read_text())["summary"]
    except (OSError, ValueError, KeyError):
        return StepState("pending")
    e = step.eval
    same = (ckpt is not None and summary.get("checkpoint") == str(ckpt.absolute())
            and summary.get("store") == str(e.store) and summary.get("split") == e.split
            and summary.get("points") == e.points and summary.get("draws") == e.draws)
    if not same:  # evaluation is cheap and writes nothing else: rerun it rather than refuse
        return StepState("pending", detail=f"{step.json} is of another checkpoint or options")
    return StepState("done", detail=f"{summary.get('objects')} objects, IoU {summary.get('iou_mean', float('nan')):.3f}")


def _eval_run(step: _EvalStep, execution: Any, progress: Any) -> Any:
    from .evaluate import run, write

    res = run(step.eval)
    write(res, step.out)
    return res


# ---------------------------------------------------------------------------------------------------
# Condition evaluation (t2s-eval condition --out OUT)


@dataclass(frozen=True)
class _ConditionStep:
    eval: Any  # t2s_train.condition_eval.ConditionEvalConfig
    out: Path

    @property
    def json(self) -> Path:
        return self.out / "condition_summary.json"


def _condition_build(opts: dict[str, Any]) -> Any:
    from .condition_eval import ConditionEvalConfig

    out = Path(opts.pop("out"))
    if "grasps" in opts and opts["grasps"] is not None:
        opts["grasps"] = tuple(int(n) for n in opts["grasps"])
    cfg = ConditionEvalConfig(**{k: v for k, v in opts.items() if v is not None})
    cfg.validate()
    return _ConditionStep(cfg, out)


def _condition_state(step: _ConditionStep) -> StepState:
    ckpt = latest_checkpoint(Path(step.eval.diffusion))
    try:
        summary = json.loads(step.json.read_text())
    except (OSError, ValueError):
        return StepState("pending")
    if summary.get("config") != step.eval.as_json() or ckpt is None or summary.get("checkpoint") != str(ckpt.absolute()):
        return StepState("pending", detail=f"{step.json} is of another checkpoint or options")
    r = summary.get("ratio_to_null", {})
    n = max(step.eval.grasps)
    return StepState("done", detail=f"{summary.get('objects')} objects, loss({n}) / null {r.get(f'grasps_{n}', float('nan')):.3f}")


def _condition_run(step: _ConditionStep, execution: Any, progress: Any) -> Any:
    from .condition_eval import run, write

    res = run(step.eval)
    write(res, step.out)
    return res


def _condition_options() -> dict[str, Opt]:
    opts = options_from_dataclass(resolve("t2s_train.condition_eval:ConditionEvalConfig"))
    return {**opts, "out": Opt("path", required=True)}


# ---------------------------------------------------------------------------------------------------
# The ablation table of rows built by earlier steps (t2s_train.ablation.table)


def _ablation_build(opts: dict[str, Any]) -> Any:
    from .ablation import AblationTableConfig

    cfg = AblationTableConfig(tuple(str(r) for r in opts["rows"]), tuple(Path(p) for p in opts["cd"]), Path(opts["out"]))
    cfg.validate()
    return cfg


def _ablation_state(cfg: Any) -> StepState:
    from .ablation import table_inputs

    try:
        stored = json.loads((Path(cfg.out) / "ablation.json").read_text())
    except (OSError, ValueError):
        return StepState("pending")
    if stored.get("inputs") != table_inputs(cfg):
        return StepState("pending", detail="its rows' CD summaries changed since the table was written")
    return StepState("done", detail=f"{len(stored.get('rows', []))} rows, {Path(cfg.out) / 'ablation.csv'}")


def _ablation_run(cfg: Any, execution: Any, progress: Any) -> Any:
    from .ablation import table

    return table(cfg)


# ---------------------------------------------------------------------------------------------------
# The kinds (entry points of the ``t2s.steps`` group in pyproject.toml)

CHARTS = data_stage_kind(
    "charts", "t2s_train.stages.charts:ChartsConfig", "t2s_train.stages.charts:run",
    stage=lambda cfg: cfg.stage, needs=("sdf",), default_workers=1,
    writes=("charts", "charts-gt", "charts-points", "charts-poke", "charts-poke-gt", "charts-poke-points"),
    extra_needs=lambda cfg: _touch(cfg, cfg.mode) + _charts_needs(cfg),
    state=_charts_state, summary="touch-chart cache from TouchCNN or GT fits (t2s-data charts)")
ENCODE = data_stage_kind(
    "encode", "t2s_train.stages.encode:EncodeConfig", "t2s_train.stages.encode:run",
    extra_needs=lambda cfg: [Resource("run", Path(cfg.checkpoint))], default_workers=1,
    state=_encode_state, summary="VQ-VAE latents of every object (t2s-data encode)")
TRAIN_VQVAE = training_kind(
    "train-vqvae", "train the 3D VQ-VAE (t2s-train vqvae); done when its final checkpoint exists",
    "t2s_train.recipes.vqvae:TrainConfig", "t2s_train.recipes.vqvae:run",
    positional=("store", "out"), needs=lambda cfg: [Resource("stage", store_loc(cfg.store), "sdf")])
TRAIN_TOUCH_CNN = training_kind(
    "train-touch-cnn", "train TouchCNN, tactile image -> chart (t2s-train touch-cnn)",
    "t2s_train.recipes.touchcnn:TouchTrainConfig", "t2s_train.recipes.touchcnn:run",
    positional=("store", "out"), needs=lambda cfg: _touch(cfg, cfg.mode))
TRAIN_CONTRASTIVE = training_kind(
    "train-contrastive", "contrastive touch or view / latent encoders, Eq. 3 (t2s-train contrastive)",
    "t2s_train.recipes.contrastive:ContrastiveTrainConfig", "t2s_train.recipes.contrastive:run",
    positional=("store", "out", "vqvae"),
    needs=lambda cfg: _store(cfg, "encode", "view" if cfg.modality == "view" else _charts_stage(cfg)) + _run(cfg.vqvae))
TRAIN_DIFFUSION = training_kind(
    "train-diffusion", "touch/view-conditioned latent diffusion, Eq. 2 (t2s-train diffusion)",
    "t2s_train.recipes.diffusion:DiffusionTrainConfig", "t2s_train.recipes.diffusion:run",
    positional=("store", "out", "vqvae"), needs=_diffusion_needs)
TRAIN_FUSION = training_kind(
    "train-fusion", "touch-shape fusion decoder, Eq. 4 (t2s-train fusion)",
    "t2s_train.recipes.fusion:FusionTrainConfig", "t2s_train.recipes.fusion:run",
    positional=("store", "out", "vqvae"), needs=lambda cfg: _store(cfg, "encode") + _fusion_touch(cfg) + _run(cfg.vqvae))
TRAIN_POLICY = training_kind(
    "train-policy", "DQN grasp policy, Eq. 5-6 (t2s-train policy)",
    "t2s_train.recipes.policy:PolicyTrainConfig", "t2s_train.recipes.policy:run",
    positional=("store", "diffusion", "out"), final_step=_policy_rounds,
    needs=lambda cfg: _store(cfg, "encode", "charts") + _run(cfg.diffusion) + _run(cfg.contrastive))
EVAL_VQVAE = StepKind(
    "eval-vqvae", "IoU / Chamfer of decoded shapes (t2s-eval vqvae --out OUT)",
    lambda: {**options_from_dataclass(resolve("t2s_train.evaluate:EvalConfig")), "out": Opt("path", required=True)},
    _eval_build, _eval_run,
    lambda s: [Resource("stage", store_loc(s.eval.store), "sdf"), Resource("run", Path(s.eval.checkpoint))],
    lambda s: [Resource("file", s.json)], _eval_state, data=False)
EVAL_POLICY = StepKind(
    "eval-policy", "Random / Even / Oracle / RL policies: CD-ratio table, plots, gallery (t2s-eval policy)",
    _policy_eval_options, _policy_eval_build,
    lambda cfg, ex, pr: resolve("t2s_train.policy.evaluate:run")(cfg, progress=pr), _policy_eval_needs,
    lambda cfg: [Resource("file", Path(cfg.out) / "index.md")], _policy_eval_state, data=False)
RECONSTRUCT = StepKind(
    "reconstruct", "sample latents from touches (and view), decode, into a reconstruction store (t2s-reconstruct)",
    lambda: options_from_dataclass(resolve("t2s_train.reconstruct:ReconstructConfig"), exclude=("force",)),
    _reconstruct_build, _reconstruct_run, _reconstruct_needs,
    lambda cfg: [Resource("file", Path(cfg.out))], _reconstruct_state, data=False)
EVAL_METRIC = StepKind(
    "eval-metric", "Chamfer / EMD of predictions against ground truth (t2s-eval --metric cd|emd --out OUT)",
    lambda: {**options_from_dataclass(resolve("t2s_train.metric_eval:MetricConfig")), "out": Opt("path", required=True)},
    _metric_build, _metric_run, _metric_needs, lambda s: [Resource("file", s.summary)], _metric_state, data=False)
EVAL_CONDITION = StepKind(
    "eval-condition", "held-out diffusion loss under n grasps vs the null condition (t2s-eval condition --out OUT)",
    _condition_options, _condition_build, _condition_run,
    lambda s: [Resource("stage", store_loc(s.eval.store), "encode"), Resource("run", Path(s.eval.diffusion))],
    lambda s: [Resource("file", s.json)], _condition_state, data=False)
REPORT = StepKind(
    "report", "report/index.md: stage summary, T-SDF / touch / chart previews, VQ-VAE, CD and EMD tables, plots",
    lambda: {**options_from_dataclass(resolve("t2s_train.report:ReportConfig")), "curve": Opt("paths", ()),
             "curve_paper": Opt("paths", ()), "emd": Opt("paths", ()), "condition": Opt("paths", ())},
    _report_build, _report_run, _report_needs,
    lambda cfg: [Resource("file", Path(cfg.out) / "index.md")], _report_state, data=False)
EVAL_ABLATION = StepKind(
    "eval-ablation", "the ablation table (CSV / JSON, paper CD beside each row) of rows reconstructed and scored by "
    "earlier steps (t2s-eval ablation trains its own)",
    lambda: {"rows": Opt("list", required=True), "cd": Opt("paths", required=True), "out": Opt("path", required=True)},
    _ablation_build, _ablation_run,
    lambda cfg: [Resource("file", Path(p) / "cd_summary.json") for p in cfg.cd],
    lambda cfg: [Resource("file", Path(cfg.out) / "ablation.json")], _ablation_state, data=False)
