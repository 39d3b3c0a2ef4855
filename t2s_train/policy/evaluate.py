"""`t2s-eval policy`: grasp policies compared by the paper's CD ratio (Section 4.4's table).

Per diffusion run (its mode, T or TV), object of ``split`` and policy (agents.POLICIES):

1. the policy chooses ``budget`` grasps one by one (agents.rollout; RL from the DQN of ``policy_run``);
2. CD(n) for n = 0 … budget: the reconstruction from the first n chosen grasps (env.Reconstructor:
   DDIM from the object's own seeded noise, VQ-VAE decode, marching cubes, seeded surface samples,
   Chamfer against the ground-truth T-SDF's mesh); CD(0) is the same for every policy;
3. ratio = CD(budget) / CD(0) × 100 %.

The table holds, per policy and mode, the mean ratio over objects (PROTOCOLS.md "Policies"), next
to the mean CD(0) and CD(budget). Outputs in ``out``: ``table.csv``, ``per_object.csv``,
``cd_vs_grasps.png``, ``gallery.png``, ``report.json`` and ``index.md`` (the summary).
"""

from __future__ import annotations

import csv
import json
import logging
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError

log = logging.getLogger(__name__)

PAPER_T = {"oracle": 4.88, "random": 8.14, "even": 7.44, "rl": 6.63}
"""Touch2Shape, ABC, touch only: CD after 5 grasps / CD with no grasp × 100 % (PROTOCOLS.md)."""


@dataclass(frozen=True)
class PolicyEvalConfig:
    store: Path
    diffusion: tuple[Path, ...]  # one run per mode (T, TV); the table gets a column per mode
    out: Path
    policies: tuple[str, ...] = ("random", "even", "oracle", "rl")
    budget: int = 5
    policy_run: Path | None = None  # `t2s-train policy` run (needed for rl)
    contrastive: Path | None = None  # state encoder for rl when the policy run names none (else the run's)
    vqvae: Path | None = None  # default: the diffusion checkpoint's VQ-VAE
    split: str = "val,test"  # held-out objects by default
    limit: int | None = None
    recon: dict[str, Any] = field(default_factory=dict)  # env.ReconSettings
    seed: int = 0  # of the Random / Even draws
    gallery: int = 2  # objects in gallery.png
    device: str = "auto"
    simulate: dict[str, Any] | None = None  # simulate.SimulateConfig: grasps of objects the store lacks (None: refused)
    fusion: Path | None = None  # `t2s-train fusion` run decoding every reconstruction with its grasps' touches

    def validate(self) -> None:
        from .agents import POLICIES
        from .env import ReconSettings

        if not self.diffusion:
            raise ConfigError("give at least one --diffusion run")
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or not self.policies:
            raise ConfigError(f"unknown --policies {bad or '(none)'}; available: {', '.join(POLICIES)}")
        if len(set(self.policies)) != len(self.policies):
            raise ConfigError(f"--policies lists a policy twice: {','.join(self.policies)}")
        if "rl" in self.policies and self.policy_run is None:
            raise ConfigError("policy rl needs --policy-run RUN (a `t2s-train policy` run); or leave rl out of "
                              "--policies")
        if self.budget < 1:
            raise ConfigError(f"--budget must be ≥ 1, got {self.budget}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit must be ≥ 1, got {self.limit}")
        if self.gallery < 0:
            raise ConfigError(f"--gallery must be ≥ 0, got {self.gallery}")
        ReconSettings.from_dict(self.recon).validate()
        from .simulate import SimulateConfig

        if self.simulate is not None:
            SimulateConfig.from_dict(self.simulate).validate()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["diffusion"] = [str(p) for p in self.diffusion]
        d["policies"] = list(self.policies)
        if self.simulate is not None and self.simulate.get("touch_cnn") is not None:
            d["simulate"] = {**self.simulate, "touch_cnn": str(self.simulate["touch_cnn"])}
        for k in ("store", "out", "policy_run", "contrastive", "vqvae", "fusion"):
            d[k] = None if d[k] is None else str(d[k])
        return d


@dataclass
class PolicyEvalResult:
    out: Path
    table: list[dict[str, Any]]
    rows: list[dict[str, Any]]
    files: list[Path]
    seconds: float
    summary: dict[str, Any]


def input_checkpoints(cfg: "PolicyEvalConfig") -> dict[str, str | None]:
    """The checkpoint files the evaluation read (a run folder: its latest); a pipeline redoes it when one moved on."""
    from t2s_data.runfolder import checkpoint_files

    runs = {f"diffusion{i}": d for i, d in enumerate(cfg.diffusion)}
    return checkpoint_files({**runs, "policy_run": cfg.policy_run, "contrastive": cfg.contrastive,
                             "vqvae": cfg.vqvae, "fusion": cfg.fusion})


def run(cfg: PolicyEvalConfig, progress: Callable[[int], Any] | None = None) -> PolicyEvalResult:
    """Roll out every policy on every object of every diffusion's mode; write the report into ``cfg.out``."""
    from ..checkpoint import resolve_device
    from ..runs import load_run
    from .agents import make_policies, rollout
    from .env import ReconSettings, Reconstructor
    from .simulate import SimulateConfig

    cfg.validate()
    t0 = time.perf_counter()
    device = resolve_device(cfg.device)
    settings = ReconSettings.from_dict(cfg.recon)
    q_net, qpay = (None, None)
    contrastive = cfg.contrastive
    if "rl" in cfg.policies:
        q_run = load_run(cfg.policy_run, device, kind="policy")
        q_net, qpay = q_run.model, q_run.payload
        if qpay.get("contrastive"):
            contrastive = Path(qpay["contrastive"])
    out = Path(cfg.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out} cannot be created ({exc.strerror or exc}); choose another folder") from None
    recons = []
    for d in cfg.diffusion:
        r = Reconstructor(cfg.store, d, settings, contrastive=contrastive, vqvae=cfg.vqvae, device=device,
                          simulate=SimulateConfig.from_dict(cfg.simulate), fusion=cfg.fusion)
        if r.max_grasps < cfg.budget:
            raise ConfigError(f"--budget {cfg.budget}: --diffusion {d} was trained with at most {r.max_grasps} grasps")
        if q_net is not None:
            if qpay["feature_dim"] != r.feature_dim or qpay["n_actions"] != r.n_actions:
                raise ConfigError(f"--policy-run {cfg.policy_run} expects {qpay['feature_dim']} state features and "
                                  f"{qpay['n_actions']} actions; with --diffusion {d} the state has {r.feature_dim} "
                                  f"and the store {r.n_actions} actions")
        recons.append(r)
    modes = [r.mode for r in recons]
    if len(set(modes)) != len(modes):
        raise ConfigError(f"two --diffusion runs of the same mode ({', '.join(modes)}); give one per mode")
    objs = recons[0].objects(cfg.split)[: cfg.limit]
    if not len(objs):
        raise ConfigError(f"store {cfg.store} has no ok object (T-SDF, latent, charts) in split {cfg.split!r}")
    policies = make_policies(cfg.policies, q_net)
    rows: list[dict[str, Any]] = []
    timing: dict[str, float] = {f"{m}/{p.name}": 0.0 for m in modes for p in policies}
    total = len(recons) * len(objs) * len(policies)
    with (progress(total) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for r in recons:
            for i in objs:
                r.cds([(int(i), ())])  # CD(0), shared by every policy
                for pol in policies:
                    ts = time.perf_counter()
                    acts = rollout(pol, r, int(i), cfg.budget, cfg.seed)
                    curve = r.cds([(int(i), tuple(acts[:n])) for n in range(cfg.budget + 1)])
                    timing[f"{r.mode}/{pol.name}"] += time.perf_counter() - ts
                    rows.append({"mode": r.mode, "policy": pol.name, "id": r.ids[i], "split": str(r.splits[i]),
                                 "actions": " ".join(map(str, acts)),
                                 **{f"cd_{n}": curve[n] for n in range(cfg.budget + 1)},
                                 "ratio_pct": 100.0 * curve[-1] / curve[0] if curve[0] > 0 else float("nan")})
                    advance(1)
    table = summarise(rows, modes, [p.name for p in policies], cfg.budget)
    trained_on = None
    if qpay is not None:
        tc = qpay.get("train_config", {})
        trained_on = {"diffusion": qpay.get("diffusion"), "mode": qpay.get("mode"),
                      "reward": tc.get("reward", "ldiff"), "fusion": tc.get("fusion")}
    summary = {"config": cfg.to_dict(), "checkpoints": input_checkpoints(cfg), "objects": len(objs), "modes": modes, "unit": recons[0].unit(),
               "state_encoder": recons[0].encoder_desc if q_net is not None else None,
               "policy_run": None if qpay is None else qpay["path"],
               "policy_trained_on": trained_on,
               "settings": settings.to_dict(), "seconds_per_policy": timing,
               "counts": {r.mode: dict(r.counts) for r in recons}, "checks": checks(table, modes),
               "paired": paired(rows, modes, [p.name for p in policies])}
    files = write(out, cfg, recons, objs, rows, table, summary)
    summary["seconds"] = time.perf_counter() - t0
    (out / "report.json").write_text(json.dumps({"summary": summary, "table": table}, indent=2, default=str) + "\n")
    return PolicyEvalResult(out, table, rows, files, summary["seconds"], summary)


def sem(x) -> float:
    """Standard error of the mean of the finite values of x: sample s.d. (n − 1) / √n; nan for n < 2."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def summarise(rows, modes, policies, budget) -> list[dict[str, Any]]:
    """One row per policy: per mode the mean ratio (%), mean CD(0), mean CD(budget), object count."""
    table = []
    for p in policies:
        t: dict[str, Any] = {"policy": p, "paper_T_abc": PAPER_T.get(p)}
        for m in modes:
            rs = [r for r in rows if r["policy"] == p and r["mode"] == m]
            ratio = np.asarray([r["ratio_pct"] for r in rs], np.float64)
            t[f"{m}_ratio_pct"] = float(np.nanmean(ratio)) if len(rs) else float("nan")
            t[f"{m}_ratio_sem"] = sem(ratio)
            t[f"{m}_cd_0"] = float(np.mean([r["cd_0"] for r in rs])) if rs else float("nan")
            t[f"{m}_cd_{budget}"] = float(np.mean([r[f"cd_{budget}"] for r in rs])) if rs else float("nan")
            t[f"{m}_objects"] = len(rs)
        table.append(t)
    return table


def checks(table, modes) -> dict[str, Any]:
    """The quality bar's comparisons, as measured: Oracle ≤ Even, Random; RL < Random."""
    by = {t["policy"]: t for t in table}
    out: dict[str, Any] = {}
    for m in modes:
        k = f"{m}_ratio_pct"
        if "oracle" in by:
            for other in ("even", "random"):
                if other in by:
                    out[f"{m}: oracle <= {other}"] = bool(by["oracle"][k] <= by[other][k])
        if "rl" in by and "random" in by:
            out[f"{m}: rl < random"] = bool(by["rl"][k] < by["random"][k])
    return out


def paired(rows, modes, policies, base: str = "random") -> list[dict[str, Any]]:
    """Per mode and policy ≠ ``base``: the mean over objects of (its ratio − base's ratio) in points, the
    standard error of that paired difference and the objects it covers — whether a lead is larger than
    the object-to-object spread (|mean| > 2 sem) or not."""
    out = []
    for m in modes:
        ref = {r["id"]: r["ratio_pct"] for r in rows if r["mode"] == m and r["policy"] == base}
        for p in policies:
            if p == base or not ref:
                continue
            d = np.asarray([r["ratio_pct"] - ref[r["id"]] for r in rows
                            if r["mode"] == m and r["policy"] == p and r["id"] in ref], np.float64)
            d = d[np.isfinite(d)]
            mean, err = (float(d.mean()) if len(d) else float("nan")), sem(d)
            out.append({"mode": m, "policy": p, "base": base, "diff_pct": mean, "diff_sem": err, "objects": int(len(d)),
                        "clear": bool(np.isfinite(err) and abs(mean) > 2 * err)})
    return out


# ---------------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------------
def write(out: Path, cfg: PolicyEvalConfig, recons, objs, rows, table, summary) -> list[Path]:
    files = [out / "per_object.csv", out / "table.csv", out / "cd_vs_grasps.png"]
    cols = ["mode", "policy", "id", "split", "actions"] + [f"cd_{n}" for n in range(cfg.budget + 1)] + ["ratio_pct"]
    with open(files[0], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    with open(files[1], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    plot_curves(files[2], rows, summary["modes"], cfg.policies, cfg.budget, summary["unit"])
    if cfg.gallery:
        files.append(out / "gallery.png")
        gallery(files[-1], recons[0], objs[: cfg.gallery], rows, cfg.policies, cfg.budget)
    files.append(out / "index.md")
    files[-1].write_text(markdown(cfg, summary, table, files))
    return files + [out / "report.json"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(path: Path, rows, modes, policies, budget: int, unit: str) -> None:
    """Mean over objects of CD(n) / CD(0) × 100 % against n, one line per policy, one panel per mode."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4.2), dpi=100, squeeze=False)
    n = np.arange(budget + 1)
    for ax, m in zip(axes[0], modes):
        for p in policies:
            rs = [r for r in rows if r["mode"] == m and r["policy"] == p]
            if not rs:
                continue
            c = np.asarray([[r[f"cd_{k}"] / r["cd_0"] * 100 for k in n] for r in rs])
            ax.errorbar(n, c.mean(0), yerr=np.nan_to_num([sem(col) for col in c.T]), marker="o", capsize=3, label=p)
        ax.set_xlabel("grasps")
        ax.set_ylabel("CD(n) / CD(0) × 100 %")
        ax.set_title(f"mode {m}: {len(rs)} objects (mean ± s.e.)", fontsize=10)
        ax.set_xticks(n)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"Chamfer: {unit}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def gallery(path: Path, recon, objs, rows, policies, budget: int) -> None:
    """Reconstructions after 0 … budget grasps (columns) per object and policy (rows), ground truth last."""
    from t2s_data.preview import marching_cubes_mesh, render_mesh

    plt = _plt()
    lines = [(int(i), p) for i in objs for p in policies]
    ncol = budget + 2
    fig = plt.figure(figsize=(1.9 * ncol, 1.9 * len(lines)), dpi=80)
    a = recon.g["sdf"].attrs
    origin = a.get("grid_origin", [-1.0, -1.0, -1.0])
    for li, (i, p) in enumerate(lines):
        r = next(r for r in rows if r["mode"] == recon.mode and r["policy"] == p and r["id"] == recon.ids[i])
        acts = [int(x) for x in r["actions"].split()] if r["actions"] else []
        sdfs = list(recon.sdfs([(i, tuple(acts[:n])) for n in range(budget + 1)]))
        sdfs.append(np.asarray(recon.g["sdf"][i], np.float32))
        for c, s in enumerate(sdfs):
            ax = fig.add_subplot(len(lines), ncol, li * ncol + c + 1, projection="3d")
            R = s.shape[0]
            try:
                v, f = marching_cubes_mesh(s, origin, 2.0 / (R - 1))
                render_mesh(ax, v, f, color=(0.55, 0.7, 0.55) if c == budget + 1 else (0.6, 0.7, 0.9))
            except ValueError:
                ax.text2D(0.3, 0.5, "empty", transform=ax.transAxes)
            ax.set_axis_off()
            title = "GT" if c == budget + 1 else f"n={c}" + (f" +{acts[c - 1]}" if c else "")
            if c <= budget:
                title += f"\nCD {r[f'cd_{c}']:.3g}"
            ax.set_title(title, fontsize=7)
        fig.text(0.005, 1 - (li + 0.5) / len(lines), f"{recon.ids[i]}\n{p}", fontsize=7, va="center")
    fig.subplots_adjust(left=0.1, right=0.99, top=0.97, bottom=0.01, wspace=0.02, hspace=0.25)
    fig.savefig(path)
    plt.close(fig)


def decoder_description(cfg: PolicyEvalConfig, settings: dict[str, Any]) -> str:
    """What decodes the reconstructions and which touch points it is given (the oracle named as one)."""
    from ..data import touch_points_label

    refine = int(settings.get("refine_steps", 0))
    if cfg.fusion is None and refine == 0:
        return "the VQ-VAE"
    what = (f"the fusion decoder `{cfg.fusion}`" if cfg.fusion is not None else "the VQ-VAE") + \
        (f" after {refine} refinement steps" if refine else "")
    return f"{what}, fed the grasp set's touch points: {touch_points_label(settings.get('touch_points', 'charts'))}"


def markdown(cfg: PolicyEvalConfig, summary, table, files) -> str:
    modes, b = summary["modes"], cfg.budget
    s = summary["settings"]
    lines = [f"# Grasp policies: CD after {b} grasps / CD with no grasp", "",
             f"- store: `{cfg.store}`, split `{cfg.split}`: {summary['objects']} objects",
             "- diffusion: " + ", ".join(f"`{d}` (mode {m})" for d, m in zip(cfg.diffusion, modes)),
             f"- reconstruction: DDIM {s['sample_steps']} steps (η = 0, guidance {s['guidance']}), x_T seeded per "
             f"object (seed {s['seed']}): every policy and candidate of an object starts from the same noise",
             f"- decoder: {decoder_description(cfg, s)}",
             f"- Chamfer: {summary['unit']}; {s['points']} surface samples per shape, {s['draws']} draw(s); an empty "
             "mesh scores metric_eval's penalty (a prediction at the frame's origin)",
             f"- policies: {', '.join(cfg.policies)} (seed {cfg.seed})"]
    if summary.get("policy_run"):
        lines.append(f"- rl: `{summary['policy_run']}` (trained with {summary['policy_trained_on']}); state encoder: "
                     f"{summary['state_encoder']}")
    lines += ["", "| policy | " + " | ".join(f"{m}: ratio % (± s.e.) | {m}: CD(0) | {m}: CD({b})" for m in modes)
              + " | paper ABC T % |",
              "|---|" + "---:|" * (3 * len(modes) + 1)]
    for t in table:
        cells = []
        for m in modes:
            cells += [f"{t[f'{m}_ratio_pct']:.2f} ± {t[f'{m}_ratio_sem']:.2f}", f"{t[f'{m}_cd_0']:.4g}",
                      f"{t[f'{m}_cd_{b}']:.4g}"]
        paper = "—" if t["paper_T_abc"] is None else f"{t['paper_T_abc']:.2f}"
        lines.append(f"| {t['policy']} | " + " | ".join(cells) + f" | {paper} |")
    lines += ["", "Measured comparisons (quality bar): " + ", ".join(
        f"{k}: {'yes' if v else 'no'}" for k, v in summary["checks"].items()), ""]
    if summary.get("paired"):
        lines += ["Paired against " + summary["paired"][0]["base"] + " (per object: ratio − its ratio, in points; "
                  "a lead is clear when |mean| > 2 s.e.): " + ", ".join(
                      f"{d['mode']}/{d['policy']} {d['diff_pct']:+.2f} ± {d['diff_sem']:.2f}"
                      f" ({'clear' if d['clear'] else 'within the spread'})" for d in summary["paired"]), ""]
    lines += [
        "Wall time per policy (s, rollouts + CD curve, cached reconstructions shared): " + ", ".join(
            f"{k} {v:.1f}" for k, v in summary["seconds_per_policy"].items()),
        "", "Work done: " + "; ".join(f"{m}: {c['samples']} DDIM samples, {c['decodes']} decodes"
                                       for m, c in summary["counts"].items()), ""]
    for f in files:
        if f.suffix == ".png":
            lines += [f"![{f.stem}]({f.name})", ""]
    lines += ["Files: " + ", ".join(f"[{f.name}]({f.name})" for f in files if f.suffix in (".csv",)) +
              ", [report.json](report.json)", ""]
    return "\n".join(lines)
