"""What every `t2s-data` command shares (built-in ones and plugins' `t2s.stages` commands alike):
logging set-up, the stage summary table, store and preview locations, the Ctrl-C/error boundary.
"""

from __future__ import annotations

import logging
from pathlib import Path

from rich.table import Table

from .ui import cli_boundary, console


def setup_logging(verbose: bool) -> None:
    """Rich log handler on the one console; dask, numba and trimesh quiet unless ``verbose``."""
    import os

    from rich.logging import RichHandler

    if not verbose:  # read by dask when distributed is first imported
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(message)s",
                        handlers=[RichHandler(console=console, show_path=False)], force=True)
    for noisy in ("distributed", "dask", "numba", "trimesh"):
        logging.getLogger(noisy).setLevel(logging.INFO if verbose else logging.WARNING)


def print_summary(result) -> None:
    """The table of a stage's StageResult (objects, ok, failed, skipped, time) and its failure reasons."""
    from rich.markup import escape

    t = Table(title=escape(f"stage {result.stage}: {result.store}"))
    for col in ("objects", "ok (this run)", "failed", "skipped (done before)", "time"):
        t.add_column(col, justify="right")
    t.add_row(str(result.total), str(result.ok), str(result.failed), str(result.skipped), f"{result.seconds:.1f} s")
    console.print(t)
    if result.failures:
        ft = Table(title="failed objects", show_lines=False)
        ft.add_column("id")
        ft.add_column("reason")
        for f in result.failures[:20]:
            ft.add_row(escape(str(f["id"])), escape(str(f["error"])))
        if len(result.failures) > 20:
            ft.add_row("…", escape(f"{len(result.failures) - 20} more: t2s-data info {result.store}"))
        console.print(ft)
    from .store import in_process_only

    if in_process_only(result.store):
        console.print(f"[yellow]note:[/] {escape(str(result.store))} lives in this process's memory and is gone when it exits")


interruptible = cli_boundary("finished objects are kept")  # a stage command: Ctrl-C keeps finished objects

STORE_HELP = "store: a folder or an fsspec URL (file://, s3://, …; docs/stores.md, Store locations)"


def store_location(value: str):
    """A --store value as a location (a URL stays a string; a path becomes absolute)."""
    from .store import store_location as location

    return location(value)


def local_out(out: str) -> Path:
    """--out of a preview: a local file (a URL is refused: previews are for a person to open)."""
    import os

    from .errors import ConfigError
    from .store import is_url

    if is_url(out):
        raise ConfigError(f"--out {out}: previews are written to a local file; give a path such as preview.png "
                          "(the store itself may be a URL)")
    path = Path(out).expanduser()
    if path.is_dir():
        raise ConfigError(f"--out {path} is a folder; give a file name such as {path / 'preview.png'}")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {path}: folder {parent} cannot be created ({exc.strerror or exc}); "
                          "choose another --out") from None
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"--out {path} is not writable; choose another --out")
    return path


def t2s_version() -> str:
    """The installed t2s distribution's version (``pyproject.toml``)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("t2s")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def _print_version(value: bool) -> None:
    if value:
        import typer

        typer.echo(f"t2s {t2s_version()}")  # stdout, plain: scripts read it
        raise typer.Exit()


def version_option():
    """``--version`` of every t2s command line: print the version and exit (eager: before anything else)."""
    import typer

    return typer.Option(False, "--version", callback=_print_version, is_eager=True, expose_value=True,
                        help="print t2s's version and exit")
