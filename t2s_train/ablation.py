"""`t2s-eval ablation`: the paper's ablation rows, each a real model trained here, reconstructed and scored by CD.

Rows (``ROWS``; PROTOCOLS.md "Ablation (ABC, CD)": T 4.430 → +CL 3.298 → +fusion 3.134; V 2.242 →
+CL 2.068; T+V 1.304):

    T              diffusion --mode T                              VQ-VAE decoder
    T + CL         diffusion --mode T  --touch-encoder <cl>        VQ-VAE decoder
    T + CL + F     the T + CL diffusion                            fusion decoder
    V              diffusion --mode V                              VQ-VAE decoder
    V + CL         diffusion --mode V  --view-encoder <cl-view>    VQ-VAE decoder
    TV             diffusion --mode TV --touch-encoder <cl>        fusion decoder (the full model)

<cl> is a contrastive touch run (``out/cl``), <cl-view> a contrastive view run (``out/cl-view``,
``--modality view``; its view tokenizer has the V diffusion's view-token config). One contrastive
run per modality and one fusion run are shared by the rows that use them. Every run lives in
``out/<name>/`` and resumes (a rerun with the same options only re-samples and re-scores); the
reconstructions are ``out/recon-<row>.zarr``; the table goes to ``out/ablation.csv`` and
``out/ablation.json``.

The fusion rows train and decode on ``touch_points`` (``t2s_train.data.TOUCH_POINTS``): points on the
TouchCNN's predicted charts by default. With "oracle" (the ground-truth contact patches) the fusion
run is ``out/fusion-oracle`` and those rows are named "… (oracle contacts)" in every table.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

PAPER_CD = {"T": 4.430, "T + CL": 3.298, "T + CL + F": 3.134, "V": 2.242, "V + CL": 2.068, "TV": 1.304}
ROWS: dict[str, dict[str, Any]] = {
    "T": {"mode": "T", "cl": False, "fusion": False},
    "T + CL": {"mode": "T", "cl": True, "fusion": False},
    "T + CL + F": {"mode": "T", "cl": True, "fusion": True},
    "V": {"mode": "V", "cl": False, "fusion": False},
    "V + CL": {"mode": "V", "cl": True, "fusion": False, "cl_modality": "view"},
    "TV": {"mode": "TV", "cl": True, "fusion": True},
}


@dataclass(frozen=True)
class AblationConfig:
    store: Path
    vqvae: Path
    out: Path
    touches: int = 5  # the paper's ablation protocol: 5 grasps per object, drawn at random
    split: str = "test"
    diffusion_steps: int = 60
    cl_steps: int = 200
    fusion_steps: int = 300
    sample_steps: int = 50
    device: str = "auto"
    seed: int = 0
    metric: dict[str, Any] = field(default_factory=dict)  # MetricConfig options (points, draws, frame, units)
    diffusion: dict[str, Any] = field(default_factory=dict)  # DiffusionTrainConfig overrides (tests: micro UNet)
    contrastive: dict[str, Any] = field(default_factory=dict)
    fusion: dict[str, Any] = field(default_factory=dict)
    rows: tuple[str, ...] = ()  # the ROWS to build and score; () = all
    touch_points: str = "charts"  # the fusion rows' touch input (data.TOUCH_POINTS); "oracle" = GT contact patches
    actions: str = "random"  # reconstruct.ACTION_CHOICES: random = distinct actions drawn per object, seeded by
    # (seed, the object's id), the same in every row; first / spread for the other protocols


def _cl_modality(spec: dict[str, Any]) -> str:
    """The contrastive run a CL row's diffusion starts from: "touch" (--touch-encoder) or "view" (--view-encoder)."""
    return spec.get("cl_modality", "touch")


def _slug(row: str) -> str:
    return row.replace(" + ", "-").replace(" ", "").lower()


def run(cfg: AblationConfig, log: Callable[[str], Any] = print) -> list[dict[str, Any]]:
    from .data import check_touch_points, touch_points_label
    from .metric_eval import MetricConfig, run as run_metric
    from .reconstruct import ACTION_CHOICES, ReconstructConfig, run as run_reconstruct
    from .recipes.contrastive import ContrastiveTrainConfig, run as run_cl
    from .recipes.diffusion import DiffusionTrainConfig, run as run_diffusion
    from .recipes.fusion import FusionTrainConfig, run as run_fusion

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation-config.json").write_text(json.dumps({k: (str(v) if isinstance(v, Path) else v)
                                                          for k, v in asdict(cfg).items()}, indent=2) + "\n")
    unknown = [r for r in cfg.rows if r not in ROWS]
    if unknown:
        from .errors import ConfigError

        raise ConfigError(f"unknown ablation rows {unknown}; available: {', '.join(ROWS)}")
    check_touch_points(cfg.touch_points)
    if cfg.actions not in ACTION_CHOICES:
        from .errors import ConfigError

        raise ConfigError(f"actions must be one of {', '.join(ACTION_CHOICES)}, got {cfg.actions!r}")
    oracle = cfg.touch_points == "oracle"
    selected = {k: v for k, v in ROWS.items() if not cfg.rows or k in cfg.rows}
    cl_runs: dict[str, Path] = {}
    fu_run = None
    for modality in ("touch", "view"):
        if not any(r["cl"] and _cl_modality(r) == modality for r in selected.values()):
            continue
        cl_runs[modality] = out / ("cl" if modality == "touch" else "cl-view")
        kw = dict(cfg.contrastive)
        if modality == "view":  # the V diffusion's view tokens: its config, dim = its UNet's context
            d = DiffusionTrainConfig.for_preset("tiny", cfg.store, out, cfg.vqvae, mode="V", **dict(cfg.diffusion))
            kw["view"] = {**d.view, "dim": d.unet["context_dim"], **(kw.get("view") or {})}
        log(f"contrastive {modality} → {cl_runs[modality]}")
        run_cl(ContrastiveTrainConfig.for_preset("tiny", cfg.store, cl_runs[modality], cfg.vqvae, steps=cfg.cl_steps,
                                                 device=cfg.device, seed=cfg.seed, modality=modality, **kw))
    if any(r["fusion"] for r in selected.values()):
        fu_run = out / ("fusion-oracle" if oracle else "fusion")
        log(f"fusion ({touch_points_label(cfg.touch_points)}) → {fu_run}")
        run_fusion(FusionTrainConfig.for_preset("tiny", cfg.store, fu_run, cfg.vqvae, steps=cfg.fusion_steps,
                                                device=cfg.device, seed=cfg.seed, touch_points=cfg.touch_points,
                                                **dict(cfg.fusion)))
    diffusions: dict[tuple[str, bool], Path] = {}
    rows: list[dict[str, Any]] = []
    for name, spec in selected.items():
        row = {"row": name + (" (oracle contacts)" if oracle and spec["fusion"] else ""), "mode": spec["mode"],
               "cl": spec["cl"], "fusion": spec["fusion"], "touches": cfg.touches, "actions": cfg.actions,
               "paper_cd": PAPER_CD.get(name),
               "touch_points": cfg.touch_points if spec["fusion"] else ""}
        t0 = time.perf_counter()
        key = (spec["mode"], bool(spec["cl"]))
        if key not in diffusions:
            d = out / f"diff-{spec['mode'].lower()}{'-cl' if spec['cl'] else ''}"
            log(f"diffusion {spec['mode']}{' + CL' if spec['cl'] else ''} → {d}")
            enc = {}
            if spec["cl"]:  # touch_encoder= or view_encoder= the contrastive run of the row's modality
                enc[f"{_cl_modality(spec)}_encoder"] = cl_runs[_cl_modality(spec)]
            run_diffusion(DiffusionTrainConfig.for_preset("tiny", cfg.store, d, cfg.vqvae, mode=spec["mode"],
                                                          steps=cfg.diffusion_steps, device=cfg.device, seed=cfg.seed,
                                                          **enc, **dict(cfg.diffusion)))
            diffusions[key] = d
        rec = out / f"recon-{_slug(name)}{'-oracle' if oracle and spec['fusion'] else ''}.zarr"
        touches = cfg.touches if "T" in spec["mode"] or spec["fusion"] else 0
        log(f"reconstruct {row['row']} → {rec}")
        res = run_reconstruct(ReconstructConfig(cfg.store, diffusions[key], rec, fu_run if spec["fusion"] else None,
                                                touches=touches, actions=cfg.actions, split=cfg.split,
                                                steps=cfg.sample_steps,
                                                seed=cfg.seed, previews=0, device=cfg.device, force=True,
                                                refine_steps=0,  # the paper's rows: no test-time refinement
                                                touch_points=cfg.touch_points))
        m = run_metric(MetricConfig("cd", rec, Path(cfg.store), **{"jobs": 1, **cfg.metric}))
        rows.append({**row, "status": "ok", "objects": res.objects, "empty": res.failed,
                     "cd_mean": m.summary["all"]["mean"], "cd_median": m.summary["all"]["median"],
                     "diffusion": str(diffusions[key]), "reconstruction": str(rec),
                     "seconds": round(time.perf_counter() - t0, 1)})
        log(f"{row['row']}: CD {rows[-1]['cd_mean']:.4g} over {res.objects} objects")
    _write_table(out, rows, {"config": json.loads((out / "ablation-config.json").read_text())})
    return rows


COLUMNS = ["row", "mode", "cl", "fusion", "touch_points", "touches", "actions", "guidance", "status", "objects", "empty",
           "cd_mean", "cd_median", "paper_cd", "seconds", "diffusion", "diffusion_step", "reconstruction"]


def _write_table(out: Path, rows: list[dict[str, Any]], doc: dict[str, Any]) -> None:
    """``out/ablation.csv`` (one line per row, ``COLUMNS``) and ``out/ablation.json`` (``doc`` + the rows)."""
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in COLUMNS})
    (out / "ablation.json").write_text(json.dumps({**doc, "rows": rows}, indent=2, default=str) + "\n")


# ---------------------------------------------------------------------------------------------------
# The table from rows a pipeline trained, reconstructed and scored in its own steps (`eval-ablation`)


@dataclass(frozen=True)
class AblationTableConfig:
    """The ablation table of rows already built by earlier steps: ``rows[i]`` is the label of the row whose
    reconstruction was scored by ``t2s-eval --metric cd --out cd[i]``. A row labelled as a paper row
    (``PAPER_CD``) gets the paper's number beside it. Every row must score the same objects with the same
    grasp draws (split, limit, actions, seed of its reconstruction), so that the rows compare models only."""

    rows: tuple[str, ...]
    cd: tuple[Path, ...]
    out: Path

    def validate(self) -> None:
        from .errors import ConfigError

        if not self.rows or len(self.rows) != len(self.cd):
            raise ConfigError(f"an ablation table needs one cd folder per row: {len(self.rows)} rows, "
                              f"{len(self.cd)} cd folders")
        dup = sorted({r for r in self.rows if self.rows.count(r) > 1})
        if dup:
            raise ConfigError(f"ablation rows named twice: {', '.join(dup)}")


def summary_path(cd_dir: Path) -> Path:
    return Path(cd_dir) / "cd_summary.json"


def table_inputs(cfg: AblationTableConfig) -> list[list[str]]:
    """What the table is made of: (label, content hash of the row's cd summary); the step reruns when it changes."""
    from .report import _fingerprint_file

    return [[label, _fingerprint_file(summary_path(d))] for label, d in zip(cfg.rows, cfg.cd)]


def _run_config(diffusion: Path) -> dict[str, Any]:
    """The diffusion run's config.json (``diffusion`` = its folder or one of its checkpoints), or {}."""
    p = Path(diffusion)
    for c in (p / "config.json", p.parent / "config.json"):
        if c.is_file():
            try:
                return json.loads(c.read_text())
            except ValueError:
                return {}
    return {}


def _checkpoint_step(diffusion: Any) -> int | None:
    """The optimiser step of the checkpoint a reconstruction sampled with (a .ckpt, or a run's latest)."""
    from t2s_data.runfolder import CKPT_RE, latest_checkpoint

    ck = latest_checkpoint(Path(diffusion)) if diffusion else None
    m = CKPT_RE.match(ck.name) if ck is not None else None
    return int(m.group(1)) if m else None


def table(cfg: AblationTableConfig) -> list[dict[str, Any]]:
    """Read each row's CD summary and its reconstruction's settings; write ``ablation.csv`` / ``.json``."""
    from t2s_data.pipeline import store_attrs

    from .errors import ConfigError, StoreError

    cfg.validate()
    rows, draws = [], {}
    for label, d in zip(cfg.rows, cfg.cd):
        try:
            doc = json.loads(summary_path(d).read_text())
            s = doc["summary"]
        except (OSError, ValueError, KeyError) as exc:
            raise StoreError(f"ablation row {label!r}: cannot read {summary_path(d)} ({exc}); run its eval-metric "
                             "step first") from None
        if s.get("metric") != "cd":
            raise ConfigError(f"ablation row {label!r}: {d} holds {s.get('metric')!r}, not cd")
        attrs = store_attrs(s["pred"]) or {}
        st = attrs.get("settings", {})
        key = {k: st.get(k) for k in ("split", "limit", "actions", "seed")}
        key["objects"] = s.get("objects")
        draws.setdefault("first", (label, key))
        if key != draws["first"][1]:
            first, want = draws["first"]
            raise ConfigError(f"ablation row {label!r} scores other objects or grasp draws than row {first!r}: "
                              f"{key} against {want}; reconstruct every row with the same split, limit, actions and "
                              "seed")
        run_cfg = _run_config(Path(st.get("diffusion", "")))
        rows.append({"row": label, "mode": st.get("mode", ""),
                     "cl": bool(run_cfg.get("touch_encoder") or run_cfg.get("view_encoder")),
                     "fusion": bool(st.get("fusion")), "touch_points": (attrs.get("touch_points") or st.get("touch_points") or "") if st.get("fusion") else "",
                     "touches": st.get("touches"), "actions": st.get("actions"), "guidance": st.get("guidance"),
                     "status": "ok", "objects": s.get("objects"), "empty": len(s.get("degenerate", [])),
                     "cd_mean": s["all"]["mean"], "cd_median": s["all"]["median"],
                     "paper_cd": PAPER_CD.get(label), "seconds": "",
                     "diffusion": st.get("diffusion", ""), "diffusion_step": _checkpoint_step(st.get("diffusion")),
                     "reconstruction": s["pred"], "unit": s.get("unit", "")})
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_table(out, rows, {"config": {"rows": list(cfg.rows), "cd": [str(p) for p in cfg.cd], "out": str(out)},
                             "inputs": table_inputs(cfg)})
    return rows
