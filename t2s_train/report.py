"""The run report: ``OUT/index.md`` with the tables and PNGs of a pipeline's results.

Written by the pipeline's ``report`` step (pipelines/demo.toml) from what the earlier steps left:

- the store's stage summary (``t2s_data.store.store_info``: ok / failed / pending, failure reasons);
- T-SDF previews (``t2s-data show``), a tactile contact sheet (``show --touch``) and, when the
  store holds charts, the chart preview (``show --charts``) of the chosen objects;
- the VQ-VAE evaluation (``t2s-eval vqvae --out``: IoU, Chamfer in ActiveVT units);
- the reconstruction curve: one ``t2s-eval --metric cd --out DIR`` folder per number of grasps
  (``curve``), each scoring a reconstruction store whose attrs say how many grasps it used: a table,
  the CD-vs-grasps plot and a gallery (ground truth + the reconstruction after each number of grasps).
  The table names the touch points each reconstruction's fusion decoder / refinement got
  (``touch_input``): points on the predicted charts, or ORACLE ground-truth contact patches;
- the EMD table (``emd``): one ``t2s-eval --metric emd --out DIR`` folder per reconstruction (its store's
  attrs give the diffusion mode and the number of touches), per category (the id's synset prefix) and
  averaged over the categories, in the layout of Touch2Shape's Table 2 beside the paper's numbers
  (``emd_paper`` = "shapenet-touchsdf": ``PAPER_EMD``);
- optionally a policy report (``t2s-eval policy``), linked.

Nothing is recomputed here except the pictures; every number comes from a file an earlier step wrote.
``report.json`` records the inputs' fingerprint, so the step reruns when any of them changes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, StoreError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReportConfig:
    store: Path
    out: Path
    vqvae_eval: Path | None = None  # the JSON of `t2s-eval vqvae --out`
    curve: tuple[Path, ...] = ()  # `t2s-eval --metric cd --out DIR` folders, one per number of grasps
    curve_label: str = ""  # what produced `curve` (e.g. "diffusion + fusion decoder")
    curve_paper: tuple[Path, ...] = ()  # the same for the paper pipeline (diffusion → VQ-VAE decoder), if run
    ids: tuple[str, ...] = ()  # objects previewed; default: the first `previews` ok objects
    previews: int = 2
    gallery: int = 4  # objects (rows) of the reconstruction gallery
    policy: Path | None = None  # a `t2s-eval policy` report folder (index.md) or file, linked
    title: str = "t2s report"
    emd: tuple[Path, ...] = ()  # `t2s-eval --metric emd --out DIR` folders, one per (mode, number of touches)
    emd_paper: str = ""  # the paper table printed beside them: a key of PAPER_EMD ("" = none)
    condition: tuple[Path, ...] = ()  # `t2s-eval condition --out DIR` folders (one per diffusion run)
    ablation: Path | None = None  # an ablation folder (its ablation.json: `t2s-eval ablation` or an eval-ablation step)

    def validate(self) -> None:
        if self.previews < 0 or self.gallery < 0:
            raise ConfigError(f"previews and gallery must be ≥ 0, got {self.previews}, {self.gallery}")
        if self.emd_paper and self.emd_paper not in PAPER_EMD:
            raise ConfigError(f"emd_paper must be one of {', '.join(sorted(PAPER_EMD))} or empty, got "
                              f"{self.emd_paper!r}")


def _fingerprint_file(p: Path) -> str | None:
    try:
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()[:16]
    except OSError:
        return None


def inputs_fingerprint(cfg: ReportConfig) -> dict[str, Any]:
    """Content hashes of every input the report reads (the store's root metadata holds each stage's config)."""
    fp: dict[str, Any] = {"store": _fingerprint_file(Path(cfg.store) / "zarr.json")}
    if cfg.vqvae_eval is not None:
        fp["vqvae_eval"] = _fingerprint_file(Path(cfg.vqvae_eval))
    fp["curve"] = [_fingerprint_file(Path(c) / "cd_summary.json") for c in cfg.curve]
    if cfg.curve_paper:
        fp["curve_paper"] = [_fingerprint_file(Path(c) / "cd_summary.json") for c in cfg.curve_paper]
    if cfg.emd:
        fp["emd"] = [_fingerprint_file(Path(c) / "emd_summary.json") for c in cfg.emd]
        fp["emd_paper"] = cfg.emd_paper
    if cfg.condition:
        fp["condition"] = [_fingerprint_file(Path(c) / "condition_summary.json") for c in cfg.condition]
    if cfg.ablation is not None:
        fp["ablation"] = _fingerprint_file(ablation_json(cfg.ablation))
    if cfg.policy is not None:
        p = Path(cfg.policy)
        fp["policy"] = _fingerprint_file(p / "index.md" if p.is_dir() else p)
    fp["options"] = {"ids": list(cfg.ids), "previews": cfg.previews, "gallery": cfg.gallery, "title": cfg.title,
                     "pages_3d": 1,  # the gallery's 3D pages (a report from before them is rewritten)
                     **({"curve_label": cfg.curve_label} if cfg.curve_label else {})}
    return fp


# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CurvePoint:
    grasps: int
    objects: int
    degenerate: int
    mean: float
    median: float
    unit: str
    pred: Path
    touch_points: str | None = None  # ``touch_input`` of the reconstruction store
    gt_samples: str = ""  # what the ground-truth side of the CD sampled (metric_eval.gt_points_label)


def touch_input(attrs: dict[str, Any]) -> str | None:
    """The touch points a reconstruction store's fusion decoder / refinement got ("charts" or "oracle";
    None when neither ran). Stores from before the choice existed used the ground-truth patches."""
    method = str(attrs.get("method", ""))
    if "+fusion" not in method and "+refine" not in method:
        return None
    return str(attrs.get("touch_points") or attrs.get("settings", {}).get("touch_points") or "oracle")


def read_curve(dirs: tuple[Path, ...]) -> list[CurvePoint]:
    """One point per `t2s-eval --metric cd --out DIR` folder, sorted by the grasps its prediction used."""
    import zarr

    pts = []
    for d in dirs:
        path = Path(d) / "cd_summary.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StoreError(f"report: cannot read {path} ({exc}); run its eval-metric step first") from None
        s = doc["summary"]
        pred = Path(s["pred"])
        try:
            attrs = dict(zarr.open_group(str(pred), mode="r").attrs)
            settings = dict(attrs.get("settings", {}))
        except (FileNotFoundError, ValueError, OSError):
            raise StoreError(f"report: {path} scores {pred}, which is not a reconstruction store") from None
        if "touches" not in settings:
            raise StoreError(f"report: {pred} does not record its number of grasps (attrs settings.touches)")
        a = s["all"]
        pts.append(CurvePoint(int(settings["touches"]), int(s["objects"]), len(s.get("degenerate", [])),
                              float("nan") if a["mean"] is None else float(a["mean"]),
                              float("nan") if a["median"] is None else float(a["median"]), s["unit"], pred,
                              touch_input(attrs), str(s.get("gt_samples", ""))))
    return sorted(pts, key=lambda p: p.grasps)


def plot_curve(points: list[CurvePoint], path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    x = [p.grasps for p in points]
    ax.plot(x, [p.mean for p in points], "o-", label="mean")
    ax.plot(x, [p.median for p in points], "s--", label="median")
    ax.set_xlabel("grasps")
    ax.set_ylabel(points[0].unit if points else "CD", fontsize=8)
    ax.set_xticks(x)
    ax.set_title(title or "Chamfer distance vs number of grasps", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_gallery(gt_store: Path, points: list[CurvePoint], path: Path, rows: int) -> Path | None:
    """Rows: objects (those in every reconstruction); columns: ground truth, then each number of grasps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import zarr

    from t2s_data.preview import marching_cubes_mesh, render_mesh
    from t2s_data.store import open_store

    if not points or rows == 0:
        return None
    g = open_store(Path(gt_store), "r")
    gt_ids = [str(x) for x in g["ids"][:]]
    recs = [zarr.open_group(str(p.pred), mode="r") for p in points]
    rec_ids = [[str(x) for x in r["ids"][:]] for r in recs]
    common = gallery_ids(gt_store, points, rows)
    if not common:
        return None
    a = g["sdf"].attrs
    fig = plt.figure(figsize=(2.2 * (len(points) + 1), 2.3 * len(common)), dpi=90)
    for r, oid in enumerate(common):
        cells = [("ground truth", np.asarray(g["sdf"][gt_ids.index(oid)]), a)]
        for p, rec, ids in zip(points, recs, rec_ids):
            cells.append((f"{p.grasps} grasp{'s' * (p.grasps != 1)}", np.asarray(rec["sdf"][ids.index(oid)]),
                          rec["sdf"].attrs))
        for c, (label, sdf, attrs) in enumerate(cells):
            ax = fig.add_subplot(len(common), len(cells), r * len(cells) + c + 1, projection="3d")
            try:
                v, f = marching_cubes_mesh(sdf, attrs["grid_origin"], float(attrs["voxel_size"]))
                render_mesh(ax, v, f, color=(0.75, 0.75, 0.75) if c == 0 else (0.6, 0.7, 0.9))
            except ValueError:
                ax.text2D(0.5, 0.5, "empty", ha="center", transform=ax.transAxes)
            ax.set_axis_off()
            ax.set_title(label if r == 0 else "", fontsize=8)
            if c == 0:
                ax.text2D(0.0, 0.95, oid, fontsize=7, transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def gallery_ids(gt_store: Path, points: list[CurvePoint], rows: int) -> list[str]:
    """The gallery's objects: the first ``rows`` ids of the first reconstruction that every reconstruction
    and the ground-truth store hold."""
    import zarr

    from t2s_data.store import open_store

    if not points or rows == 0:
        return []
    gt_ids = {str(x) for x in open_store(Path(gt_store), "r")["ids"][:]}
    rec_ids = [[str(x) for x in zarr.open_group(str(p.pred), mode="r")["ids"][:]] for p in points]
    return [i for i in rec_ids[0] if all(i in ids for ids in rec_ids[1:]) and i in gt_ids][:rows]


def write_3d_pages(gt_store: Path, points: list[CurvePoint], ids: list[str], folder: Path, prefix: str) -> list[Path]:
    """One offline 3D page per object (t2s_data.html_view): the ground truth beside the reconstruction after
    each number of grasps (buttons), with the contact patches it was given; the pages of a folder share one
    plotly.min.js."""
    from t2s_data.html_view import reconstruction_figure, write_page

    pages = []
    for oid in ids:
        fig, _ = reconstruction_figure(gt_store, oid, [(f"{p.grasps} grasp{'s' * (p.grasps != 1)}", p.pred)
                                                       for p in points])
        pages.append(write_page(fig, folder / f"{prefix}{_slug(oid)}.html", plotlyjs="directory"))
    return pages


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def write_report(cfg: ReportConfig) -> Path:
    """Write OUT/index.md (+ PNGs, report.json); returns the index path."""
    from t2s_data.errors import T2SError
    from t2s_data.show import show_object, show_touch
    from t2s_data.store import OK, open_store, store_info

    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    store = Path(cfg.store)
    info = store_info(store)
    g = open_store(store, "r")
    ids = [str(x) for x in g["ids"][:]]
    lines = [f"# {cfg.title}", "", f"Store `{store}`: {info['objects']} objects "
             f"({', '.join(f'{k} {v}' for k, v in sorted(info['splits'].items()))}); "
             f"written {time.strftime('%Y-%m-%d %H:%M:%S')}.", "", "## Stages", "",
             "| stage | ok | failed | pending |", "|---|---:|---:|---:|"]
    failures = []
    for name, st in info["stages"].items():
        lines.append(f"| {name} | {st['ok']} | {st['failed']} | {st['pending']} |")
        failures += [(name, f["id"], f["error"]) for f in st["failures"]]
    if failures:
        lines += ["", f"Failed objects ({len(failures)}):", ""]
        lines += [f"- `{oid}` ({stage}): {err}" for stage, oid, err in failures[:20]]
        if len(failures) > 20:
            lines.append(f"- … and {len(failures) - 20} more (`t2s-data info {store}`)")

    chosen = list(cfg.ids)
    if not chosen:
        ok = g["status/sdf"][:] == OK
        chosen = [ids[i] for i in np.flatnonzero(ok)[: cfg.previews]]
    unknown = [i for i in chosen if i not in ids]
    if unknown:
        raise ConfigError(f"report: ids {unknown} are not objects of {store}")

    def picture(title: str, fn, name: str) -> None:
        try:
            p = fn(out / name)
        except (T2SError, ValueError) as exc:  # a preview that cannot be drawn is noted, not fatal
            lines.extend([f"*{title}: not drawn ({exc})*", ""])
            return
        lines.extend([f"![{title}]({Path(p).name})", ""])

    if chosen:
        lines += ["", "## T-SDFs", ""]
        for oid in chosen:
            picture(f"T-SDF of {oid}", lambda p, oid=oid: show_object(store, oid, p), f"sdf-{_slug(oid)}.png")
    touch_stages = [s for s in info["stages"] if s.startswith("touch-")]
    if chosen and touch_stages:
        lines += ["## Touches", ""]
        for s in touch_stages:
            st = info["stages"][s]
            lines += [f"`{s}`: {st['ok']} objects simulated.", ""]
        for oid in chosen[:1]:
            picture(f"tactile contact sheet of {oid}", lambda p, oid=oid: show_touch(store, oid, p),
                    f"touch-{_slug(oid)}.png")
            if "charts" in g:
                from t2s_data.show import charts_figure

                picture(f"touch charts of {oid}", lambda p, oid=oid: charts_figure(store, oid, p),
                        f"charts-{_slug(oid)}.png")

    if cfg.vqvae_eval is not None:
        try:
            s = json.loads(Path(cfg.vqvae_eval).read_text())["summary"]
        except (OSError, ValueError, KeyError) as exc:
            raise StoreError(f"report: cannot read the VQ-VAE evaluation {cfg.vqvae_eval} ({exc})") from None
        lines += ["## VQ-VAE", "", f"Decoded {s.get('split', '?')} shapes of checkpoint `{s.get('checkpoint')}`:", "",
                  "| objects | IoU mean | IoU min | Chamfer mean | Chamfer median | unit |",
                  "|---:|---:|---:|---:|---:|---|",
                  f"| {s.get('objects')} | {_fmt(s.get('iou_mean'), 3)} | {_fmt(s.get('iou_min'), 3)} | "
                  f"{_fmt(s.get('chamfer_mean'))} | {_fmt(s.get('chamfer_median'))} | {s.get('chamfer_unit', '')} |", ""]

    if cfg.condition:
        lines += condition_section(cfg.condition, out)

    curves = [(cfg.curve_label, tuple(cfg.curve), ""),
              ("paper pipeline: diffusion → VQ-VAE decoder (no fusion, no refinement)", tuple(cfg.curve_paper),
               "-paper")]
    curves = [(label, dirs, suffix) for label, dirs, suffix in curves if dirs]
    if curves:
        lines += ["## Reconstruction vs grasps", ""]
    for label, dirs, suffix in curves:
        points = read_curve(dirs)
        if len(curves) > 1 or label:
            lines += [f"### {label or 'reconstructions'}", ""]
        gts = sorted({p.gt_samples for p in points if p.gt_samples})
        lines += [f"Chamfer distance of the reconstructions ({points[0].unit}); degenerate (empty) predictions are "
                  "scored with the documented penalty and counted."
                  + (f" Ground truth: {'; '.join(gts)}." if gts else ""), "",
                  "| grasps | objects | degenerate | CD mean | CD median | ratio to 0 grasps | touch points |",
                  "|---:|---:|---:|---:|---:|---:|---|"]
        base = next((p.mean for p in points if p.grasps == 0), None)
        for p in points:
            ratio = f"{100 * p.mean / base:.1f} %" if base and math.isfinite(p.mean) else "—"
            lines.append(f"| {p.grasps} | {p.objects} | {p.degenerate} | {_fmt(p.mean)} | {_fmt(p.median)} | {ratio} | "
                         f"{_TOUCH_LABEL.get(p.touch_points, '—')} |")
        lines.append("")
        if any(p.touch_points == "oracle" for p in points):
            lines += [("**Oracle figures:** rows marked ORACLE gave the fusion decoder / refinement the ground-truth "
                       "contact patches, which a robot does not have (an upper bound, not a test-time result); "
                       "`t2s-reconstruct --touch-points charts` gives the test-time figures."), ""]
        plot_curve(points, out / f"cd-vs-grasps{suffix}.png", title=label)
        lines += [f"![CD vs grasps](cd-vs-grasps{suffix}.png)", ""]
        gal = plot_gallery(store, points, out / f"gallery{suffix}.png", cfg.gallery)
        if gal is not None:
            lines += ["Reconstructions after 0… grasps (first column: ground truth):", "",
                      f"![gallery](gallery{suffix}.png)", ""]
            shown = gallery_ids(store, points, cfg.gallery)
            pages = write_3d_pages(store, points, shown, out / "3d", f"recon{suffix}-")
            if pages:
                links = ", ".join(f"[{oid}](3d/{p.name})" for oid, p in zip(shown, pages))
                lines += [f"3D views (offline HTML: ground truth beside each reconstruction; rotate, zoom): {links}",
                          ""]

    if cfg.emd:
        lines += emd_section(read_emd(cfg.emd), cfg.emd_paper)
    if cfg.ablation is not None:
        lines += ablation_section(ablation_json(cfg.ablation))
    if cfg.policy is not None:
        p = Path(cfg.policy)
        target = p / "index.md" if p.is_dir() else p
        if not target.exists():
            raise StoreError(f"report: policy report {target} does not exist; run `t2s-eval policy --out {p}` first")
        lines += ["## Exploration policies", "", f"See [{target.name}]({_relative(target, out)}).", ""]

    index = out / "index.md"
    index.write_text("\n".join(lines).rstrip() + "\n")
    (out / "report.json").write_text(json.dumps({"inputs": inputs_fingerprint(cfg),
                                                 "seconds": time.perf_counter() - t0}, indent=2) + "\n")
    log.info("report written to %s", index)
    return index


def ablation_json(path: Path) -> Path:
    p = Path(path)
    return p if p.suffix == ".json" else p / "ablation.json"


def ablation_section(path: Path) -> list[str]:
    """Markdown: the ablation rows (each a trained model), CD beside the paper's (PROTOCOLS.md, ABC)."""
    try:
        rows = json.loads(Path(path).read_text())["rows"]
    except (OSError, ValueError, KeyError) as exc:
        raise StoreError(f"report: cannot read the ablation table {path} ({exc}); run its eval-ablation step "
                         "first") from None
    lines = ["## Ablation", "",
             "Each row a trained model, reconstructed from the same grasps of the same objects and scored by CD "
             f"({rows[0].get('unit') or 'ActiveVT units' if rows else ''}); the paper's rows are on ABC.", "",
             "| row | mode | CL | fusion | grasps | guidance | diffusion step | objects | CD mean | CD median | paper CD |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        yes = {True: "yes", False: "—"}
        lines.append(f"| {r['row']} | {r.get('mode', '')} | {yes.get(r.get('cl'), '')} | {yes.get(r.get('fusion'), '')} | "
                     f"{r.get('touches', '')} | {r.get('guidance', '') or ''} | {r.get('diffusion_step') or ''} | "
                     f"{r.get('objects', '')} | {_fmt(r.get('cd_mean'))} | {_fmt(r.get('cd_median'))} | "
                     f"{_fmt(r.get('paper_cd')) if r.get('paper_cd') is not None else '—'} |")
    return lines + [""]


def condition_section(dirs: tuple[Path, ...], out: Path) -> list[str]:
    """Markdown: per `t2s-eval condition` folder the held-out loss under n grasps, the null condition and
    another object's grasps, with the ratios to the null condition; its plot copied beside the report."""
    import shutil

    lines = ["## Does the diffusion use its touches?", "",
             "Held-out diffusion loss per object on the same fixed (t, ε) draws under each condition "
             "(`t2s-eval condition`); below 1 in the last columns = the touches help.", "",
             "| run | mode | objects | grasps: loss (/ null) | null | another object's grasps (/ own) |",
             "|---|---|---:|---|---:|---:|"]
    plots = []
    for k, d in enumerate(dirs):
        try:
            s = json.loads((Path(d) / "condition_summary.json").read_text())
        except (OSError, ValueError) as exc:
            raise StoreError(f"report: cannot read {d}/condition_summary.json ({exc}); run its eval-condition "
                             "step first") from None
        n_max = max(s["grasps"])
        per_n = ", ".join(f"{n}: {_fmt(s['mean'][f'grasps_{n}'])} ({s['ratio_to_null'][f'grasps_{n}']:.3f})"
                          for n in s["grasps"])
        lines.append(f"| `{Path(d).name}` | {s['mode']} | {s['objects']} | {per_n} | {_fmt(s['mean']['null'])} | "
                     f"{_fmt(s['mean']['other'])} ({s['other_over_own']:.3f}; higher for "
                     f"{s['objects_other_above_own']} of {s['objects']}; {n_max} grasps) |")
        src = Path(d) / "condition.png"
        if src.exists():
            name = f"condition-{k}-{Path(d).name}.png"
            shutil.copyfile(src, out / name)
            plots.append(f"![held-out loss vs grasps, {Path(d).name}]({name})")
    return lines + [""] + [x for p in plots for x in (p, "")]


# ---------------------------------------------------------------------------------------------------
# EMD per category and number of touches (Touch2Shape's Table 2 layout)

PAPER_EMD: dict[str, dict[str, Any]] = {
    # Touch2Shape (CVPR 2025), Table 2: ShapeNet, TouchSDF's 1,650 objects, pokes; EMD at 2,048 points
    # (docs/protocols.md, "ShapeNet pokes"). Per category: {touches: (TouchSDF, Touch2Shape-T, Touch2Shape-TV)}.
    "shapenet-touchsdf": {
        "methods": ("TouchSDF", "Touch2Shape-T", "Touch2Shape-TV"),
        "categories": {
            "02876657": {1: (0.113, 0.110, 0.036), 10: (0.082, 0.042, 0.034), 20: (0.047, 0.041, 0.033)},
            "03797390": {1: (0.091, 0.118, 0.042), 10: (0.072, 0.050, 0.042), 20: (0.066, 0.049, 0.042)},
            "02880940": {1: (0.085, 0.128, 0.046), 10: (0.073, 0.051, 0.045), 20: (0.048, 0.049, 0.040)},
            "02942699": {1: (0.131, 0.132, 0.055), 10: (0.101, 0.058, 0.052), 20: (0.092, 0.056, 0.050)},
            "03467517": {1: (0.195, 0.139, 0.059), 10: (0.177, 0.067, 0.056), 20: (0.155, 0.064, 0.045)},
            "03593526": {1: (0.164, 0.122, 0.048), 10: (0.136, 0.059, 0.046), 20: (0.071, 0.055, 0.045)},
        },
        "average": {1: (0.136, 0.124, 0.048), 10: (0.112, 0.056, 0.046), 20: (0.081, 0.053, 0.042)},
    },
}
"""Published EMD tables the report prints beside ours (the paper's own rounding, 3 decimals)."""


@dataclass(frozen=True)
class EmdPoint:
    """One `t2s-eval --metric emd` folder: the reconstruction's method label, touches, per-category means."""

    method: str
    touches: int
    objects: int
    degenerate: int
    per_category: dict[str, float]
    points: int
    pred: Path


def read_emd(dirs: tuple[Path, ...]) -> list[EmdPoint]:
    """One point per `t2s-eval --metric emd --out DIR` folder; the method is the reconstruction store's
    diffusion mode (``settings.mode``) and decoder, the touches its ``settings.touches``."""
    import zarr

    pts = []
    for d in dirs:
        path = Path(d) / "emd_summary.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StoreError(f"report: cannot read {path} ({exc}); run its eval-metric step (metric emd) first") from None
        s = doc["summary"]
        if s.get("metric") != "emd":
            raise StoreError(f"report: {path} holds a {s.get('metric')} summary, not EMD")
        pred = Path(s["pred"])
        try:
            attrs = dict(zarr.open_group(str(pred), mode="r").attrs)
        except (FileNotFoundError, ValueError, OSError):
            raise StoreError(f"report: {path} scores {pred}, which is not a reconstruction store") from None
        settings = dict(attrs.get("settings", {}))
        if "touches" not in settings or "mode" not in settings:
            raise StoreError(f"report: {pred} does not record its mode and touches (attrs settings.mode, .touches)")
        method = str(attrs.get("method") or f"touch2shape-{settings['mode']}")
        cats = {c: float(v["mean"]) for c, v in s.get("per_category", {}).items() if v.get("mean") is not None}
        pts.append(EmdPoint(method, int(settings["touches"]), int(s["objects"]), len(s.get("degenerate", [])),
                            cats, int(s["points"]), pred))
    return sorted(pts, key=lambda p: (p.method, p.touches))


def _paper(v: float | None) -> str:
    """A paper number as printed there (3 decimals)."""
    return "—" if v is None else f"{v:.3f}"


def _category_name(c: str) -> str:
    from t2s_data.datasets.shapenet import SYNSETS

    names = {v: k for k, v in SYNSETS.items()}
    return f"{names[c]} ({c})" if c in names else c


def _ours_label(method: str) -> str:
    """"touch2shape-TV-poke+refine20" → "t2s TV (+refine20)": what a row of ours is."""
    base, _, extra = method.partition("+")
    mode = base.removeprefix("touch2shape-").removesuffix("-poke")
    return f"t2s {mode}" + (f" (+{extra})" if extra else "")


def emd_section(points: list[EmdPoint], paper: str = "") -> list[str]:
    """Markdown of the EMD tables: the paper's layout (rows: categories and their average; column groups:
    touches, each with the paper's methods then ours) and a summary (rows: methods; columns: touches)."""
    if not points:
        return []
    ref = PAPER_EMD.get(paper) if paper else None
    methods = sorted({p.method for p in points})
    touches = sorted({p.touches for p in points} | (set(ref["average"]) if ref else set()))
    cats = sorted({c for p in points for c in p.per_category} | (set(ref["categories"]) if ref else set()))
    by = {(p.method, p.touches): p for p in points}
    paper_names = list(ref["methods"]) if ref else []
    cols = [f"{n} (paper)" for n in paper_names] + [_ours_label(m) for m in methods]

    def ours(m: str, t: int, c: str | None) -> float | None:
        p = by.get((m, t))
        if p is None:
            return None
        if c is not None:
            return p.per_category.get(c)
        vals = list(p.per_category.values())
        return float(np.mean(vals)) if vals else None

    def row(label: str, c: str | None) -> str:
        cells = []
        for t in touches:
            if ref:
                src = ref["average"] if c is None else ref["categories"].get(c, {})
                cells += [_paper(v) for v in src.get(t, (None,) * len(paper_names))]
            cells += [_fmt(ours(m, t, c), 3) for m in methods]
        return f"| {label} | " + " | ".join(cells) + " |"

    n = len(cols)
    lines = ["## EMD per category and number of touches", "",
             f"Earth Mover's distance (exact assignment, {points[0].points} surface points per shape, canonical frame, "
             "lower is better) of each reconstruction; a category is the ids' synset prefix, **Average** is the mean "
             "of the category means (the paper's average of its six categories). Degenerate (empty) reconstructions "
             "are scored with the documented penalty and counted below."
             + (" Paper columns: Touch2Shape (CVPR 2025) Table 2, ShapeNet (TouchSDF's 1,650 objects); ours come "
                "from this run's store and models, not the paper's." if ref else ""), "",
             "| Category | " + " | ".join(f"{t} touch{'es' * (t != 1)}: {c}" for t in touches for c in cols) + " |",
             "|---|" + "---:|" * (n * len(touches))]
    lines += [row(_category_name(c), c) for c in cats]
    lines += [row("**Average**", None), ""]
    lines += ["Average over categories by method (rows) and number of touches (columns):", "",
              "| method | " + " | ".join(str(t) for t in touches) + " |", "|---|" + "---:|" * len(touches)]
    for k, name in enumerate(paper_names):
        lines.append(f"| {name} (paper) | " + " | ".join(_paper(ref["average"].get(t, (None,) * 3)[k])
                                                        for t in touches) + " |")
    for m in methods:
        lines.append(f"| {_ours_label(m)} (this run) | " + " | ".join(_fmt(ours(m, t, None), 3) for t in touches) + " |")
    lines += ["", "| reconstruction | touches | objects | degenerate | store |", "|---|---:|---:|---:|---|"]
    lines += [f"| {_ours_label(p.method)} | {p.touches} | {p.objects} | {p.degenerate} | `{p.pred.name}` |"
              for p in points]
    return lines + [""]


_TOUCH_LABEL = {"charts": "predicted charts", "oracle": "**ORACLE** (ground-truth contacts)"}


def _slug(oid: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in oid)


def _relative(target: Path, base: Path) -> str:
    import os

    return os.path.relpath(Path(target).absolute(), Path(base).absolute())
