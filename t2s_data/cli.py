"""`t2s-data`: thin Typer layer that builds stage configs, runs them and prints results."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from .choices import FRAMES, MESH_FORMATS, NORMALISATIONS, SDF_DTYPES, TOUCH_MODES, choice
from .cli_common import (STORE_HELP, interruptible, local_out, print_summary, setup_logging, store_location,
                         version_option)
from .datasets import available as _datasets
from .ui import cli_boundary, console, progress_bar

app = typer.Typer(no_args_is_help=True,
                  help="t2s data pipeline: meshes -> T-SDFs -> simulated touch -> charts -> latents, in Zarr stores.")
DATASET_METAVAR = "<" + "|".join(_datasets()) + ">"


@app.callback()
def _root(version: bool = version_option()) -> None:
    """t2s data pipeline: meshes -> T-SDFs -> simulated touch -> charts -> latents, in Zarr stores."""


@app.command()
@interruptible
def sdf(
    dataset: str = typer.Option(..., "--dataset", "-d", metavar=DATASET_METAVAR,
                                help="data set reader (built-in or a package's t2s.datasets entry point)"),
    store: str = typer.Option(..., "--store", "-s",
                              help="Zarr store to create or resume: a folder or an fsspec URL (file://, s3://, …)"),
    root: Optional[Path] = typer.Option(None, "--root", help="data set root folder (not needed for demo)"),
    categories: str = typer.Option("", "--categories", help="comma-separated category names or synset ids"),
    split_file: Optional[Path] = typer.Option(None, "--split-file", help="split file overriding the data set's own"),
    limit: Optional[int] = typer.Option(None, "--limit", help="first N objects only"),
    resolution: int = typer.Option(64, "--resolution", help="grid points per axis"),
    truncation: float = typer.Option(0.2, "--truncation", help="T-SDF clamp, canonical units"),
    normalisation: choice(NORMALISATIONS) = typer.Option(
        "unit-cube", "--normalisation", help="unit-cube (ActiveVT's longest side) or sdfusion (docs/conventions.md)"),
    dtype: choice(SDF_DTYPES) = typer.Option("float32", "--dtype",
                                             help="float32 (exact) or float16 (half the size, ~1e-3 rel. error)"),
    seed: int = typer.Option(0, "--seed", help="seed of the sdfusion surface samples"),
    max_faces: int = typer.Option(5_000_000, "--max-faces", help="fail objects with more faces than this"),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="local worker processes (default: all cores)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="redo finished objects; accept a changed config"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Normalise meshes and compute their T-SDFs (exact distance, winding-number sign)."""
    from .datasets import DatasetConfig
    from .runner import ExecConfig
    from .stages.sdf import SdfConfig, run

    setup_logging(verbose)
    cats = tuple(c.strip() for c in categories.split(",") if c.strip())
    cfg = SdfConfig(dataset=dataset, store=store_location(store),
                    data=DatasetConfig(root=root.expanduser().absolute() if root else None, categories=cats,
                                       split_file=split_file, limit=limit),
                    resolution=resolution, truncation=truncation, normalisation=normalisation, dtype=dtype,
                    seed=seed, max_faces=max_faces)
    execution = ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True)
    result = run(cfg, execution, progress=functools.partial(progress_bar, "sdf"))
    print_summary(result)
    raise typer.Exit(result.exit_code)


@app.command("render-touch")
@interruptible
def render_touch(
    store: str = typer.Option(..., "--store", "-s", help="store with T-SDFs (t2s-data sdf)"),
    mode: choice(TOUCH_MODES) = typer.Option("grasp", "--mode",
                                             help="grasp (ActiveVT: 50 actions x 4 fingers) or poke (TouchSDF)"),
    pokes: int = typer.Option(20, "--pokes", help="poke mode: touches per object"),
    patch_points: int = typer.Option(256, "--patch-points", help="points kept per touch (resampled contact pixels)"),
    min_contact_pixels: Optional[int] = typer.Option(None, "--min-contact-pixels",
                                                     help="pixels a touch needs to be valid (default 1 grasp, 50 poke)"),
    seed: int = typer.Option(0, "--seed", help="seed of poke directions and patch resampling"),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="local worker processes (default: all cores)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="redo finished objects; accept a changed config"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Simulate grasps or pokes in pybullet and store tactile depth, sensor poses and contact patches."""
    from .runner import ExecConfig
    from .stages.touch import TouchConfig, run, touch_summary

    setup_logging(verbose)
    cfg = TouchConfig(store=store_location(store), mode=mode, pokes=pokes, patch_points=patch_points,
                      min_contact_pixels=min_contact_pixels, seed=seed)
    result = run(cfg, ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True),
                 progress=functools.partial(progress_bar, f"touch ({mode})"))
    print_summary(result)
    from .store import open_store

    s = touch_summary(open_store(cfg.store, "r"), mode)
    if s.get("objects"):
        console.print(f"{s['objects']} objects: {s['touch']} touches, {s['no_touch']} no touch, "
                      f"{s['no_intersection']} no intersection; "
                      f"{100 * s['actions_with_touch']:.1f}% of the {'grasps' if mode == 'grasp' else 'pokes'} "
                      "have a valid touch")
    raise typer.Exit(result.exit_code)


@app.command("render-view")
@interruptible
def render_view(
    store: str = typer.Option(..., "--store", "-s", help="store with T-SDFs (t2s-data sdf)"),
    size: Optional[int] = typer.Option(None, "--size", help="image width = height (pixels) [default: 256]"),
    fov: Optional[float] = typer.Option(None, "--fov", help="vertical field of view (degrees) [default: 60]"),
    eye: Optional[tuple[float, float, float]] = typer.Option(
        None, "--eye", metavar="X Y Z", help="camera position (simulator frame, metres) [default: -0.3 0 0.3]"),
    target: Optional[tuple[float, float, float]] = typer.Option(
        None, "--target", metavar="X Y Z", help="point looked at (simulator frame, metres) [default: 0 0 0]"),
    up: Optional[tuple[float, float, float]] = typer.Option(
        None, "--up", metavar="X Y Z", help="camera up direction (simulator frame) [default: 0 0 1]"),
    near: Optional[float] = typer.Option(None, "--near", help="near clipping distance (metres) [default: 0.01]"),
    far: Optional[float] = typer.Option(None, "--far", help="far clipping distance (metres) [default: 10]"),
    colour: Optional[tuple[float, float, float]] = typer.Option(
        None, "--colour", metavar="R G B", help="the object's clay colour, 0…1 each [default: 0.78 0.62 0.48]"),
    max_faces: Optional[int] = typer.Option(None, "--max-faces",
                                            help="fail objects with more faces than this [default: 5000000]"),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="local worker processes (default: all cores)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="redo finished objects; accept a changed config"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Render the initial RGB view of every object (T+V input) into `view/rgb`."""
    from .runner import ExecConfig
    from .stages.view import ViewConfig, run

    setup_logging(verbose)
    given = {"size": size, "fov_deg": fov, "eye": eye, "target": target, "up": up, "near": near, "far": far,
             "colour": colour, "max_faces": max_faces}  # unset: ViewConfig's defaults (ActiveVT's camera)
    cfg = ViewConfig(store=store_location(store),
                     **{k: tuple(v) if isinstance(v, (tuple, list)) else v for k, v in given.items() if v is not None})
    result = run(cfg,
                 ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True),
                 progress=functools.partial(progress_bar, "view"))
    print_summary(result)
    raise typer.Exit(result.exit_code)


@app.command("import-activevt")
@interruptible
def import_activevt(
    root: Path = typer.Option(..., "--root", help="ActiveVT data folder with grasp_info/, images_colourful/, point_cloud_info/"),
    store: str = typer.Option(..., "--store", "-s", help="store with the abc T-SDFs of the same objects (t2s-data sdf --dataset abc)"),
    patch_points: int = typer.Option(256, "--patch-points", help="points kept per touch (resampled from ActiveVT's)"),
    seed: int = typer.Option(0, "--seed", help="seed of the patch resampling"),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="local worker processes (default: all cores)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786"),
    force: bool = typer.Option(False, "--force", help="redo finished objects; accept a changed config"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Import ActiveVT's pre-rendered grasps, tactile images, views and GT points (no re-simulation)."""
    from .runner import ExecConfig
    from .stages.activevt import ImportConfig, run

    setup_logging(verbose)
    cfg = ImportConfig(root=root.expanduser().absolute(), store=store_location(store),
                       patch_points=patch_points, seed=seed)
    result = run(cfg, ExecConfig(workers=workers, scheduler=scheduler, force=force, progress=True),
                 progress=functools.partial(progress_bar, "import-activevt"))
    print_summary(result)
    raise typer.Exit(result.exit_code)


pipeline_app = typer.Typer(add_completion=False, no_args_is_help=True,
                           help="Declarative pipelines (pipelines/*.toml): check, run in order, resume, status.")


def _load_pipeline(file: Path, sets: list[str], check_conflicts: bool = True):
    from .pipeline import load, parse_set

    return load(file, parse_set(sets or []), check_conflicts)


@pipeline_app.command("run")
@cli_boundary("finished steps and objects are kept")
def pipeline_run(
    file: Path = typer.Argument(..., help="pipeline file, e.g. pipelines/demo.toml"),
    sets: Optional[list[str]] = typer.Option(None, "--set", help="override a variable: NAME=VALUE (repeatable)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address for every data step"),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="local worker processes of every data step"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Check the whole pipeline file, then run its steps in order, skipping finished ones."""
    from .pipeline import run
    from .runner import ExecConfig

    setup_logging(verbose)
    pipe = _load_pipeline(file, sets)
    console.print(f"[bold]{escape(str(pipe.path))}[/]: {len(pipe.steps)} steps, paths relative to "
                  f"{escape(str(pipe.base))}")

    def summary(outcome) -> None:
        if hasattr(outcome.result, "total") and hasattr(outcome.result, "skipped"):
            print_summary(outcome.result)

    res = run(pipe, ExecConfig(workers=workers, scheduler=scheduler, progress=True),
              progress=lambda label: functools.partial(progress_bar, label), echo=console.print, on_step=summary)
    if res.failed:
        console.print(f"[bold red]error:[/] {escape(res.failed.error)}")
        console.print(f"fix it and rerun `t2s-data pipeline run {escape(str(file))}`: finished steps are skipped")
        raise typer.Exit(1)
    console.print(f"[green]pipeline done[/]: {sum(o.action == 'ran' for o in res.outcomes)} steps ran, "
                  f"{sum(o.action == 'skipped' for o in res.outcomes)} were done before")


@pipeline_app.command("status")
@cli_boundary("nothing was changed")
def pipeline_status(
    file: Path = typer.Argument(..., help="pipeline file, e.g. pipelines/demo.toml"),
    sets: Optional[list[str]] = typer.Option(None, "--set", help="override a variable: NAME=VALUE (repeatable)"),
) -> None:
    """Each step's state (done, running, running?, pending, failed, conflict) with object counts."""
    from .pipeline import status

    pipe = _load_pipeline(file, sets, check_conflicts=False)
    t = Table(title=escape(f"pipeline {pipe.path}"))
    for col in ("step", "stage", "state", "ok", "failed", "pending", "detail"):
        t.add_column(col, justify="right" if col in ("ok", "failed", "pending") else "left")
    colour = {"done": "green", "failed": "red", "conflict": "red", "running": "yellow", "running?": "yellow"}
    for s, st in status(pipe):
        c = colour.get(st.state)
        t.add_row(f"{s.index} {s.label}" if s.label != s.kind.name else str(s.index), s.kind.name,
                  f"[{c}]{st.state}[/]" if c else st.state,
                  *("" if v is None else str(v) for v in (st.ok, st.failed, st.pending)), escape(st.detail))
    console.print(t)


app.add_typer(pipeline_app, name="pipeline")


@app.command()
@interruptible
def info(
    store: str = typer.Argument(..., help=STORE_HELP),
    as_json: bool = typer.Option(False, "--json", help="machine-readable output (a stable contract)"),
) -> None:
    """Objects, splits, stages and their ok / failed / pending counts with failure reasons."""
    from .store import store_info

    data = store_info(store)
    if as_json:
        sys.stdout.write(json.dumps(data, indent=2) + "\n")
        return
    ds = data["dataset"]
    if data.get("kind") == "reconstruction":
        grid = data["grid"]
        console.print(f"[bold]{escape(str(store))}[/]  reconstruction store  method "
                      f"[cyan]{escape(str(data.get('method')))}[/]  {data['objects']} objects  "
                      f"grid {grid['resolution']}³ ({grid['frame']} frame)")
        console.print(f"  ground truth {escape(str(data.get('gt_store')))}  grasp actions "
                      f"{escape(str(data.get('actions_used')))}  touch points {escape(str(data.get('touch_points')))}")
    else:
        console.print(f"[bold]{escape(str(store))}[/]  data set [cyan]{escape(str(ds.get('name')))}[/]  "
                      f"{data['objects']} objects  splits {escape(str(data['splits']))}")
    t = Table()
    for col in ("stage", "ok", "failed", "pending", "stale", "damaged"):
        t.add_column(col, justify="right" if col != "stage" else "left")
    for name, s in data["stages"].items():
        t.add_row(escape(name), str(s["ok"]), f"[red]{s['failed']}[/]" if s["failed"] else "0", str(s["pending"]),
                  f"[yellow]{s.get('stale', 0)}[/]" if s.get("stale") else "0",
                  f"[bold red]{s['damaged']}[/]" if s.get("damaged") else "0")
    console.print(t)
    for name, s in data["stages"].items():
        for d in s.get("damaged_objects", [])[:20]:
            console.print(f"  [bold red]damaged[/] {escape(name)} {escape(d['id'])}: {escape(d['array'])}: "
                          f"{escape(d['reason'])}")
    if any(s.get("damaged") for s in data["stages"].values()):
        console.print(f"[bold red]error:[/] the store is damaged; `t2s-data verify {escape(str(store))}` reads every "
                      "chunk and marks the damaged objects, which the stages' next runs recompute")
        raise typer.Exit(1)
    for name, s in data["stages"].items():
        for f in s["failures"]:
            console.print(f"  [red]{escape(name)}[/] {escape(f['id'])}: {escape(f['error'])}")
        if s.get("stale"):
            ids = ", ".join(s["stale_ids"][:5]) + (" …" if len(s["stale_ids"]) > 5 else "")
            console.print(f"  [yellow]{escape(name)}[/] {s['stale']} objects are stale (computed from inputs that "
                          f"changed since: {escape(ids)}); rerun the stage to recompute them")


@app.command()
@cli_boundary("chunks already checked are not checked again (rerun to check all)")
def verify(
    store: str = typer.Argument(..., help=STORE_HELP),
    check_only: bool = typer.Option(False, "--check-only", help="only list the damage; change nothing"),
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
) -> None:
    """Read every chunk of a store (checksums) and list the damaged objects; they are marked failed
    ("damaged: …") so that their stage's next run recomputes them. Exit 1 if anything is damaged."""
    from .verify import verify_store

    rep = verify_store(store_location(store), mark=not check_only)
    if as_json:
        sys.stdout.write(json.dumps(rep, indent=2) + "\n")
        raise typer.Exit(0 if rep["ok"] else 1)
    if rep["ok"]:
        console.print(f"[green]ok[/]: {escape(str(rep['store']))}: every chunk of {rep['objects']} objects reads "
                      "and matches its checksum")
        return
    for m in rep["metadata"]:
        what = "removed" if m["node"] in rep["removed"] else "found"
        console.print(f"[red]damaged[/] node {escape(m['node'])}: {escape(m['reason'])} ({what})")
    for stage, items in rep["damaged"].items():
        console.print(f"[red]{escape(stage)}[/]: {len({it['index'] for it in items})} damaged objects")
        for it in items[:20]:
            console.print(f"  {escape(it['id'])}: {escape(it['array'])}: {escape(it['reason'])}")
        if len(items) > 20:
            console.print(f"  … {len(items) - 20} more (--json lists all)")
    if check_only:
        console.print("nothing was changed (--check-only); run without it to mark them for recomputation")
    else:
        console.print(f"{rep['marked']} objects marked failed (\"damaged: …\"); rerun their stages to recompute them")
    raise typer.Exit(1)


@app.command()
@interruptible
def show(
    store: str = typer.Argument(..., help=STORE_HELP),
    object_id: Optional[str] = typer.Option(None, "--id", help="object id (default: the first done object)"),
    out: Optional[str] = typer.Option(None, "--out", "-o", help="PNG file to write (a local path)"),
    touch: bool = typer.Option(False, "--touch", help="tactile contact sheet + patches on the object instead"),
    charts: bool = typer.Option(False, "--charts", help="the object's cached touch charts instead"),
    mode: Optional[choice(TOUCH_MODES)] = typer.Option(None, "--mode",
                                                       help="with --touch / --html: the touches shown (default: what "
                                                            "the store has)"),
    html: Optional[str] = typer.Option(None, "--html", help="also (or only) an offline 3D page (.html, a local path): "
                                                            "object, hand, sensor frames, contact patches, charts"),
    grasps: str = typer.Option("", "--grasps", help="with --html: actions (or pokes) drawn, e.g. 0,3,7, all or none "
                                                    "(default: 3 touched ones, spread)"),
) -> None:
    """PNG preview of an object: T-SDF slices and the marching-cubes mesh beside the input mesh (or --touch, --charts);
    --html writes a 3D page to rotate and zoom."""
    from .errors import ConfigError
    from .show import show_object, show_touch

    if out is None and html is None:
        raise ConfigError("give --out PREVIEW.png, --html PAGE.html or both")
    if grasps and html is None:
        raise ConfigError("--grasps chooses what the --html page draws; add --html PAGE.html")
    if out is not None:
        out = local_out(out)
        if charts:
            from .show import charts_figure

            path = charts_figure(store, object_id, out)
        else:
            path = show_touch(store, object_id, out, mode) if touch else show_object(store, object_id, out)
        console.print(f"wrote [green]{escape(str(path))}[/]")
    if html is not None:
        from .html_view import HtmlViewConfig, show_html

        page, summary = show_html(HtmlViewConfig(store=store_location(store), out=local_out(html).absolute(),
                                                 object_id=object_id, grasps=grasps, mode=mode))
        what = [f"{summary.get('hands', 0)} hands", f"{summary.get('sensor_frames', 0)} sensor frames",
                f"{summary.get('patch_points', 0)} contact points", f"{summary.get('charts', 0)} charts"] \
            if "predictions" not in summary else [f"{len(summary['predictions'])} prediction(s) beside the ground truth"]
        console.print(f"wrote [green]{escape(str(page))}[/] ({escape(summary['id'])}, canonical frame: "
                      f"{escape(', '.join(what))})")


@app.command()
@cli_boundary("files already written are kept")
def export(
    store: Annotated[str, typer.Option("--store", "-s", help=STORE_HELP)],
    out: Annotated[Path, typer.Option("--out", "-o", help="folder: meshes/, contacts/, charts/, export.json")],
    ids: Annotated[list[str] | None,
                   typer.Option("--ids", help="object ids (repeatable or comma list; default: all ok)")] = None,
    fmt: Annotated[choice(MESH_FORMATS), typer.Option("--format", help="mesh format")] = "obj",
    frame: Annotated[choice(FRAMES), typer.Option("--frame", help="canonical, sim (simulator metres) or source (input "
                                                                  "mesh units)")] = "canonical",
) -> None:
    """Meshes (marching cubes of the T-SDFs, level 0) and contact points / charts (.ply point clouds) of a data
    or reconstruction store's objects, in a chosen frame."""
    from .export import FRAME_UNITS, ExportConfig
    from .export import export as run_export

    setup_logging(False)
    chosen = tuple(i.strip() for x in ids for i in x.split(",") if i.strip()) if ids else None
    res = run_export(ExportConfig(store=store, out=out.expanduser().absolute(), ids=chosen, format=fmt, frame=frame))
    console.print(f"{len(res.meshes)} meshes and {len(res.clouds)} point clouds in [green]{escape(str(res.out))}[/] "
                  f"({escape(frame)} frame, {escape(FRAME_UNITS[frame])}); manifest {escape(str(res.manifest))}")
    for oid, why in res.skipped:
        console.print(f"  [yellow]skipped[/] {escape(oid)}: {escape(why)}")


def _unavailable(name: str, value: str, exc: Exception):
    """A plugin command whose module cannot be imported: it still shows up and says why and how to fix."""
    reason = f"{type(exc).__name__}: {exc}"

    def command() -> None:
        from .errors import ConfigError

        raise ConfigError(f"`t2s-data {name}` comes from {value}, which cannot be loaded ({reason}); "
                          "reinstall the package that provides it (e.g. `pip install -e .` in t2s)")

    command.__doc__ = f"(unavailable: {reason[:80]})"
    return cli_boundary("nothing was run")(command)


def _add_plugin_commands() -> None:
    """The `t2s.stages` entry points of installed packages (t2s_train's charts and encode, users' stages)."""
    from .plugins import entry_points

    for name, ep in entry_points("t2s.stages").items():
        try:
            fn = ep.load()
        except Exception as exc:  # a broken plugin must not take the built-in commands down with it
            fn = _unavailable(name, ep.value, exc)
        app.command(name)(fn)


_add_plugin_commands()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
